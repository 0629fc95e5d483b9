//! Every route of the service driven over real HTTP against the in-process server with
//! tiny random weights (no `../shared` needed).

use crate::common;
use crate::server_harness;

use futures_util::StreamExt;
use serde_json::{json, Value};
use server_harness::{synthetic_frame, Frame, Options, TestServer};

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn system_routes_report_health_readiness_info_and_openapi() {
    let srv = TestServer::start(Options::tiny()).await;
    let health = srv.http.get(srv.url("/health")).send().await.unwrap();
    assert_eq!(health.status(), 200);
    assert_eq!(health.json::<Value>().await.unwrap()["status"], "ok");

    let ready = srv.http.get(srv.url("/ready")).send().await.unwrap();
    assert_eq!(ready.status(), 200);
    assert_eq!(ready.json::<Value>().await.unwrap()["ready"], true);

    let info: Value = srv.http.get(srv.url("/info")).send().await.unwrap().json().await.unwrap();
    let tiny = common::tiny_weights::tiny_aomsg_config(common::tiny_weights::tiny_dinov2_config().hidden_size);
    assert_eq!(info["mode"], "aomsg");
    assert_eq!(info["model"]["output_dim"], tiny.output_dim);
    assert_eq!(info["model"]["decoder_heads"], tiny.num_heads);
    assert_eq!(info["default_pp_threshold"].as_f64().unwrap() as f32, 0.3);
    assert_eq!(info["version"], env!("CARGO_PKG_VERSION"));
    let per_request =
        srv.state.service.limits().max_request_frames.min(info["limits"]["queue_capacity"].as_u64().unwrap() as usize);
    assert_eq!(info["limits"]["max_request_frames"], per_request);
    assert_eq!(info["damaged_sessions"], json!([]));

    let doc = srv.http.get(srv.url("/v1/openapi.json")).send().await.unwrap();
    assert_eq!(doc.status(), 200);
    let doc: Value = doc.json().await.unwrap();
    assert!(doc["paths"]["/v1/sessions/{id}/frames"]["post"].is_object());
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sessions_frames_graph_and_metrics_round_trip() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({"mode": "aomsg", "pp_threshold": 0.5, "box_source": "ground_truth"})).await;

    // An empty body takes all defaults.
    let r = srv.http.post(srv.url("/v1/sessions")).send().await.unwrap();
    assert_eq!(r.status(), 201);
    let other: Value = r.json().await.unwrap();

    let frames = vec![synthetic_frame("a", 1, 2), synthetic_frame("b", 2, 0), synthetic_frame("c", 3, 3)];
    let r = srv.post_frames_json(&id, &frames).await;
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    let deltas = body["frames"].as_array().unwrap();
    assert_eq!(deltas.len(), 3);
    for (i, (d, f)) in deltas.iter().zip(&frames).enumerate() {
        assert_eq!(d["frame_id"], f.frame_id.as_str());
        assert_eq!(d["place_index"], i);
        assert_eq!(d["seq"], i + 1);
        assert_eq!(d["assignments"].as_array().unwrap().len(), f.detections.len());
        // Edges only point back to earlier places.
        for e in d["place_edges"].as_array().unwrap() {
            assert!(e["other_index"].as_u64().unwrap() < i as u64);
        }
    }
    // The first frame with boxes creates every object it sees.
    assert_eq!(deltas[0]["objects_created"].as_array().unwrap().len(), 2);

    let more = vec![synthetic_frame("d", 4, 1), synthetic_frame("e", 5, 2)];
    let r = srv.post_frames_multipart(&id, &more).await;
    assert_eq!(r.status(), 200);
    let body: Value = r.json().await.unwrap();
    assert_eq!(body["frames"][0]["frame_id"], "d");
    assert_eq!(body["frames"][1]["place_index"], 4);

    let info: Value = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["places"], 5);
    assert_eq!(info["counts"]["detections"], 8);
    assert_eq!(info["config"]["pp_threshold"].as_f64().unwrap() as f32, 0.5);
    assert_eq!(info["config"]["box_source"], "ground_truth");
    assert_eq!(info["last_event_id"], 5);
    assert!(info["timings"]["model_ms_total"].as_f64().unwrap() > 0.0);

    let list: Value = srv.http.get(srv.url("/v1/sessions")).send().await.unwrap().json().await.unwrap();
    let ids: Vec<&str> = list["sessions"].as_array().unwrap().iter().map(|s| s["id"].as_str().unwrap()).collect();
    assert!(ids.contains(&id.as_str()) && ids.contains(&other["id"].as_str().unwrap()));

    // Every export format, with its content type.
    let r = srv.graph(&id, "node-link").await;
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("application/json"));
    let nl: Value = r.json().await.unwrap();
    let place_nodes =
        nl["nodes"].as_array().unwrap().iter().filter(|n| n["id"].as_str().unwrap().starts_with("place:")).count();
    assert_eq!(place_nodes, 5);
    let results = srv.results_json(&id).await;
    assert_eq!(results["p-p"].as_array().unwrap().len(), 5);
    assert_eq!(results["video_id"], id.as_str());
    let dets: usize = results["detections"].as_object().unwrap().values().map(|f| f.as_object().unwrap().len()).sum();
    assert_eq!(dets, 8);
    let r = srv.graph(&id, "graphml").await;
    assert_eq!(r.headers()["content-type"], "application/graphml+xml");
    let xml = r.text().await.unwrap();
    assert!(xml.starts_with("<?xml") && xml.matches("<node ").count() >= 5);
    let r = srv.graph(&id, "pairs").await;
    assert!(r.headers()["content-type"].to_str().unwrap().starts_with("text/plain"));
    let pairs = r.text().await.unwrap();
    assert_eq!(pairs.lines().count(), info["counts"]["place_edges"].as_u64().unwrap() as usize);
    let default_format: Value =
        srv.http.get(srv.url(&format!("/v1/sessions/{id}/graph"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(default_format, nl);

    let metrics = srv.http.get(srv.url("/metrics")).send().await.unwrap().text().await.unwrap();
    for needle in [
        "msg_request_duration_seconds_bucket{method=\"POST\",route=\"/v1/sessions/{id}/frames\",le=\"+Inf\"} 2",
        "msg_frames_applied_total 5",
        "msg_store_commit_frames_total 5",
        "msg_store_commit_seconds_count",
        "msg_sessions 2",
        "msg_queue_depth 0",
        "msg_batch_size_count",
        "msg_ready 1",
    ] {
        assert!(metrics.contains(needle), "metrics lack {needle:?}:\n{metrics}");
    }

    let r = srv.http.delete(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap();
    assert_eq!(r.status(), 204);
    let r = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap();
    server_harness::expect_error(r, 404, "session_not_found").await;
    srv.stop().await;
}

/// Reads NDJSON lines from a streaming response.
struct Lines {
    stream: std::pin::Pin<Box<dyn futures_util::Stream<Item = reqwest::Result<axum::body::Bytes>> + Send>>,
    buf: Vec<u8>,
}

impl Lines {
    fn new(resp: reqwest::Response) -> Lines {
        Lines { stream: Box::pin(resp.bytes_stream()), buf: Vec::new() }
    }

    async fn next(&mut self) -> Option<Value> {
        loop {
            if let Some(pos) = self.buf.iter().position(|&b| b == b'\n') {
                let line: Vec<u8> = self.buf.drain(..=pos).collect();
                return Some(serde_json::from_slice(&line).expect("NDJSON line"));
            }
            match self.stream.next().await {
                Some(chunk) => self.buf.extend_from_slice(&chunk.expect("chunk")),
                None => return None,
            }
        }
    }
}

fn ndjson(frame: &Frame) -> axum::body::Bytes {
    let mut s = frame.to_json().to_string();
    s.push('\n');
    s.into()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn ndjson_stream_answers_each_line_while_the_upload_is_open() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<axum::body::Bytes, std::io::Error>>(4);
    let body = reqwest::Body::wrap_stream(tokio_stream::wrappers::ReceiverStream::new(rx));
    tx.send(Ok(ndjson(&synthetic_frame("f1", 1, 2)))).await.unwrap();
    let resp = srv.post_ndjson(&id, body).await;
    assert_eq!(resp.status(), 200);
    assert_eq!(resp.headers()["content-type"], "application/x-ndjson");
    let mut lines = Lines::new(resp);
    // The answer to line 1 arrives while the request body is still open.
    let first = lines.next().await.unwrap();
    assert_eq!(first["frame_id"], "f1");
    assert_eq!(first["seq"], 1);

    // A bad line gets an error line in its place and the stream goes on.
    tx.send(Ok("{not json}\n".into())).await.unwrap();
    tx.send(Ok(ndjson(&synthetic_frame("f2", 2, 1)))).await.unwrap();
    tx.send(Ok(ndjson(&synthetic_frame("f1", 1, 2)))).await.unwrap();
    drop(tx);
    let bad = lines.next().await.unwrap();
    assert_eq!(bad["error_type"], "malformed_json");
    assert_eq!(bad["line"], 2);
    let second = lines.next().await.unwrap();
    assert_eq!(second["frame_id"], "f2");
    assert_eq!(second["place_index"], 1);
    let dup = lines.next().await.unwrap();
    assert_eq!(dup["error_type"], "duplicate_frame");
    assert_eq!(dup["frame_id"], "f1");
    assert!(lines.next().await.is_none(), "stream ends after the upload");
    srv.stop().await;
}

async fn read_sse_events(resp: reqwest::Response, n: usize) -> Vec<(u64, Value)> {
    let mut stream = Box::pin(resp.bytes_stream());
    let mut buf = String::new();
    let mut out = Vec::new();
    while out.len() < n {
        let chunk = tokio::time::timeout(std::time::Duration::from_secs(20), stream.next())
            .await
            .expect("event in time")
            .expect("stream open")
            .unwrap();
        buf.push_str(std::str::from_utf8(&chunk).unwrap());
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let mut id = None;
            let mut data = String::new();
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("id:") {
                    id = Some(v.trim().parse::<u64>().unwrap());
                } else if let Some(v) = line.strip_prefix("data:") {
                    data.push_str(v.trim_start());
                }
            }
            if let Some(id) = id {
                out.push((id, serde_json::from_str(&data).unwrap()));
            }
        }
    }
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn sse_replays_after_last_event_id_then_follows_live() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let frames: Vec<Frame> = (0..3).map(|i| synthetic_frame(&format!("s{i}"), i, 1)).collect();
    assert_eq!(srv.post_frames_json(&id, &frames).await.status(), 200);

    let resp =
        srv.http.get(srv.url(&format!("/v1/sessions/{id}/events"))).header("Last-Event-ID", "1").send().await.unwrap();
    assert_eq!(resp.status(), 200);
    assert!(resp.headers()["content-type"].to_str().unwrap().starts_with("text/event-stream"));
    let replay_and_live = tokio::spawn(read_sse_events(resp, 3));
    // Give the subscriber time to connect before the live frame.
    tokio::time::sleep(std::time::Duration::from_millis(200)).await;
    assert_eq!(srv.post_frames_json(&id, &[synthetic_frame("s3", 3, 1)]).await.status(), 200);
    let events = replay_and_live.await.unwrap();
    assert_eq!(events.iter().map(|e| e.0).collect::<Vec<_>>(), vec![2, 3, 4]);
    assert_eq!(events[0].1["frame_id"], "s1");
    assert_eq!(events[2].1["frame_id"], "s3");
    assert_eq!(events[2].1["seq"], 4);

    let resp = srv.http.get(srv.url(&format!("/v1/sessions/{id}/events?last_event_id=3"))).send().await.unwrap();
    let events = read_sse_events(resp, 1).await;
    assert_eq!(events[0].0, 4);

    let r = srv
        .http
        .get(srv.url(&format!("/v1/sessions/{id}/events")))
        .header("Last-Event-ID", "abc")
        .send()
        .await
        .unwrap();
    server_harness::expect_error(r, 400, "invalid_request").await;
    srv.stop().await;
}

type Ws = tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn next_json(ws: &mut Ws) -> Value {
    use tokio_tungstenite::tungstenite::Message;
    loop {
        match ws.next().await.expect("message").expect("ws ok") {
            Message::Text(t) => return serde_json::from_str(&t).unwrap(),
            _ => continue,
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn websocket_answers_each_frame_message() {
    use futures_util::SinkExt;
    use tokio_tungstenite::tungstenite::Message;
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let url = format!("{}/v1/sessions/{id}/ws", srv.base.replace("http://", "ws://"));
    let (mut ws, _) = tokio_tungstenite::connect_async(url).await.expect("websocket connects");
    ws.send(Message::Text(synthetic_frame("w1", 1, 2).to_json().to_string().into())).await.unwrap();
    let d = next_json(&mut ws).await;
    assert_eq!(d["frame_id"], "w1");
    assert_eq!(d["assignments"].as_array().unwrap().len(), 2);
    ws.send(Message::Text(json!({"frame_id": "w2", "image_base64": "!!!"}).to_string().into())).await.unwrap();
    let e = next_json(&mut ws).await;
    assert_eq!(e["error_type"], "invalid_request");
    ws.send(Message::Text(synthetic_frame("w2", 2, 0).to_json().to_string().into())).await.unwrap();
    let d = next_json(&mut ws).await;
    assert_eq!(d["place_index"], 1);
    ws.close(None).await.unwrap();
    let info: Value = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["places"], 2);
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn graceful_shutdown_ends_open_event_streams() {
    let srv = TestServer::start(Options::tiny()).await;
    let id = srv.create_session(json!({})).await;
    let resp = srv.http.get(srv.url(&format!("/v1/sessions/{id}/events"))).send().await.unwrap();
    assert_eq!(resp.status(), 200);
    let reader = tokio::spawn(async move { resp.bytes().await.is_ok() });
    tokio::time::timeout(std::time::Duration::from_secs(10), srv.stop())
        .await
        .expect("shutdown completes with an SSE client attached");
    assert!(reader.await.unwrap(), "the event stream ended cleanly");
}
