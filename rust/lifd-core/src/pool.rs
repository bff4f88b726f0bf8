//! The thread pools every parallel loop of the core runs on, one set per process.
//!
//! Rayon's global pool does not survive `fork()`: the child inherits the pool's bookkeeping but
//! not its threads, so the first parallel call in a forked child (a `PyTorch` `DataLoader` worker
//! on Linux, say) waits forever. The core therefore keeps its own pools, tagged with the id of
//! the process that built them, and builds fresh ones when it finds itself in a new process.
//! Compute (the SCI) runs on a pool sized to the cores; reads (window gathers) on a wider one,
//! since a cold read spends its time waiting on the disk.

use std::sync::{Arc, Mutex};

type Tagged = Option<(u32, Arc<rayon::ThreadPool>)>;

static POOL: Mutex<Tagged> = Mutex::new(None);
static IO_POOL: Mutex<Tagged> = Mutex::new(None);

/// Threads for reads: more than cores, so that a cold read keeps several requests in flight.
fn io_threads() -> usize {
    std::thread::available_parallelism().map_or(8, |n| (4 * n.get()).max(8))
}

fn tagged(slot: &Mutex<Tagged>, threads: Option<usize>) -> Option<Arc<rayon::ThreadPool>> {
    let pid = std::process::id();
    let mut slot = slot
        .lock()
        .unwrap_or_else(std::sync::PoisonError::into_inner);
    if let Some((owner, pool)) = slot.as_ref() {
        if *owner == pid {
            return Some(Arc::clone(pool));
        }
    }
    // A pool inherited across fork has no threads here; dropping it would wait on them.
    if let Some(stale) = slot.take() {
        std::mem::forget(stale);
    }
    let mut builder = rayon::ThreadPoolBuilder::new();
    if let Some(n) = threads {
        builder = builder.num_threads(n);
    }
    let pool = Arc::new(builder.build().ok()?);
    *slot = Some((pid, Arc::clone(&pool)));
    Some(pool)
}

/// Runs `f` on this process's compute pool, so that its parallel iterators use live threads;
/// if no pool can be built, `f` runs on the calling thread's default pool.
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match tagged(&POOL, None) {
        Some(pool) => pool.install(f),
        None => f(),
    }
}

/// Runs `f` on this process's I/O pool (more threads than cores, for reads that may wait on
/// the disk); otherwise as [`install`].
pub fn install_io<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match tagged(&IO_POOL, Some(io_threads())) {
        Some(pool) => pool.install(f),
        None => f(),
    }
}

#[cfg(test)]
mod tests {
    use rayon::prelude::*;

    use super::*;

    #[test]
    fn parallel_work_runs_on_the_process_pools() {
        let total: u64 = install(|| (0..1000_u64).into_par_iter().sum());
        assert_eq!(total, 499_500);
        let threads = install_io(rayon::current_num_threads);
        assert_eq!(threads, io_threads());
        let a = tagged(&POOL, None).unwrap();
        let b = tagged(&POOL, None).unwrap();
        assert!(Arc::ptr_eq(&a, &b));
    }
}
