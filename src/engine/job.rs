//! One queued unit of work: a request's frames, the semaphore permits they hold, and the
//! type-erased completion that carries the result back to the caller.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::{oneshot, OwnedSemaphorePermit};

use super::EngineFrame;
use super::{EngineError, JobOutput};

/// Shared by the jobs of one connection; set once any of them is skipped.
pub type CancelFlag = Arc<AtomicBool>;

/// The caller's side of a job, without its result type.
pub(super) trait Completion: Send {
    fn receiver_gone(&self) -> bool;
    fn complete(self: Box<Self>, result: Result<JobOutput, EngineError>);
}

pub(super) struct Reply<T, F> {
    pub tx: oneshot::Sender<T>,
    pub complete: F,
}

impl<T, F> Completion for Reply<T, F>
where
    T: Send,
    F: FnOnce(Result<JobOutput, EngineError>) -> T + Send,
{
    fn receiver_gone(&self) -> bool {
        self.tx.is_closed()
    }

    fn complete(self: Box<Self>, result: Result<JobOutput, EngineError>) {
        let value = (self.complete)(result);
        // The receiver may have gone since; the callback has done its work either way.
        let _ = self.tx.send(value);
    }
}

pub(super) struct Job {
    pub frames: Vec<EngineFrame>,
    pub submitted: Instant,
    completion: Option<Box<dyn Completion>>,
    cancel: Option<CancelFlag>,
    /// Set when the batch that took it found it abandoned: it is completed unrun.
    skipped: bool,
    // Held until the job is dropped, so queue depth counts running frames too.
    _permit: OwnedSemaphorePermit,
}

impl Job {
    pub fn new(
        frames: Vec<EngineFrame>,
        completion: Box<dyn Completion>,
        cancel: Option<CancelFlag>,
        permit: OwnedSemaphorePermit,
        submitted: Instant,
    ) -> Job {
        Job { frames, submitted, completion: Some(completion), cancel, skipped: false, _permit: permit }
    }

    /// True when nobody waits for the result any more (or an earlier job of the same
    /// connection was skipped).
    pub fn abandoned(&self) -> bool {
        self.cancel.as_ref().is_some_and(|c| c.load(Ordering::Acquire))
            || self.completion.as_ref().is_none_or(|c| c.receiver_gone())
    }

    /// Marks the job to be completed unrun, and its connection cancelled, so the
    /// connection's later jobs are skipped too.
    pub fn skip(&mut self) {
        self.skipped = true;
        if let Some(c) = &self.cancel {
            c.store(true, Ordering::Release);
        }
    }

    pub fn is_skipped(&self) -> bool {
        self.skipped
    }

    /// Drops the job without running its callback: it was never accepted (the caller got
    /// an error from `submit` instead and may hold locks the callback would take).
    pub fn discard(mut self) {
        self.completion.take();
    }

    pub fn finish(&mut self, result: Result<JobOutput, EngineError>) {
        if let Some(c) = self.completion.take() {
            c.complete(result);
        }
    }
}

impl Drop for Job {
    /// A job dropped unfinished (the engine stopped) still runs its callback, so callers
    /// never leak what they reserved for it.
    fn drop(&mut self) {
        self.finish(Err(EngineError::Stopped));
    }
}
