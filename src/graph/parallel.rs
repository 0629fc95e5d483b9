//! The mapper's helper thread, for the memory-bound reads of a frame (the coded place
//! search and the object similarities), split into pieces of rows.
//!
//! At 10,000 places one frame reads about 18 MB, and one core's share of memory bandwidth
//! bounds it; the pieces are independent, so two cores take them. Measured against
//! the alternatives on the 2-core development VM (`bench --what mapper`):
//! - the model's rayon pool is busy with GEMM blocks, and a job injected there waits
//!   behind them;
//! - a pool of sleeping rayon threads costs two wake-ups a frame (worker, then caller) and
//!   was slower than one thread;
//! - a scoped thread a frame was slower still (each exit unmaps a stack: a TLB shootdown).
//!
//! So one long-lived thread sleeps until a frame hands it work (one wake-up); it and the
//! caller share the frame's pieces, and the caller spins on a flag for the helper's last
//! one. A second caller while the helper is busy (two sessions' appliers at once) computes
//! all its pieces itself.

use std::panic::{catch_unwind, resume_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, OnceLock};

/// About the bytes a piece of a frame's reads should cover: pieces much smaller cost more
/// to hand over than they save.
pub(crate) const PIECE_BYTES: usize = 1 << 20;

/// A job with its borrows' lifetimes erased; see [`map_pieces`] for why that is sound.
type Job = Box<dyn FnOnce() + Send + 'static>;

struct Helper {
    job: Mutex<Option<Job>>,
    posted: Condvar,
    /// Held by the one caller whose job the helper runs (or is about to).
    busy: AtomicBool,
}

fn helper() -> Option<&'static Helper> {
    static HELPER: OnceLock<Option<&'static Helper>> = OnceLock::new();
    *HELPER.get_or_init(|| {
        if std::thread::available_parallelism().map_or(1, |n| n.get()) < 2 {
            return None;
        }
        let helper: &'static Helper =
            Box::leak(Box::new(Helper { job: Mutex::new(None), posted: Condvar::new(), busy: AtomicBool::new(false) }));
        let spawned = std::thread::Builder::new().name("mapper-helper".into()).spawn(move || loop {
            let job = {
                let mut slot = helper.job.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
                loop {
                    match slot.take() {
                        Some(job) => break job,
                        None => slot = helper.posted.wait(slot).unwrap_or_else(std::sync::PoisonError::into_inner),
                    }
                }
            };
            job();
        });
        spawned.ok().map(|_| helper)
    })
}

/// `f` of every piece, in order. When there are several pieces and the helper is free, the
/// caller and the helper take pieces in turn from a shared counter, so they finish together
/// whatever each piece costs; otherwise the caller computes them all. A panic in `f` is
/// resumed here.
pub(crate) fn map_pieces<P, R, F>(pieces: &[P], f: F) -> Vec<R>
where
    P: Sync,
    R: Send,
    F: Fn(&P) -> R + Sync,
{
    let helper = match helper() {
        Some(h) if pieces.len() > 1 => h,
        _ => return pieces.iter().map(f).collect(),
    };
    if helper.busy.compare_exchange(false, true, Ordering::Acquire, Ordering::Relaxed).is_err() {
        return pieces.iter().map(f).collect();
    }
    let slots: Vec<Mutex<Option<std::thread::Result<R>>>> = pieces.iter().map(|_| Mutex::new(None)).collect();
    let next = AtomicUsize::new(0);
    let work = || loop {
        let i = next.fetch_add(1, Ordering::Relaxed);
        let Some(piece) = pieces.get(i) else { break };
        let r = catch_unwind(AssertUnwindSafe(|| f(piece)));
        *slots[i].lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(r);
    };
    let done = AtomicBool::new(false);
    {
        let (work, done) = (&work, &done);
        let job: Box<dyn FnOnce() + Send + '_> = Box::new(move || {
            work();
            done.store(true, Ordering::Release);
        });
        // SAFETY: the job borrows `pieces`, `f`, `slots`, `next` and `done`, which all live
        // until this function returns; it does not return before `done` is set, the job's
        // last access to them, and `work` cannot unwind (each `f` runs under catch_unwind).
        let job: Job = unsafe { std::mem::transmute::<Box<dyn FnOnce() + Send + '_>, Job>(job) };
        *helper.job.lock().unwrap_or_else(std::sync::PoisonError::into_inner) = Some(job);
        helper.posted.notify_one();
    }
    work();
    // The helper is on its last piece at most, so the wait is short: spin, and give the
    // core away only if the helper has not even been scheduled yet.
    let mut spins = 0u32;
    while !done.load(Ordering::Acquire) {
        spins += 1;
        if spins < 1 << 16 {
            std::hint::spin_loop();
        } else {
            std::thread::yield_now();
        }
    }
    helper.busy.store(false, Ordering::Release);
    slots
        .into_iter()
        .map(|slot| {
            match slot
                .into_inner()
                .unwrap_or_else(std::sync::PoisonError::into_inner)
                .expect("every piece was computed")
            {
                Ok(r) => r,
                Err(panic) => resume_unwind(panic),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_piece_is_mapped_in_order() {
        for n in [0, 1, 2, 7, 64] {
            let pieces: Vec<u64> = (0..n).collect();
            for _ in 0..50 {
                assert_eq!(map_pieces(&pieces, |&p| p * p), pieces.iter().map(|p| p * p).collect::<Vec<_>>());
            }
        }
    }

    #[test]
    fn concurrent_callers_all_get_their_results() {
        let threads: Vec<_> = (0..4u64)
            .map(|t| {
                std::thread::spawn(move || {
                    let pieces: Vec<u64> = (0..9).collect();
                    for i in 0..200u64 {
                        let want: Vec<u64> = pieces.iter().map(|p| p * t + i).collect();
                        assert_eq!(map_pieces(&pieces, |p| p * t + i), want);
                    }
                })
            })
            .collect();
        threads.into_iter().for_each(|t| t.join().unwrap());
    }

    #[test]
    fn a_panic_in_a_piece_reaches_the_caller_and_the_helper_carries_on() {
        let pieces = [1, 2, 3, 4];
        let caught = catch_unwind(|| map_pieces(&pieces, |&p| if p == 3 { panic!("piece 3") } else { p }));
        assert!(caught.is_err());
        assert_eq!(map_pieces(&pieces, |&p| p + 1), vec![2, 3, 4, 5]);
    }
}
