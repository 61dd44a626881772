//! pyengine's native core.
//!
//! Plain Rust lives in the modules below; `python` (behind the `python`
//! feature, which maturin enables) is the thin pyo3 layer that exposes them
//! as `pyengine._native`.

pub mod compose;
pub mod pixels;
pub mod raster;
pub mod skia;

#[cfg(feature = "wgpu")]
pub mod gpu;

pub use compose::{composite, Backend, ComposeError, Frame, Layer};

#[cfg(feature = "python")]
mod python;

/// Version of the native core (the crate version).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
