//! Large output buffers, reserved without zeroing: the kernels write every value once.
//!
//! No transparent-huge-page advice: with the common `defrag = madvise` setting the
//! kernel may stall to compact memory when it faults such pages in. A caller that keeps
//! every voxel buffer (so each call gets fresh memory) measured 68-73 ms a call with the
//! advice and 26 ms without; a caller that drops them saw no difference.

use crate::error::{Error, Result};

/// An empty vector with room for `len` values; `argument` is named in the error when
/// the buffer cannot be allocated.
pub fn buffer<T>(len: usize, argument: &'static str) -> Result<Vec<T>> {
    let mut v: Vec<T> = Vec::new();
    v.try_reserve_exact(len).map_err(|_| Error::invalid(argument, format!("a buffer of {len} values does not fit in memory")))?;
    Ok(v)
}
