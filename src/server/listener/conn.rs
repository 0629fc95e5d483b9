//! What one connection is doing (waiting for a request, receiving a request head, serving
//! requests), the deadline that follows from it, and the registry the accept loop picks
//! an idle connection from when every slot is taken.

use std::collections::HashMap;
use std::io;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncWrite, ReadBuf};
use tokio::net::TcpStream;
use tokio::sync::{Notify, OwnedSemaphorePermit};
use tokio::time::Instant;

#[derive(Clone, Copy, Debug)]
enum Phase {
    /// No request under way. `served`: one was answered before (a kept-alive connection).
    Waiting { since: Instant, served: bool },
    /// The first bytes of a request head have come; the head must be complete in time.
    Head { since: Instant },
    /// Requests handed to the router and not finished (their response body not yet sent).
    Busy { requests: usize },
}

/// Timeouts of the connection itself (a request body keeps its own, see `body`).
#[derive(Clone, Copy, Debug)]
pub struct ConnTimeouts {
    pub header: Option<Duration>,
    pub idle: Option<Duration>,
}

/// Why a connection was closed by the server.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Closed {
    HeaderTimeout,
    IdleTimeout,
    /// Every slot was taken and this was the longest-idle connection.
    Evicted,
}

/// The shared state of one connection: written by its socket reads and its requests, read
/// by its watchdog and by the accept loop.
pub struct Watch {
    phase: Mutex<Phase>,
    changed: Notify,
    evicted: AtomicBool,
}

impl Watch {
    pub fn new() -> Arc<Watch> {
        Arc::new(Watch {
            phase: Mutex::new(Phase::Waiting { since: Instant::now(), served: false }),
            changed: Notify::new(),
            evicted: AtomicBool::new(false),
        })
    }

    fn phase(&self) -> std::sync::MutexGuard<'_, Phase> {
        self.phase.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Bytes arrived from the client.
    fn on_bytes(&self) {
        let mut phase = self.phase();
        if let Phase::Waiting { since, served } = *phase {
            // A new connection's first request keeps the clock started at accept: a client
            // that waits before its first byte gets no extra time for the head.
            let since = if served { Instant::now() } else { since };
            *phase = Phase::Head { since };
            drop(phase);
            self.changed.notify_one();
        }
    }

    /// A request head was parsed and handed to the router; the guard ends it.
    pub fn begin_request(self: &Arc<Self>) -> RequestGuard {
        let mut phase = self.phase();
        *phase = match *phase {
            Phase::Busy { requests } => Phase::Busy { requests: requests + 1 },
            _ => Phase::Busy { requests: 1 },
        };
        drop(phase);
        self.changed.notify_one();
        RequestGuard(self.clone())
    }

    fn end_request(&self) {
        let mut phase = self.phase();
        if let Phase::Busy { requests } = *phase {
            *phase = if requests > 1 {
                Phase::Busy { requests: requests - 1 }
            } else {
                Phase::Waiting { since: Instant::now(), served: true }
            };
        }
        drop(phase);
        self.changed.notify_one();
    }

    /// When the connection is due to be closed, and why; None while it serves a request.
    fn deadline(&self, timeouts: ConnTimeouts) -> Option<(Instant, Closed)> {
        match *self.phase() {
            Phase::Waiting { since, served: true } => timeouts.idle.map(|t| (since + t, Closed::IdleTimeout)),
            Phase::Waiting { since, served: false } | Phase::Head { since } => {
                timeouts.header.map(|t| (since + t, Closed::HeaderTimeout))
            }
            Phase::Busy { .. } => None,
        }
    }

    /// Resolves when the connection must be closed: a timeout, or eviction.
    pub async fn expired(&self, timeouts: ConnTimeouts) -> Closed {
        loop {
            let changed = self.changed.notified();
            if self.evicted.load(Ordering::Acquire) {
                return Closed::Evicted;
            }
            match self.deadline(timeouts) {
                Some((at, why)) if at <= Instant::now() => return why,
                Some((at, _)) => {
                    tokio::select! {
                        _ = tokio::time::sleep_until(at) => {}
                        _ = changed => {}
                    }
                }
                None => changed.await,
            }
        }
    }

    fn evict(&self) {
        self.evicted.store(true, Ordering::Release);
        self.changed.notify_one();
    }

    /// How idle the connection is, for eviction: those waiting for a request before those
    /// inside a request head (a slow head is suspect, but a fast one is nearly done), older
    /// first. None for a connection serving a request.
    fn idleness(&self) -> Option<(bool, Instant)> {
        match *self.phase() {
            Phase::Waiting { since, .. } => Some((false, since)),
            Phase::Head { since } => Some((true, since)),
            Phase::Busy { .. } => None,
        }
    }
}

/// Held by a request from its head until its response body is sent (or dropped).
pub struct RequestGuard(Arc<Watch>);

impl Drop for RequestGuard {
    fn drop(&mut self) {
        self.0.end_request();
    }
}

/// The socket, reporting reads to its [`Watch`] and holding its connection slot: the slot
/// frees when the socket closes, also when a WebSocket upgrade carried it away from hyper.
pub struct WatchedIo {
    stream: TcpStream,
    watch: Arc<Watch>,
    _slot: OwnedSemaphorePermit,
}

impl WatchedIo {
    pub fn new(stream: TcpStream, watch: Arc<Watch>, slot: OwnedSemaphorePermit) -> WatchedIo {
        WatchedIo { stream, watch, _slot: slot }
    }
}

impl AsyncRead for WatchedIo {
    fn poll_read(mut self: Pin<&mut Self>, cx: &mut Context<'_>, buf: &mut ReadBuf<'_>) -> Poll<io::Result<()>> {
        let before = buf.filled().len();
        let polled = Pin::new(&mut self.stream).poll_read(cx, buf);
        if matches!(polled, Poll::Ready(Ok(()))) && buf.filled().len() > before {
            self.watch.on_bytes();
        }
        polled
    }
}

impl AsyncWrite for WatchedIo {
    fn poll_write(mut self: Pin<&mut Self>, cx: &mut Context<'_>, data: &[u8]) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write(cx, data)
    }

    fn poll_write_vectored(
        mut self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        Pin::new(&mut self.stream).poll_write_vectored(cx, bufs)
    }

    fn is_write_vectored(&self) -> bool {
        self.stream.is_write_vectored()
    }

    fn poll_flush(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_flush(cx)
    }

    fn poll_shutdown(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.stream).poll_shutdown(cx)
    }
}

/// The connections hyper is serving (upgraded ones have left it).
#[derive(Default)]
pub struct Registry {
    next: AtomicU64,
    open: Mutex<HashMap<u64, Arc<Watch>>>,
}

impl Registry {
    fn open(&self) -> std::sync::MutexGuard<'_, HashMap<u64, Arc<Watch>>> {
        self.open.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Lists `watch` until the returned guard drops.
    pub fn register(self: &Arc<Self>, watch: Arc<Watch>) -> Registered {
        let id = self.next.fetch_add(1, Ordering::Relaxed);
        self.open().insert(id, watch);
        Registered { registry: self.clone(), id }
    }

    /// Asks the longest-idle connection not serving a request to close; false if none.
    pub fn evict_idlest(&self) -> bool {
        let open = self.open();
        let idlest = open
            .values()
            .filter(|w| !w.evicted.load(Ordering::Acquire))
            .filter_map(|w| w.idleness().map(|rank| (rank, w)))
            .min_by_key(|(rank, _)| *rank);
        match idlest {
            Some((_, w)) => {
                w.evict();
                true
            }
            None => false,
        }
    }
}

pub struct Registered {
    registry: Arc<Registry>,
    id: u64,
}

impl Drop for Registered {
    fn drop(&mut self) {
        self.registry.open().remove(&self.id);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const T: ConnTimeouts =
        ConnTimeouts { header: Some(Duration::from_millis(100)), idle: Some(Duration::from_millis(300)) };

    #[tokio::test(start_paused = true)]
    async fn a_new_connection_has_the_header_timeout_from_accept() {
        let w = Watch::new();
        let start = Instant::now();
        tokio::time::sleep(Duration::from_millis(60)).await;
        w.on_bytes();
        assert_eq!(w.expired(T).await, Closed::HeaderTimeout);
        assert_eq!(start.elapsed(), Duration::from_millis(100), "the first byte does not restart the clock");
    }

    #[tokio::test(start_paused = true)]
    async fn a_served_connection_waits_the_idle_timeout_then_a_fresh_header_timeout() {
        let w = Watch::new();
        drop(w.begin_request());
        let start = Instant::now();
        tokio::time::sleep(Duration::from_millis(250)).await;
        w.on_bytes();
        assert_eq!(w.expired(T).await, Closed::HeaderTimeout);
        assert_eq!(start.elapsed(), Duration::from_millis(350));
        let w = Watch::new();
        drop(w.begin_request());
        let start = Instant::now();
        assert_eq!(w.expired(T).await, Closed::IdleTimeout);
        assert_eq!(start.elapsed(), Duration::from_millis(300));
    }

    #[tokio::test(start_paused = true)]
    async fn a_busy_connection_has_no_deadline_and_eviction_skips_it() {
        let registry = Arc::new(Registry::default());
        let (busy, idle) = (Watch::new(), Watch::new());
        let _a = registry.register(busy.clone());
        let _b = registry.register(idle.clone());
        let guard = busy.begin_request();
        assert!(tokio::time::timeout(Duration::from_secs(3600), busy.expired(T)).await.is_err());
        assert!(registry.evict_idlest());
        assert_eq!(idle.expired(T).await, Closed::Evicted);
        assert!(!registry.evict_idlest(), "the busy one is never evicted, the evicted one not twice");
        drop(guard);
        assert!(registry.evict_idlest());
        assert_eq!(busy.expired(T).await, Closed::Evicted);
    }
}
