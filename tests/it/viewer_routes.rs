//! The viewer, thumbnail, subgraph and localisation routes over a stand-in `SessionGraphs`
//! (a hand-built graph and a fixed "model"), served on 127.0.0.1 and called over HTTP.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use base64::Engine as _;
use msg_server::graph::mapper::{DetectionInput, FrameInput, Mapper, MapperConfig};
use msg_server::viewer::routes::{viewer_router, QueryImage, QueryVectors, SessionGraphs, ViewerError, APP_JS_PATH};
use serde_json::{json, Value};

const SESSION: &str = "s1";

/// One session; the "model" makes the place vector from the image bytes, one value each,
/// and gives box i the vector `[1, i]`.
struct FakeGraphs {
    mapper: Mutex<Mapper>,
    thumbnails: HashMap<String, Vec<u8>>,
}

impl SessionGraphs for FakeGraphs {
    fn with_mapper<R>(&self, session: &str, f: impl FnOnce(&Mapper) -> R) -> Option<R> {
        (session == SESSION).then(|| f(&self.mapper.lock().unwrap()))
    }

    async fn thumbnail(&self, session: &str, frame_id: &str) -> Result<Option<Vec<u8>>, ViewerError> {
        Ok((session == SESSION).then(|| self.thumbnails.get(frame_id).cloned()).flatten())
    }

    async fn embed_query(&self, _session: &str, query: QueryImage) -> Result<QueryVectors, ViewerError> {
        let place = query.image.iter().map(|&b| f32::from(b)).collect();
        let objects = (0..query.detections.len()).map(|i| vec![1.0, i as f32]).collect();
        Ok(QueryVectors { place, objects })
    }
}

fn frame(id: &str, place: [f32; 2], objects: &[[f32; 2]]) -> FrameInput {
    FrameInput {
        frame_id: id.into(),
        place: place.to_vec(),
        detections: objects
            .iter()
            .map(|v| DetectionInput {
                bbox: [0.0, 0.0, 50.0, 50.0],
                vector: v.to_vec(),
                label: Some(1),
                score: Some(0.9),
                uniq: None,
            })
            .collect(),
        image_size: (256, 192),
    }
}

/// Places a - b linked, c alone; object 0 in a and c, object 1 in b.
fn fake() -> Arc<FakeGraphs> {
    let mut m = Mapper::new(MapperConfig { pp_threshold: 0.5, object_threshold: 0.5 });
    m.update(frame("a", [1.0, 0.0], &[[1.0, 0.0]])).unwrap();
    m.update(frame("b", [1.0, 0.2], &[[0.0, 1.0]])).unwrap();
    m.update(frame("c", [-1.0, 0.0], &[[1.0, 0.1]])).unwrap();
    Arc::new(FakeGraphs {
        mapper: Mutex::new(m),
        thumbnails: HashMap::from([("a".to_string(), vec![0xff, 0xd8, 0xff])]),
    })
}

async fn serve(graphs: Arc<FakeGraphs>) -> String {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let base = format!("http://{}", listener.local_addr().unwrap());
    tokio::spawn(async move { axum::serve(listener, viewer_router::<_, ()>(graphs)).await });
    base
}

async fn get(url: String) -> reqwest::Response {
    reqwest::get(url).await.unwrap()
}

async fn error_type(r: reqwest::Response, status: u16) -> String {
    assert_eq!(r.status().as_u16(), status);
    let body: Value = r.json().await.unwrap();
    assert!(body["error"].as_str().is_some_and(|e| !e.is_empty()), "{body}");
    body["error_type"].as_str().unwrap().to_string()
}

#[tokio::test]
async fn page_script_graph_and_thumbnails() {
    let base = serve(fake()).await;
    let page = get(format!("{base}/v1/sessions/{SESSION}/view")).await;
    assert_eq!(page.status(), 200);
    assert!(page.headers()["content-type"].to_str().unwrap().starts_with("text/html"));
    let html = page.text().await.unwrap();
    assert!(html.contains(&format!("data-session=\"{SESSION}\"")) && html.contains(APP_JS_PATH));

    let js = get(format!("{base}{APP_JS_PATH}")).await;
    assert!(js.headers()["content-type"].to_str().unwrap().starts_with("text/javascript"));
    assert!(js.text().await.unwrap().contains("data-rendered-nodes"));

    let g: Value = get(format!("{base}/v1/sessions/{SESSION}/view/graph.json")).await.json().await.unwrap();
    assert_eq!(g["nodes"].as_array().unwrap().len(), 5);
    assert_eq!(g["nodes"][0]["image_size"], json!([256, 192]));

    let t = get(format!("{base}/v1/sessions/{SESSION}/frames/a/thumbnail")).await;
    assert_eq!(t.headers()["content-type"], "image/jpeg");
    assert_eq!(t.bytes().await.unwrap().as_ref(), &[0xff, 0xd8, 0xff]);
    assert_eq!(
        error_type(get(format!("{base}/v1/sessions/{SESSION}/frames/b/thumbnail")).await, 404).await,
        "thumbnail_not_found"
    );
    assert_eq!(error_type(get(format!("{base}/v1/sessions/nope/view")).await, 404).await, "session_not_found");
}

#[tokio::test]
async fn subgraph_by_frame_object_and_as_pairs() {
    let base = serve(fake()).await;
    let sub = |q: &str| get(format!("{base}/v1/sessions/{SESSION}/subgraph?{q}"));
    let s: Value = sub("node=a&hops=1").await.json().await.unwrap();
    assert_eq!(s["image_ids"], json!(["a", "b"]));
    assert_eq!(
        s["objects"].as_array().unwrap().iter().map(|o| o["object_id"].clone()).collect::<Vec<_>>(),
        vec![json!(0)]
    );
    // a -> object 0 -> c: two hops.
    let s: Value = sub("frame=a&hops=2").await.json().await.unwrap();
    assert_eq!(s["image_ids"], json!(["a", "b", "c"]));
    let s: Value = sub("object=1&hops=0").await.json().await.unwrap();
    assert_eq!((s["image_ids"].clone(), s["seed"].clone()), (json!([]), json!({"type": "object", "object_id": 1})));
    let pairs = sub("node=b&hops=3&format=pairs").await;
    assert!(pairs.headers()["content-type"].to_str().unwrap().starts_with("text/plain"));
    assert_eq!(pairs.text().await.unwrap(), "a b\n");

    assert_eq!(error_type(sub("node=zzz").await, 404).await, "node_not_found");
    assert_eq!(error_type(sub("object=9").await, 404).await, "node_not_found");
    assert_eq!(error_type(sub("frame=a&object=1").await, 400).await, "invalid_request");
    assert_eq!(error_type(sub("node=a&hops=-1").await, 400).await, "invalid_request");
}

#[tokio::test]
async fn localize_ranks_places_and_leaves_the_session_alone() {
    let graphs = fake();
    let before = graphs.mapper.lock().unwrap().clone();
    let base = serve(graphs.clone()).await;
    let http = reqwest::Client::new();
    let url = format!("{base}/v1/sessions/{SESSION}/localize");
    // Place vector [1, 0] (bytes 1, 0); two boxes -> vectors [1, 0] and [1, 1].
    let image = base64::engine::general_purpose::STANDARD.encode([1u8, 0]);
    let body = json!({"image_base64": image, "k": 2, "detections": [{"bbox": [0, 0, 5, 5]}, {"bbox": [1, 1, 6, 6]}]});
    let r = http.post(&url).json(&body).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let loc: Value = r.json().await.unwrap();
    let frames: Vec<&str> = loc["places"].as_array().unwrap().iter().map(|p| p["frame_id"].as_str().unwrap()).collect();
    assert_eq!(frames, vec!["a", "b"]);
    assert_eq!(loc["places"][0]["similarity"], json!(1.0));
    let objects: Vec<Value> = loc["objects"].as_array().unwrap().iter().map(|o| o["object_id"].clone()).collect();
    assert_eq!(objects, vec![json!(0), json!(1)]);
    assert_eq!(*graphs.mapper.lock().unwrap(), before);

    let bad = |b: Value| http.post(&url).json(&b).send();
    assert_eq!(error_type(bad(json!({"image_base64": image, "k": 0})).await.unwrap(), 400).await, "invalid_request");
    assert_eq!(error_type(bad(json!({"image_base64": "***"})).await.unwrap(), 400).await, "invalid_request");
    // Three bytes make a 3-dimensional place vector; the graph's are 2-dimensional.
    let wrong = base64::engine::general_purpose::STANDARD.encode([1u8, 2, 3]);
    assert_eq!(error_type(bad(json!({"image_base64": wrong})).await.unwrap(), 422).await, "invalid_query");
    assert_eq!(
        error_type(http.post(format!("{base}/v1/sessions/nope/localize")).json(&body).send().await.unwrap(), 404).await,
        "session_not_found"
    );
}
