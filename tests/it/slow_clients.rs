//! Issue 12 item 2: slow and idle clients. A half-sent header, a stalled or trickling body
//! and an idle kept-alive connection are closed after their timeouts (short ones here);
//! SSE, WebSocket and NDJSON streams outlive them; and the real binary under a
//! 128-descriptor limit serves a new client at once while 160 idle or half-sent sockets
//! are open, with the default cap and with `MSG_MAX_CONNECTIONS` below their count.
//!
//! `MSG_SERVER_BIN=<a binary> cargo test --test it slow_clients::lockout -- --nocapture`
//! runs the lockout tests against another build, to measure it (an old one fails them).

use std::io::{Read, Write};
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use futures_util::{SinkExt, StreamExt};
use msg_server::server::HttpLimits;
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use crate::server_harness::{self, synthetic_frame, Options, TestServer};

const MS: fn(u64) -> Duration = Duration::from_millis;

/// A tiny-weights server with these HTTP limits.
async fn server(http: HttpLimits) -> TestServer {
    let mut opts = Options::tiny();
    opts.server.http = http;
    TestServer::start(opts).await
}

async fn connect(srv: &TestServer) -> TcpStream {
    TcpStream::connect(srv.base.trim_start_matches("http://")).await.expect("connect")
}

/// Reads until the server closes `s` (EOF or reset); what came, and how long it took.
async fn read_to_close(s: &mut (impl tokio::io::AsyncRead + Unpin), limit: Duration) -> (Vec<u8>, Duration) {
    let start = Instant::now();
    let mut got = Vec::new();
    let mut buf = [0u8; 8192];
    loop {
        match tokio::time::timeout(limit.saturating_sub(start.elapsed()), s.read(&mut buf)).await {
            Err(_) => {
                panic!("the server kept the connection open for {limit:?}; got {:?}", String::from_utf8_lossy(&got))
            }
            Ok(Ok(0)) | Ok(Err(_)) => return (got, start.elapsed()),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
        }
    }
}

/// Writes `bytes` one every `every` while reading the answer, until the server closes;
/// the answer and the time from the first byte. Reading meanwhile keeps the answer from
/// being lost to the reset our later bytes draw from a closed socket.
async fn trickle(s: &mut TcpStream, bytes: &[u8], every: Duration, limit: Duration) -> (Vec<u8>, Duration) {
    let start = Instant::now();
    let (mut rd, mut wr) = s.split();
    let answered = std::sync::atomic::AtomicBool::new(false);
    let reading = async {
        let got = read_to_close(&mut rd, limit).await.0;
        answered.store(true, std::sync::atomic::Ordering::Release);
        got
    };
    let writing = async {
        for b in bytes.iter().cycle() {
            if answered.load(std::sync::atomic::Ordering::Acquire) || wr.write_all(&[*b]).await.is_err() {
                return;
            }
            tokio::time::sleep(every).await;
        }
    };
    let (got, ()) = tokio::join!(reading, writing);
    (got, start.elapsed())
}

/// One response with a Content-Length body, leaving the connection open: status and body.
async fn read_response(s: &mut TcpStream) -> (u16, Vec<u8>) {
    let mut got = Vec::new();
    let mut buf = [0u8; 8192];
    loop {
        if let Some(end) = got.windows(4).position(|w| w == b"\r\n\r\n") {
            let head = String::from_utf8_lossy(&got[..end]).to_ascii_lowercase();
            let status = head[9..12].parse().expect("status code");
            let len: usize = head
                .lines()
                .find_map(|l| l.strip_prefix("content-length:"))
                .map_or(0, |v| v.trim().parse().expect("content length"));
            if got.len() >= end + 4 + len {
                return (status, got[end + 4..end + 4 + len].to_vec());
            }
        }
        let n =
            tokio::time::timeout(Duration::from_secs(10), s.read(&mut buf)).await.expect("response in time").unwrap();
        assert!(n > 0, "closed before a whole response: {:?}", String::from_utf8_lossy(&got));
        got.extend_from_slice(&buf[..n]);
    }
}

/// Status and JSON body of a whole response read to its close.
fn parse_closed_response(raw: &[u8]) -> (u16, String, Value) {
    let text = String::from_utf8_lossy(raw).to_string();
    let (head, body) = text.split_once("\r\n\r\n").unwrap_or_else(|| panic!("no response in {text:?}"));
    let status = head[9..12].parse().expect("status code");
    (status, head.to_ascii_lowercase(), serde_json::from_str(body).unwrap_or(Value::Null))
}

fn short(header_ms: u64, idle_ms: u64, body_ms: u64, min_rate: u64) -> HttpLimits {
    HttpLimits {
        header_timeout: Some(MS(header_ms)),
        idle_timeout: Some(MS(idle_ms)),
        body_timeout: Some(MS(body_ms)),
        body_min_rate: min_rate,
        ..HttpLimits::default()
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_half_sent_header_is_cut_after_the_header_timeout() {
    let srv = server(short(300, 5_000, 5_000, 0)).await;
    // Half a head, then nothing.
    let mut s = connect(&srv).await;
    s.write_all(b"GET /health HTTP/1.1\r\nHost: x\r\nAcc").await.unwrap();
    let (_, took) = read_to_close(&mut s, Duration::from_secs(5)).await;
    println!("half-sent header: closed after {took:?} (header timeout 300ms)");
    assert!(took >= MS(250) && took < MS(2000), "{took:?}");
    // A socket that never sends a byte is held no longer (not the 5 s idle timeout).
    let mut s = connect(&srv).await;
    let (_, took) = read_to_close(&mut s, Duration::from_secs(5)).await;
    println!("silent socket: closed after {took:?}");
    assert!(took >= MS(250) && took < MS(2000), "{took:?}");
    // A byte every 100 ms keeps no single read waiting long, but the head as a whole is late.
    let mut s = connect(&srv).await;
    let (_, took) =
        trickle(&mut s, b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: abc", MS(100), Duration::from_secs(5)).await;
    println!("header trickled a byte per 100 ms: closed after {took:?}");
    assert!(took >= MS(250) && took < MS(2000), "{took:?}");
    // A client that sends its head in time is served.
    let mut s = connect(&srv).await;
    s.write_all(b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n").await.unwrap();
    assert_eq!(read_response(&mut s).await.0, 200);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_stalled_or_trickling_body_gets_408() {
    let srv = server(short(5_000, 5_000, 300, 1_000)).await;
    let id = srv.create_session(json!({})).await;
    let head = |len: usize, ty: &str| {
        format!(
            "POST /v1/sessions/{id}/frames HTTP/1.1\r\nHost: x\r\nContent-Type: {ty}\r\nContent-Length: {len}\r\n\r\n"
        )
    };
    // Content-Length 1000, ten bytes sent, then a stall.
    let mut s = connect(&srv).await;
    s.write_all(head(1000, "application/json").as_bytes()).await.unwrap();
    s.write_all(br#"{"frames":"#).await.unwrap();
    let (raw, took) = read_to_close(&mut s, Duration::from_secs(5)).await;
    let (status, head_text, body) = parse_closed_response(&raw);
    println!("stalled JSON body: {status} after {took:?}: {body}");
    assert_eq!(status, 408, "{body}");
    assert_eq!(body["error_type"], "request_timeout", "{body}");
    assert!(body["error"].as_str().unwrap().contains("--body-timeout"), "{body}");
    assert!(head_text.contains("connection: close"), "{head_text}");
    assert!(took >= MS(250) && took < MS(2000), "{took:?}");

    // A byte every 100 ms never stalls 300 ms, but is 10 B/s against 1000 B/s: a multipart
    // upload cut for its rate.
    let mut s = connect(&srv).await;
    s.write_all(head(100_000, "multipart/form-data; boundary=b").as_bytes()).await.unwrap();
    let part = b"--b\r\nContent-Disposition: form-data; name=\"f1\"; filename=\"f.png\"\r\n\r\n";
    let (raw, took) = trickle(&mut s, part, MS(100), Duration::from_secs(5)).await;
    let (status, _, body) = parse_closed_response(&raw);
    println!("trickled multipart body (10 B/s): {status} after {took:?}: {body}");
    assert_eq!(status, 408, "{body}");
    assert!(body["error"].as_str().unwrap().contains("slower than 1000 bytes/s"), "{body}");
    assert!(took < Duration::from_secs(3), "{took:?}");

    // An NDJSON upload has its answer under way: a stall ends it with an error line.
    let mut s = connect(&srv).await;
    let line = format!("{}\n", synthetic_frame("n1", 1, 1).to_json());
    let req = format!(
        "POST /v1/sessions/{id}/stream HTTP/1.1\r\nHost: x\r\nContent-Type: application/x-ndjson\r\nContent-Length: {}\r\n\r\n",
        line.len() * 10
    );
    s.write_all(req.as_bytes()).await.unwrap();
    s.write_all(line.as_bytes()).await.unwrap();
    let (raw, took) = read_to_close(&mut s, Duration::from_secs(10)).await;
    let text = String::from_utf8_lossy(&raw);
    println!("stalled NDJSON upload: ended after {took:?}");
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    assert!(text.contains(r#""frame_id":"n1""#) && text.contains("--body-timeout"), "{text}");
    let info: Value = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["places"], 1, "the line sent before the stall was applied");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_idle_keep_alive_connection_is_closed_after_the_idle_timeout() {
    let srv = server(short(300, 1_000, 5_000, 0)).await;
    let mut s = connect(&srv).await;
    let get = b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n";
    s.write_all(get).await.unwrap();
    assert_eq!(read_response(&mut s).await.0, 200);
    // Longer than the header timeout, shorter than the idle one: the connection is reused.
    tokio::time::sleep(MS(600)).await;
    s.write_all(get).await.unwrap();
    assert_eq!(
        read_response(&mut s).await.0,
        200,
        "a kept-alive connection waits the idle timeout, not the header one"
    );
    let (_, took) = read_to_close(&mut s, Duration::from_secs(5)).await;
    println!("idle kept-alive connection: closed {took:?} after its last response (idle timeout 1s)");
    assert!(took >= MS(900) && took < MS(2500), "{took:?}");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn event_streams_websockets_and_ndjson_uploads_outlive_the_timeouts() {
    // Every timeout far shorter than the streams below stay quiet or last.
    let srv = server(short(200, 200, 500, 0)).await;
    // No pooled connections: one the server closes for idleness could race a request.
    let http = reqwest::Client::builder().pool_max_idle_per_host(0).build().unwrap();
    let r = http.post(srv.url("/v1/sessions")).json(&json!({})).send().await.unwrap();
    let id = r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string();
    let events = http.get(srv.url(&format!("/v1/sessions/{id}/events"))).send().await.unwrap();
    assert_eq!(events.status(), 200);
    let url = format!("{}/v1/sessions/{id}/ws", srv.base.replace("http://", "ws://"));
    let (mut ws, _) = tokio_tungstenite::connect_async(url).await.expect("websocket connects");
    tokio::time::sleep(MS(1_000)).await;

    // The event stream, quiet for 1 s, carries the next frame's delta.
    let frames = json!({ "frames": [synthetic_frame("e1", 1, 1).to_json()] });
    let r = http.post(srv.url(&format!("/v1/sessions/{id}/frames"))).json(&frames).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let mut sse = Box::pin(events.bytes_stream());
    let mut seen = String::new();
    while !seen.contains("e1") {
        let chunk = tokio::time::timeout(Duration::from_secs(10), sse.next()).await.expect("event in time");
        seen.push_str(&String::from_utf8_lossy(&chunk.expect("stream open").expect("no error")));
    }

    // The WebSocket, quiet for over 1 s, still answers.
    use tokio_tungstenite::tungstenite::Message;
    ws.send(Message::Text(synthetic_frame("w1", 2, 1).to_json().to_string().into())).await.unwrap();
    let answer = loop {
        match tokio::time::timeout(Duration::from_secs(10), ws.next()).await.expect("answer in time") {
            Some(Ok(Message::Text(t))) => break serde_json::from_str::<Value>(&t).unwrap(),
            Some(Ok(_)) => continue,
            other => panic!("websocket ended: {other:?}"),
        }
    };
    assert_eq!(answer["frame_id"], "w1", "{answer}");
    ws.close(None).await.unwrap();

    // An NDJSON upload of a line every 300 ms runs for 1.5 s, past the header and idle timeouts.
    let lines = futures_util::stream::unfold(0u32, |k| async move {
        if k == 5 {
            return None;
        }
        tokio::time::sleep(MS(300)).await;
        let line = format!("{}\n", synthetic_frame(&format!("s{k}"), 10 + k, 1).to_json());
        Some((Ok::<_, std::io::Error>(line), k + 1))
    });
    let r = http
        .post(srv.url(&format!("/v1/sessions/{id}/stream")))
        .header("content-type", "application/x-ndjson")
        .body(reqwest::Body::wrap_stream(lines))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let text = r.text().await.unwrap();
    let answers: Vec<Value> = text.lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    assert_eq!(answers.len(), 5, "{text}");
    assert!(answers.iter().all(|a| a.get("error_type").is_none()), "{text}");
    srv.stop().await;
}

// ---- the real binary under a 128-descriptor limit ----------------------------------------

struct Spawned {
    child: Child,
    addr: String,
    log: Arc<Mutex<String>>,
}

impl Drop for Spawned {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Spawned {
    fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    fn open_descriptors(&self) -> usize {
        std::fs::read_dir(format!("/proc/{}/fd", self.child.id())).map_or(0, |d| d.count())
    }
}

/// `msg-server serve` (or `MSG_SERVER_BIN`) under `ulimit -n 128`, with `env` set; waits
/// for its listening line.
fn spawn_limited(env: &[(&str, &str)]) -> Spawned {
    let w = server_harness::tiny_weights();
    let bin = std::env::var("MSG_SERVER_BIN").unwrap_or_else(|_| env!("CARGO_BIN_EXE_msg-server").to_string());
    let mut cmd = Command::new("sh");
    cmd.args(["-c", r#"ulimit -n 128 && exec "$0" "$@""#, &bin])
        .args(["serve", "--in-memory", "--detector", "off", "--host", "127.0.0.1", "--port", "0", "--dinov2"])
        .arg(&w.dinov2_dir)
        .arg("--aomsg")
        .arg(&w.aomsg_file)
        .env("HF_HUB_OFFLINE", "1")
        .env("NO_COLOR", "1")
        .env("RUST_LOG", "info")
        .stdout(Stdio::null())
        .stderr(Stdio::piped());
    for (k, v) in env {
        cmd.env(k, v);
    }
    let mut child = cmd.spawn().expect("spawn msg-server");
    let stderr = child.stderr.take().unwrap();
    let log = Arc::new(Mutex::new(String::new()));
    let (tx, rx) = std::sync::mpsc::channel();
    let sink = log.clone();
    // Drained to the end: a full pipe would block the server's logging.
    std::thread::spawn(move || {
        let mut reader = std::io::BufReader::new(stderr);
        let mut line = String::new();
        while std::io::BufRead::read_line(&mut reader, &mut line).unwrap_or(0) > 0 {
            if let Some(at) = line.find("addr=") {
                let addr: String = line[at + 5..].chars().take_while(|c| !c.is_whitespace()).collect();
                let _ = tx.send(addr);
            }
            sink.lock().unwrap().push_str(&line);
            line.clear();
        }
    });
    let addr = rx
        .recv_timeout(Duration::from_secs(60))
        .unwrap_or_else(|_| panic!("no listening line: {}", log.lock().unwrap()));
    Spawned { child, addr, log }
}

/// `GET /health` on a new connection: the status and how long it took, or None if not
/// answered within `limit`.
fn health(addr: &str, limit: Duration) -> Option<(u16, Duration)> {
    let start = Instant::now();
    let mut s = std::net::TcpStream::connect(addr).ok()?;
    s.set_read_timeout(Some(limit)).unwrap();
    s.write_all(b"GET /health HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n").ok()?;
    let mut got = Vec::new();
    let _ = s.read_to_end(&mut got);
    let status = String::from_utf8_lossy(&got).get(9..12)?.parse().ok()?;
    Some((status, start.elapsed()))
}

/// 160 sockets held open, idle or inside a request head, then new clients one by one:
/// the time each took to be served (None: not within 20 s).
fn attack_then_measure(srv: &Spawned) -> (Vec<std::net::TcpStream>, Vec<Option<Duration>>) {
    assert_eq!(health(&srv.addr, Duration::from_secs(20)).map(|h| h.0), Some(200), "up before the attack");
    let sockets: Vec<std::net::TcpStream> = (0..160)
        .map(|k| {
            let mut s = std::net::TcpStream::connect(&srv.addr).expect("connect");
            if k % 2 == 1 {
                s.write_all(b"GET /health HTTP/1.1\r\nHost: x\r\nX-Slow: ").unwrap();
            }
            s
        })
        .collect();
    // Let the server take them all in before a client arrives.
    std::thread::sleep(MS(500));
    let served = (0..5)
        .map(|_| match health(&srv.addr, Duration::from_secs(20)) {
            Some((200, took)) => Some(took),
            _ => None,
        })
        .collect();
    (sockets, served)
}

fn closed_by_server(sockets: &[std::net::TcpStream]) -> usize {
    sockets
        .iter()
        .filter(|s| {
            s.set_nonblocking(true).unwrap();
            let mut b = [0u8; 1024];
            !matches!((&**s).read(&mut b), Err(e) if e.kind() == std::io::ErrorKind::WouldBlock)
        })
        .count()
}

fn report(what: &str, srv: &Spawned, served: &[Option<Duration>], sockets: &[std::net::TcpStream]) {
    let shown: Vec<String> =
        served.iter().map(|t| t.map_or("not served in 20 s".into(), |t| format!("{t:?}"))).collect();
    println!(
        "{what}: 160 idle/half-sent sockets; new clients served in [{}]; server holds {} descriptors; {} of the 160 closed by the server",
        shown.join(", "),
        srv.open_descriptors(),
        closed_by_server(sockets),
    );
}

fn assert_served(served: &[Option<Duration>]) {
    for took in served {
        let took = took.expect("a new client is served while 160 sockets are held");
        assert!(took < Duration::from_secs(3), "{took:?}");
    }
}

#[test]
fn lockout_160_idle_sockets_under_128_descriptors() {
    let srv = spawn_limited(&[]);
    let (sockets, served) = attack_then_measure(&srv);
    report("default --max-connections (lowered to fit ulimit -n 128)", &srv, &served, &sockets);
    assert_served(&served);
    assert!(closed_by_server(&sockets) >= 160 - 96, "the longest-idle ones made room");
    let log = srv.log();
    assert!(log.contains("--max-connections lowered") && log.contains("max_connections=96"), "{log}");
}

#[test]
fn lockout_with_max_connections_below_the_idle_count() {
    // Set through the environment twins.
    let srv =
        spawn_limited(&[("MSG_MAX_CONNECTIONS", "50"), ("MSG_HEADER_TIMEOUT", "30s"), ("MSG_IDLE_TIMEOUT", "2m")]);
    let (sockets, served) = attack_then_measure(&srv);
    report("MSG_MAX_CONNECTIONS=50", &srv, &served, &sockets);
    assert_served(&served);
    assert!(closed_by_server(&sockets) >= 160 - 50, "the longest-idle ones made room");
    let log = srv.log();
    assert!(
        log.contains("max_connections=50")
            && log.contains("header_timeout=Some(30s)")
            && log.contains("idle_timeout=Some(120s)"),
        "{log}"
    );
}
