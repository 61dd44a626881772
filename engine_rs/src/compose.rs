//! Backend dispatch: [`Backend`] names the rasterisers compiled into this
//! build and [`composite`] validates the arguments (see [`crate::layer`] for
//! the contract every backend implements) and hands them to one.

use crate::layer::{validate, ComposeError, Frame, Layer};

/// Threads to use when the caller passes 0: the machine's parallelism.
pub fn default_threads() -> usize {
    std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1)
}

/// The rasteriser backends compiled into this build.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Backend {
    /// Fused half-space rasteriser written here (the default).
    Fused,
    /// tiny-skia: a `Pattern` fill per triangle.
    TinySkia,
    /// wgpu: offscreen render and read-back (feature `wgpu`).
    #[cfg(feature = "wgpu")]
    Wgpu,
}

impl Backend {
    pub const DEFAULT: Backend = Backend::Fused;

    pub fn name(self) -> &'static str {
        match self {
            Backend::Fused => "fused",
            Backend::TinySkia => "tiny-skia",
            #[cfg(feature = "wgpu")]
            Backend::Wgpu => "wgpu",
        }
    }

    pub fn all() -> Vec<Backend> {
        vec![
            Backend::Fused,
            Backend::TinySkia,
            #[cfg(feature = "wgpu")]
            Backend::Wgpu,
        ]
    }

    pub fn parse(name: &str) -> Result<Backend, ComposeError> {
        Backend::all()
            .into_iter()
            .find(|b| b.name() == name)
            .ok_or_else(|| {
                let names: Vec<_> = Backend::all().iter().map(|b| b.name()).collect();
                ComposeError(format!(
                    "unknown compositor backend {name:?} (this build has: {})",
                    names.join(", ")
                ))
            })
    }
}

/// Composite `layers` onto `frame` in place with `backend`, on up to
/// `threads` threads (0 = automatic: the fused backend takes one thread per
/// 150k shaded pixels, at most one per core; tiny-skia one per core).
pub fn composite(
    frame: &mut Frame<'_>,
    layers: &[Layer<'_>],
    backend: Backend,
    threads: usize,
) -> Result<(), ComposeError> {
    validate(frame, layers)?;
    match backend {
        Backend::Fused => {
            crate::raster::composite(frame, layers, threads);
            Ok(())
        }
        Backend::TinySkia => crate::skia::composite(frame, layers, resolve_threads(threads)),
        #[cfg(feature = "wgpu")]
        Backend::Wgpu => crate::gpu::composite(frame, layers),
    }
}

/// The fused backend with its per-pixel kernel chosen: `portable` forces the
/// plain-Rust kernel even where a SIMD one exists (the two are bit-identical;
/// tests compare them). Validates like [`composite`]; `threads` 0 =
/// automatic, as there. Use [`composite`] with [`Backend::Fused`] otherwise.
pub fn composite_fused(
    frame: &mut Frame<'_>,
    layers: &[Layer<'_>],
    threads: usize,
    portable: bool,
) -> Result<(), ComposeError> {
    let kernel = if portable {
        crate::raster::Kernel::Portable
    } else {
        crate::raster::Kernel::best()
    };
    composite_fused_kernel(frame, layers, threads, kernel)
}

/// [`composite_fused`] with any of the per-pixel kernels ([`crate::raster::Kernel`];
/// one this CPU does not run is replaced by the best it does).
pub fn composite_fused_kernel(
    frame: &mut Frame<'_>,
    layers: &[Layer<'_>],
    threads: usize,
    kernel: crate::raster::Kernel,
) -> Result<(), ComposeError> {
    validate(frame, layers)?;
    crate::raster::composite_with(frame, layers, threads, kernel);
    Ok(())
}

/// `threads` as given, or one per core for 0.
fn resolve_threads(threads: usize) -> usize {
    if threads == 0 {
        default_threads()
    } else {
        threads
    }
}
