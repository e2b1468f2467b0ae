//! Which SIMD path the kernels take ([`crate::simd`]).

use pyo3::prelude::*;

use crate::simd;

/// The path every kernel takes in this process.
#[pyfunction]
fn simd_path() -> &'static str {
    simd::path().name()
}

/// The paths this CPU runs, slowest first.
#[pyfunction]
fn simd_paths() -> Vec<&'static str> {
    simd::available().into_iter().map(|p| p.name()).collect()
}

/// ``{site: path}`` of every dispatch site (``module.kernel``), the path it last ran, or ``None``.
#[pyfunction]
fn simd_kernels() -> Vec<(&'static str, Option<&'static str>)> {
    simd::taken().into_iter().map(|(site, path)| (site.name(), path.map(simd::Path::name))).collect()
}

/// Registers the functions; a `DGFUSION_SIMD` that names no path or one this CPU
/// lacks fails the import with a `ValueError` naming it.
pub(super) fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    simd::env_path()?;
    m.add_function(wrap_pyfunction!(simd_path, m)?)?;
    m.add_function(wrap_pyfunction!(simd_paths, m)?)?;
    m.add_function(wrap_pyfunction!(simd_kernels, m)?)?;
    Ok(())
}
