//! Thin pyo3 layer: argument checking and GIL handling only.

use numpy::{PyArrayMethods, PyReadwriteArray3, PyUntypedArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

/// Premultiply an `(H, W, 4) uint8` C-contiguous RGBA array in place.
#[pyfunction]
fn premultiply(py: Python<'_>, mut image: PyReadwriteArray3<'_, u8>) -> PyResult<()> {
    let shape = image.shape().to_vec();
    if shape[2] != 4 {
        return Err(PyValueError::new_err(format!(
            "expected an (H, W, 4) RGBA array, got shape {:?}",
            shape
        )));
    }
    let slice = image
        .as_slice_mut()
        .map_err(|_| PyValueError::new_err("RGBA array must be C-contiguous"))?;
    py.detach(|| crate::pixels::premultiply_rgba8(slice))
        .map_err(PyValueError::new_err)
}

#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", crate::VERSION)?;
    m.add_function(wrap_pyfunction!(premultiply, m)?)?;
    Ok(())
}
