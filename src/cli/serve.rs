//! `msg-server serve`'s flags, each with an `MSG_*` environment twin, checked and turned
//! into the server's [`ServeConfig`]: every refusal names its flag, before anything is
//! opened or loaded.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use anyhow::bail;

use super::args::{ModelArgs, PromptArgs};
use crate::engine::{EngineConfig, DEFAULT_WORKERS};
use crate::model::weights::hub::DEFAULT_DETECTOR;
use crate::server::auth::ApiKey;
use crate::server::config::{DetectorChoice, ServeConfig, StoreChoice, DEFAULT_MAX_BATCH, DEFAULT_QUEUE_CAPACITY};
use crate::server::state::{
    HttpLimits, DEFAULT_BODY_MIN_RATE, DEFAULT_BODY_TIMEOUT, DEFAULT_HEADER_TIMEOUT, DEFAULT_IDLE_TIMEOUT,
    DEFAULT_MAX_BODY_BYTES, DEFAULT_MAX_CONNECTIONS,
};
use crate::service::admission::DEFAULT_MAX_REQUEST_FRAMES;
use crate::service::limits::{DEFAULT_EVENT_BUFFER, DEFAULT_MAX_BOXES, DEFAULT_MAX_PIXELS, DEFAULT_MAX_SESSIONS};
use crate::service::Limits;
use crate::store::duration::parse_ttl;
use crate::store::SnapshotPolicy;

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
    #[arg(long, env = "MSG_WORKERS", default_value_t = DEFAULT_WORKERS, value_parser = clap::builder::RangedU64ValueParser::<usize>::new().range(1..=64))]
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
    /// The server's configuration from the flags; refuses what cannot work (a host that is
    /// not an address, an empty API key, a store URL that is not PostgreSQL's).
    pub fn into_config(self) -> anyhow::Result<ServeConfig> {
        let host = self.host.trim_start_matches('[').trim_end_matches(']');
        let ip: std::net::IpAddr = match host.parse() {
            Ok(ip) => ip,
            Err(e) => bail!("--host {:?}: {e}", self.host),
        };
        let store = match self.store {
            Some(url) if url.starts_with("postgres://") || url.starts_with("postgresql://") => {
                StoreChoice::Shared { url, advertise_url: self.advertise_url, lease_ttl: self.lease_ttl }
            }
            Some(_) => bail!(
                "--store / MSG_STORE: only postgres://USER@HOST:PORT/DB is supported (unset: the embedded database under --data-dir)"
            ),
            None if self.in_memory => StoreChoice::InMemory,
            None => StoreChoice::Embedded { data_dir: self.data_dir },
        };
        let api_key = match self.api_key.as_deref() {
            // An empty key would be a typo that opens everything; refuse it.
            Some("") => bail!("--api-key / MSG_API_KEY is set but empty"),
            Some(k) => Some(ApiKey::new(k).with_token_ttl(self.viewer_token_ttl)),
            None => None,
        };
        let mode = self.model.mode;
        let (pp, obj) = mode.published_thresholds();
        let limits = Limits {
            mode,
            pp_threshold: self.pp_threshold.unwrap_or(pp),
            object_threshold: self.object_threshold.unwrap_or(obj),
            max_pixels: self.max_pixels,
            max_boxes: self.max_boxes,
            max_request_frames: self.max_request_frames,
            max_sessions: self.max_sessions,
            event_buffer: self.event_buffer.max(1),
            detector: self.prompt.settings(),
        };
        let http = HttpLimits {
            max_body_bytes: self.max_body_bytes,
            header_timeout: self.header_timeout.0,
            body_timeout: self.body_timeout.0,
            body_min_rate: self.body_min_rate,
            idle_timeout: self.idle_timeout.0,
            max_connections: self.max_connections,
        };
        let detector = match self.detector.as_str() {
            "off" => None,
            _ => Some(DetectorChoice { spec: self.detector, shortest_edge: self.prompt.detector_size }),
        };
        Ok(ServeConfig {
            listen: SocketAddr::new(ip, self.port),
            model: self.model.spec(),
            detector,
            engine: EngineConfig {
                max_batch: self.max_batch,
                queue_capacity: self.queue_capacity,
                workers: self.workers,
            },
            limits,
            http,
            store,
            snapshots: SnapshotPolicy { every: self.snapshot_every },
            session_ttl: self.session_ttl.0,
            api_key,
        })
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
        assert_eq!(
            cli.serve.into_config().unwrap().store,
            StoreChoice::Shared {
                url: "postgres://msg@db:5432/msg".into(),
                advertise_url: None,
                lease_ttl: Duration::from_secs(2)
            }
        );
        let named =
            Cli::try_parse_from(["serve", "--store", "postgresql://x/y", "--advertise-url", "http://r-1:8080/"])
                .unwrap();
        match named.serve.into_config().unwrap().store {
            StoreChoice::Shared { advertise_url, .. } => assert_eq!(advertise_url.as_deref(), Some("http://r-1:8080/")),
            other => panic!("{other:?}"),
        }
        assert!(Cli::try_parse_from(["serve", "--lease-ttl", "off"]).is_err(), "a lease must expire");
        assert!(Cli::try_parse_from(["serve", "--store", "postgres://x/y", "--in-memory"]).is_err());
        let mysql = Cli::try_parse_from(["serve", "--store", "mysql://x/y"]).unwrap();
        let err = mysql.serve.into_config().unwrap_err().to_string();
        assert!(err.starts_with("--store / MSG_STORE: only postgres://"), "{err}");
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
        let http = cli.serve.into_config().unwrap().http;
        assert_eq!(http.header_timeout, Some(Duration::from_millis(300)));
        assert_eq!(http.body_timeout, Some(Duration::from_secs(2)));
        assert_eq!(http.body_min_rate, 0);
        assert_eq!(http.idle_timeout, None);
        assert_eq!(http.max_connections, 50);
        let defaults = Cli::try_parse_from(["serve"]).unwrap().serve.into_config().unwrap().http;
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

    #[test]
    fn the_config_from_the_default_flags() {
        let config = Cli::try_parse_from(["serve"]).unwrap().serve.into_config().unwrap();
        assert_eq!(config.listen, "0.0.0.0:8080".parse::<SocketAddr>().unwrap());
        assert_eq!(config.store, StoreChoice::Embedded { data_dir: PathBuf::from("./data") });
        assert_eq!(config.model, crate::model::spec::ModelSpec::published());
        assert_eq!(
            config.detector,
            Some(DetectorChoice {
                spec: DEFAULT_DETECTOR.into(),
                shortest_edge: crate::model::detector::DEFAULT_SHORTEST_EDGE
            })
        );
        assert_eq!(
            (config.engine.max_batch, config.engine.queue_capacity),
            (DEFAULT_MAX_BATCH, DEFAULT_QUEUE_CAPACITY)
        );
        assert_eq!(config.session_ttl, None);
        assert!(config.api_key.is_none());
        let (pp, obj) = config.limits.mode.published_thresholds();
        assert_eq!((config.limits.pp_threshold, config.limits.object_threshold), (pp, obj));
    }

    #[test]
    fn flags_that_cannot_work_are_refused_by_name() {
        let parse = |args: &[&str]| {
            let mut argv = vec!["serve"];
            argv.extend_from_slice(args);
            Cli::try_parse_from(argv).unwrap().serve.into_config()
        };
        let err = parse(&["--host", "example.org"]).unwrap_err().to_string();
        assert!(err.starts_with("--host \"example.org\""), "{err}");
        assert_eq!(parse(&["--host", "[::1]", "--port", "9"]).unwrap().listen, "[::1]:9".parse().unwrap());
        let err = parse(&["--api-key", ""]).unwrap_err().to_string();
        assert!(err.contains("set but empty"), "{err}");
        assert!(parse(&["--api-key", "k"]).unwrap().api_key.is_some_and(|k| k.matches("k")));
        assert_eq!(parse(&["--in-memory"]).unwrap().store, StoreChoice::InMemory);
        assert_eq!(parse(&["--detector", "off"]).unwrap().detector, None);
        let thresholds = parse(&["--pp-threshold", "0.25", "--object-threshold", "0.75"]).unwrap().limits;
        assert_eq!((thresholds.pp_threshold, thresholds.object_threshold), (0.25, 0.75));
    }
}
