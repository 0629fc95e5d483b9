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
    fn with_mapper<R>(&self, session: &str, f: impl FnOnce(&Mapper) -> R) -> Result<R, ViewerError> {
        if session != SESSION {
            return Err(ViewerError::SessionNotFound(session.to_string()));
        }
        Ok(f(&self.mapper.lock().unwrap()))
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

/// 30 places on an arc (neighbours within ~0.3 rad linked, so a few edges each) and one
/// object seen in every third place.
fn arc_graphs() -> Arc<FakeGraphs> {
    let mut m = Mapper::new(MapperConfig { pp_threshold: 0.95, object_threshold: 0.5 });
    for i in 0..30 {
        let t = i as f32 * 0.1;
        let objects: &[[f32; 2]] = if i % 3 == 0 { &[[1.0, 0.0]] } else { &[] };
        m.update(frame(&format!("p{i}"), [t.cos(), t.sin()], objects)).unwrap();
    }
    Arc::new(FakeGraphs { mapper: Mutex::new(m), thumbnails: HashMap::new() })
}

fn place_pairs(links: &[Value]) -> Vec<(String, String, f64)> {
    let mut pairs: Vec<(String, String, f64)> = links
        .iter()
        .filter(|l| l["type"] == "place-place")
        .map(|l| {
            (
                l["source"].as_str().unwrap().into(),
                l["target"].as_str().unwrap().into(),
                l["similarity"].as_f64().unwrap(),
            )
        })
        .collect();
    pairs.sort_by(|a, b| (&a.0, &a.1).cmp(&(&b.0, &b.1)));
    pairs
}

/// The level-of-detail route: the first page carries the same nodes and place-object links
/// as `view/graph.json`; pages of place edges, strongest first within each rank, are
/// disjoint and together are exactly the graph's place edges.
#[tokio::test]
async fn lod_pages_hold_every_place_edge_once() {
    let base = serve(arc_graphs()).await;
    let lod = |q: &str| get(format!("{base}/v1/sessions/{SESSION}/view/lod.json?{q}"));
    let full: Value = get(format!("{base}/v1/sessions/{SESSION}/view/graph.json")).await.json().await.unwrap();
    let full_links = full["links"].as_array().unwrap();
    let want = place_pairs(full_links);
    assert!(want.len() > 40, "the arc has enough edges to page: {}", want.len());

    let first: Value = lod("").await.json().await.unwrap();
    assert_eq!(first["nodes"], full["nodes"]);
    assert_eq!(
        first["lod"],
        json!({"place_edges": want.len(), "offset": 0, "returned": want.len(), "next_offset": null})
    );
    let object_links =
        |links: &Vec<Value>| links.iter().filter(|l| l["type"] == "place-object").cloned().collect::<Vec<_>>();
    assert_eq!(object_links(first["links"].as_array().unwrap()), object_links(full_links));
    assert_eq!(place_pairs(first["links"].as_array().unwrap()), want);

    let mut paged = Vec::new();
    let mut offset = 0;
    loop {
        let page: Value = lod(&format!("offset={offset}&limit=7")).await.json().await.unwrap();
        assert_eq!(page.get("nodes").is_some(), offset == 0, "nodes only on the first page");
        let links = page["links"].as_array().unwrap();
        let place: Vec<&Value> = links.iter().filter(|l| l["type"] == "place-place").collect();
        assert_eq!(page["lod"]["returned"], place.len());
        assert!(place.len() <= 7);
        paged.extend(place.into_iter().cloned());
        match page["lod"]["next_offset"].as_u64() {
            Some(next) => offset = next as usize,
            None => break,
        }
    }
    assert_eq!(place_pairs(&paged), want, "the pages are the graph's edges, each once");
    // Rank 0 (each place's strongest edge) comes first: every place is in the first 30.
    let head: std::collections::HashSet<&str> =
        paged[..30].iter().flat_map(|l| [l["source"].as_str().unwrap(), l["target"].as_str().unwrap()]).collect();
    assert_eq!(head.len(), 30, "every place has an edge among the first page's head");

    let zero: Value = lod("limit=0").await.json().await.unwrap();
    assert_eq!((zero["lod"]["returned"].clone(), zero["lod"]["next_offset"].clone()), (json!(0), json!(0)));
    assert_eq!(error_type(lod("limit=200001").await, 400).await, "invalid_request");
    assert_eq!(error_type(lod("offset=x").await, 400).await, "invalid_request");
    assert_eq!(error_type(get(format!("{base}/v1/sessions/nope/view/lod.json")).await, 404).await, "session_not_found");
}
