//! `dgfusion._core`: conversion only. Arrays come in as numpy views, go to the
//! pure functions, and errors become `ValueError`s (a bad argument, an overflowing
//! size included) or `MemoryError`s (an allocation refused).
//!
//! Every binding runs its body in [`guarded`], so a panic that still happens (a bug)
//! reaches Python as a `RuntimeError` naming the op, never as pyo3's
//! `PanicException` (a `BaseException` that `except Exception` lets through).
//!
//! The `///` comment of a `#[pyfunction]` is its Python docstring, copied into the
//! stub `_core.pyi` by `scripts/gen_core_stub.py` (with the argument names and
//! defaults of its signature); `//` comments are for Rust readers.

use std::any::Any;
use std::panic::{catch_unwind, AssertUnwindSafe};

use numpy::ndarray::ArrayView3;
use numpy::{Element, PyArray3};
use pyo3::exceptions::{PyMemoryError, PyRuntimeError, PyValueError};
use pyo3::prelude::*;

use crate::buffers::{recycle, Recyclable};
use crate::error::{Error, Result};

mod depth;
mod geometry;
mod instance;
mod simd;

impl From<Error> for PyErr {
    fn from(err: Error) -> PyErr {
        match err {
            Error::InvalidArgument { .. } => PyValueError::new_err(err.to_string()),
            Error::OutOfMemory { .. } => PyMemoryError::new_err(err.to_string()),
        }
    }
}

/// Runs the body of the binding `op`; a panic inside it (the kernels' rayon jobs
/// included) becomes a `RuntimeError` naming `op` and the panic's message.
fn guarded<T>(op: &'static str, body: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    // Unwind safety: the kernels share only the recycled buffers and the voxel scratch,
    // whose locks are only tried (a poisoned one is skipped), and the thread-pool
    // state, which recovers from poisoning.
    catch_unwind(AssertUnwindSafe(body)).unwrap_or_else(|payload| {
        Err(PyRuntimeError::new_err(format!("{op}: internal error (Rust panic: {}); please report the input", panic_message(&*payload))))
    })
}

fn panic_message(payload: &(dyn Any + Send)) -> &str {
    payload.downcast_ref::<&str>().copied().or_else(|| payload.downcast_ref::<String>().map(String::as_str)).unwrap_or("no message")
}

/// Checks that numpy can describe an array of `shape` and `T` values: the product of
/// its non-zero lengths in bytes must fit `isize` (numpy refuses a larger one, even an
/// empty one, and rust-numpy would then be handed a NULL array).
fn check_array_shape<T>(shape: &[usize], argument: &'static str) -> Result<()> {
    let size = std::mem::size_of::<T>();
    let bytes = shape.iter().filter(|&&d| d > 0).try_fold(size, |n, &d| n.checked_mul(d));
    match bytes {
        Some(b) if b <= isize::MAX as usize => Ok(()),
        _ => Err(Error::invalid(argument, format!("an array of shape {shape:?} ({size}-byte values) would exceed 2^63 bytes"))),
    }
}

/// Owner of an output array's memory: when numpy frees the array, the buffer goes
/// back to the pool of [`crate::buffers`] instead of to the allocator.
#[pyclass(frozen)]
struct RecycledBuffer {
    _data: Box<dyn Send + Sync>,
}

struct Recycle<T: Recyclable>(Vec<T>);

impl<T: Recyclable> Drop for Recycle<T> {
    fn drop(&mut self) {
        recycle(std::mem::take(&mut self.0));
    }
}

/// `v` as a C-contiguous `shape` array whose memory is recycled when it is freed.
fn recycled_array3<'py, T: Element + Recyclable + Sync>(
    py: Python<'py>,
    mut v: Vec<T>,
    shape: [usize; 3],
    argument: &'static str,
) -> PyResult<Bound<'py, PyAny>> {
    check_array_shape::<T>(&shape, argument)?;
    if Some(v.len()) != shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)) {
        return Err(PyValueError::new_err(format!("internal error: {} values for shape {shape:?}", v.len())));
    }
    let ptr = v.as_mut_ptr();
    // Moving the vector into its owner leaves its heap memory where it is.
    let owner = Bound::new(py, RecycledBuffer { _data: Box::new(Recycle(v)) })?;
    // SAFETY: `ptr` holds `shape`'s product of values, owned by `owner` (never
    // reallocated, freed only when `owner` is), which becomes the array's base.
    unsafe {
        let view = ArrayView3::from_shape_ptr(shape, ptr as *const T);
        Ok(PyArray3::borrow_from_array(&view, owner.into_any()).into_any())
    }
}

/// Panics in Rust (on this thread or in the kernels' pool): raises ``RuntimeError`` (tests only).
// The tests' view of the binding edge ([`guarded`]), which no input of a real op reaches.
#[pyfunction]
fn _panic_probe(in_pool: bool) -> PyResult<()> {
    guarded("_panic_probe", || {
        let boom = || -> PyResult<()> { panic!("probe") };
        if in_pool {
            crate::threads::install(|| rayon::join(boom, || ()).0)
        } else {
            boom()
        }
    })
}

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    depth::register(m)?;
    m.add_function(wrap_pyfunction!(_panic_probe, m)?)?;
    geometry::register(m)?;
    instance::register(m)?;
    simd::register(m)?;
    Ok(())
}
