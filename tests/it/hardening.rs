//! Issue 12 (hardening): each test here is one item, run against the real server.
//! `cargo test --test it hardening::`.

use crate::server_harness;

use futures_util::{SinkExt, StreamExt};
use msg_server::server::auth::ApiKey;
use serde_json::{json, Value};
use server_harness::{synthetic_frame, Options, TestServer};
use tokio_tungstenite::tungstenite::Message;

/// Item 10: every response, whatever produced it (a route, the fallback, the auth guard,
/// an error, the viewer), tells browsers not to sniff its content type.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_response_says_nosniff() {
    let mut opts = Options::tiny();
    opts.server.api_key = Some(ApiKey::new("k"));
    let srv = TestServer::start(opts).await;
    let r = srv.http.post(srv.url("/v1/sessions")).bearer_auth("k").json(&json!({})).send().await.unwrap();
    let id = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    let gets = [
        "/health".to_string(),
        "/ready".into(),
        "/metrics".into(),
        "/v1/openapi.json".into(),
        "/v1/sessions".into(),
        format!("/v1/sessions/{id}"),
        format!("/v1/sessions/{id}/graph?format=graphml"),
        format!("/v1/sessions/{id}/view"),
        format!("/v1/sessions/{id}/frames/nope/thumbnail"),
        "/v1/sessions/nope".into(),
        "/no/such/route".into(),
    ];
    for path in &gets {
        for key in [Some("k"), None, Some("wrong")] {
            let mut req = srv.http.get(srv.url(path));
            if let Some(k) = key {
                req = req.bearer_auth(k);
            }
            let r = req.send().await.unwrap();
            let status = r.status();
            assert_eq!(
                r.headers().get("x-content-type-options").and_then(|v| v.to_str().ok()),
                Some("nosniff"),
                "GET {path} (key {key:?}) answered {status} without nosniff"
            );
        }
    }
    // 405, 413 and a malformed body come from other code paths.
    let r = srv.http.put(srv.url("/v1/sessions")).bearer_auth("k").send().await.unwrap();
    assert_eq!(r.status(), 405);
    assert_eq!(r.headers()["x-content-type-options"], "nosniff");
    let r = srv
        .http
        .post(srv.url(&format!("/v1/sessions/{id}/frames")))
        .bearer_auth("k")
        .body("{")
        .header("content-type", "application/json")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 400);
    assert_eq!(r.headers()["x-content-type-options"], "nosniff");
    srv.stop().await;
}

/// Item 10: the WebSocket takes what `--max-body-bytes` documents, also as one frame (the
/// frame limit used to stay at tungstenite's 16 MiB under a 64 MiB message limit), and
/// refuses one byte more.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn websocket_frame_limit_is_the_message_limit() {
    const LIMIT: usize = 20 << 20;
    let mut opts = Options::tiny();
    opts.server.http.max_body_bytes = LIMIT;
    let srv = TestServer::start(opts).await;
    let id = srv.create_session(json!({})).await;
    let url = format!("{}/v1/sessions/{id}/ws", srv.base.replace("http://", "ws://"));

    // Exactly the limit, in one frame above 16 MiB: read and answered (an invalid frame,
    // which proves it arrived whole), and the socket stays usable.
    let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    let head = r#"{"frame_id": "big", "image_base64": ""#;
    let tail = r#""}"#;
    let pad = "A".repeat(LIMIT - head.len() - tail.len());
    let message = format!("{head}{pad}{tail}");
    assert_eq!(message.len(), LIMIT);
    ws.send(Message::Text(message.into())).await.unwrap();
    let answer = next_text(&mut ws).await.expect("an answer to a message at the limit");
    let answer: Value = serde_json::from_str(&answer).unwrap();
    assert_eq!(answer["frame_id"], "big", "{answer}");
    assert!(answer["error_type"].is_string(), "{answer}");
    ws.send(Message::Text(synthetic_frame("small", 1, 1).to_json().to_string().into())).await.unwrap();
    let answer: Value = serde_json::from_str(&next_text(&mut ws).await.expect("the socket still works")).unwrap();
    assert_eq!(answer["frame_id"], "small");
    assert_eq!(answer["place_index"], 0, "{answer}");
    let _ = ws.close(None).await;

    // One byte over: the server closes the socket without answering it.
    let (mut ws, _) = tokio_tungstenite::connect_async(&url).await.unwrap();
    let over = format!("{head}{pad}A{tail}");
    let _ = ws.send(Message::Text(over.into())).await;
    assert_eq!(next_text(&mut ws).await, None, "a message over the limit must not be answered");
    srv.stop().await;
}

/// The next text message, or None once the socket closes or fails.
async fn next_text(
    ws: &mut tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>,
) -> Option<String> {
    let wait = std::time::Duration::from_secs(60);
    loop {
        match tokio::time::timeout(wait, ws.next()).await.expect("no answer within a minute") {
            Some(Ok(Message::Text(t))) => return Some(t.to_string()),
            Some(Ok(Message::Close(_))) | Some(Err(_)) | None => return None,
            Some(Ok(_)) => continue,
        }
    }
}

/// 256 bytes of UTF-8 (128 two-byte characters): the longest id allowed.
fn longest_id() -> String {
    "é".repeat(128)
}

/// Item 7: hostile but allowed frame ids and labels go through every export intact:
/// GraphML parses as XML 1.0 with the same ids, `pairs` has one two-token line per place
/// edge, node-link is JSON with the same ids.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_ids_and_labels_survive_every_export() {
    let srv = TestServer::start(Options::tiny()).await;
    // pp_threshold -1: every pair of places is an edge, so pairs has n(n-1)/2 lines.
    let id = srv.create_session(json!({"pp_threshold": -1.0})).await;
    let ids = [
        "a\"b".to_string(),
        "<x>&amp;'y'".into(),
        "]]>--><!--".into(),
        "🦀🦀".into(),
        longest_id(),
        "50%".into(),
        "\\u0000".into(),
    ];
    let labels = ["\u{FFFE}", "\u{FFFF}x", "a\u{1}b", "\"<&'>", "tab\there\nnew\rline", "🦀"];
    for (k, fid) in ids.iter().enumerate() {
        let mut frame = synthetic_frame(fid, k as u32, 1);
        frame.detections[0]["uniq"] = json!(labels[k % labels.len()]);
        let r = srv.post_frames_json(&id, &[frame]).await;
        assert_eq!(r.status(), 200, "frame {fid:?}: {}", r.text().await.unwrap());
    }

    // GraphML through a real XML 1.0 parser.
    let r = srv.graph(&id, "graphml").await;
    assert_eq!(r.status(), 200);
    let xml = r.text().await.unwrap();
    let doc = roxmltree::Document::parse(&xml).unwrap_or_else(|e| panic!("GraphML is not well-formed XML: {e}\n{xml}"));
    let data = |key: &str| -> Vec<String> {
        doc.descendants()
            .filter(|n| n.has_tag_name("data") && n.attribute("key") == Some(key))
            .map(|n| n.text().unwrap_or("").to_string())
            .collect()
    };
    assert_eq!(data("d_frame"), ids, "frame ids read back from GraphML");
    let uniqs = data("d_uniq");
    assert!(!uniqs.is_empty());
    for u in &uniqs {
        // What XML 1.0 cannot carry became U+FFFD; the rest is exact.
        let allowed = labels.iter().any(|l| {
            let expected: String = l
                .chars()
                .map(|c| if c == '\u{FFFE}' || c == '\u{FFFF}' || c == '\u{1}' { '\u{FFFD}' } else { c })
                .collect();
            &expected == u
        });
        assert!(allowed, "uniq {u:?} read back from GraphML is none of the labels sent");
    }
    let place_edges_xml = doc
        .descendants()
        .filter(|n| n.has_tag_name("data") && n.attribute("key") == Some("d_etype") && n.text() == Some("place-place"))
        .count();
    let n = ids.len();
    assert_eq!(place_edges_xml, n * (n - 1) / 2);

    // Node-link JSON.
    let r = srv.graph(&id, "node-link").await;
    let graph: Value = r.json().await.expect("node-link is JSON");
    let frame_ids: Vec<String> = graph["nodes"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|n| n["type"] == "place")
        .map(|n| n["frame_id"].as_str().unwrap().to_string())
        .collect();
    assert_eq!(frame_ids, ids);
    let links = graph["links"].as_array().unwrap().iter().filter(|l| l["type"] == "place-place").count();
    assert_eq!(links, n * (n - 1) / 2);

    // Pairs: one `a b` line per place edge, both tokens frame ids.
    let pairs = srv.graph(&id, "pairs").await.text().await.unwrap();
    let lines: Vec<&str> = pairs.lines().collect();
    assert_eq!(lines.len(), links, "{pairs}");
    for line in &lines {
        let tokens: Vec<&str> = line.split(' ').collect();
        assert_eq!(tokens.len(), 2, "line {line:?}");
        assert!(tokens.iter().all(|t| ids.iter().any(|i| i == t)), "line {line:?}");
    }
    // The subgraph's pairs file too (its node parameter is a frame id).
    let r = srv
        .http
        .get(srv.url(&format!("/v1/sessions/{id}/subgraph")))
        .query(&[("node", ids[1].as_str()), ("hops", "1"), ("format", "pairs")])
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let sub = r.text().await.unwrap();
    assert_eq!(sub.lines().count(), links, "{sub}");
    assert!(sub.lines().all(|l| l.split(' ').count() == 2));
    srv.stop().await;
}

/// Item 7: ids outside the rule are refused with 400 `invalid_request` by every upload
/// route, before anything is applied.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn frame_ids_outside_the_rule_are_refused() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let bad = [
        String::new(),
        "a b".into(),
        "tab\t".into(),
        "line\nbreak".into(),
        "nul\u{0}".into(),
        "del\u{7f}".into(),
        "nbsp\u{a0}".into(),
        "zw\u{200b}sp".into(),
        "bidi\u{202e}".into(),
        "non\u{FFFE}char".into(),
        "\u{FFFF}".into(),
        format!("{}x", longest_id()),
    ];
    for fid in &bad {
        let r = srv.post_frames_json(&id, &[synthetic_frame(fid, 1, 1)]).await;
        server_harness::expect_error(r, 400, "invalid_request").await;
    }
    // Multipart part names, sent raw (reqwest would percent-encode them into valid ids).
    for fid in ["a b".to_string(), "nbsp\u{a0}".into(), "non\u{FFFE}char".into(), format!("{}x", longest_id())] {
        let frame = synthetic_frame(&fid, 1, 0);
        let form = reqwest::multipart::Form::new().percent_encode_noop().part(
            fid.clone(),
            reqwest::multipart::Part::bytes(frame.png).file_name("f.png").mime_str("image/png").unwrap(),
        );
        let r = srv.http.post(srv.url(&format!("/v1/sessions/{id}/frames"))).multipart(form).send().await.unwrap();
        server_harness::expect_error(r, 400, "invalid_request").await;
    }
    // NDJSON stream: an error line per bad id, the good one applied.
    let mut body = String::new();
    for fid in ["a b", "ok-1"] {
        body.push_str(&synthetic_frame(fid, 2, 1).to_json().to_string());
        body.push('\n');
    }
    let r = srv.post_ndjson(&id, body).await;
    let lines: Vec<Value> = r.text().await.unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(lines[0]["error_type"], "invalid_request", "{lines:?}");
    assert_eq!(lines[1]["frame_id"], "ok-1", "{lines:?}");
    let info: Value = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["places"], 1, "only the allowed id was applied");
    srv.stop().await;
}

// ---- Item 4: a corrupt database --------------------------------------------------------

/// `msg-server serve` on a data dir whose `sessions.redb` holds `bytes`: it must exit
/// non-zero with one clear error line, no panic, and leave the file as it was.
fn serve_on_damaged_file(bytes: &[u8]) -> (i32, String) {
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join(msg_server::store::redb_store::FILE_NAME);
    std::fs::write(&file, bytes).unwrap();
    let w = server_harness::tiny_weights();
    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_msg-server"))
        .args(["serve", "--host", "127.0.0.1", "--port", "0", "--data-dir"])
        .arg(dir.path())
        .arg("--dinov2")
        .arg(&w.dinov2_dir)
        .arg("--aomsg")
        .arg(&w.aomsg_file)
        .env("HF_HUB_OFFLINE", "1")
        .env("RUST_BACKTRACE", "1")
        .env_remove("MSG_IN_MEMORY")
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // A server that came up anyway would never exit: give it a bounded time.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
    let status = loop {
        if let Some(status) = child.try_wait().unwrap() {
            break status;
        }
        if std::time::Instant::now() > deadline {
            let _ = child.kill();
            panic!("serve did not exit on a damaged database");
        }
        std::thread::sleep(std::time::Duration::from_millis(50));
    };
    let mut stderr = String::new();
    std::io::Read::read_to_string(child.stderr.as_mut().unwrap(), &mut stderr).unwrap();
    assert_eq!(std::fs::read(&file).unwrap(), bytes, "the damaged file must be left as it was");
    (status.code().unwrap_or(-1), stderr)
}

fn assert_clear_failure(what: &str, (code, stderr): (i32, String)) {
    assert_ne!(code, 0, "{what}: exit status 0\n{stderr}");
    assert!(!stderr.contains("panicked") && !stderr.contains("stack backtrace"), "{what}: a panic\n{stderr}");
    let errors: Vec<&str> = stderr.lines().filter(|l| l.starts_with("error:")).collect();
    assert_eq!(errors.len(), 1, "{what}: one error line expected\n{stderr}");
    assert!(errors[0].contains("sessions.redb") && errors[0].contains("not a valid database"), "{what}: {}", errors[0]);
}

/// A real database written by the store, with one session of a few frames.
fn valid_database_bytes() -> Vec<u8> {
    use msg_server::store::{RedbStore, SessionStore};
    let dir = tempfile::tempdir().unwrap();
    let store = RedbStore::open(dir.path()).unwrap();
    let (meta, frames) = stored_session("s1", 4);
    store.create(&meta).unwrap();
    store.append("s1", 0, &frames, 1).unwrap();
    drop(store);
    std::fs::read(dir.path().join(msg_server::store::redb_store::FILE_NAME)).unwrap()
}

fn stored_session(id: &str, n: usize) -> (msg_server::store::SessionMeta, Vec<msg_server::graph::FrameInput>) {
    use msg_server::graph::{DetectionInput, FrameInput, MapperConfig};
    let meta = msg_server::store::SessionMeta {
        id: id.into(),
        mapper: MapperConfig { pp_threshold: 0.3, object_threshold: 0.2 },
        settings: "{}".into(),
        created_at_ms: 1,
    };
    let frames = (0..n)
        .map(|k| FrameInput {
            frame_id: format!("f{k}"),
            place: (0..16).map(|d| ((d * 7 + k * 3) % 11) as f32 - 5.0).collect(),
            detections: vec![DetectionInput {
                bbox: [1.0, 2.0, 30.0, 40.0],
                vector: (0..8).map(|d| ((d + k) % 5) as f32 - 2.0).collect(),
                label: Some(3),
                score: Some(0.9),
                uniq: None,
            }],
            image_size: (64, 48),
        })
        .collect();
    (meta, frames)
}

#[test]
fn serve_refuses_a_zero_length_truncated_or_foreign_database() {
    assert_clear_failure("zero-length", serve_on_damaged_file(&[]));
    let valid = valid_database_bytes();
    for cut in [16, 512, valid.len() / 2] {
        assert_clear_failure(&format!("truncated to {cut}"), serve_on_damaged_file(&valid[..cut]));
    }
    let mut seed = 0x9E37_79B9_7F4A_7C15u64;
    let random: Vec<u8> = (0..64 * 1024)
        .map(|_| {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed as u8
        })
        .collect();
    assert_clear_failure("random bytes", serve_on_damaged_file(&random));
    // A damaged header (the magic number) of an otherwise valid file.
    let mut damaged = valid.clone();
    for b in &mut damaged[..9] {
        *b ^= 0xFF;
    }
    assert_clear_failure("damaged header", serve_on_damaged_file(&damaged));
}

/// Item 4: one session whose stored frame has a flipped byte is reported (checksum) and
/// left out; the other sessions are served exactly as before.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_flipped_byte_costs_only_its_session() {
    use msg_server::service::ServiceOptions;
    use msg_server::store::{RedbStore, SnapshotPolicy};
    let dir = tempfile::tempdir().unwrap();
    let durable = |dir: &std::path::Path| {
        let mut opts = Options::tiny();
        opts.server.service = ServiceOptions {
            store: std::sync::Arc::new(RedbStore::open(dir).unwrap()),
            snapshots: SnapshotPolicy { every: 0 },
            ..ServiceOptions::default()
        };
        opts
    };
    let srv = TestServer::start(durable(dir.path())).await;
    let good = srv.create_session(json!({})).await;
    let bad = srv.create_session(json!({})).await;
    for k in 0..3 {
        for id in [&good, &bad] {
            let r = srv.post_frames_json(id, &[synthetic_frame(&format!("f{k}"), k, 2)]).await;
            assert_eq!(r.status(), 200);
        }
    }
    let expected = srv.results_json(&good).await;
    srv.stop().await;
    // The snapshot thread may hold the file a moment after the stop.
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;

    // Flip one byte in the middle of the bad session's second frame record.
    {
        use redb::ReadableTable;
        const FRAMES: redb::TableDefinition<&[u8], &[u8]> = redb::TableDefinition::new("frames.v2");
        let db = redb::Database::open(dir.path().join(msg_server::store::redb_store::FILE_NAME)).unwrap();
        let txn = db.begin_write().unwrap();
        {
            let mut table = txn.open_table(FRAMES).unwrap();
            let key = msg_server::store::keys::numbered(&bad, 1);
            let mut value = table.get(key.as_slice()).unwrap().unwrap().value().to_vec();
            let mid = value.len() / 2;
            value[mid] ^= 0x01;
            table.insert(key.as_slice(), value.as_slice()).unwrap();
        }
        txn.commit().unwrap();
    }

    let (srv, report) = TestServer::start_reporting(durable(dir.path())).await;
    assert_eq!(report.sessions, 1);
    assert_eq!(report.failed.len(), 1, "{:?}", report.failed);
    assert_eq!(report.failed[0].0, bad);
    assert!(report.failed[0].1.to_string().contains("checksum"), "{}", report.failed[0].1);
    assert_eq!(srv.results_json(&good).await, expected, "the intact session is served unchanged");
    let r = srv.post_frames_json(&good, &[synthetic_frame("f3", 3, 1)]).await;
    assert_eq!(r.status(), 200, "and goes on");
    // Quarantined: its routes say it is damaged rather than unknown (issue 29).
    server_harness::expect_error(srv.graph(&bad, "results").await, 500, "session_corrupt").await;
    let failed = srv.state.service.store().failed_sessions();
    assert_eq!(failed.len(), 1);
    assert!(failed[0].1.contains("checksum"), "{failed:?}");
    // The listing reports it beside the served one.
    let list: serde_json::Value = srv.http.get(srv.url("/v1/sessions")).send().await.unwrap().json().await.unwrap();
    assert_eq!(list["sessions"].as_array().unwrap().len(), 1);
    assert_eq!(list["unreadable"][0]["id"], bad.as_str());
    assert!(list["unreadable"][0]["error"].as_str().unwrap().contains("checksum"), "{list}");
    srv.stop().await;
}

// ---- Item 3: store faults ----------------------------------------------------------------

/// redb's file backend with an injectable fault: while `failing` is set every write, resize
/// and fsync fails with ENOSPC (a full disk); reads go on working.
#[derive(Debug)]
struct FaultyDisk {
    inner: redb::backends::FileBackend,
    failing: std::sync::Arc<std::sync::atomic::AtomicBool>,
}

impl FaultyDisk {
    fn check(&self) -> std::io::Result<()> {
        if self.failing.load(std::sync::atomic::Ordering::SeqCst) {
            Err(std::io::Error::from_raw_os_error(28))
        } else {
            Ok(())
        }
    }
}

impl redb::StorageBackend for FaultyDisk {
    fn len(&self) -> std::io::Result<u64> {
        self.inner.len()
    }
    fn read(&self, offset: u64, len: usize) -> std::io::Result<Vec<u8>> {
        self.inner.read(offset, len)
    }
    fn set_len(&self, len: u64) -> std::io::Result<()> {
        self.check()?;
        self.inner.set_len(len)
    }
    fn sync_data(&self, eventual: bool) -> std::io::Result<()> {
        self.check()?;
        self.inner.sync_data(eventual)
    }
    fn write(&self, offset: u64, data: &[u8]) -> std::io::Result<()> {
        self.check()?;
        self.inner.write(offset, data)
    }
}

/// Item 3: a full disk makes writes fail with 503 `store_unavailable` while the session
/// stays served unchanged; once the disk has room again the store reopens by itself (no
/// restart), the same frames go in, and the database holds exactly the acknowledged ones.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_store_recovers_by_itself_after_a_full_disk() {
    use msg_server::service::ServiceOptions;
    use msg_server::store::{RedbStore, SessionStore, SnapshotPolicy};
    use std::sync::atomic::{AtomicBool, Ordering};
    use std::sync::Arc;

    let dir = tempfile::tempdir().unwrap();
    let failing = Arc::new(AtomicBool::new(false));
    let flag = failing.clone();
    let store = Arc::new(
        RedbStore::open_with_backend(dir.path(), move |inner| Box::new(FaultyDisk { inner, failing: flag.clone() }))
            .unwrap(),
    );
    let mut opts = Options::tiny();
    opts.server.service =
        ServiceOptions { store: store.clone(), snapshots: SnapshotPolicy { every: 2 }, ..ServiceOptions::default() };
    let srv = TestServer::start(opts).await;
    let id = srv.create_session(json!({})).await;
    let frame = |k: u32| synthetic_frame(&format!("f{k}"), k, (k % 3) as usize + 1);
    for k in 0..3 {
        assert_eq!(srv.post_frames_json(&id, &[frame(k)]).await.status(), 200);
    }
    let before = srv.results_json(&id).await;

    failing.store(true, Ordering::SeqCst);
    for _ in 0..3 {
        server_harness::expect_error(srv.post_frames_json(&id, &[frame(3)]).await, 503, "store_unavailable").await;
    }
    let r = srv.http.post(srv.url("/v1/sessions")).json(&json!({})).send().await.unwrap();
    server_harness::expect_error(r, 503, "store_unavailable").await;
    assert_eq!(srv.results_json(&id).await, before, "the session is still served, unchanged");
    assert!(store.is_broken());

    failing.store(false, Ordering::SeqCst);
    let freed = std::time::Instant::now();
    let mut tries = 0;
    loop {
        tries += 1;
        let r = srv.post_frames_json(&id, &[frame(3)]).await;
        match r.status().as_u16() {
            200 => break,
            503 if freed.elapsed() < std::time::Duration::from_secs(10) => {
                tokio::time::sleep(std::time::Duration::from_millis(20)).await
            }
            s => panic!("status {s} after the disk has room again: {}", r.text().await.unwrap()),
        }
    }
    let recovery = freed.elapsed();
    eprintln!("store recovered {} ms after the fault ended ({tries} tries)", recovery.as_millis());
    assert!(!store.is_broken());
    for k in 4..6 {
        assert_eq!(srv.post_frames_json(&id, &[frame(k)]).await.status(), 200);
    }
    let mut served = srv.results_json(&id).await;
    srv.stop().await;

    // What is stored is exactly the acknowledged frames, in order: the same graph as a
    // run that never saw a fault.
    let reference = TestServer::start(Options::tiny()).await;
    let ref_id = reference.create_session(json!({})).await;
    for k in 0..6 {
        assert_eq!(reference.post_frames_json(&ref_id, &[frame(k)]).await.status(), 200);
    }
    let mut expected = reference.results_json(&ref_id).await;
    // The video id is the session id; everything else must match.
    served.as_object_mut().unwrap().remove("video_id");
    expected.as_object_mut().unwrap().remove("video_id");
    assert_eq!(served, expected);
    reference.stop().await;
    drop(store);
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    let reopened = RedbStore::open(dir.path()).unwrap();
    let stored = reopened.load(&id).unwrap().unwrap();
    assert_eq!(stored.frames, 6);
    let mapper = stored.restore().unwrap();
    let ids: Vec<&str> = mapper.places().iter().map(|p| p.frame_id.as_str()).collect();
    assert_eq!(ids, ["f0", "f1", "f2", "f3", "f4", "f5"]);
}
