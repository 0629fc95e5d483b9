//! `msg-server serve` flags (each with an `MSG_*` environment twin) and the limits the
//! handlers enforce.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use crate::model::spec::{ModelArgs, PromptArgs};
use crate::model::weights::hub::DEFAULT_DETECTOR;
use crate::server::state::{
    HttpLimits, DEFAULT_BODY_MIN_RATE, DEFAULT_BODY_TIMEOUT, DEFAULT_HEADER_TIMEOUT, DEFAULT_IDLE_TIMEOUT,
    DEFAULT_MAX_BODY_BYTES, DEFAULT_MAX_CONNECTIONS,
};
use crate::service::admission::DEFAULT_MAX_REQUEST_FRAMES;
use crate::service::limits::{DEFAULT_EVENT_BUFFER, DEFAULT_MAX_BOXES, DEFAULT_MAX_PIXELS, DEFAULT_MAX_SESSIONS};
use crate::service::Limits;
use crate::store::duration::parse_ttl;
use crate::store::SnapshotPolicy;

pub const DEFAULT_MAX_BATCH: usize = 8;
pub const DEFAULT_QUEUE_CAPACITY: usize = 128;

#[derive(clap::Args, Clone, Debug)]
pub struct ServeArgs {
    /// Address to listen on.
    #[arg(long, env = "MSG_HOST", default_value = "0.0.0.0")]
    pub host: String,
    #[arg(long, env = "MSG_PORT", default_value_t = 8080)]
    pub port: u16,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Default place-place threshold for new sessions (published default for the mode if unset).
    #[arg(long, env = "MSG_PP_THRESHOLD")]
    pub pp_threshold: Option<f32>,
    /// Default object-association threshold for new sessions (published default if unset).
    #[arg(long, env = "MSG_OBJECT_THRESHOLD")]
    pub object_threshold: Option<f32>,
    /// Most frames per model call; frames of different sessions share a batch.
    #[arg(long, env = "MSG_MAX_BATCH", default_value_t = DEFAULT_MAX_BATCH)]
    pub max_batch: usize,
    /// Most frames queued or running at once; beyond it requests get 429 at once.
    #[arg(long, env = "MSG_QUEUE_CAPACITY", default_value_t = DEFAULT_QUEUE_CAPACITY)]
    pub queue_capacity: usize,
    /// Model threads running batches at once, sharing one copy of the weights, each on its
    /// share of the cores (per-session order is kept).
    #[arg(long, env = "MSG_WORKERS", default_value_t = crate::engine::DEFAULT_WORKERS, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=64))]
    pub workers: usize,
    /// Largest request body (multipart / JSON frames) and largest NDJSON or WebSocket message.
    #[arg(long, env = "MSG_MAX_BODY_BYTES", default_value_t = DEFAULT_MAX_BODY_BYTES)]
    pub max_body_bytes: usize,
    /// Time for a request's header to arrive (from accept for a connection's first request,
    /// from its first byte for a later one); slower clients are disconnected. `off`: no limit.
    #[arg(long, env = "MSG_HEADER_TIMEOUT", default_value = DEFAULT_HEADER_TIMEOUT, value_parser = parse_timeout)]
    pub header_timeout: Timeout,
    /// Longest a request body may go without data; answered 408 `request_timeout`. `off`:
    /// no limit (nor a rate check).
    #[arg(long, env = "MSG_BODY_TIMEOUT", default_value = DEFAULT_BODY_TIMEOUT, value_parser = parse_timeout)]
    pub body_timeout: Timeout,
    /// Least rate of a request body, bytes per second of waiting for it, after a first
    /// `--body-timeout` of grace (0: no rate check); slower is 408 `request_timeout`.
    #[arg(long, env = "MSG_BODY_MIN_RATE", default_value_t = DEFAULT_BODY_MIN_RATE)]
    pub body_min_rate: u64,
    /// Longest a kept-alive connection may wait for its next request. `off`: no limit.
    #[arg(long, env = "MSG_IDLE_TIMEOUT", default_value = DEFAULT_IDLE_TIMEOUT, value_parser = parse_timeout)]
    pub idle_timeout: Timeout,
    /// Most open connections (lowered to fit the open-file limit, with room for the store and
    /// weights); when all are taken a new client takes the longest-idle one's place.
    #[arg(long, env = "MSG_MAX_CONNECTIONS", default_value_t = DEFAULT_MAX_CONNECTIONS)]
    pub max_connections: usize,
    /// Largest image, in pixels (checked from the header, before decoding).
    #[arg(long, env = "MSG_MAX_PIXELS", default_value_t = DEFAULT_MAX_PIXELS)]
    pub max_pixels: u64,
    /// Most frames in one request (multipart or JSON), refused with 413 before any image is
    /// decoded; never more than --queue-capacity.
    #[arg(long, env = "MSG_MAX_REQUEST_FRAMES", default_value_t = DEFAULT_MAX_REQUEST_FRAMES)]
    pub max_request_frames: usize,
    /// Most detections per frame.
    #[arg(long, env = "MSG_MAX_BOXES", default_value_t = DEFAULT_MAX_BOXES)]
    pub max_boxes: usize,
    /// Most live sessions.
    #[arg(long, env = "MSG_MAX_SESSIONS", default_value_t = DEFAULT_MAX_SESSIONS)]
    pub max_sessions: usize,
    /// Graph deltas kept per session for `/events` resumption (Last-Event-ID).
    #[arg(long, env = "MSG_EVENT_BUFFER", default_value_t = DEFAULT_EVENT_BUFFER)]
    pub event_buffer: usize,
    /// Folder of the session database (`sessions.redb`); sessions survive restarts and crashes.
    #[arg(long, env = "MSG_DATA_DIR", default_value = "./data")]
    pub data_dir: PathBuf,
    /// Keep sessions in memory only (lost on restart); `--data-dir` is then unused.
    #[arg(long, env = "MSG_IN_MEMORY", conflicts_with = "store")]
    pub in_memory: bool,
    /// Keep sessions in a PostgreSQL database shared by several replicas instead of the
    /// embedded one: `postgres://USER[:PASSWORD]@HOST:PORT/DB` (`--data-dir` is then unused).
    #[arg(long, env = "MSG_STORE", hide_env_values = true)]
    pub store: Option<String>,
    /// With `--store postgres://...`: the base URL other replicas reach this one at, to pass
    /// it requests for the sessions it holds. Default `http://<--host>:<port>` (127.0.0.1
    /// for an unspecified --host).
    #[arg(long, env = "MSG_ADVERTISE_URL")]
    pub advertise_url: Option<String>,
    /// With `--store postgres://...`: how long a session's lease lasts unless renewed, and
    /// so how long a session of a replica that died waits before another takes it over.
    #[arg(long, env = "MSG_LEASE_TTL", default_value = "10s", value_parser = parse_lease_ttl)]
    pub lease_ttl: Duration,
    /// Delete sessions idle for longer than this: seconds, or e.g. `90m`, `24h`, `7d`; `off` keeps them.
    #[arg(long, env = "MSG_SESSION_TTL", default_value = "off", value_parser = parse_session_ttl)]
    pub session_ttl: SessionTtl,
    /// Snapshot a session's graph every N frames, so a restart replays fewer than N (0: never).
    #[arg(long, env = "MSG_SNAPSHOT_EVERY", default_value_t = SnapshotPolicy::default().every)]
    pub snapshot_every: u64,
    /// Require `Authorization: Bearer <key>` (or `x-api-key: <key>`) on every route but /health.
    #[arg(long, env = "MSG_API_KEY", hide_env_values = true)]
    pub api_key: Option<String>,
    /// How long a viewer token from `POST /v1/viewer-token` opens the web viewer (with
    /// `--api-key`): seconds, or e.g. `30m`, `8h`.
    #[arg(long, env = "MSG_VIEWER_TOKEN_TTL", default_value = "1h", value_parser = parse_token_ttl)]
    pub viewer_token_ttl: Duration,
    /// GroundingDINO for sessions that ask for model boxes: a local folder (config.json,
    /// model.safetensors, tokenizer.json) or a Hugging Face id, loaded in the background at
    /// start (downloaded once into the cache); `off` runs without one.
    #[arg(long, env = "MSG_DETECTOR", default_value = DEFAULT_DETECTOR)]
    pub detector: String,
    /// Defaults of model-boxes sessions, and the detector's image size.
    #[command(flatten)]
    pub prompt: PromptArgs,
}

/// `--session-ttl`: None keeps sessions forever.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SessionTtl(pub Option<Duration>);

fn parse_token_ttl(text: &str) -> Result<Duration, String> {
    parse_ttl(text)?.ok_or_else(|| "a viewer token must expire: give a duration such as 30m or 8h".to_string())
}

fn parse_lease_ttl(text: &str) -> Result<Duration, String> {
    match parse_ttl(text)? {
        Some(ttl) if ttl >= Duration::from_millis(300) => Ok(ttl),
        _ => Err("a lease must expire, after at least 300ms: give a duration such as 10s".to_string()),
    }
}

fn parse_session_ttl(text: &str) -> Result<SessionTtl, String> {
    parse_ttl(text).map(SessionTtl)
}

/// A connection or body timeout: a duration like `--session-ttl`'s; None (`off`, `0`) for none.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Timeout(pub Option<Duration>);

fn parse_timeout(text: &str) -> Result<Timeout, String> {
    parse_ttl(text).map(Timeout)
}

impl ServeArgs {
    /// The HTTP layer's limits, from the flags.
    pub fn http_limits(&self) -> HttpLimits {
        HttpLimits {
            max_body_bytes: self.max_body_bytes,
            header_timeout: self.header_timeout.0,
            body_timeout: self.body_timeout.0,
            body_min_rate: self.body_min_rate,
            idle_timeout: self.idle_timeout.0,
            max_connections: self.max_connections,
        }
    }

    /// What the service enforces, from the flags.
    pub fn limits(&self) -> Limits {
        let mode = self.model.mode;
        let (pp, obj) = mode.published_thresholds();
        Limits {
            mode,
            pp_threshold: self.pp_threshold.unwrap_or(pp),
            object_threshold: self.object_threshold.unwrap_or(obj),
            max_pixels: self.max_pixels,
            max_boxes: self.max_boxes,
            max_request_frames: self.max_request_frames,
            max_sessions: self.max_sessions,
            event_buffer: self.event_buffer.max(1),
            detector: self.prompt.settings(),
        }
    }

    /// The detector to load, or None with `--detector off`.
    pub fn detector_spec(&self) -> Option<&str> {
        (self.detector != "off").then_some(self.detector.as_str())
    }

    /// Where other replicas reach this one, once it listens on `bound`.
    pub fn advertised_url(&self, bound: SocketAddr) -> String {
        if let Some(url) = &self.advertise_url {
            return url.trim_end_matches('/').to_string();
        }
        let ip = match bound.ip() {
            ip if ip.is_unspecified() => std::net::IpAddr::from([127, 0, 0, 1]),
            ip => ip,
        };
        format!("http://{}", SocketAddr::new(ip, bound.port()))
    }

    pub fn addr(&self) -> anyhow::Result<SocketAddr> {
        let host = self.host.trim_start_matches('[').trim_end_matches(']');
        let ip: std::net::IpAddr = host.parse().map_err(|e| anyhow::anyhow!("--host {:?}: {e}", self.host))?;
        Ok(SocketAddr::new(ip, self.port))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        serve: ServeArgs,
    }

    #[test]
    fn store_and_auth_flags() {
        let cli = Cli::try_parse_from([
            "serve",
            "--data-dir",
            "state",
            "--session-ttl",
            "1h30m",
            "--snapshot-every",
            "64",
            "--api-key",
            "k",
        ])
        .unwrap();
        assert_eq!(cli.serve.data_dir, PathBuf::from("state"));
        assert_eq!(cli.serve.session_ttl, SessionTtl(Some(Duration::from_secs(5400))));
        assert_eq!(cli.serve.snapshot_every, 64);
        assert_eq!(cli.serve.api_key.as_deref(), Some("k"));
        assert_eq!(
            Cli::try_parse_from(["serve", "--session-ttl", "3600"]).unwrap().serve.session_ttl,
            SessionTtl(Some(Duration::from_secs(3600)))
        );
        let err = Cli::try_parse_from(["serve", "--session-ttl", "soon"]).err().expect("a bad TTL is refused");
        assert!(err.to_string().contains("not a duration"), "{err}");
    }

    #[test]
    fn replica_flags() {
        let cli = Cli::try_parse_from(["serve", "--store", "postgres://msg@db:5432/msg", "--lease-ttl", "2s"]).unwrap();
        assert_eq!(cli.serve.store.as_deref(), Some("postgres://msg@db:5432/msg"));
        assert_eq!(cli.serve.lease_ttl, Duration::from_secs(2));
        let bound: SocketAddr = "0.0.0.0:8081".parse().unwrap();
        assert_eq!(cli.serve.advertised_url(bound), "http://127.0.0.1:8081");
        let named = Cli::try_parse_from(["serve", "--advertise-url", "http://replica-1:8080/"]).unwrap();
        assert_eq!(named.serve.advertised_url(bound), "http://replica-1:8080");
        assert!(Cli::try_parse_from(["serve", "--lease-ttl", "off"]).is_err(), "a lease must expire");
        assert!(Cli::try_parse_from(["serve", "--store", "postgres://x/y", "--in-memory"]).is_err());
    }

    #[test]
    fn connection_flags_and_their_defaults() {
        let cli = Cli::try_parse_from([
            "serve",
            "--header-timeout",
            "300ms",
            "--body-timeout",
            "2s",
            "--body-min-rate",
            "0",
            "--idle-timeout",
            "off",
            "--max-connections",
            "50",
        ])
        .unwrap();
        let http = cli.serve.http_limits();
        assert_eq!(http.header_timeout, Some(Duration::from_millis(300)));
        assert_eq!(http.body_timeout, Some(Duration::from_secs(2)));
        assert_eq!(http.body_min_rate, 0);
        assert_eq!(http.idle_timeout, None);
        assert_eq!(http.max_connections, 50);
        let defaults = Cli::try_parse_from(["serve"]).unwrap().serve.http_limits();
        let expected = HttpLimits::default();
        assert_eq!(defaults.header_timeout, expected.header_timeout);
        assert_eq!(defaults.header_timeout, Some(Duration::from_secs(10)));
        assert_eq!(defaults.body_timeout, expected.body_timeout);
        assert_eq!(defaults.body_min_rate, expected.body_min_rate);
        assert_eq!(defaults.idle_timeout, Some(Duration::from_secs(60)));
        assert_eq!(defaults.max_connections, 512);
        let err = Cli::try_parse_from(["serve", "--idle-timeout", "a while"]).err().expect("refused");
        assert!(err.to_string().contains("not a duration"), "{err}");
    }
}
