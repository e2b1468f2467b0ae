//! Large output buffers: reserved without zeroing, on transparent huge pages.
//!
//! First-touch page faults on 4 KiB pages cost more than the writes that follow (6000
//! faults for a 24 MB voxel buffer), so on Linux buffers of several MiB ask the kernel
//! for 2 MiB pages. The kernels then write every value once (no zeroing pass).

use crate::error::{Error, Result};

/// An empty vector with room for `len` values (see the module docs); `argument` is named
/// in the error when the buffer cannot be allocated.
pub fn buffer<T>(len: usize, argument: &'static str) -> Result<Vec<T>> {
    let mut v: Vec<T> = Vec::new();
    v.try_reserve_exact(len).map_err(|_| Error::invalid(argument, format!("a buffer of {len} values does not fit in memory")))?;
    #[cfg(target_os = "linux")]
    {
        const HUGE: usize = 2 << 20;
        let bytes = len * std::mem::size_of::<T>();
        if bytes >= HUGE {
            let start = v.as_ptr() as usize;
            let (lo, hi) = (start.next_multiple_of(HUGE), (start + bytes) / HUGE * HUGE);
            if hi > lo {
                // SAFETY: [lo, hi) lies inside this vector's allocation; MADV_HUGEPAGE only
                // changes how the kernel backs the pages and fails harmlessly when unsupported.
                unsafe { libc::madvise(lo as *mut libc::c_void, hi - lo, libc::MADV_HUGEPAGE) };
            }
        }
    }
    Ok(v)
}
