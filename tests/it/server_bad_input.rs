//! Hostile and broken input: every case gets a 4xx with the `{"error", "error_type"}` body
//! and leaves the session exactly as it was (frame count and graph compared before and
//! after). Bounded proptest runs fuzz the image decoder and the request parsers.

use crate::server_harness;

use std::io::Cursor;
use std::time::{Duration, Instant};

use base64::Engine as _;
use futures_util::StreamExt;
use msg_server::model::preprocess::{decode_image, PreprocessError};
use msg_server::server::dto::FramesRequest;
use msg_server::server::frame_stream::ndjson_lines;

use proptest::prelude::*;
use serde_json::{json, Value};
use server_harness::{expect_error, png, synthetic_frame, Options, TestServer};

// --- crafted images -------------------------------------------------------------------

fn crc32(bytes: &[u8]) -> u32 {
    let mut crc = 0xFFFF_FFFFu32;
    for &b in bytes {
        crc ^= u32::from(b);
        for _ in 0..8 {
            crc = if crc & 1 == 1 { (crc >> 1) ^ 0xEDB8_8320 } else { crc >> 1 };
        }
    }
    !crc
}

fn png_chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
    let mut chunk = kind.to_vec();
    chunk.extend_from_slice(data);
    out.extend_from_slice(&(data.len() as u32).to_be_bytes());
    out.extend_from_slice(&chunk);
    out.extend_from_slice(&crc32(&chunk).to_be_bytes());
}

/// A valid IHDR claiming `width` x `height` and a few bytes of image data: a decompression
/// bomb as the decoder first sees it (the real one's data would inflate to the full size).
fn png_header(width: u32, height: u32) -> Vec<u8> {
    let mut ihdr = width.to_be_bytes().to_vec();
    ihdr.extend_from_slice(&height.to_be_bytes());
    ihdr.extend_from_slice(&[8, 2, 0, 0, 0]);
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    png_chunk(&mut out, b"IHDR", &ihdr);
    // zlib header and the start of a deflate stream.
    png_chunk(&mut out, b"IDAT", &[0x78, 0x9C, 0xED, 0xC1, 0x01, 0x0D, 0x00, 0x00]);
    png_chunk(&mut out, b"IEND", &[]);
    out
}

/// A real JPEG whose frame header is patched to claim `width` x `height`.
fn jpeg_header(width: u16, height: u16) -> Vec<u8> {
    let mut out = jpeg(16, 16);
    let sof = out.windows(2).position(|w| w == [0xFF, 0xC0]).expect("baseline JPEG");
    out[sof + 5..sof + 7].copy_from_slice(&height.to_be_bytes());
    out[sof + 7..sof + 9].copy_from_slice(&width.to_be_bytes());
    out
}

fn jpeg(width: u32, height: u32) -> Vec<u8> {
    let img =
        image::RgbImage::from_fn(width, height, |x, y| image::Rgb([(x * 7) as u8, (y * 5) as u8, ((x + y) * 3) as u8]));
    let mut out = Vec::new();
    img.write_to(&mut Cursor::new(&mut out), image::ImageFormat::Jpeg).unwrap();
    out
}

const LIMIT: u64 = 4096 * 4096;

fn block_on<F: std::future::Future>(f: F) -> F::Output {
    tokio::runtime::Builder::new_current_thread().build().unwrap().block_on(f)
}

#[test]
fn decompression_bombs_are_refused_from_the_header() {
    for bomb in [png_header(100_000, 100_000), jpeg_header(65_000, 65_000)] {
        let started = Instant::now();
        let err = decode_image(&bomb, LIMIT).unwrap_err();
        assert!(matches!(err, PreprocessError::TooManyPixels { .. }), "{err}");
        // Allocating 30 GB of pixels (or even touching 1 GB) would take far longer.
        assert!(started.elapsed() < Duration::from_millis(200), "{:?}", started.elapsed());
    }
    assert!(matches!(
        decode_image(&png_header(0, 10), LIMIT),
        Err(PreprocessError::Decode(_) | PreprocessError::ZeroSize { .. })
    ));
}

#[test]
fn truncated_and_corrupt_images_are_decode_errors() {
    let good_png = png(32, 24, 3);
    let good_jpeg = jpeg(32, 24);
    assert!(decode_image(&good_png, LIMIT).is_ok() && decode_image(&good_jpeg, LIMIT).is_ok());
    // Cuts into the pixel data. (A JPEG cut near its end decodes, grey-filled: the server
    // refuses those by their missing end marker; see the server cases below.)
    for img in [&good_png, &good_jpeg] {
        for cut in [8, img.len() / 3] {
            assert!(decode_image(&img[..cut], LIMIT).is_err(), "cut at {cut} of {}", img.len());
        }
    }
    assert!(decode_image(&good_png[..good_png.len() - 20], LIMIT).is_err());
    let mut corrupt = good_jpeg.clone();
    for b in corrupt.iter_mut().skip(200).take(64) {
        *b = 0xFF;
    }
    // Either refused or decoded to the stated size; never a panic or a wrong-sized frame.
    if let Ok(frame) = decode_image(&corrupt, LIMIT) {
        assert_eq!((frame.width, frame.height), (32, 24));
    }
    assert!(matches!(decode_image(&[], LIMIT), Err(PreprocessError::Empty)));
    assert!(matches!(decode_image(b"\x00\x01not an image", LIMIT), Err(PreprocessError::UnknownFormat)));
    assert!(decode_image(b"GIF89a....", LIMIT).is_err(), "only PNG and JPEG are decoded");
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 256, failure_persistence: None, ..ProptestConfig::default() })]

    /// Arbitrary bytes, and valid images with bytes flipped or cut: the decoder returns a
    /// typed error or a frame within the limit whose buffer matches its size.
    #[test]
    fn decoder_never_panics_or_exceeds_the_limit(
        noise in proptest::collection::vec(any::<u8>(), 0..512),
        flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..8),
        cut in any::<prop::sample::Index>(),
        use_jpeg in any::<bool>(),
    ) {
        let limit = 64 * 64;
        let _ = decode_image(&noise, limit);
        let mut img = if use_jpeg { jpeg(24, 16) } else { png(24, 16, 1) };
        for (at, byte) in flips {
            let i = at.index(img.len());
            img[i] = byte;
        }
        let n = cut.index(img.len() + 1);
        if let Ok(frame) = decode_image(&img[..n], limit) {
            prop_assert!((frame.width * frame.height) as u64 <= limit);
            prop_assert_eq!(frame.data.len(), frame.width * frame.height * 3);
        }
    }

    /// A JSON frames body, mangled: parsing and base64 decoding fail with a value, never a panic.
    #[test]
    fn frame_json_parsing_never_panics(cut in any::<prop::sample::Index>(), flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 0..6)) {
        let body = json!({"frames": [synthetic_frame("a", 1, 2).to_json()]}).to_string().into_bytes();
        let mut bytes = body[..cut.index(body.len() + 1)].to_vec();
        for (at, byte) in flips {
            if !bytes.is_empty() {
                let i = at.index(bytes.len());
                bytes[i] = byte;
            }
        }
        if let Ok(req) = serde_json::from_slice::<FramesRequest>(&bytes) {
            for f in req.frames {
                let _ = f.into_raw();
            }
        }
    }

    /// However the body is chunked, NDJSON lines come out as a plain split would give them;
    /// a line over the limit ends the stream with one error.
    #[test]
    fn ndjson_lines_are_independent_of_chunking(
        lines in proptest::collection::vec("[a-z{}\":, ]{0,40}", 0..12),
        cuts in proptest::collection::vec(any::<prop::sample::Index>(), 0..10),
        crlf in any::<bool>(),
    ) {
        let sep = if crlf { "\r\n" } else { "\n" };
        let text: String = lines.iter().map(|l| format!("{l}{sep}")).collect();
        let bytes = text.as_bytes();
        let mut points: Vec<usize> = cuts.iter().map(|c| c.index(bytes.len() + 1)).collect();
        points.extend([0, bytes.len()]);
        points.sort_unstable();
        points.dedup();
        let chunks: Vec<Result<axum::body::Bytes, std::io::Error>> = points.windows(2).map(|w| Ok(axum::body::Bytes::copy_from_slice(&bytes[w[0]..w[1]]))).collect();
        let got: Vec<String> = block_on(ndjson_lines(futures_util::stream::iter(chunks), 1 << 20).map(|l| l.expect("line")).collect());
        prop_assert_eq!(got, lines);
    }
}

#[test]
fn ndjson_refuses_non_utf8_and_overlong_lines() {
    let run = |body: &'static [u8], max| {
        let chunks = futures_util::stream::iter(vec![Ok::<_, std::io::Error>(axum::body::Bytes::from_static(body))]);
        block_on(ndjson_lines(chunks, max).collect::<Vec<_>>())
    };
    let out = run(b"{}\n\xff\xfe\n{}\n", 100);
    assert!(out[0].is_ok() && out[2].is_ok());
    assert_eq!(out[1].as_ref().unwrap_err().error_type(), "invalid_request");
    let out = run(b"0123456789abcdef0123456789", 8);
    assert_eq!(out.last().unwrap().as_ref().unwrap_err().error_type(), "payload_too_large");
}

/// The splitter is linear in the bytes received: one 64 MB line in 16 kB pieces (4,096
/// chunks) scanned from the start at every chunk would touch ~137 GB (a minute even in
/// release); scanned once it is milliseconds (printed). The bound is loose on purpose: it separates the
/// two growth rates, not two machines.
#[test]
fn ndjson_splitting_is_linear_in_the_bytes() {
    let piece = axum::body::Bytes::from(vec![b'a'; 16 * 1024]);
    let pieces = 64 * 64;
    let chunks = (0..pieces)
        .map(|_| Ok::<_, std::io::Error>(piece.clone()))
        .chain([Ok(axum::body::Bytes::from_static(b"\n{}\n"))]);
    let started = std::time::Instant::now();
    let out = block_on(ndjson_lines(futures_util::stream::iter(chunks), 80 << 20).collect::<Vec<_>>());
    let elapsed = started.elapsed();
    assert_eq!(out.len(), 2);
    assert_eq!(out[0].as_ref().unwrap().len(), pieces * piece.len());
    assert_eq!(out[1].as_ref().unwrap(), "{}");
    eprintln!("one 64 MB NDJSON line in 16 kB pieces split in {:.1} ms", elapsed.as_secs_f64() * 1e3);
    assert!(elapsed < std::time::Duration::from_secs(4), "64 MB line took {elapsed:?}");
    // A line over the limit is refused once the limit is passed, before the line ends.
    let endless = (0..pieces).map(|_| Ok::<_, std::io::Error>(piece.clone()));
    let out = block_on(ndjson_lines(futures_util::stream::iter(endless), 1 << 20).collect::<Vec<_>>());
    assert_eq!(out.len(), 1);
    assert_eq!(out[0].as_ref().unwrap_err().error_type(), "payload_too_large");
    // Many short lines in one chunk come out whole.
    let many: String = (0..20_000).map(|i| format!("{{\"i\":{i}}}\n")).collect();
    let one = futures_util::stream::iter([Ok::<_, std::io::Error>(axum::body::Bytes::from(many))]);
    let out = block_on(ndjson_lines(one, 1 << 20).map(|l| l.unwrap()).collect::<Vec<_>>());
    assert_eq!(out.len(), 20_000);
    assert_eq!(out[19_999], "{\"i\":19999}");
}

// --- through the server ----------------------------------------------------------------

/// What must not change: the frame count and the whole graph.
async fn snapshot(srv: &TestServer, id: &str) -> (Value, Value) {
    let info: Value = srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
    (info["counts"].clone(), srv.results_json(id).await)
}

fn frame_body(frame_id: &str, image: &[u8], detections: Value) -> Value {
    json!({"frames": [{"frame_id": frame_id, "image_base64": base64::engine::general_purpose::STANDARD.encode(image), "detections": detections}]})
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn bad_frames_get_a_json_4xx_and_change_nothing() {
    let mut opts = Options::tiny();
    opts.server.http.max_body_bytes = 256 * 1024;
    let srv = TestServer::start(opts).await;
    let id = srv.create_session(json!({})).await;
    assert_eq!(srv.post_frames_json(&id, &[synthetic_frame("ok", 1, 2)]).await.status(), 200);
    let before = snapshot(&srv, &id).await;
    let url = srv.url(&format!("/v1/sessions/{id}/frames"));
    let good = png(64, 48, 5);
    let good_jpeg = jpeg(64, 48);

    let json_cases: Vec<(&str, Value, u16, &str)> = vec![
        ("truncated PNG", frame_body("t1", &good[..good.len() / 2], json!([])), 400, "invalid_image"),
        ("truncated JPEG", frame_body("t2", &good_jpeg[..good_jpeg.len() / 2], json!([])), 400, "invalid_image"),
        (
            "JPEG without its last bytes",
            frame_body("t2b", &good_jpeg[..good_jpeg.len() - 2], json!([])),
            400,
            "invalid_image",
        ),
        ("header-only JPEG", frame_body("t3", &jpeg(64, 48)[..200], json!([])), 400, "invalid_image"),
        ("empty image", frame_body("t4", b"", json!([])), 400, "invalid_image"),
        ("zero-size PNG", frame_body("t5", &png_header(0, 0), json!([])), 400, "invalid_image"),
        ("PNG bomb header", frame_body("t6", &png_header(100_000, 100_000), json!([])), 413, "image_too_large"),
        ("JPEG bomb header", frame_body("t7", &jpeg_header(65_000, 65_000), json!([])), 413, "image_too_large"),
        ("infinite box", frame_body("b1", &good, json!([{"bbox": [0, 0, 1e39, 10]}])), 422, "invalid_detections"),
        ("negative box", frame_body("b2", &good, json!([{"bbox": [-5, 0, 10, 10]}])), 422, "invalid_detections"),
        ("inverted box", frame_body("b3", &good, json!([{"bbox": [20, 20, 10, 10]}])), 422, "invalid_detections"),
        (
            "infinite score",
            frame_body("b4", &good, json!([{"bbox": [0, 0, 10, 10], "score": -1e39}])),
            422,
            "invalid_detections",
        ),
        ("box with 3 numbers", frame_body("b5", &good, json!([{"bbox": [0, 0, 10]}])), 400, "invalid_request"),
        ("box as strings", frame_body("b6", &good, json!([{"bbox": ["0", "0", "1", "1"]}])), 400, "invalid_request"),
        ("existing frame id", frame_body("ok", &good, json!([])), 409, "duplicate_frame"),
        ("empty frame id", frame_body("", &good, json!([])), 400, "invalid_request"),
        ("bad base64", json!({"frames": [{"frame_id": "x", "image_base64": "not base64!!"}]}), 400, "invalid_request"),
        ("unknown field", json!({"frames": [], "extra": 1}), 400, "invalid_request"),
    ];
    for (what, body, status, kind) in json_cases {
        let r = srv.http.post(&url).json(&body).send().await.unwrap();
        assert_eq!(r.status().as_u16(), status, "{what}");
        expect_error(r, status, kind).await;
    }
    let two = json!({"frames": [frame_body("d", &good, json!([]))["frames"][0], frame_body("d", &good, json!([]))["frames"][0]]});
    expect_error(srv.http.post(&url).json(&two).send().await.unwrap(), 409, "duplicate_frame").await;

    let raw_cases: Vec<(&str, &str, Vec<u8>, u16, &str)> = vec![
        (
            "NaN literal",
            "application/json",
            br#"{"frames": [{"frame_id": "n", "image_base64": "", "detections": [{"bbox": [NaN, 0, 1, 1]}]}]}"#
                .to_vec(),
            400,
            "malformed_json",
        ),
        (
            "non-UTF-8 JSON",
            "application/json",
            b"{\"frames\": [{\"frame_id\": \"\xff\xfe\"}]}".to_vec(),
            400,
            "malformed_json",
        ),
        ("truncated JSON", "application/json", b"{\"frames\": [{\"frame_id\": ".to_vec(), 400, "malformed_json"),
        ("plain text", "text/plain", b"hello".to_vec(), 415, "unsupported_media_type"),
        ("XML", "application/xml", b"<frames/>".to_vec(), 415, "unsupported_media_type"),
        ("a bare PNG", "image/png", good.clone(), 415, "unsupported_media_type"),
        ("multipart without boundary", "multipart/form-data", b"--x\r\n\r\n".to_vec(), 400, "malformed_multipart"),
        (
            "multipart cut short",
            "multipart/form-data; boundary=B",
            b"--B\r\nContent-Disposition: form-data; name=\"f\"\r\n\r\n\x89PNG".to_vec(),
            400,
            "malformed_multipart",
        ),
        (
            "multipart, bad detections part",
            "multipart/form-data; boundary=B",
            b"--B\r\nContent-Disposition: form-data; name=\"detections\"\r\n\r\n{not json\r\n--B--\r\n".to_vec(),
            400,
            "malformed_json",
        ),
        (
            "multipart, nameless part",
            "multipart/form-data; boundary=B",
            b"--B\r\nContent-Disposition: form-data\r\n\r\nxyz\r\n--B--\r\n".to_vec(),
            400,
            "malformed_multipart",
        ),
        ("oversized body", "application/json", vec![b' '; 300 * 1024], 413, "payload_too_large"),
    ];
    for (what, content_type, body, status, kind) in raw_cases {
        let r = srv.http.post(&url).header("content-type", content_type).body(body).send().await.unwrap();
        assert_eq!(r.status().as_u16(), status, "{what}");
        expect_error(r, status, kind).await;
    }

    // NDJSON: each bad line is answered with an error line of its own; none is applied.
    // A line that is not UTF-8 ends the stream (the byte stream itself is broken).
    let stream_url = srv.url(&format!("/v1/sessions/{id}/stream"));
    let mut ndjson = b"not json\n{\"frame_id\": \"s1\"}\n".to_vec();
    ndjson.extend_from_slice(format!("{}\n", frame_body("ok", &good, json!([]))["frames"][0]).as_bytes());
    ndjson.extend_from_slice(
        format!("{}\n", frame_body("s2", &png_header(100_000, 100_000), json!([]))["frames"][0]).as_bytes(),
    );
    ndjson.extend_from_slice(b"\xff\xfe\n");
    ndjson.extend_from_slice(format!("{}\n", frame_body("after", &good, json!([]))["frames"][0]).as_bytes());
    let r =
        srv.http.post(&stream_url).header("content-type", "application/x-ndjson").body(ndjson).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let answers: Vec<Value> = r.text().await.unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect();
    let kinds: Vec<&str> = answers.iter().map(|a| a["error_type"].as_str().unwrap_or("applied")).collect();
    assert_eq!(kinds, ["malformed_json", "invalid_request", "duplicate_frame", "image_too_large", "invalid_request"]);
    assert!(answers.iter().all(|a| a["error"].as_str().is_some_and(|m| !m.is_empty())));
    let r = srv.http.post(&stream_url).header("content-type", "application/xml").body("<x/>").send().await.unwrap();
    expect_error(r, 415, "unsupported_media_type").await;

    assert_eq!(snapshot(&srv, &id).await, before, "a refused request changed the session");
    srv.stop().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn unknown_sessions_are_404_on_every_route() {
    let srv = TestServer::start(Options::tiny()).await;
    let frame = frame_body("a", &png(16, 16, 1), json!([]));
    let cases = [
        srv.http.post(srv.url("/v1/sessions/nope/frames")).json(&frame),
        srv.http.post(srv.url("/v1/sessions/nope/stream")).body("{}\n"),
        srv.http.get(srv.url("/v1/sessions/nope/graph?format=results")),
        srv.http.get(srv.url("/v1/sessions/nope/ws")),
        srv.http.delete(srv.url("/v1/sessions/nope")),
    ];
    for req in cases {
        expect_error(req.send().await.unwrap(), 404, "session_not_found").await;
    }
    srv.stop().await;
}

/// Random multipart bodies through the real server (one server, 32 bounded cases): always
/// a 4xx JSON error, never a 5xx or a hang, and the session never changes.
#[test]
fn random_multipart_bodies_are_refused_cleanly() {
    use proptest::test_runner::{Config, TestRunner};
    let rt = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().unwrap();
    let srv = rt.block_on(TestServer::start(Options::tiny()));
    let id = rt.block_on(srv.create_session(json!({})));
    let parts = proptest::collection::vec(("[a-z]{0,6}", proptest::collection::vec(any::<u8>(), 0..64)), 0..4);
    let mut runner = TestRunner::new(Config { cases: 32, failure_persistence: None, ..Config::default() });
    runner
        .run(&(parts, any::<bool>()), |(parts, close)| {
            let mut body = Vec::new();
            for (name, data) in &parts {
                body.extend_from_slice(
                    format!("--B\r\nContent-Disposition: form-data; name=\"{name}\"\r\n\r\n").as_bytes(),
                );
                body.extend_from_slice(data);
                body.extend_from_slice(b"\r\n");
            }
            if close {
                body.extend_from_slice(b"--B--\r\n");
            }
            let (status, err, places) = rt.block_on(async {
                let r = srv
                    .http
                    .post(srv.url(&format!("/v1/sessions/{id}/frames")))
                    .header("content-type", "multipart/form-data; boundary=B")
                    .body(body)
                    .timeout(Duration::from_secs(20))
                    .send()
                    .await
                    .unwrap();
                let status = r.status().as_u16();
                let err: Value = r.json().await.unwrap();
                let info: Value =
                    srv.http.get(srv.url(&format!("/v1/sessions/{id}"))).send().await.unwrap().json().await.unwrap();
                (status, err, info["counts"]["places"].clone())
            });
            prop_assert!((400..500).contains(&status), "status {}: {}", status, err);
            prop_assert!(err["error_type"].is_string() && err["error"].is_string(), "{}", err);
            prop_assert_eq!(places, json!(0));
            Ok(())
        })
        .unwrap();
    rt.block_on(srv.stop());
}
