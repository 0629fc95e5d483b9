//! Issue 12 item 1: frames are admitted (frame count, queue room, pixel limits from the
//! image header) before any image is decoded, and decoding runs on a bounded pool, so a
//! burst costs the server bounded memory. Measured on the real binary (its VmHWM over its
//! idle RSS), since in-process servers share their RSS with the other tests.

use std::io::Cursor;
use std::time::Instant;

use serde_json::Value;

use crate::server_harness::process::ServerProcess;

/// The bound on a burst's peak RSS over idle.
const BURST_BUDGET_MIB: f64 = 300.0;

fn one_pixel_png(seed: u32) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(1, 1, image::Rgb([seed as u8, (seed >> 8) as u8, 7]));
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png).unwrap();
    out
}

/// A 4096x4096 PNG of one colour: ~50 kB on the wire, 48 MiB once decoded.
fn big_flat_png(seed: u8) -> Vec<u8> {
    let img = image::RgbImage::from_pixel(4096, 4096, image::Rgb([seed, 90, 200]));
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Png).unwrap();
    out
}

async fn create_session(http: &reqwest::Client, server: &ServerProcess) -> String {
    let r = http.post(server.url("/v1/sessions")).json(&serde_json::json!({})).send().await.unwrap();
    assert_eq!(r.status(), 201);
    r.json::<Value>().await.unwrap()["id"].as_str().unwrap().to_string()
}

fn multipart(parts: Vec<(String, Vec<u8>)>) -> reqwest::multipart::Form {
    parts.into_iter().fold(reqwest::multipart::Form::new(), |form, (name, png)| {
        let part = reqwest::multipart::Part::bytes(png).file_name(format!("{name}.png")).mime_str("image/png").unwrap();
        form.part(name, part)
    })
}

/// Peak RSS over idle while `burst` runs, in MiB.
async fn burst_peak_over_idle<F: std::future::Future<Output = ()>>(server: &ServerProcess, burst: F) -> f64 {
    // Let start-up work settle, then measure the burst alone.
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let idle = server.rss_mib();
    server.reset_peak();
    burst.await;
    server.peak_mib() - idle
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn a_burst_is_admitted_before_anything_is_decoded() {
    let server = ServerProcess::start(&["--in-memory"]);
    let http = reqwest::Client::new();
    let session = create_session(&http, &server).await;
    let url = server.url(&format!("/v1/sessions/{session}/frames"));

    // 1,500 one-pixel PNGs in one ~250 kB body: more frames than one request may carry.
    let parts: Vec<(String, Vec<u8>)> = (0..1500).map(|i| (format!("f{i}"), one_pixel_png(i))).collect();
    let started = Instant::now();
    let mut status = 0;
    let mut body = Value::Null;
    let many = burst_peak_over_idle(&server, async {
        let r = http.post(&url).multipart(multipart(parts)).send().await.unwrap();
        status = r.status().as_u16();
        let text = r.text().await.unwrap_or_else(|e| format!("<unreadable body: {e}>"));
        body = serde_json::from_str(&text).unwrap_or_else(|_| Value::String(text));
    })
    .await;
    println!(
        "1,500 one-pixel PNGs in one request: {status} in {:?}, peak RSS over idle {many:.1} MiB",
        started.elapsed()
    );
    assert_eq!(status, 413, "{body}");
    assert_eq!(body["error_type"], "too_many_frames", "{body}");
    assert!(many < BURST_BUDGET_MIB, "peak over idle {many:.1} MiB");

    // 16 concurrent requests of one 4096x4096 PNG each: all accepted, decoded a few at a time.
    let pngs: Vec<Vec<u8>> = (0..16).map(|i| big_flat_png(i as u8)).collect();
    let started = Instant::now();
    let mut statuses = Vec::new();
    let big = burst_peak_over_idle(&server, async {
        let sends = pngs.iter().enumerate().map(|(i, png)| {
            let form = multipart(vec![(format!("big{i}"), png.clone())]);
            http.post(&url).multipart(form).send()
        });
        statuses =
            futures_util::future::join_all(sends).await.into_iter().map(|r| r.unwrap().status().as_u16()).collect();
    })
    .await;
    println!("16 concurrent 4096x4096 PNGs: {statuses:?} in {:?}, peak RSS over idle {big:.1} MiB", started.elapsed());
    assert!(statuses.iter().all(|&s| s == 200), "{statuses:?}");
    assert!(big < BURST_BUDGET_MIB, "peak over idle {big:.1} MiB");
    let info: Value =
        http.get(server.url(&format!("/v1/sessions/{session}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["places"], 16, "{info}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_image_over_the_pixel_limit_is_refused_from_its_header() {
    // 1,000,000 pixels allowed; the 4096x4096 header says 16.7 M, so no decode happens:
    // the refusal costs next to nothing.
    let server = ServerProcess::start(&["--in-memory", "--max-pixels", "1000000"]);
    let http = reqwest::Client::new();
    let session = create_session(&http, &server).await;
    let url = server.url(&format!("/v1/sessions/{session}/frames"));
    let pngs: Vec<Vec<u8>> = (0..16).map(|i| big_flat_png(i as u8)).collect();
    let mut statuses = Vec::new();
    let peak = burst_peak_over_idle(&server, async {
        let sends = pngs.iter().enumerate().map(|(i, png)| {
            // A good frame first: the whole request must still be refused.
            let form =
                multipart(vec![("small".to_string(), one_pixel_png(i as u32)), (format!("big{i}"), png.clone())]);
            http.post(&url).multipart(form).send()
        });
        statuses =
            futures_util::future::join_all(sends).await.into_iter().map(|r| r.unwrap().status().as_u16()).collect();
    })
    .await;
    println!("16 concurrent over-limit PNGs: {statuses:?}, peak RSS over idle {peak:.1} MiB");
    assert!(statuses.iter().all(|&s| s == 413), "{statuses:?}");
    assert!(peak < 100.0, "refusing from the header must not decode: peak over idle {peak:.1} MiB");
    let info: Value =
        http.get(server.url(&format!("/v1/sessions/{session}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["places"], 0, "{info}");
}

#[tokio::test]
async fn the_frame_count_is_refused_on_every_upload_route() {
    use crate::server_harness::{expect_error, synthetic_frame, Options, TestServer};
    let mut opts = Options::tiny();
    opts.limits.max_request_frames = 3;
    let srv = TestServer::start(opts).await;
    let session = srv.create_session(serde_json::json!({})).await;
    let four: Vec<_> = (0..4).map(|i| synthetic_frame(&format!("f{i}"), i, 1)).collect();
    let body = expect_error(srv.post_frames_json(&session, &four).await, 413, "too_many_frames").await;
    assert!(body["error"].as_str().unwrap().contains("at most 3"), "{body}");
    expect_error(srv.post_frames_multipart(&session, &four).await, 413, "too_many_frames").await;
    assert_eq!(srv.post_frames_multipart(&session, &four[..3]).await.status(), 200);
    let info: Value =
        srv.http.get(srv.url(&format!("/v1/sessions/{session}"))).send().await.unwrap().json().await.unwrap();
    assert_eq!(info["counts"]["places"], 3, "only the admitted request was applied: {info}");
    srv.stop().await;
}

#[tokio::test]
async fn the_queue_bounds_a_request_below_the_flag() {
    use crate::server_harness::{expect_error, synthetic_frame, Options, TestServer};
    let mut opts = Options::tiny();
    opts.engine.queue_capacity = 2;
    let srv = TestServer::start(opts).await;
    let session = srv.create_session(serde_json::json!({})).await;
    let three: Vec<_> = (0..3).map(|i| synthetic_frame(&format!("f{i}"), i, 0)).collect();
    let body = expect_error(srv.post_frames_multipart(&session, &three).await, 413, "too_many_frames").await;
    assert!(body["error"].as_str().unwrap().contains("at most 2"), "{body}");
    srv.stop().await;
}
