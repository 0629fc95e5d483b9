//! A request body that fails when the client stops sending or trickles: no data for
//! `--body-timeout`, or, over all the time the server has waited on it, less than
//! `--body-min-rate` bytes a second beyond a first `--body-timeout` of grace.
//!
//! Only time spent waiting counts: while a handler is busy and does not read (an NDJSON
//! stream with a full queue), the client is not to blame and no clock runs.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, OnceLock};
use std::task::{Context, Poll};
use std::time::Duration;

use axum::body::Bytes;
use hyper::body::{Body, Frame, SizeHint};
use tokio::time::{Instant, Sleep};

use crate::server::error::BodyTimeout;

/// How slow a request body may be. `timeout: None` turns both checks off.
#[derive(Clone, Copy, Debug)]
pub struct BodyLimits {
    pub timeout: Option<Duration>,
    /// Bytes per second of waiting, after a first `timeout` of grace; 0: no rate check.
    pub min_rate: u64,
}

/// Set once a body timed out, so the response to it can say so (408).
pub type Expired = Arc<OnceLock<BodyTimeout>>;

pub struct TimedBody<B> {
    inner: B,
    limits: BodyLimits,
    expired: Expired,
    /// Bytes received, and time spent waiting for them (closed episodes).
    bytes: u64,
    waited: Duration,
    /// The current wait: when it began, and the alarm for its deadline.
    waiting: Option<(Instant, Pin<Box<Sleep>>, BodyTimeout)>,
    done: bool,
}

impl<B> TimedBody<B> {
    pub fn new(inner: B, limits: BodyLimits, expired: Expired) -> TimedBody<B> {
        TimedBody { inner, limits, expired, bytes: 0, waited: Duration::ZERO, waiting: None, done: false }
    }

    /// The deadline of a wait that begins `now`, and the failure it stands for.
    fn deadline(&self, now: Instant, timeout: Duration) -> (Instant, BodyTimeout) {
        let stall = (now + timeout, BodyTimeout::Stalled(timeout));
        if self.limits.min_rate == 0 {
            return stall;
        }
        let earned = Duration::from_secs_f64(self.bytes as f64 / self.limits.min_rate as f64);
        let left = (timeout + earned).saturating_sub(self.waited);
        let slow = (now + left, BodyTimeout::TooSlow(self.limits.min_rate));
        if slow.0 < stall.0 {
            slow
        } else {
            stall
        }
    }

    fn end_wait(&mut self) {
        if let Some((since, _, _)) = self.waiting.take() {
            self.waited += since.elapsed();
        }
    }
}

impl<B> Body for TimedBody<B>
where
    B: Body<Data = Bytes> + Unpin,
    B::Error: Into<axum::BoxError>,
{
    type Data = Bytes;
    type Error = axum::BoxError;

    fn poll_frame(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Result<Frame<Bytes>, Self::Error>>> {
        let this = &mut *self;
        if this.done {
            return Poll::Ready(None);
        }
        match Pin::new(&mut this.inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => {
                this.end_wait();
                this.bytes += frame.data_ref().map_or(0, |d| d.len() as u64);
                Poll::Ready(Some(Ok(frame)))
            }
            Poll::Ready(other) => {
                this.end_wait();
                this.done = other.is_none();
                Poll::Ready(other.map(|r| r.map_err(Into::into)))
            }
            Poll::Pending => {
                let Some(timeout) = this.limits.timeout else { return Poll::Pending };
                if this.waiting.is_none() {
                    let now = Instant::now();
                    let (at, why) = this.deadline(now, timeout);
                    this.waiting = Some((now, Box::pin(tokio::time::sleep_until(at)), why));
                }
                let (_, alarm, why) = this.waiting.as_mut().expect("set above");
                if alarm.as_mut().poll(cx).is_pending() {
                    return Poll::Pending;
                }
                let why = why.clone();
                this.done = true;
                let _ = this.expired.set(why.clone());
                Poll::Ready(Some(Err(why.into())))
            }
        }
    }

    fn is_end_stream(&self) -> bool {
        self.done || self.inner.is_end_stream()
    }

    fn size_hint(&self) -> SizeHint {
        self.inner.size_hint()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use futures_util::StreamExt;
    use tokio::sync::mpsc;

    /// A body fed by hand, and what reading it all gives: the bytes, or the failure.
    fn fed(limits: BodyLimits) -> (mpsc::Sender<&'static [u8]>, TimedBody<axum::body::Body>, Expired) {
        let (tx, rx) = mpsc::channel::<&'static [u8]>(16);
        let stream = tokio_stream::wrappers::ReceiverStream::new(rx).map(|b| Ok::<_, std::io::Error>(Bytes::from(b)));
        let expired = Expired::default();
        (tx, TimedBody::new(axum::body::Body::from_stream(stream), limits, expired.clone()), expired)
    }

    async fn read_all(body: TimedBody<axum::body::Body>) -> Result<usize, String> {
        let mut stream = axum::body::Body::new(body).into_data_stream();
        let mut n = 0;
        while let Some(chunk) = stream.next().await {
            n += chunk.map_err(|e| e.to_string())?.len();
        }
        Ok(n)
    }

    const MS: fn(u64) -> Duration = Duration::from_millis;

    #[tokio::test(start_paused = true)]
    async fn a_stall_fails_after_the_timeout_and_steady_chunks_pass() {
        let (tx, body, expired) = fed(BodyLimits { timeout: Some(MS(100)), min_rate: 0 });
        let start = Instant::now();
        let reader = tokio::spawn(read_all(body));
        for _ in 0..5 {
            tx.send(b"0123456789").await.unwrap();
            tokio::time::sleep(MS(90)).await;
        }
        let err = reader.await.unwrap().expect_err("a stall after the last chunk");
        assert!(err.contains("no data for 100ms"), "{err}");
        assert_eq!(start.elapsed(), MS(450 + 100 - 90), "the clock ran from the last chunk");
        assert_eq!(expired.get(), Some(&BodyTimeout::Stalled(MS(100))));
        drop(tx);

        let (tx, body, expired) = fed(BodyLimits { timeout: Some(MS(100)), min_rate: 0 });
        let reader = tokio::spawn(read_all(body));
        tx.send(b"abc").await.unwrap();
        drop(tx);
        assert_eq!(reader.await.unwrap(), Ok(3));
        assert!(expired.get().is_none());
    }

    #[tokio::test(start_paused = true)]
    async fn a_trickle_under_the_min_rate_fails_after_the_grace() {
        // A byte every 50 ms never stalls for 100 ms, but is 20 B/s against 1000.
        let (tx, body, expired) = fed(BodyLimits { timeout: Some(MS(100)), min_rate: 1000 });
        let start = Instant::now();
        let reader = tokio::spawn(read_all(body));
        let feeder = tokio::spawn(async move {
            while tx.send(b"x").await.is_ok() {
                tokio::time::sleep(MS(50)).await;
            }
        });
        let err = reader.await.unwrap().expect_err("too slow");
        assert!(err.contains("slower than 1000 bytes/s"), "{err}");
        // 100 ms of grace plus 1 ms earned per byte: cut a little after 100 ms.
        assert!(start.elapsed() >= MS(100) && start.elapsed() <= MS(110), "{:?}", start.elapsed());
        assert_eq!(expired.get(), Some(&BodyTimeout::TooSlow(1000)));
        feeder.abort();
    }

    #[tokio::test(start_paused = true)]
    async fn time_the_reader_is_busy_does_not_count() {
        let (tx, body, expired) = fed(BodyLimits { timeout: Some(MS(100)), min_rate: 1000 });
        let feeder = tokio::spawn(async move {
            for _ in 0..3 {
                tx.send(b"0123456789").await.unwrap();
                tokio::time::sleep(MS(520)).await;
            }
        });
        let mut stream = axum::body::Body::new(body).into_data_stream();
        let start = Instant::now();
        for _ in 0..3 {
            assert_eq!(stream.next().await.unwrap().unwrap().len(), 10);
            // The handler works on what it got, not reading: the client waits on us. Each
            // read then waits 20 ms, well inside the rate; the wall clock (over 1 s for 30
            // bytes) would not be.
            tokio::time::sleep(MS(500)).await;
        }
        assert!(stream.next().await.is_none());
        assert!(start.elapsed() > MS(1500));
        assert!(expired.get().is_none());
        feeder.await.unwrap();
    }
}
