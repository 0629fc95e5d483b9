//! Issue 29 item 1: one damaged session must not stop the server. A real database file,
//! written by the store the server uses (sessions of a few frames of tiny generated data,
//! snapshots, previews), is damaged thousands of ways: flipped bytes at every place a
//! session id is stored (keys, rows) and just after, in frame and preview records, in every
//! data page; truncations; zeroed pages; random bursts. Each case opens the store and
//! restores it in process, as `serve` does at start, under `catch_unwind`. It must never
//! panic, never serve a session's data other than exactly as it was stored (nor one
//! session's as another's), and either start (every stored session restored or listed as
//! damaged) or refuse the file with a typed error (`InvalidFile`: the server then refuses to
//! start and says so). A few of the damaged files then go through a real server start and
//! `msg-server store check` (report, export, drop).
//!
//! `cargo test --test it store_damage:: -- --nocapture` prints the case counts and times.

use std::collections::{BTreeMap, BTreeSet};
use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use msg_server::graph::mapper::{DetectionInput, FrameInput, Mapper, MapperConfig};
use msg_server::model::embedder::Mode;
use msg_server::model::preprocess::BoxSource;
use msg_server::service::session::SessionConfig;
use msg_server::store::codec::encode_at;
use msg_server::store::redb_store::FILE_NAME;
use msg_server::store::{keys, RedbStore, SessionMeta, SessionStore, StoreError};
use serde_json::{json, Value};

use crate::server_harness::{self, expect_error, Options, TestServer};

/// Ids chosen to make damage bite: two one bit apart (a flipped bit turns one into the
/// other), one with multi-byte UTF-8 (a flipped bit makes it no UTF-8), a server-style one,
/// one without frames.
const IDS: [&str; 6] = ["sA1", "sA3", "sB", "s\u{e9}t\u{e9}", "9f86d081884c7d659a2feaa0c55ad015", "empty0"];
const PAGE: usize = 4096;

fn mapper_config() -> MapperConfig {
    MapperConfig { pp_threshold: 0.3, object_threshold: 0.2 }
}

/// Settings a server restores (the session layer's JSON).
pub(crate) fn settings() -> String {
    serde_json::to_string(&SessionConfig {
        mode: Mode::Aomsg,
        pp_threshold: 0.3,
        object_threshold: 0.2,
        box_source: BoxSource::Detector,
        detector: None,
        model: None,
    })
    .unwrap()
}

fn frames_of(s: usize) -> usize {
    if IDS[s] == "empty0" {
        0
    } else {
        3 + s % 3
    }
}

fn frame(s: usize, k: usize) -> FrameInput {
    FrameInput {
        frame_id: format!("{s}.{k}"),
        place: (0..8).map(|d| (((d * 7 + k * 3 + s) % 9) as f32) - 4.0).collect(),
        detections: (0..1 + k % 2)
            .map(|j| DetectionInput {
                bbox: [j as f32, 2.0, 20.0 + j as f32, 30.0],
                vector: (0..4).map(|d| (((d + k + j + s) % 5) as f32) - 2.0).collect(),
                label: Some((s + j) as i64),
                score: Some(0.5),
                uniq: None,
            })
            .collect(),
        image_size: (32, 24),
    }
}

fn preview(id: &str, seq: u64) -> Vec<u8> {
    format!("jpeg:{id}:{seq}").into_bytes()
}

fn json_of(m: &Mapper) -> String {
    serde_json::to_string(m).unwrap()
}

/// The undamaged database and what each session restores to.
struct Fixture {
    bytes: Vec<u8>,
    /// id -> the restored mapper (JSON) and its frame count.
    expected: Expected,
    /// (id, place) -> its preview.
    previews: Previews,
    /// The exact bytes of every frame and preview record, to find them in the file.
    records: Vec<Vec<u8>>,
}

/// id -> (restored mapper as JSON, frames).
type Expected = BTreeMap<String, (String, u64)>;
/// (id, place) -> preview.
type Previews = BTreeMap<(String, u64), Vec<u8>>;

/// Writes the sessions through the store API the server's applier uses: two appends each
/// (frames with previews of even places), a snapshot after the second frame.
fn write_sessions(dir: &Path) -> (Expected, Previews, Vec<Vec<u8>>) {
    let store = RedbStore::open(dir).unwrap();
    let mut expected = BTreeMap::new();
    let mut previews = BTreeMap::new();
    let mut records = Vec::new();
    for (s, id) in IDS.iter().enumerate() {
        let meta = SessionMeta {
            id: id.to_string(),
            mapper: mapper_config(),
            settings: settings(),
            created_at_ms: 1_000 + s as u64,
        };
        store.create(&meta).unwrap();
        let frames: Vec<FrameInput> = (0..frames_of(s)).map(|k| frame(s, k)).collect();
        let mut live = Mapper::new(mapper_config());
        for (first, chunk) in [(0usize, &frames[..frames.len().min(2)]), (2, frames.get(2..).unwrap_or(&[]))] {
            if chunk.is_empty() {
                continue;
            }
            let jpegs: Vec<Vec<u8>> = (first..first + chunk.len()).map(|seq| preview(id, seq as u64)).collect();
            let thumbs: Vec<Option<&[u8]>> =
                (first..).zip(&jpegs).map(|(seq, j)| (seq % 2 == 0).then_some(j.as_slice())).collect();
            store.append_with_thumbnails(id, first as u64, chunk, &thumbs, 2_000 + s as u64).unwrap();
            for (seq, f) in (first as u64..).zip(chunk) {
                live.update(f.clone()).unwrap();
                records.push(encode_at("frame", &keys::numbered(id, seq), f).unwrap());
                if seq % 2 == 0 {
                    previews.insert((id.to_string(), seq), preview(id, seq));
                    records.push(encode_at("thumbnail", &keys::numbered(id, seq), &preview(id, seq)).unwrap());
                }
            }
            if first == 0 && chunk.len() == 2 {
                store.save_snapshot(id, &live).unwrap();
            }
        }
        expected.insert(id.to_string(), (json_of(&live), frames.len() as u64));
    }
    (expected, previews, records)
}

fn fixture() -> &'static Fixture {
    static FIXTURE: std::sync::OnceLock<Fixture> = std::sync::OnceLock::new();
    FIXTURE.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let (expected, previews, records) = write_sessions(dir.path());
        let bytes = std::fs::read(dir.path().join(FILE_NAME)).unwrap();
        // The pristine file restores every session exactly.
        let store = RedbStore::open(dir.path()).unwrap();
        let (restored, failed) = store.restore_all().unwrap();
        assert!(failed.is_empty(), "{failed:?}");
        for r in &restored {
            assert_eq!(json_of(&r.mapper), expected[&r.meta.id].0);
        }
        assert_eq!(restored.len(), IDS.len());
        Fixture { bytes, expected, previews, records }
    })
}

/// A database file in memory: every case runs the real store code on its own copy of the
/// damaged bytes without touching the disk.
#[derive(Debug)]
struct MemFile(Mutex<Vec<u8>>);

impl redb::StorageBackend for MemFile {
    fn len(&self) -> std::io::Result<u64> {
        Ok(self.0.lock().unwrap().len() as u64)
    }
    fn read(&self, offset: u64, len: usize) -> std::io::Result<Vec<u8>> {
        let data = self.0.lock().unwrap();
        let (start, end) = (offset as usize, offset as usize + len);
        if end > data.len() {
            return Err(std::io::Error::new(std::io::ErrorKind::UnexpectedEof, "read past the end"));
        }
        Ok(data[start..end].to_vec())
    }
    fn set_len(&self, len: u64) -> std::io::Result<()> {
        self.0.lock().unwrap().resize(len as usize, 0);
        Ok(())
    }
    fn sync_data(&self, _eventual: bool) -> std::io::Result<()> {
        Ok(())
    }
    fn write(&self, offset: u64, data: &[u8]) -> std::io::Result<()> {
        let mut file = self.0.lock().unwrap();
        let end = offset as usize + data.len();
        if end > file.len() {
            file.resize(end, 0);
        }
        file[offset as usize..end].copy_from_slice(data);
        Ok(())
    }
}

/// Opens `bytes` with the store's own open (`RedbStore::open_with_backend`; the file in
/// `dir` is a placeholder the backend replaces, as long as the bytes, so an empty file is
/// refused as the real one is).
fn open_bytes(dir: &Path, bytes: &[u8]) -> Result<RedbStore, StoreError> {
    std::fs::write(dir.join(FILE_NAME), &bytes[..bytes.len().min(1)]).unwrap();
    let bytes = bytes.to_vec();
    RedbStore::open_with_backend(dir, move |_file| Box::new(MemFile(Mutex::new(bytes.clone()))))
}

#[derive(Debug, Default)]
struct Tally {
    cases: usize,
    refused: usize,
    started: usize,
    all_restored: usize,
    some_damaged: usize,
    writes_tried: usize,
}

/// One damaged file: opened and restored as at a server start, then (with `write`) written
/// to and its damaged sessions deleted. Err: a broken promise.
fn run_case(dir: &Path, bytes: &[u8], write: bool, tally: &mut Tally) -> Result<(), String> {
    let fx = fixture();
    tally.cases += 1;
    let store = match open_bytes(dir, bytes) {
        Ok(store) => store,
        Err(StoreError::InvalidFile { .. }) => {
            tally.refused += 1;
            return Ok(());
        }
        Err(e) => return Err(format!("the open failed with something other than InvalidFile: {e:?}")),
    };
    tally.started += 1;
    let (restored, failed) = store.restore_all().map_err(|e| format!("restore_all failed (no start): {e}"))?;
    let mut served = BTreeSet::new();
    for r in &restored {
        let Some((want, frames)) = fx.expected.get(&r.meta.id) else {
            return Err(format!("restored a session that was never stored: {:?}", r.meta.id));
        };
        if &json_of(&r.mapper) != want {
            return Err(format!("session {:?} restored to other data than was stored", r.meta.id));
        }
        if r.mapper.places().len() as u64 != *frames {
            return Err(format!("session {:?}: {} frames", r.meta.id, r.mapper.places().len()));
        }
        served.insert(r.meta.id.clone());
    }
    let listed: BTreeSet<&str> = failed.iter().map(|(id, _)| id.as_str()).collect();
    for id in &served {
        if listed.contains(id.as_str()) {
            return Err(format!("session {id:?} both restored and listed as damaged"));
        }
    }
    // Every stored session is served or listed; if one is neither, the damage that hid it
    // must at least be reported (a key that names no session, a table read short).
    let missing: Vec<&String> =
        fx.expected.keys().filter(|id| !served.contains(*id) && !listed.contains(id.as_str())).collect();
    if !missing.is_empty() && failed.is_empty() {
        return Err(format!("sessions {missing:?} vanished without any damage reported"));
    }
    // Previews: exactly the stored one, or none, or an error; never another's.
    for id in &served {
        for seq in 0..fx.expected[id].1 {
            match store.thumbnail(id, seq) {
                Ok(Some(jpeg)) if fx.previews.get(&(id.clone(), seq)) != Some(&jpeg) => {
                    return Err(format!("session {id:?} place {seq}: a preview that was not stored there"));
                }
                Ok(_) | Err(_) => {}
            }
        }
    }
    if failed.is_empty() && served.len() == IDS.len() {
        tally.all_restored += 1;
    } else {
        tally.some_damaged += 1;
    }
    if write {
        tally.writes_tried += 1;
        // The server goes on: a frame for each served session, then the damaged are deleted.
        // Any of these may fail (a damaged page on the way), with an error, never a panic.
        for id in &served {
            let s = IDS.iter().position(|i| i == id).unwrap();
            let n = fx.expected[id].1;
            let next = frame(s, n as usize);
            if store.append(id, n, std::slice::from_ref(&next), 9_000).is_ok() && !store.is_poisoned() {
                if let Ok(Some(stored)) = store.load(id) {
                    if let Ok(m) = stored.restore() {
                        let mut want: Mapper = serde_json::from_str(&fx.expected[id].0).unwrap();
                        want.update(next).unwrap();
                        if json_of(&m) != json_of(&want) {
                            return Err(format!("session {id:?}: after an append it restores to other data"));
                        }
                    }
                }
            }
        }
        for (id, _) in &failed {
            let _ = store.delete(id);
        }
    }
    drop(store);
    Ok(())
}

/// Every offset at which `needle` occurs in `hay`.
fn find_all(hay: &[u8], needle: &[u8]) -> Vec<usize> {
    if needle.is_empty() || needle.len() > hay.len() {
        return Vec::new();
    }
    (0..=hay.len() - needle.len()).filter(|&i| &hay[i..i + needle.len()] == needle).collect()
}

/// One way to damage the file.
#[derive(Clone, Debug)]
enum Damage {
    Flip { at: usize, mask: u8 },
    Truncate(usize),
    ZeroPage(usize),
    Burst { at: usize, seed: u64 },
}

impl Damage {
    fn apply(&self, pristine: &[u8]) -> Vec<u8> {
        let mut b = pristine.to_vec();
        match *self {
            Damage::Flip { at, mask } => b[at] ^= mask,
            Damage::Truncate(len) => b.truncate(len),
            Damage::ZeroPage(page) => b[page * PAGE..((page + 1) * PAGE).min(pristine.len())].fill(0),
            Damage::Burst { at, mut seed } => {
                for x in b.iter_mut().skip(at).take(8) {
                    seed = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                    *x = (seed >> 33) as u8;
                }
            }
        }
        b
    }
}

/// The cases: flips at every stored id (4 bytes before, the id, 8 after: the length prefix,
/// the number, the row that follows a key), in every frame and preview record, and sampled
/// over every page that holds any; truncations; every page zeroed in turn; random bursts.
fn cases(fx: &Fixture) -> Vec<(&'static str, Damage)> {
    let b = &fx.bytes;
    let mut out = Vec::new();
    let mut data_pages = BTreeSet::new();
    let mut flipped = BTreeSet::new();
    for id in IDS {
        for at in find_all(b, id.as_bytes()) {
            data_pages.insert(at / PAGE);
            for i in at.saturating_sub(4)..(at + id.len() + 8).min(b.len()) {
                for mask in [0x02, 0x80, 0xFF] {
                    if flipped.insert((i, mask)) {
                        out.push(("key", Damage::Flip { at: i, mask }));
                    }
                }
            }
        }
    }
    for record in &fx.records {
        for at in find_all(b, record) {
            data_pages.insert(at / PAGE);
            for i in (at..at + record.len()).step_by(3) {
                if flipped.insert((i, 0x04)) {
                    out.push(("record", Damage::Flip { at: i, mask: 0x04 }));
                }
            }
        }
    }
    for &page in &data_pages {
        for i in (page * PAGE..((page + 1) * PAGE).min(b.len())).step_by(23) {
            if flipped.insert((i, 0x10)) {
                out.push(("page", Damage::Flip { at: i, mask: 0x10 }));
            }
        }
    }
    let len = b.len();
    let mut cuts: BTreeSet<usize> = [0, 1, 7, 64, 511, 512, 4095, 4096, 4097, len / 4, len / 2, len * 3 / 4, len - 1]
        .into_iter()
        .chain(data_pages.iter().flat_map(|p| [p * PAGE, p * PAGE + PAGE / 2]))
        .chain([len.saturating_sub(PAGE), len.saturating_sub(2 * PAGE)])
        .filter(|&c| c < len)
        .collect();
    cuts.insert(len - 2);
    out.extend(cuts.into_iter().map(|c| ("truncate", Damage::Truncate(c))));
    for page in 0..len.div_ceil(PAGE) {
        if b[page * PAGE..((page + 1) * PAGE).min(len)].iter().any(|&x| x != 0) {
            out.push(("zero page", Damage::ZeroPage(page)));
        }
    }
    let pages: Vec<usize> = data_pages.iter().copied().collect();
    for k in 0..200u64 {
        let page = pages[(k as usize * 7) % pages.len()];
        let at = page * PAGE + ((k * 2_654_435_761) as usize % (PAGE - 8));
        out.push(("burst", Damage::Burst { at: at.min(len - 8), seed: k }));
    }
    out
}

#[test]
fn thousands_of_damaged_files_never_panic_never_mix_sessions_and_always_start_or_refuse() {
    let fx = fixture();
    let cases = cases(fx);
    let total = cases.len();
    assert!(total >= 3_000, "{total} cases");
    let done = Arc::new(AtomicUsize::new(0));
    let started = Instant::now();
    let worker = {
        let done = done.clone();
        std::thread::spawn(move || {
            let dir = tempfile::tempdir().unwrap();
            // The placeholder the in-memory backend stands in for (the open checks it exists).
            std::fs::write(dir.path().join(FILE_NAME), b"placeholder").unwrap();
            let mut tally = Tally::default();
            let mut by_kind: BTreeMap<&str, (usize, usize)> = BTreeMap::new();
            let mut broken = Vec::new();
            for (n, (kind, damage)) in cases.iter().enumerate() {
                let bytes = damage.apply(&fx.bytes);
                let refused_before = tally.refused;
                let outcome = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    run_case(dir.path(), &bytes, n % 5 == 0, &mut tally)
                }));
                let entry = by_kind.entry(kind).or_default();
                entry.0 += 1;
                entry.1 += tally.refused - refused_before;
                match outcome {
                    Ok(Ok(())) => {}
                    Ok(Err(why)) => broken.push(format!("{kind} {damage:?}: {why}")),
                    Err(_) => broken.push(format!("{kind} {damage:?}: PANICKED")),
                }
                done.store(n + 1, Ordering::Release);
            }
            (tally, by_kind, broken)
        })
    };
    // A case that hangs (an endless loop on a damaged page) fails the test instead of CI.
    let mut last = (0, Instant::now());
    while !worker.is_finished() {
        std::thread::sleep(Duration::from_millis(200));
        let now = done.load(Ordering::Acquire);
        if now != last.0 {
            last = (now, Instant::now());
        } else if last.1.elapsed() > Duration::from_secs(60) {
            panic!("case {now} of {total} ({:?}) has run for over 60 s", cases_at(fx, now));
        }
    }
    let (tally, by_kind, broken) = worker.join().expect("the case runner itself must not panic");
    let secs = started.elapsed().as_secs_f64();
    println!(
        "{total} damaged files in {secs:.1} s ({:.1} ms each): {tally:?}; by kind (cases, refused at open): {by_kind:?}",
        secs * 1e3 / total as f64
    );
    assert!(broken.is_empty(), "{} of {total} cases broke a promise:\n{}", broken.len(), broken.join("\n"));
    assert_eq!(tally.cases, total);
    assert!(tally.some_damaged > 100, "the damage must have hit sessions: {tally:?}");
    assert!(tally.started > total / 2, "most damage leaves a file the server starts on: {tally:?}");
}

fn cases_at(fx: &Fixture, n: usize) -> Option<(&'static str, Damage)> {
    cases(fx).into_iter().nth(n)
}

// ---- Through a real server and `msg-server store check` ---------------------------------

/// The fixture with one flip in the first stored copy of `victim`'s id (a key: the damage
/// that used to panic) such that every other session restores and `victim` does not: the
/// damaged bytes and the ids it is listed under (its own, and `key:<hex>` or the damaged
/// id when its row sits under a damaged key), found by trying the flips in process.
fn one_session_damaged(victim: &str, mask: u8) -> (Vec<u8>, BTreeSet<String>) {
    let fx = fixture();
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join(FILE_NAME), b"placeholder").unwrap();
    for at in find_all(&fx.bytes, victim.as_bytes()) {
        for i in at..at + victim.len() {
            let bytes = Damage::Flip { at: i, mask }.apply(&fx.bytes);
            let Ok(store) = open_bytes(dir.path(), &bytes) else { continue };
            let Ok((restored, failed)) = store.restore_all() else { continue };
            let served: BTreeSet<&str> = restored.iter().map(|r| r.meta.id.as_str()).collect();
            let others: BTreeSet<&str> = IDS.iter().copied().filter(|id| *id != victim).collect();
            if served == others && !failed.is_empty() {
                return (bytes, failed.into_iter().map(|(id, _)| id).collect());
            }
        }
    }
    panic!("no flip of {victim:?} damages just that session");
}

fn durable(dir: &Path) -> Options {
    use msg_server::service::ServiceOptions;
    use msg_server::store::SnapshotPolicy;
    let mut opts = Options::tiny();
    opts.server.service = ServiceOptions {
        store: Arc::new(RedbStore::open(dir).unwrap()),
        snapshots: SnapshotPolicy { every: 0 },
        ..ServiceOptions::default()
    };
    opts
}

async fn get_json(srv: &TestServer, path: &str) -> (u16, Value) {
    let r = srv.http.get(srv.url(path)).send().await.unwrap();
    (r.status().as_u16(), r.json().await.unwrap_or(Value::Null))
}

async fn metric(srv: &TestServer, name: &str) -> f64 {
    let text = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    text.lines()
        .find_map(|l| l.strip_prefix(name).and_then(|v| v.strip_prefix(' ')).and_then(|v| v.parse().ok()))
        .unwrap_or_else(|| panic!("no {name} in\n{text}"))
}

/// The server starts on a file with one damaged session (an id byte that makes it no
/// UTF-8, the original panic; a flip into the other id one bit away; a damaged frame
/// record), serves the others unchanged, lists the damaged one with its state and damage,
/// counts it, answers its routes 500 `session_corrupt`, and lets DELETE remove it.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_on_a_damaged_file_serves_the_rest_and_quarantines_the_damaged_session() {
    let fx = fixture();
    let cases = [
        ("s\u{e9}t\u{e9}", 0x80u8, "its id is no longer UTF-8"),
        ("9f86d081884c7d659a2feaa0c55ad015", 0x01, "its id turned into another id"),
        ("sB", 0x20, "its id changed case"),
    ];
    for (victim, mask, what) in cases {
        let (bytes, listed_as) = one_session_damaged(victim, mask);
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join(FILE_NAME), &bytes).unwrap();
        let (srv, report) = TestServer::start_reporting(durable(dir.path())).await;
        assert_eq!(report.sessions, IDS.len() - 1, "{what}: {:?}", report.failed);
        let (status, list) = get_json(&srv, "/v1/sessions").await;
        assert_eq!(status, 200);
        let served: BTreeSet<&str> =
            list["sessions"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
        assert_eq!(served.len(), IDS.len() - 1, "{what}: {list}");
        assert!(list["sessions"].as_array().unwrap().iter().all(|s| s["state"] == "ok"), "{list}");
        let damaged = list["unreadable"].as_array().unwrap();
        let ids: BTreeSet<String> = damaged.iter().map(|d| d["id"].as_str().unwrap().to_string()).collect();
        assert_eq!(ids, listed_as, "{what}: {list}");
        for d in damaged {
            assert_eq!(d["state"], "damaged", "{d}");
            assert!(!d["damage"].as_str().unwrap().is_empty(), "{d}");
            assert_eq!(d["key_hex"].is_string(), d["id"].as_str().unwrap().starts_with("key:"), "{d}");
        }
        assert_eq!(metric(&srv, "msg_sessions_damaged").await, listed_as.len() as f64, "{what}");
        let (_, info) = get_json(&srv, "/info").await;
        assert_eq!(info["damaged_sessions"], list["unreadable"], "{what}: /info lists them too");
        for id in &served {
            let (status, info) = get_json(&srv, &format!("/v1/sessions/{id}")).await;
            assert_eq!(status, 200, "{what}: {id}");
            assert_eq!(info["state"], "ok");
            assert_eq!(info["counts"]["places"], fx.expected[*id].1, "{what}: {id}");
        }
        for id in &listed_as {
            let path = format!("/v1/sessions/{}", urlencode(id));
            let r = srv.http.get(srv.url(&path)).send().await.unwrap();
            let body = expect_error(r, 500, "session_corrupt").await;
            assert!(body["error"].as_str().unwrap().contains("damaged"), "{body}");
            // Every route of it, the viewer's included, says why rather than 404.
            for tail in
                ["/graph?format=node-link", "/view", "/view/graph.json", "/view/lod.json", "/frames/f0/thumbnail"]
            {
                let r = srv.http.get(srv.url(&format!("{path}{tail}"))).send().await.unwrap();
                expect_error(r, 500, "session_corrupt").await;
            }
        }
        // The server goes on taking sessions and frames (the fixture's own sessions hold
        // vectors of another size than the tiny model's, so a new one).
        let fresh = srv.create_session(json!({})).await;
        let r = srv.post_frames_json(&fresh, &[server_harness::synthetic_frame("new", 1, 1)]).await;
        assert_eq!(r.status(), 200, "{what}");
        for id in &listed_as {
            let path = format!("/v1/sessions/{}", urlencode(id));
            let r = srv.http.delete(srv.url(&path)).send().await.unwrap();
            assert_eq!(r.status(), 204, "{what}: DELETE removes a damaged session");
            expect_error(srv.http.get(srv.url(&path)).send().await.unwrap(), 404, "session_not_found").await;
        }
        assert_eq!(metric(&srv, "msg_sessions_damaged").await, 0.0);
        srv.stop().await;
    }
}

fn urlencode(id: &str) -> String {
    id.bytes()
        .map(|b| if b.is_ascii_alphanumeric() || b == b':' { (b as char).to_string() } else { format!("%{b:02X}") })
        .collect()
}

fn store_check(args: &[&str]) -> (i32, Value, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_msg-server"))
        .arg("store")
        .arg("check")
        .args(args)
        .env_remove("MSG_STORE")
        .env_remove("MSG_DATA_DIR")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(!stderr.contains("panicked"), "{stderr}");
    let report = serde_json::from_slice(&out.stdout).unwrap_or(Value::Null);
    (out.status.code().unwrap_or(-1), report, stderr)
}

/// `msg-server store check` on the damaged file: reports it (exit 2), exports what is
/// readable of a session, drops the damaged ones keeping the rest (exit 0, the damaged file
/// kept aside), after which the real `msg-server serve` starts on it with every other
/// session; on a file that cannot be opened at all it fails with one error line.
#[test]
fn store_check_reports_exports_and_drops_the_damaged_sessions() {
    let fx = fixture();
    let (bytes, damaged_ids) = one_session_damaged("sB", 0x20);
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    std::fs::create_dir(&data).unwrap();
    std::fs::write(data.join(FILE_NAME), &bytes).unwrap();
    let data_arg = data.to_str().unwrap();

    let (code, report, stderr) = store_check(&["--data-dir", data_arg]);
    assert_eq!(code, 2, "{report}\n{stderr}");
    assert_eq!(report["damaged"], damaged_ids.len(), "{report}");
    let sessions = report["sessions"].as_array().unwrap();
    assert_eq!(sessions.len(), IDS.len() - 1 + damaged_ids.len(), "{report}");
    let bad: BTreeSet<String> = sessions
        .iter()
        .filter(|s| s["state"] == "damaged")
        .inspect(|s| assert!(s["damage"].is_string(), "{s}"))
        .map(|s| s["id"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(bad, damaged_ids);
    for s in sessions.iter().filter(|s| s["state"] == "ok") {
        assert_eq!(s["frames"], fx.expected[s["id"].as_str().unwrap()].1, "{s}");
    }
    assert_eq!(std::fs::read(data.join(FILE_NAME)).unwrap(), bytes, "a check alone changes nothing");

    // Export: a healthy session whole, and what is left of the damaged one.
    let healthy = "sA1";
    let file = dir.path().join("export.json");
    let (code, report, stderr) = store_check(&["--data-dir", data_arg, "--export", healthy, file.to_str().unwrap()]);
    assert_eq!(code, 2, "{stderr}");
    assert_eq!(report["exported"]["id"], healthy);
    let export: Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(export["state"], "ok");
    assert_eq!(export["frames"].as_array().unwrap().len() as u64, fx.expected[healthy].1);
    assert_eq!(export["replayed_frames"], fx.expected[healthy].1);
    assert!(export["graph"]["nodes"].is_array(), "{}", export["graph"]);
    assert_eq!(export["meta"]["id"], healthy);
    let (code, _, stderr) = store_check(&["--data-dir", data_arg, "--export", "sB", file.to_str().unwrap()]);
    assert_eq!(code, 2, "{stderr}");
    let export: Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    assert_eq!(export["state"], "damaged");
    assert!(export["damage"].is_string());

    // Drop: a new file with the rest, the damaged one kept aside.
    let (code, report, stderr) = store_check(&["--data-dir", data_arg, "--drop-damaged"]);
    assert_eq!(code, 0, "{report}\n{stderr}");
    assert_eq!(report["dropped"], json!(damaged_ids));
    let kept_file = Path::new(report["damaged_file"].as_str().unwrap()).to_path_buf();
    assert_eq!(std::fs::read(&kept_file).unwrap(), bytes, "the damaged file is kept as it was");
    let (code, report, _) = store_check(&["--data-dir", data_arg]);
    assert_eq!((code, report["damaged"].clone()), (0, json!(0)), "{report}");
    let store = RedbStore::open(&data).unwrap();
    let (restored, failed) = store.restore_all().unwrap();
    assert!(failed.is_empty(), "{failed:?}");
    assert_eq!(restored.len(), IDS.len() - 1);
    for r in &restored {
        assert_eq!(json_of(&r.mapper), fx.expected[&r.meta.id].0, "{} kept exactly", r.meta.id);
        for seq in 0..fx.expected[&r.meta.id].1 {
            assert_eq!(store.thumbnail(&r.meta.id, seq).unwrap(), fx.previews.get(&(r.meta.id.clone(), seq)).cloned());
        }
    }
    drop(store);

    // A file redb cannot open at all: one error line, exit 1.
    let broken = dir.path().join("broken");
    std::fs::create_dir(&broken).unwrap();
    std::fs::write(broken.join(FILE_NAME), &fx.bytes[..PAGE / 2]).unwrap();
    let (code, _, stderr) = store_check(&["--data-dir", broken.to_str().unwrap()]);
    assert_eq!(code, 1, "{stderr}");
    assert_eq!(stderr.lines().filter(|l| l.starts_with("error:")).count(), 1, "{stderr}");
    assert!(stderr.contains("not a valid database"), "{stderr}");
    let (code, _, stderr) = store_check(&["--data-dir", dir.path().join("nothing").to_str().unwrap()]);
    assert_eq!(code, 1, "{stderr}");
}

/// The real binary starts on a file whose damaged id made the restore task panic before
/// (`Utf8Error`), lists it, and serves the rest.
#[test]
fn the_real_server_starts_on_the_file_that_used_to_panic() {
    let (bytes, damaged_ids) = one_session_damaged("s\u{e9}t\u{e9}", 0x80);
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join(FILE_NAME), &bytes).unwrap();
    let server = server_harness::process::ServerProcess::start(&["--data-dir", dir.path().to_str().unwrap()]);
    let body = plain_http::get(&server.url("/v1/sessions"));
    let list: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(list["sessions"].as_array().unwrap().len(), IDS.len() - 1, "{list}");
    let listed: BTreeSet<String> =
        list["unreadable"].as_array().unwrap().iter().map(|d| d["id"].as_str().unwrap().to_string()).collect();
    assert_eq!(listed, damaged_ids, "{list}");
    assert!(server.log().contains("quarantined"), "a warning names it:\n{}", server.log());
    assert!(!server.log().contains("panicked"), "{}", server.log());
}

mod plain_http {
    /// GET over a plain socket (the test runs outside any async runtime).
    pub fn get(url: &str) -> String {
        use std::io::{Read, Write};
        let rest = url.strip_prefix("http://").unwrap();
        let (host, path) = rest.split_once('/').map(|(h, p)| (h, format!("/{p}"))).unwrap();
        let mut s = std::net::TcpStream::connect(host).unwrap();
        write!(s, "GET {path} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n").unwrap();
        let mut out = String::new();
        s.read_to_string(&mut out).unwrap();
        let (head, body) = out.split_once("\r\n\r\n").unwrap();
        assert!(head.starts_with("HTTP/1.1 200"), "{head}");
        if head.to_ascii_lowercase().contains("transfer-encoding: chunked") {
            dechunk(body)
        } else {
            body.to_string()
        }
    }

    fn dechunk(mut body: &str) -> String {
        let mut out = String::new();
        while let Some((size, rest)) = body.split_once("\r\n") {
            let n = usize::from_str_radix(size.trim(), 16).unwrap_or(0);
            if n == 0 {
                break;
            }
            out.push_str(&rest[..n]);
            body = &rest[n + 2..];
        }
        out
    }
}
