//! The accept loop, in place of `axum::serve` (which runs hyper without a timer, so no
//! timeout applied and 160 idle sockets under a 128-descriptor limit locked everyone out).
//!
//! - Each connection has a watchdog ([`conn`]): the first request's head must be in within
//!   `--header-timeout` of accept, a later one's within `--header-timeout` of its first
//!   byte, and a kept-alive connection waits at most `--idle-timeout` for its next request.
//!   Our own rather than hyper's `header_read_timeout`, which also runs while a kept-alive
//!   connection waits, so the two could not differ. A connection serving a request has no
//!   deadline: SSE streams and long NDJSON uploads are not cut; an upgraded WebSocket has
//!   left hyper and its watchdog.
//! - Request bodies time out between chunks and under a minimum rate ([`body`]); the
//!   answer is a 408 where one can still be sent.
//! - At most `--max-connections` sockets are open (kept under the open-file limit,
//!   [`fd_limit`]). With every slot taken, a new client is accepted by closing the
//!   longest-idle connection, so idle or slow sockets cannot hold the door shut; with all
//!   of them busy it waits for one to finish. `accept` errors (EMFILE) back off instead of
//!   spinning, and free a descriptor the same way.
//! - Shutdown: stop accepting, let each connection finish its request, then return.

pub mod body;
pub mod conn;
pub mod fd_limit;
pub mod service;

use std::future::Future;
use std::io;
use std::pin::Pin;
use std::sync::Arc;
use std::time::Duration;

use axum::Router;
use hyper::server::conn::http1;
use hyper_util::rt::TokioIo;
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{watch, OwnedSemaphorePermit, Semaphore};
use tokio::time::Instant;

use crate::server::state::HttpLimits;
use body::BodyLimits;
use conn::{ConnTimeouts, Registry, Watch, WatchedIo};
use service::ConnService;

/// Pause after an `accept` error that is not one client's (EMFILE, ENOBUFS): the socket
/// stays in the backlog and would fail again at once.
const ACCEPT_BACKOFF: Duration = Duration::from_millis(50);
/// How often a client waiting for a slot retries eviction, should none be idle.
const SLOT_RETRY: Duration = Duration::from_millis(100);
/// At most one accept-error line per this long.
const ERROR_LOG_EVERY: Duration = Duration::from_secs(5);

/// Serves `router` on `listener` until `shutdown` resolves, then lets open requests finish.
pub async fn serve(
    listener: TcpListener,
    router: Router,
    limits: HttpLimits,
    shutdown: impl Future<Output = ()> + Send + 'static,
) -> io::Result<()> {
    let cap = fd_limit::connection_cap(limits.max_connections);
    tracing::info!(
        max_connections = cap,
        header_timeout = ?limits.header_timeout,
        idle_timeout = ?limits.idle_timeout,
        body_timeout = ?limits.body_timeout,
        body_min_rate = limits.body_min_rate,
        "connection limits"
    );
    let shared = Arc::new(Shared {
        router,
        timeouts: ConnTimeouts { header: limits.header_timeout, idle: limits.idle_timeout },
        body: BodyLimits { timeout: limits.body_timeout, min_rate: limits.body_min_rate },
        registry: Arc::new(Registry::default()),
    });
    let slots = Arc::new(Semaphore::new(cap));
    // `stop` tells the connections to finish; each holds an `open` receiver until it ends.
    let (stop_tx, stop_rx) = watch::channel(());
    let (open_tx, open_rx) = watch::channel(());
    let mut errors = AcceptErrors::default();
    tokio::pin!(shutdown);
    loop {
        let stream = tokio::select! {
            biased;
            () = &mut shutdown => break,
            accepted = listener.accept() => match accepted {
                Ok((stream, _)) => stream,
                Err(e) => {
                    if errors.on(&e, &shared.registry) {
                        tokio::select! {
                            () = &mut shutdown => break,
                            () = tokio::time::sleep(ACCEPT_BACKOFF) => {}
                        }
                    }
                    continue;
                }
            },
        };
        let slot = match slots.clone().try_acquire_owned() {
            Ok(slot) => slot,
            Err(_) => match wait_for_slot(&slots, &shared.registry, shutdown.as_mut()).await {
                Some(slot) => slot,
                None => break,
            },
        };
        tokio::spawn(serve_connection(shared.clone(), stream, slot, stop_rx.clone(), open_rx.clone()));
    }
    drop(listener);
    let _ = stop_tx.send(());
    drop(open_rx);
    open_tx.closed().await;
    Ok(())
}

struct Shared {
    router: Router,
    timeouts: ConnTimeouts,
    body: BodyLimits,
    registry: Arc<Registry>,
}

/// A slot for a client already accepted: frees the longest-idle connection's. None on
/// shutdown.
async fn wait_for_slot(
    slots: &Arc<Semaphore>,
    registry: &Registry,
    mut shutdown: Pin<&mut impl Future<Output = ()>>,
) -> Option<OwnedSemaphorePermit> {
    loop {
        registry.evict_idlest();
        tokio::select! {
            slot = slots.clone().acquire_owned() => return Some(slot.expect("the slots are never closed")),
            () = &mut shutdown => return None,
            () = tokio::time::sleep(SLOT_RETRY) => {}
        }
    }
}

async fn serve_connection(
    shared: Arc<Shared>,
    stream: TcpStream,
    slot: OwnedSemaphorePermit,
    mut stop: watch::Receiver<()>,
    open: watch::Receiver<()>,
) {
    // Small writes (SSE events, NDJSON lines) go out at once.
    let _ = stream.set_nodelay(true);
    let watch = Watch::new();
    let registered = shared.registry.register(watch.clone());
    let io = TokioIo::new(WatchedIo::new(stream, watch.clone(), slot));
    let service = ConnService { router: shared.router.clone(), watch: watch.clone(), body: shared.body };
    let mut builder = http1::Builder::new();
    // The watchdog keeps the header and idle deadlines; hyper has no timer.
    builder.header_read_timeout(None);
    let conn = builder.serve_connection(io, service).with_upgrades();
    tokio::pin!(conn);
    let mut stopping = false;
    loop {
        tokio::select! {
            served = conn.as_mut() => {
                if let Err(e) = served {
                    tracing::debug!(error = %e, "connection ended with an error");
                }
                break;
            }
            why = watch.expired(shared.timeouts) => {
                tracing::debug!(?why, "closing the connection");
                break;
            }
            _ = stop.changed(), if !stopping => {
                stopping = true;
                conn.as_mut().graceful_shutdown();
            }
        }
    }
    drop(registered);
    drop(open);
}

/// Sorts `accept` errors and keeps their log lines few.
#[derive(Default)]
struct AcceptErrors {
    logged_at: Option<Instant>,
    unlogged: u64,
}

impl AcceptErrors {
    /// Handles one error; true if the loop should back off before accepting again.
    fn on(&mut self, e: &io::Error, registry: &Registry) -> bool {
        // One client's trouble (it reset before we took it): the next one is fine.
        if matches!(
            e.kind(),
            io::ErrorKind::ConnectionAborted | io::ErrorKind::ConnectionReset | io::ErrorKind::ConnectionRefused
        ) {
            return false;
        }
        let out_of_descriptors = is_out_of_descriptors(e);
        if out_of_descriptors {
            registry.evict_idlest();
        }
        let now = Instant::now();
        if self.logged_at.is_none_or(|at| now.duration_since(at) >= ERROR_LOG_EVERY) {
            tracing::error!(error = %e, out_of_descriptors, repeated = self.unlogged, "accept failed; backing off");
            self.logged_at = Some(now);
            self.unlogged = 0;
        } else {
            self.unlogged += 1;
        }
        true
    }
}

fn is_out_of_descriptors(e: &io::Error) -> bool {
    #[cfg(unix)]
    {
        matches!(e.raw_os_error(), Some(libc::EMFILE | libc::ENFILE))
    }
    #[cfg(not(unix))]
    {
        let _ = e;
        false
    }
}
