//! Issue 12 item 11: exports of a big graph run in bounded memory. A session of 2,010
//! frames and 1.8 M place edges is written into a store, the real `msg-server serve`
//! binary restores it, and its RSS (VmRSS, sampled every 20 ms) is measured while each
//! export is downloaded in full. `cargo test --test it big_exports:: -- --nocapture`;
//! `MSG_SERVER_BIN=<path>` measures another build of the server (e.g. a release one).

use std::path::Path;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};

use futures_util::StreamExt;
use msg_server::graph::{DetectionInput, FrameInput, MapperConfig, ResultsJson};
use msg_server::store::{RedbStore, SessionMeta, SessionStore};
use serde::Deserialize;

use crate::server_harness;
use crate::server_harness::process::{self, ServerProcess};

const SESSION: &str = "big";
const FRAMES: usize = 2010;
/// Frames whose place vector is the opposite of the others': the two groups are cliques
/// with no edge between them, so 2,010 frames give the 1.8 M place edges.
const APART: usize = 115;
const PLACE_EDGES: usize = (FRAMES - APART) * (FRAMES - APART - 1) / 2 + APART * (APART - 1) / 2;
const DETECTIONS: usize = 2;
/// The tiny model's place and object vector size, so frames posted later join the graph.
const DIM: usize = 24;
/// What any one export may add to the server's RSS (the bound).
const MAX_GROWTH_MB: f64 = 100.0;
/// How far above its level after restore the server may stay once an export is over. The
/// bulk of an export's copy of the graph (8 bytes an edge: 14 MB here) is off the heap and
/// returned at once; what is left is the heap's share (frame ids, sightings) and
/// connection buffers, which the allocator keeps for reuse.
const MAX_AFTER_MB: f64 = 10.0;
/// How much the level after an export may climb from the first export to the last.
const MAX_DRIFT_MB: f64 = 5.0;

fn big_session() -> (SessionMeta, Vec<FrameInput>) {
    let mapper = MapperConfig { pp_threshold: 0.3, object_threshold: 0.2 };
    let config = msg_server::service::session::SessionConfig {
        mode: msg_server::model::embedder::Mode::Aomsg,
        pp_threshold: mapper.pp_threshold,
        object_threshold: mapper.object_threshold,
        box_source: msg_server::model::preprocess::BoxSource::GroundTruth,
        detector: None,
        // Recorded before identities (as an old store would be): checked by mode alone.
        model: None,
    };
    let meta = SessionMeta {
        id: SESSION.into(),
        mapper,
        settings: serde_json::to_string(&config).unwrap(),
        created_at_ms: msg_server::service::session::now_ms(),
    };
    // Nearly equal vectors, so similarities are long decimals (as real ones are) and all
    // far above the threshold.
    let place = |k: usize| -> Vec<f32> {
        let sign = if k < APART { -1.0 } else { 1.0 };
        (0..DIM).map(|d| sign * (((d * 7) % 11) as f32 - 4.5 + 0.01 * ((k * (d + 1)) % 7) as f32)).collect()
    };
    let frames = (0..FRAMES)
        .map(|k| FrameInput {
            frame_id: format!("frame-{k:05}"),
            place: place(k),
            detections: (0..DETECTIONS)
                .map(|j| DetectionInput {
                    bbox: [10.0 + j as f32, 20.0, 120.0, 200.0],
                    vector: (0..DIM).map(|d| if d % DETECTIONS == j { 1.0 } else { 0.0 }).collect(),
                    label: Some(3 + j as i64),
                    score: Some(0.75),
                    uniq: None,
                })
                .collect(),
            image_size: (640, 480),
        })
        .collect();
    (meta, frames)
}

fn write_store(dir: &Path) {
    let store = RedbStore::open(dir).unwrap();
    let (meta, frames) = big_session();
    store.create(&meta).unwrap();
    store.append(SESSION, 0, &frames, msg_server::service::session::now_ms()).unwrap();
}

fn rss_mb(pid: u32) -> f64 {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let kb: f64 = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
        .expect("VmRSS in /proc/PID/status");
    kb / 1024.0
}

/// CPU seconds the process has used (utime + stime).
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command name, which is in parentheses and may hold spaces.
    let fields: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split(' ').collect();
    let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
    // USER_HZ is 100 on every Linux this runs on.
    ticks / 100.0
}

/// The highest RSS seen from `start` until `stop`, sampled every 20 ms.
struct PeakRss {
    stop: Arc<AtomicBool>,
    thread: std::thread::JoinHandle<f64>,
}

impl PeakRss {
    fn start(pid: u32) -> PeakRss {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::spawn(move || {
            let mut peak = rss_mb(pid);
            while !flag.load(Ordering::Relaxed) {
                peak = peak.max(rss_mb(pid));
                std::thread::sleep(Duration::from_millis(20));
            }
            peak.max(rss_mb(pid))
        });
        PeakRss { stop, thread }
    }

    fn finish(self) -> f64 {
        self.stop.store(true, Ordering::Relaxed);
        self.thread.join().unwrap()
    }
}

struct Server {
    process: ServerProcess,
    base: String,
    _dir: tempfile::TempDir,
}

impl Server {
    /// `msg-server serve` on a store holding the big session; returns once it is ready.
    async fn start() -> Server {
        let dir = tempfile::tempdir().unwrap();
        let t = Instant::now();
        write_store(dir.path());
        println!("store written in {:.1} s", t.elapsed().as_secs_f64());
        let data_dir = dir.path().to_str().unwrap().to_string();
        let process = tokio::task::spawn_blocking(move || {
            let mut cmd = process::binary();
            cmd.env_remove("MSG_IN_MEMORY");
            ServerProcess::start_with(cmd, server_harness::tiny_weights(), &["--data-dir", &data_dir])
        })
        .await
        .unwrap();
        println!("server restored and ready in {:.1} s", t.elapsed().as_secs_f64());
        let base = process.base.clone();
        Server { process, base, _dir: dir }
    }

    fn pid(&self) -> u32 {
        self.process.child.id()
    }

    fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// RSS once the allocator has settled (freed memory goes back within moments).
    async fn settled_rss(&self) -> f64 {
        tokio::time::sleep(Duration::from_millis(500)).await;
        rss_mb(self.pid())
    }
}

#[derive(Deserialize, PartialEq, Clone, Copy, Debug)]
#[serde(rename_all = "kebab-case")]
enum Kind {
    Place,
    Object,
    PlacePlace,
    PlaceObject,
}

#[derive(Deserialize)]
struct Node {
    #[serde(rename = "type")]
    kind: Kind,
    image_size: Option<[u32; 2]>,
}

#[derive(Deserialize)]
struct Link {
    #[serde(rename = "type")]
    kind: Kind,
}

#[derive(Deserialize)]
struct NodeLink {
    nodes: Vec<Node>,
    links: Vec<Link>,
}

fn count<T>(items: &[T], kind: Kind, of: impl Fn(&T) -> Kind) -> usize {
    items.iter().filter(|i| of(i) == kind).count()
}

/// Checks a node-link document of the big session; `viewer` adds place image sizes.
fn check_node_link(body: &[u8], viewer: bool) {
    let g: NodeLink = serde_json::from_slice(body).expect("node-link is JSON");
    assert_eq!(count(&g.nodes, Kind::Place, |n| n.kind), FRAMES);
    assert_eq!(count(&g.nodes, Kind::Object, |n| n.kind), DETECTIONS);
    assert_eq!(count(&g.links, Kind::PlacePlace, |l| l.kind), PLACE_EDGES);
    assert_eq!(count(&g.links, Kind::PlaceObject, |l| l.kind), FRAMES * DETECTIONS);
    let sized = g.nodes.iter().filter(|n| n.image_size == Some([640, 480])).count();
    assert_eq!(sized, if viewer { FRAMES } else { 0 });
}

fn check_results(body: &[u8]) {
    let r: ResultsJson = serde_json::from_slice(body).expect("results is JSON");
    assert_eq!(r.video_id, SESSION);
    assert_eq!(r.pp.len(), FRAMES);
    let ones: f64 = r.pp.iter().inspect(|row| assert_eq!(row.len(), FRAMES)).flatten().sum();
    // Both directions of every edge, and the diagonal.
    assert_eq!(ones as usize, 2 * PLACE_EDGES + FRAMES);
    let sims = r.pp_sim.expect("pp-sim was asked for");
    assert_eq!(sims.len(), FRAMES);
    assert!(sims.iter().all(|row| row.len() == FRAMES));
    assert_eq!(r.detections.len(), FRAMES);
    assert!(r.detections.iter().all(|(_, dets)| dets.len() == DETECTIONS));
}

fn check_graphml(body: &[u8]) {
    let text = std::str::from_utf8(body).expect("GraphML is UTF-8");
    assert!(text.starts_with("<?xml") && text.ends_with("</graph>\n</graphml>\n"));
    let edges = |ty: &str| text.matches(&format!("<data key=\"d_etype\">{ty}</data>")).count();
    assert_eq!(edges("place-place"), PLACE_EDGES);
    assert_eq!(edges("place-object"), FRAMES * DETECTIONS);
    assert_eq!(text.matches("<node ").count(), FRAMES + DETECTIONS);
}

fn check_pairs(body: &[u8]) {
    let text = std::str::from_utf8(body).expect("pairs is UTF-8");
    let mut lines = 0;
    for line in text.lines() {
        let (a, b) = line.split_once(' ').expect("two names a line");
        assert!(a.starts_with("frame-") && b.starts_with("frame-") && !b.contains(' '), "{line:?}");
        lines += 1;
    }
    assert_eq!(lines, PLACE_EDGES);
}

/// Asserts a downloaded export is the big session, in full.
type Check = fn(&[u8]);

/// What one export cost the server.
struct Measured {
    before: f64,
    peak: f64,
    after: f64,
    bytes: usize,
    seconds: f64,
}

/// Downloads `path` in full while sampling the server's RSS.
async fn measure(srv: &Server, http: &reqwest::Client, path: &str) -> (Measured, Vec<u8>) {
    let before = srv.settled_rss().await;
    let sampler = PeakRss::start(srv.pid());
    let t = Instant::now();
    let r = http.get(srv.url(path)).send().await.unwrap();
    assert_eq!(r.status(), 200, "{path}");
    let mut body = Vec::new();
    let mut stream = r.bytes_stream();
    while let Some(chunk) = stream.next().await {
        body.extend_from_slice(&chunk.unwrap());
    }
    let seconds = t.elapsed().as_secs_f64();
    let peak = sampler.finish();
    let after = srv.settled_rss().await;
    (Measured { before, peak, after, bytes: body.len(), seconds }, body)
}

/// Every export format and the viewer's data route of a 2,010-frame, 1.8 M-edge session:
/// the server's RSS grows by at most 100 MB during each and returns to its level after.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_export_of_a_big_session_runs_in_bounded_memory() {
    let srv = Server::start().await;
    let restored = srv.settled_rss().await;
    println!("{FRAMES} frames, {PLACE_EDGES} place edges: RSS after restore {restored:.0} MB");
    let http = reqwest::Client::new();
    let exports: [(&str, Check); 5] = [
        ("/graph?format=node-link", |b| check_node_link(b, false)),
        ("/graph?format=results&pp_sim=true", check_results),
        ("/graph?format=graphml", check_graphml),
        ("/graph?format=pairs", check_pairs),
        ("/view/graph.json", |b| check_node_link(b, true)),
    ];
    let mut failures = Vec::new();
    let mut levels = Vec::new();
    for (route, check) in exports {
        let path = format!("/v1/sessions/{SESSION}{route}");
        let (m, body) = measure(&srv, &http, &path).await;
        println!(
            "{route}: {:.1} MB in {:.1} s; RSS before {:.0} MB, peak {:.0} MB (+{:.0}), after {:.0} MB (+{:.0})",
            m.bytes as f64 / 1e6,
            m.seconds,
            m.before,
            m.peak,
            m.peak - m.before,
            m.after,
            m.after - m.before
        );
        check(&body);
        if m.peak - m.before > MAX_GROWTH_MB {
            failures.push(format!("{route}: RSS grew by {:.0} MB during the export", m.peak - m.before));
        }
        if m.after - restored > MAX_AFTER_MB {
            failures.push(format!("{route}: RSS stayed {:.0} MB above its level after restore", m.after - restored));
        }
        levels.push(m.after);
    }
    let drift = levels.last().unwrap() - levels[0];
    if drift > MAX_DRIFT_MB {
        failures.push(format!("RSS after each export climbed by {drift:.0} MB from the first export to the last"));
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
}

/// An export holds the session only while copying the graph, and a client that stops
/// reading holds neither the session nor memory: a frame posted while a node-link export
/// is under way is applied at once, RSS stays bounded while the reader stalls, and once
/// it hangs up the server stops producing (it goes idle and frees the copy).
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_reader_blocks_neither_frames_nor_memory() {
    let srv = Server::start().await;
    let before = srv.settled_rss().await;
    let http = reqwest::Client::new();
    let sampler = PeakRss::start(srv.pid());
    let export = srv.url(&format!("/v1/sessions/{SESSION}/graph?format=node-link"));
    let reader = tokio::spawn(http.get(export).send());
    // The export has begun (building a whole document took seconds under the lock).
    tokio::time::sleep(Duration::from_millis(300)).await;

    let t = Instant::now();
    let frame = server_harness::synthetic_frame("posted-during-export", 1, 1);
    let r = http
        .post(srv.url(&format!("/v1/sessions/{SESSION}/frames")))
        .json(&serde_json::json!({ "frames": [frame.to_json()] }))
        .send()
        .await
        .unwrap();
    let status = r.status();
    let text = r.text().await.unwrap();
    let applied_in = t.elapsed().as_secs_f64();
    assert_eq!(status, 200, "{text}");

    let r = reader.await.unwrap().unwrap();
    assert_eq!(r.status(), 200);
    let mut stalled = r.bytes_stream();
    let first = stalled.next().await.expect("a first chunk").unwrap();
    assert!(first.starts_with(b"{"), "{:?}", &first[..first.len().min(40)]);
    // Long enough for a producer that does not wait for the reader to write it all.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let stalled_peak = sampler.finish();
    let info: serde_json::Value =
        http.get(srv.url(&format!("/v1/sessions/{SESSION}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["places"], FRAMES + 1, "{info}");

    drop(stalled);
    tokio::time::sleep(Duration::from_millis(500)).await;
    let cpu = cpu_seconds(srv.pid());
    tokio::time::sleep(Duration::from_secs(1)).await;
    let idle_cpu = cpu_seconds(srv.pid()) - cpu;
    // The copy of the graph is released only when the producer returns.
    let after = rss_mb(srv.pid());
    println!(
        "stalled reader: frame applied in {applied_in:.2} s; RSS {before:.0} MB, peak {stalled_peak:.0} MB (+{:.0}), \
         {after:.0} MB after it hung up; CPU after hang-up {idle_cpu:.2} s/s",
        stalled_peak - before
    );
    assert!(after - before <= MAX_AFTER_MB, "RSS stayed {:.0} MB up after the reader hung up", after - before);
    assert!(applied_in < 5.0, "a frame waited {applied_in:.1} s behind an export");
    assert!(
        stalled_peak - before <= MAX_GROWTH_MB,
        "RSS grew by {:.0} MB behind a stalled reader",
        stalled_peak - before
    );
    assert!(idle_cpu < 0.3, "the server kept working ({idle_cpu:.2} CPU s in 1 s) after the reader hung up");
}
