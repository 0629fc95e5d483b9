//! The session store: what is acknowledged survives a reopen and a SIGKILL, what is not is
//! absent as a whole, a restore replays to the identical mapper, deletion and expiry
//! really remove data. Frames are synthetic (seeded), so no weights or data are needed.
//!
//! `cargo test --test it -- --ignored --nocapture restore_benchmark` measures
//! the restore time of an hour-long session (7,200 frames, 1024-d vectors, 4 detections).

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use msg_server::graph::mapper::{DetectionInput, FrameInput, Mapper, MapperConfig};
use msg_server::store::{Append, MemoryStore, RedbStore, SessionMeta, SessionStore, SnapshotPolicy, StoreError};

/// splitmix64: a tiny seeded generator, so every run (and the crash child) makes the same frames.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [-1, 1).
    fn unit(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
}

/// A scene of `objects` things seen from a camera going round a loop of `LAP` frames:
/// place vectors are smooth in the position on the loop (so neighbours link, and so does
/// the same spot on the next lap, a few dozen edges per place as in a real scan), and
/// detections are noisy copies of object prototypes (so the bank matches and stays small).
pub(crate) struct Scene {
    prototypes: Vec<Vec<f32>>,
    /// Per dimension: (spatial frequency on the loop, phase).
    waves: Vec<(f32, f32)>,
}

const LAP: f32 = 1800.0;

impl Scene {
    pub(crate) fn new(dim: usize, objects: usize) -> Scene {
        let mut rng = Rng(7);
        let prototypes = (0..objects).map(|_| (0..dim).map(|_| rng.unit()).collect()).collect();
        let waves = (0..dim).map(|_| ((1 + rng.next() % 40) as f32, rng.unit() * std::f32::consts::PI)).collect();
        Scene { prototypes, waves }
    }

    pub(crate) fn frame(&self, seq: u64, detections: usize) -> FrameInput {
        let mut rng = Rng(1_000 + seq);
        let at = std::f32::consts::TAU * (seq as f32 % LAP) / LAP;
        let place = self.waves.iter().map(|&(k, phase)| (k * at + phase).sin() + 0.3 * rng.unit()).collect();
        let detections = (0..detections)
            .map(|k| {
                let proto = &self.prototypes[(seq as usize / 10 + k * 7) % self.prototypes.len()];
                DetectionInput {
                    bbox: [k as f32 * 10.0, 5.0, k as f32 * 10.0 + 50.0, 120.0],
                    vector: proto.iter().map(|v| v + 0.2 * rng.unit()).collect(),
                    label: Some((k % 5) as i64),
                    score: Some(0.5 + 0.1 * k as f32),
                    uniq: Some(format!("thing:{k}")),
                }
            })
            .collect();
        FrameInput { frame_id: format!("{seq:06}"), place, detections, image_size: (640, 480) }
    }

    pub(crate) fn frames(&self, range: std::ops::Range<u64>, detections: usize) -> Vec<FrameInput> {
        range.map(|s| self.frame(s, detections)).collect()
    }
}

pub(crate) fn mapper_config() -> MapperConfig {
    MapperConfig { pp_threshold: 0.3, object_threshold: 0.2 }
}

pub(crate) fn meta(id: &str, created_at_ms: u64) -> SessionMeta {
    SessionMeta { id: id.into(), mapper: mapper_config(), settings: r#"{"mode":"aomsg"}"#.into(), created_at_ms }
}

pub(crate) fn json(m: &Mapper) -> String {
    serde_json::to_string(m).unwrap()
}

/// Applies `frames` live and to the store in batches of `batch`, snapshotting per `policy`.
pub(crate) fn feed(
    store: &dyn SessionStore,
    live: &mut Mapper,
    id: &str,
    frames: &[FrameInput],
    batch: usize,
    policy: SnapshotPolicy,
) {
    for chunk in frames.chunks(batch) {
        let before = live.places().len() as u64;
        for f in chunk {
            live.update(f.clone()).unwrap();
        }
        store.append(id, before, chunk, 1_000 + before).unwrap();
        let after = live.places().len() as u64;
        if policy.due(before, after) {
            store.save_snapshot(id, live).unwrap();
        }
    }
}

/// The same checks against any store: restore equals the live mapper, with and without a
/// snapshot, and a refused append changes nothing.
pub(crate) fn check_semantics(store: &dyn SessionStore) {
    let scene = Scene::new(24, 12);
    let frames = scene.frames(0..45, 3);
    store.create(&meta("s", 1)).unwrap();
    assert!(matches!(store.create(&meta("s", 2)), Err(StoreError::SessionExists(_))));
    let mut live = Mapper::new(mapper_config());
    feed(store, &mut live, "s", &frames[..37], 4, SnapshotPolicy { every: 16 });

    let stored = store.load("s").unwrap().expect("stored");
    assert_eq!(stored.frames, 37);
    let snap = stored.snapshot.as_ref().expect("a snapshot was due at 16 and 32");
    assert_eq!(snap.frames, 32, "batches end on multiples of 4, so the last snapshot is at 32");
    assert_eq!(stored.tail.len() as u64, 37 - snap.frames);
    let last_active_ms = stored.last_active_ms;
    assert_eq!(json(&stored.restore().unwrap()), json(&live));

    // Refused appends: a gap, a repeat, an unknown session. None changes anything.
    let gap = store.append("s", 38, &frames[38..39], 5_000);
    assert!(matches!(gap, Err(StoreError::OutOfOrder { stored: 37, first_seq: 38, .. })), "{gap:?}");
    let repeat = store.append("s", 36, &frames[36..37], 5_000);
    assert!(matches!(repeat, Err(StoreError::OutOfOrder { stored: 37, first_seq: 36, .. })), "{repeat:?}");
    assert!(matches!(store.append("nope", 0, &frames[..1], 5_000), Err(StoreError::SessionNotFound(_))));
    let after = store.load("s").unwrap().unwrap();
    assert_eq!((after.frames, after.last_active_ms), (37, last_active_ms));

    // An older snapshot finishing late does not replace the newer one.
    let mut early = Mapper::new(mapper_config());
    for f in &frames[..8] {
        early.update(f.clone()).unwrap();
    }
    store.save_snapshot("s", &early).unwrap();
    assert_eq!(store.load("s").unwrap().unwrap().snapshot.unwrap().frames, 32);

    // A snapshot cannot be ahead of the stored frames.
    let mut ahead = live.clone();
    ahead.update(frames[37].clone()).unwrap();
    assert!(matches!(store.save_snapshot("s", &ahead), Err(StoreError::OutOfOrder { .. })));
    assert_eq!(json(&store.load("s").unwrap().unwrap().restore().unwrap()), json(&live));
}

/// A batch's appends in one call (group commit): each is refused or stored on its own,
/// a session listed twice continues with its first append, previews go with their frames.
fn check_append_many(store: &dyn SessionStore) {
    let scene = Scene::new(16, 6);
    let frames = scene.frames(0..6, 2);
    for id in ["a", "b"] {
        store.create(&meta(id, 1)).unwrap();
    }
    let jpeg: &[u8] = b"\xff\xd8preview";
    let previews = [Some(jpeg), None];
    let batch = [
        Append { id: "a", first_seq: 0, frames: &frames[..2], thumbnails: &previews, now_ms: 10, fence: None },
        Append { id: "b", first_seq: 3, frames: &frames[2..3], thumbnails: &[], now_ms: 10, fence: None },
        Append { id: "a", first_seq: 2, frames: &frames[2..4], thumbnails: &[], now_ms: 20, fence: None },
        Append { id: "gone", first_seq: 0, frames: &frames[..1], thumbnails: &[], now_ms: 10, fence: None },
        Append { id: "b", first_seq: 0, frames: &frames[4..6], thumbnails: &[], now_ms: 30, fence: None },
    ];
    let results = store.append_many(&batch);
    assert_eq!(results.len(), batch.len());
    assert!(results[0].is_ok() && results[2].is_ok() && results[4].is_ok(), "{results:?}");
    assert!(matches!(results[1], Err(StoreError::OutOfOrder { stored: 0, first_seq: 3, .. })), "{results:?}");
    assert!(matches!(results[3], Err(StoreError::SessionNotFound(_))), "{results:?}");
    let a = store.load("a").unwrap().unwrap();
    assert_eq!((a.frames, a.last_active_ms), (4, 20));
    let ids: Vec<&str> = a.tail.iter().map(|f| f.frame_id.as_str()).collect();
    assert_eq!(ids, ["000000", "000001", "000002", "000003"]);
    let b = store.load("b").unwrap().unwrap();
    assert_eq!(b.tail.iter().map(|f| f.frame_id.as_str()).collect::<Vec<_>>(), ["000004", "000005"]);
    assert_eq!(store.thumbnail("a", 0).unwrap().as_deref(), Some(jpeg));
    assert_eq!(store.thumbnail("a", 1).unwrap(), None);
}

#[test]
fn append_many_keeps_each_appends_rules() {
    check_append_many(&MemoryStore::new());
    let dir = tempfile::tempdir().unwrap();
    let redb = RedbStore::open(dir.path()).unwrap();
    check_append_many(&redb);
}

#[test]
fn memory_store_semantics() {
    check_semantics(&MemoryStore::new());
}

#[test]
fn redb_store_semantics() {
    let dir = tempfile::tempdir().unwrap();
    check_semantics(&RedbStore::open(dir.path()).unwrap());
}

#[test]
fn reopened_store_continues_with_the_same_object_ids_and_edges() {
    let dir = tempfile::tempdir().unwrap();
    let scene = Scene::new(32, 10);
    let frames = scene.frames(0..60, 4);
    let mut live = Mapper::new(mapper_config());
    {
        let store = RedbStore::open(dir.path()).unwrap();
        store.create(&meta("robot", 10)).unwrap();
        feed(&store, &mut live, "robot", &frames[..41], 3, SnapshotPolicy { every: 8 });
    }
    let store = RedbStore::open(dir.path()).unwrap();
    let stored = store.load("robot").unwrap().unwrap();
    assert_eq!(stored.meta, meta("robot", 10));
    assert_eq!(stored.frames, 41);
    let mut restored = stored.restore().unwrap();
    assert_eq!(json(&restored), json(&live));
    for f in &frames[41..] {
        assert_eq!(restored.update(f.clone()).unwrap(), live.update(f.clone()).unwrap(), "frame {}", f.frame_id);
    }
    assert!(live.objects().len() < 4 * 60, "the scene must exercise matching, not only new objects");
    assert!(live.places().iter().any(|p| !p.edges.is_empty()), "the scene must exercise place edges");
}

#[test]
fn restore_without_snapshots_replays_the_whole_log() {
    let dir = tempfile::tempdir().unwrap();
    let scene = Scene::new(16, 6);
    let frames = scene.frames(0..30, 2);
    let store = RedbStore::open(dir.path()).unwrap();
    store.create(&meta("a", 1)).unwrap();
    let mut live = Mapper::new(mapper_config());
    feed(&store, &mut live, "a", &frames, 1, SnapshotPolicy { every: 0 });
    let stored = store.load("a").unwrap().unwrap();
    assert!(stored.snapshot.is_none());
    assert_eq!(stored.tail, frames);
    assert_eq!(json(&stored.restore().unwrap()), json(&live));
}

#[test]
fn unreadable_snapshot_costs_a_longer_replay_not_data() {
    let dir = tempfile::tempdir().unwrap();
    let scene = Scene::new(16, 6);
    let frames = scene.frames(0..20, 2);
    let mut live = Mapper::new(mapper_config());
    {
        let store = RedbStore::open(dir.path()).unwrap();
        store.create(&meta("a", 1)).unwrap();
        feed(&store, &mut live, "a", &frames, 5, SnapshotPolicy { every: 10 });
    }
    {
        // What a build with another record layout would leave behind.
        let db = redb::Database::create(dir.path().join(msg_server::store::redb_store::FILE_NAME)).unwrap();
        let txn = db.begin_write().unwrap();
        txn.open_table(redb::TableDefinition::<&[u8], &[u8]>::new("snapshots.v2"))
            .unwrap()
            .insert(b"a".as_slice(), [99u8, 1, 2, 3].as_slice())
            .unwrap();
        txn.commit().unwrap();
    }
    let store = RedbStore::open(dir.path()).unwrap();
    let stored = store.load("a").unwrap().unwrap();
    assert!(stored.snapshot.is_none());
    assert_eq!(stored.tail.len(), 20);
    assert_eq!(json(&stored.restore().unwrap()), json(&live));
}

#[test]
fn delete_removes_the_session_from_the_database() {
    let dir = tempfile::tempdir().unwrap();
    let scene = Scene::new(8, 4);
    {
        let store = RedbStore::open(dir.path()).unwrap();
        for id in ["keep", "drop"] {
            store.create(&meta(id, 5)).unwrap();
            store.append(id, 0, &scene.frames(0..6, 1), 6).unwrap();
            store.save_snapshot(id, &replayed(&scene, 6)).unwrap();
        }
        assert!(store.delete("drop").unwrap());
        assert!(!store.delete("drop").unwrap());
    }
    let store = RedbStore::open(dir.path()).unwrap();
    assert!(store.load("drop").unwrap().is_none());
    assert_eq!(store.list().unwrap().iter().map(|s| s.id.as_str()).collect::<Vec<_>>(), ["keep"]);
    assert_eq!(store.load("keep").unwrap().unwrap().frames, 6);
    // Nothing of the old log or snapshot is left to leak into a new session of that id.
    store.create(&meta("drop", 9)).unwrap();
    let fresh = store.load("drop").unwrap().unwrap();
    assert_eq!((fresh.frames, fresh.tail.len(), fresh.snapshot.is_none()), (0, 0, true));
    store.append("drop", 0, &scene.frames(100..101, 1), 10).unwrap();
}

fn replayed(scene: &Scene, frames: u64) -> Mapper {
    let mut m = Mapper::new(mapper_config());
    for f in scene.frames(0..frames, 1) {
        m.update(f).unwrap();
    }
    m
}

#[test]
fn ttl_expiry_deletes_only_idle_sessions() {
    let dir = tempfile::tempdir().unwrap();
    let scene = Scene::new(8, 4);
    {
        let store = RedbStore::open(dir.path()).unwrap();
        store.create(&meta("old", 100)).unwrap();
        store.create(&meta("busy", 100)).unwrap();
        store.create(&meta("new", 900)).unwrap();
        // Activity counts, not age: "busy" was created early but appended to late.
        store.append("busy", 0, &scene.frames(0..2, 1), 950).unwrap();
        assert_eq!(store.expire(500).unwrap(), ["old"]);
        assert!(store.expire(500).unwrap().is_empty());
    }
    let store = RedbStore::open(dir.path()).unwrap();
    let left: Vec<(String, u64)> = store.list().unwrap().into_iter().map(|s| (s.id, s.last_active_ms)).collect();
    assert_eq!(left, [("busy".to_string(), 950), ("new".to_string(), 900)]);
    let memory = MemoryStore::new();
    memory.create(&meta("old", 100)).unwrap();
    memory.create(&meta("new", 900)).unwrap();
    assert_eq!(memory.expire(500).unwrap(), ["old"]);
}

// ---------------------------------------------------------------------------------------
// Crash safety: a child process appends batches as fast as it can and reports each commit;
// the parent SIGKILLs it at random moments and checks what a reopen finds.

const CHILD_ENV: &str = "MSG_STORE_CRASH_CHILD_DIR";
const CRASH_BATCH: u64 = 3;
const CRASH_DIM: usize = 64;

fn crash_scene() -> Scene {
    Scene::new(CRASH_DIM, 8)
}

/// Not a test: the writer the crash test kills (run by it with `--ignored --exact`).
#[test]
#[ignore = "helper process for killed_writer_leaves_only_whole_acknowledged_appends"]
fn crash_child_writer() {
    let Some(dir) = std::env::var_os(CHILD_ENV) else { return };
    let store = RedbStore::open(Path::new(&dir)).unwrap();
    match store.create(&meta("crash", 1)) {
        Ok(()) | Err(StoreError::SessionExists(_)) => {}
        Err(e) => panic!("{e}"),
    }
    let stored = store.load("crash").unwrap().unwrap();
    let mut frames = stored.frames;
    let mut mapper = stored.restore().unwrap();
    let scene = crash_scene();
    let policy = SnapshotPolicy { every: 12 };
    let deadline = Instant::now() + Duration::from_secs(60);
    while Instant::now() < deadline && frames < 100_000 {
        let batch = scene.frames(frames..frames + CRASH_BATCH, 2);
        for f in &batch {
            mapper.update(f.clone()).unwrap();
        }
        store.append("crash", frames, &batch, frames).unwrap();
        if policy.due(frames, frames + CRASH_BATCH) {
            store.save_snapshot("crash", &mapper).unwrap();
        }
        frames += CRASH_BATCH;
        // The acknowledgement: printed only after the commit returned.
        println!("ACK {frames}");
    }
}

#[test]
fn killed_writer_leaves_only_whole_acknowledged_appends() {
    let dir = tempfile::tempdir().unwrap();
    let seed = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos() as u64;
    eprintln!("crash test seed {seed}");
    let mut rng = Rng(seed);
    let scene = crash_scene();
    let mut last_stored = 0;
    for kill in 0..6 {
        let mut child = Command::new(std::env::current_exe().unwrap())
            .args(["store_durability::crash_child_writer", "--exact", "--ignored", "--nocapture", "--test-threads=1"])
            .env(CHILD_ENV, dir.path())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let wanted = 2 + rng.next() % 8;
        let mut acked = 0;
        let mut seen = 0;
        while seen < wanted {
            let line = lines.next().expect("the writer ended early").unwrap();
            if let Some(n) = line.strip_prefix("ACK ") {
                acked = n.parse().unwrap();
                seen += 1;
            }
        }
        // A few milliseconds more, so the kill lands anywhere in a commit, not just after one.
        std::thread::sleep(Duration::from_micros(rng.next() % 8_000));
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        // Every ACK the writer printed before it died was committed, read or not.
        for line in lines.map_while(Result::ok) {
            if let Some(n) = line.strip_prefix("ACK ") {
                acked = n.parse().unwrap();
            }
        }

        let opened = Instant::now();
        let store = RedbStore::open(dir.path()).unwrap();
        let open_ms = opened.elapsed().as_secs_f64() * 1e3;
        let stored = store.load("crash").unwrap().unwrap();
        let n = stored.frames;
        eprintln!("kill {kill}: acknowledged {acked}, stored {n}, reopen {open_ms:.1} ms");
        assert!(n >= acked, "acknowledged frames were lost: {acked} acknowledged, {n} stored");
        assert!(n <= acked + CRASH_BATCH, "more than the one in-flight batch appeared");
        assert_eq!(n % CRASH_BATCH, 0, "a batch was stored in part");
        assert!(n > last_stored, "the writer did not continue the log");
        last_stored = n;
        let restored = stored.restore().unwrap();
        let mut expected = Mapper::new(mapper_config());
        for f in scene.frames(0..n, 2) {
            expected.update(f).unwrap();
        }
        assert_eq!(json(&restored), json(&expected), "after kill {kill}");
    }
}

// ---------------------------------------------------------------------------------------

/// Restore time of an hour at 2 frames/s: 7,200 frames, 1024-d vectors, 4 detections each,
/// with the default snapshot interval. Ignored by default (building the session runs the
/// mapper over every frame); prints the figures.
#[test]
#[ignore = "benchmark: cargo test --test it -- --ignored --nocapture restore_benchmark"]
fn restore_benchmark_7200_frames() {
    let frames: u64 = std::env::var("MSG_BENCH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(7_200);
    let every: u64 = std::env::var("MSG_BENCH_SNAPSHOT_EVERY")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(SnapshotPolicy::default().every);
    let policy = SnapshotPolicy { every };
    let dir = tempfile::tempdir().unwrap();
    let scene = Scene::new(1024, 300);
    let mut live = Mapper::new(mapper_config());
    let (mut append_s, mut snapshot_s, mut mapper_s, mut snapshots) = (0.0, 0.0, 0.0, 0);
    {
        let store = RedbStore::open(dir.path()).unwrap();
        store.create(&meta("hour", 1)).unwrap();
        for seq in 0..frames {
            let f = scene.frame(seq, 4);
            let t = Instant::now();
            live.update(f.clone()).unwrap();
            mapper_s += t.elapsed().as_secs_f64();
            let t = Instant::now();
            store.append("hour", seq, std::slice::from_ref(&f), seq).unwrap();
            append_s += t.elapsed().as_secs_f64();
            if policy.due(seq, seq + 1) {
                let t = Instant::now();
                store.save_snapshot("hour", &live).unwrap();
                snapshot_s += t.elapsed().as_secs_f64();
                snapshots += 1;
            }
        }
    }
    let size = std::fs::metadata(dir.path().join(msg_server::store::redb_store::FILE_NAME)).unwrap().len();
    let t = Instant::now();
    let store = RedbStore::open(dir.path()).unwrap();
    let open_ms = t.elapsed().as_secs_f64() * 1e3;
    let t = Instant::now();
    let stored = store.load("hour").unwrap().unwrap();
    let load_ms = t.elapsed().as_secs_f64() * 1e3;
    let tail = stored.tail.len();
    let t = Instant::now();
    let restored = stored.restore().unwrap();
    let replay_ms = t.elapsed().as_secs_f64() * 1e3;
    assert_eq!(restored, live);
    let snapshot_bytes = msg_server::store::codec::encode("snapshot", &live).unwrap().len();
    let edges: usize = live.places().iter().map(|p| p.edges.len()).sum::<usize>() / 2;
    println!(
        "restore benchmark: {frames} frames x (1024-d place + 4 x 1024-d detections), {} objects, snapshot every {every}\n  \
         live: mapper {:.2} ms/frame, append+fsync {:.2} ms/frame, {snapshots} snapshots {:.0} ms each\n  \
         {edges} place edges, snapshot {:.1} MiB, database {:.1} MiB\n  restore: open {open_ms:.0} ms + load {load_ms:.0} ms (snapshot + {tail} frames) + replay {replay_ms:.0} ms = {:.0} ms",
        live.objects().len(),
        mapper_s * 1e3 / frames as f64,
        append_s * 1e3 / frames as f64,
        snapshot_s * 1e3 / snapshots.max(1) as f64,
        snapshot_bytes as f64 / (1 << 20) as f64,
        size as f64 / (1 << 20) as f64,
        open_ms + load_ms + replay_ms,
    );
}
