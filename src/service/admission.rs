//! Admission of uploaded frames before any of them is decoded: how many one request may
//! carry, and a small pool of decoder threads shared by all requests. A decoded frame costs
//! 3 bytes per pixel (48 MiB at 4096x4096) against a few kB on the wire, so decodes running
//! at once must be bounded; and they run on the pool's own few threads rather than on
//! tokio's blocking pool, whose hundreds of threads would each leave freed frames behind in
//! a malloc arena of their own (the model keeps freed blocks, see `model::kernels::alloc`).

use tokio::sync::oneshot;

use crate::service::error::ServiceError;

pub const DEFAULT_MAX_REQUEST_FRAMES: usize = 64;

pub struct Admission {
    decoders: rayon::ThreadPool,
}

impl Admission {
    /// `decoders` threads (at least one): about one per core, since decoding is CPU-bound
    /// and more would only hold more decoded frames at a time.
    pub fn new(decoders: usize) -> Admission {
        let decoders = rayon::ThreadPoolBuilder::new()
            .num_threads(decoders.max(1))
            .thread_name(|i| format!("msg-decode-{i}"))
            .build()
            .expect("decoder threads start");
        Admission { decoders }
    }

    /// One per core of this machine.
    pub fn per_core() -> Admission {
        Admission::new(std::thread::available_parallelism().map_or(1, |n| n.get()))
    }

    pub fn decoders(&self) -> usize {
        self.decoders.current_num_threads()
    }

    /// Runs `work` (a decode) on a decoder thread once one is free; work waiting for a
    /// thread holds only what it captured (the encoded bytes).
    pub async fn decode<T: Send + 'static>(
        &self,
        work: impl FnOnce() -> T + Send + 'static,
    ) -> Result<T, ServiceError> {
        let (tx, rx) = oneshot::channel();
        self.decoders.spawn(move || {
            // The requester may have gone (client disconnected): nothing to hand back.
            let _ = tx.send(work());
        });
        rx.await.map_err(|_| ServiceError::Internal("a decoder thread failed".into()))
    }
}

/// The most frames one request may carry: the per-request limit, and never more than the
/// queue holds (such a request could never be queued).
pub fn request_frame_limit(max_request_frames: usize, queue_capacity: usize) -> usize {
    max_request_frames.min(queue_capacity).max(1)
}

/// Refuses a request of `frames` frames over `limit` (413), counted while the request is
/// read, before its images are decoded.
pub fn admit_count(frames: usize, limit: usize) -> Result<(), ServiceError> {
    if frames > limit {
        return Err(ServiceError::TooManyFrames { frames, capacity: limit });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};
    use std::sync::Arc;

    use super::*;

    #[test]
    fn the_request_limit_is_the_smaller_of_the_flag_and_the_queue() {
        assert_eq!(request_frame_limit(64, 128), 64);
        assert_eq!(request_frame_limit(64, 8), 8);
        assert_eq!(request_frame_limit(0, 8), 1);
        assert!(admit_count(8, 8).is_ok());
        assert!(matches!(admit_count(9, 8), Err(ServiceError::TooManyFrames { frames: 9, capacity: 8 })));
    }

    #[tokio::test]
    async fn no_more_decodes_than_decoder_threads_run_at_once() {
        let admission = Arc::new(Admission::new(2));
        assert_eq!(admission.decoders(), 2);
        let running = Arc::new(AtomicUsize::new(0));
        let peak = Arc::new(AtomicUsize::new(0));
        let tasks: Vec<_> = (0..8)
            .map(|i| {
                let (admission, running, peak) = (admission.clone(), running.clone(), peak.clone());
                tokio::spawn(async move {
                    admission
                        .decode(move || {
                            let now = running.fetch_add(1, Ordering::SeqCst) + 1;
                            peak.fetch_max(now, Ordering::SeqCst);
                            std::thread::sleep(std::time::Duration::from_millis(10));
                            running.fetch_sub(1, Ordering::SeqCst);
                            i
                        })
                        .await
                })
            })
            .collect();
        let mut done = Vec::new();
        for t in tasks {
            done.push(t.await.unwrap().unwrap());
        }
        assert_eq!(done, (0..8).collect::<Vec<_>>(), "each caller gets its own result");
        assert_eq!(peak.load(Ordering::SeqCst), 2);
        assert_eq!(Admission::new(0).decoders(), 1);
    }
}
