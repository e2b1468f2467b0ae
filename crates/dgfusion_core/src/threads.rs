//! The crate's own rayon pool.
//!
//! rayon's global pool can be built only once, so the kernels run in a pool of
//! their own (entered with [`install`]) whose size [`set_num_threads`] changes at
//! any time. Every kernel gives bit-identical output for any pool size: parallel
//! loops only write independent items (no floating-point reductions across
//! threads).
//!
//! Fork safety: torch DataLoader workers `fork()` the process, and a rayon pool's
//! threads do not exist in the child. The pool remembers the process id it was
//! built in; a child sees another id, leaks the parent's (dead) pool without
//! touching it and builds a fresh one. (The state lock is held only for a few
//! instructions, never while kernels run, so a fork cannot inherit it locked
//! except in the rare case another thread was inside `set_num_threads` or a
//! pool build at that instant.)

use std::sync::{Arc, Mutex, MutexGuard, OnceLock};

use rayon::ThreadPool;

use crate::error::{Error, Result};

/// Environment variable read for the default pool size.
pub const ENV_NUM_THREADS: &str = "DGFUSION_NUM_THREADS";

struct PoolState {
    /// Process that built `pool` (0 before the first build).
    pid: u32,
    /// Requested size; 0 = the default.
    threads: usize,
    pool: Option<Arc<ThreadPool>>,
}

static STATE: Mutex<PoolState> = Mutex::new(PoolState { pid: 0, threads: 0, pool: None });

fn state() -> MutexGuard<'static, PoolState> {
    // A panic while holding the lock cannot leave the state inconsistent.
    STATE.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The most threads a pool may have: more only adds start-up time and memory (a
/// thread's stack) to CPU-bound kernels, and a typo of a few zeros would stall the
/// process while it spawns them.
pub const MAX_THREADS: usize = 1024;

/// `DGFUSION_NUM_THREADS` when set to a positive integer (at most [`MAX_THREADS`]),
/// else the number of CPUs.
fn default_threads() -> usize {
    std::env::var(ENV_NUM_THREADS)
        .ok()
        .and_then(|v| v.trim().parse::<u128>().ok())
        .filter(|&n| n > 0)
        .map(|n| n.min(MAX_THREADS as u128) as usize)
        .unwrap_or_else(cpus)
}

/// The CPUs this process may use, read once: `available_parallelism` reads the cgroup's
/// CPU quota from files, 17 µs a call.
fn cpus() -> usize {
    static CPUS: OnceLock<usize> = OnceLock::new();
    *CPUS.get_or_init(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

/// Forgets a pool built by another (parent) process: its threads are gone, so
/// dropping it could wait on them.
fn forget_foreign_pool(s: &mut PoolState) {
    let pid = std::process::id();
    if s.pid != pid {
        if let Some(stale) = s.pool.take() {
            std::mem::forget(stale);
        }
        s.pid = pid;
    }
}

/// Sets the number of threads of the kernels' pool (`1 <= n <=` [`MAX_THREADS`]).
pub fn set_num_threads(n: usize) -> Result<()> {
    if n == 0 || n > MAX_THREADS {
        return Err(Error::invalid("n", format!("expected a number of threads in 1..={MAX_THREADS}, got {n}")));
    }
    let mut s = state();
    forget_foreign_pool(&mut s);
    if s.threads != n {
        s.threads = n;
        s.pool = None; // running `install`s keep the old pool alive until they finish
    }
    Ok(())
}

/// The number of threads the kernels use: the size set, else the size of this process's
/// pool, else (no kernel has run yet) the default.
pub fn get_num_threads() -> usize {
    let s = state();
    if s.threads > 0 {
        s.threads
    } else if let Some(pool) = s.pool.as_ref().filter(|_| s.pid == std::process::id()) {
        pool.current_num_threads()
    } else {
        default_threads()
    }
}

/// The pool of this process, built on first use; `None` if the OS refuses threads.
fn pool() -> Option<Arc<ThreadPool>> {
    let mut s = state();
    forget_foreign_pool(&mut s);
    if s.pool.is_none() {
        let n = if s.threads > 0 { s.threads } else { default_threads() };
        s.pool = rayon::ThreadPoolBuilder::new().num_threads(n).thread_name(|i| format!("dgfusion-{i}")).build().ok().map(Arc::new);
    }
    s.pool.clone()
}

/// Runs `f` inside the kernels' pool, so rayon iterators in `f` use it.
///
/// Falls back to running `f` on the calling thread (rayon then uses its global
/// pool) only when no pool can be built.
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match pool() {
        Some(p) => p.install(f),
        None => f(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn set_and_get() {
        let before = get_num_threads();
        set_num_threads(3).unwrap();
        assert_eq!(get_num_threads(), 3);
        assert_eq!(install(rayon::current_num_threads), 3);
        assert!(set_num_threads(0).is_err());
        assert!(set_num_threads(MAX_THREADS + 1).is_err());
        assert_eq!(get_num_threads(), 3);
        set_num_threads(before).unwrap();
    }
}
