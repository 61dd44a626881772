//! pyengine's native core.
//!
//! Plain Rust lives in the modules below; `python` (behind the `python`
//! feature, which maturin enables) is the thin pyo3 layer that exposes them
//! as `pyengine._native`.
//!
//! Module graph (no cycles): [`layer`] is the contract every backend
//! implements (layers, frame, validation, triangle set-up); the backends
//! `raster` (fused, the default), `skia` (tiny-skia) and `gpu` (wgpu, cargo
//! feature `wgpu`) are private and depend on [`layer`] only; [`compose`]
//! dispatches to them ([`composite`], [`Backend`]). [`synth`] is the
//! clone-mode texture synthesis of the streaming transfer (Eq. 14–15);
//! [`outline`] the keep mask that holds a wider avatar inside the person's
//! outline; [`colour`] Eq. 16's robust colour statistics; [`colour_matrix`]
//! Eq. 16's PCA colour matrix; [`transfer_forehead`] the forehead blend's
//! texture; [`transfer_shape`] the streaming transfer's shape (Eq. 12);
//! [`occlusion`] one frame of the occlusion mask (scores, cleaning,
//! stability in time) in one pass.

pub mod colour;
pub mod colour_matrix;
pub mod compose;
pub mod layer;
pub mod occlusion;
pub mod outline;
pub mod pixels;
pub mod synth;
pub mod transfer_forehead;
pub mod transfer_shape;

mod raster;
mod skia;

#[cfg(feature = "wgpu")]
mod gpu;

pub use compose::{composite, composite_fused, composite_fused_kernel, Backend};
pub use layer::{ComposeError, Frame, Layer};
pub use raster::Kernel;

/// A description of the GPU adapter the wgpu backend renders on, or why
/// there is none (no Vulkan driver); the device is created on first use.
#[cfg(feature = "wgpu")]
pub use gpu::adapter_info as wgpu_adapter_info;

#[cfg(feature = "python")]
mod python;

/// Version of the native core (the crate version).
pub const VERSION: &str = env!("CARGO_PKG_VERSION");
