//! `dgfusion._core`: conversion only. Arrays come in as numpy views, go to the
//! pure functions, and errors become `ValueError`s.

use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;

use crate::error::Error;

mod geometry;
mod instance;

impl From<Error> for PyErr {
    fn from(err: Error) -> PyErr {
        PyValueError::new_err(err.to_string())
    }
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    geometry::register(m)?;
    instance::register(m)?;
    Ok(())
}
