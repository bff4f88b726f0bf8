//! The thread pool every parallel loop of the core runs on, one per process.
//!
//! Rayon's global pool does not survive `fork()`: the child inherits the pool's bookkeeping but
//! not its threads, so the first parallel call in a forked child (a `PyTorch` `DataLoader` worker
//! on Linux, say) waits forever. The core therefore keeps its own pool, tagged with the id of
//! the process that built it, and builds a fresh one when it finds itself in a new process.

use std::sync::{Arc, Mutex};

type Tagged = Option<(u32, Arc<rayon::ThreadPool>)>;

static POOL: Mutex<Tagged> = Mutex::new(None);

fn current() -> Option<Arc<rayon::ThreadPool>> {
    let pid = std::process::id();
    let mut slot = POOL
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
    let pool = Arc::new(rayon::ThreadPoolBuilder::new().build().ok()?);
    *slot = Some((pid, Arc::clone(&pool)));
    Some(pool)
}

/// Runs `f` on this process's pool, so that its parallel iterators use live threads; if no
/// pool can be built, `f` runs on the calling thread's default pool.
pub fn install<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    match current() {
        Some(pool) => pool.install(f),
        None => f(),
    }
}

#[cfg(test)]
mod tests {
    use rayon::prelude::*;

    use super::*;

    #[test]
    fn parallel_work_runs_on_the_process_pool() {
        let total: u64 = install(|| (0..1000_u64).into_par_iter().sum());
        assert_eq!(total, 499_500);
        let a = current().unwrap();
        let b = current().unwrap();
        assert!(Arc::ptr_eq(&a, &b));
    }
}
