//! The streamed writers against the whole-document builders they replaced (kept here as
//! the reference): byte for byte the same output on random graphs with hostile ids and
//! labels, so no client can tell the exports changed.

use std::collections::HashMap;
use std::fmt::Write as _;

use serde_json::{json, Value};

use crate::graph::mapper::{DetectionInput, FrameInput, Mapper, MapperConfig};
use crate::graph::scene_graph::graphml::xml_escape;
use crate::graph::scene_graph::snapshot::{GraphExport, ResultsExport};
use crate::graph::scene_graph::{detection_record, pairs_txt, results_json, UNKNOWN_LABEL};

fn place_node_id(index: usize) -> String {
    format!("place:{index}")
}

fn object_node_id(id: usize) -> String {
    format!("object:{id}")
}

fn node_link_json(mapper: &Mapper) -> Value {
    let places = mapper.places();
    let mut nodes = Vec::new();
    let mut links = Vec::new();
    for (i, place) in places.iter().enumerate() {
        nodes.push(json!({
            "id": place_node_id(i), "type": "place", "index": i, "frame_id": place.frame_id,
        }));
        for edge in place.edges.iter().filter(|e| e.other > i) {
            links.push(json!({
                "source": place_node_id(i), "target": place_node_id(edge.other),
                "type": "place-place", "similarity": edge.similarity,
            }));
        }
    }
    for obj in mapper.objects() {
        let first = detection_record(&obj.appearances[0]);
        let appearances: Vec<Value> = obj
            .appearances
            .iter()
            .map(|a| json!({"frame_id": places[a.place].frame_id, "place_index": a.place, "bbox": a.bbox}))
            .collect();
        nodes.push(json!({
            "id": object_node_id(obj.id), "type": "object", "object_id": obj.id,
            "label": obj.label().unwrap_or(UNKNOWN_LABEL), "uniq": first.uniq, "appearances": appearances,
        }));
        for a in &obj.appearances {
            let d = detection_record(a);
            links.push(json!({
                "source": place_node_id(a.place), "target": object_node_id(obj.id),
                "type": "place-object", "bbox": d.bbox, "label": d.label, "score": d.score,
            }));
        }
    }
    json!({"directed": false, "multigraph": false, "graph": {}, "nodes": nodes, "links": links})
}

/// The viewer's data: node-link with each place's `image_size`.
fn viewer_graph_json(mapper: &Mapper) -> Value {
    let mut graph = node_link_json(mapper);
    let places = mapper.places();
    if let Some(nodes) = graph.get_mut("nodes").and_then(Value::as_array_mut) {
        for node in nodes.iter_mut().filter(|n| n["type"] == "place") {
            if let Some(place) = node["index"].as_u64().and_then(|i| places.get(i as usize)) {
                node["image_size"] = json!([place.image_size.0, place.image_size.1]);
            }
        }
    }
    graph
}

fn graphml(mapper: &Mapper) -> String {
    let mut out = String::new();
    out.push_str("<?xml version=\"1.0\" encoding=\"UTF-8\"?>\n");
    out.push_str("<graphml xmlns=\"http://graphml.graphdrawing.org/xmlns\">\n");
    for (id, domain, name, ty) in [
        ("d_type", "node", "type", "string"),
        ("d_frame", "node", "frame_id", "string"),
        ("d_label", "node", "label", "long"),
        ("d_uniq", "node", "uniq", "string"),
        ("d_etype", "edge", "type", "string"),
        ("d_sim", "edge", "similarity", "double"),
        ("d_bbox", "edge", "bbox", "string"),
        ("d_elabel", "edge", "label", "long"),
        ("d_score", "edge", "score", "double"),
    ] {
        let _ = writeln!(out, "  <key id=\"{id}\" for=\"{domain}\" attr.name=\"{name}\" attr.type=\"{ty}\"/>");
    }
    out.push_str("  <graph id=\"G\" edgedefault=\"undirected\">\n");
    let places = mapper.places();
    for (i, place) in places.iter().enumerate() {
        let _ = writeln!(
            out,
            "    <node id=\"{}\"><data key=\"d_type\">place</data><data key=\"d_frame\">{}</data></node>",
            place_node_id(i),
            xml_escape(&place.frame_id)
        );
    }
    for obj in mapper.objects() {
        let first = detection_record(&obj.appearances[0]);
        let _ = writeln!(
            out,
            "    <node id=\"{}\"><data key=\"d_type\">object</data><data key=\"d_label\">{}</data><data key=\"d_uniq\">{}</data></node>",
            object_node_id(obj.id),
            obj.label().unwrap_or(UNKNOWN_LABEL),
            xml_escape(&first.uniq)
        );
    }
    for (i, place) in places.iter().enumerate() {
        for edge in place.edges.iter().filter(|e| e.other > i) {
            let _ = writeln!(
                out,
                "    <edge source=\"{}\" target=\"{}\"><data key=\"d_etype\">place-place</data><data key=\"d_sim\">{}</data></edge>",
                place_node_id(i),
                place_node_id(edge.other),
                edge.similarity
            );
        }
    }
    for obj in mapper.objects() {
        for a in &obj.appearances {
            let d = detection_record(a);
            let b = d.bbox;
            let _ = writeln!(
                out,
                "    <edge source=\"{}\" target=\"{}\"><data key=\"d_etype\">place-object</data><data key=\"d_bbox\">{} {} {} {}</data><data key=\"d_elabel\">{}</data><data key=\"d_score\">{}</data></edge>",
                place_node_id(a.place),
                object_node_id(obj.id),
                b[0], b[1], b[2], b[3], d.label, d.score
            );
        }
    }
    out.push_str("  </graph>\n</graphml>\n");
    out
}

fn reference_pairs_txt(mapper: &Mapper, image_names: &HashMap<String, String>) -> String {
    use crate::graph::frame_id::pairs_token;
    let places = mapper.places();
    let name = |i: usize| {
        let id = &places[i].frame_id;
        pairs_token(image_names.get(id).map_or(id.as_str(), String::as_str)).into_owned()
    };
    let mut out = String::new();
    for (i, place) in places.iter().enumerate() {
        for edge in place.edges.iter().filter(|e| e.other > i) {
            let _ = writeln!(out, "{} {}", name(i), name(edge.other));
        }
    }
    out
}

/// Xorshift: reproducible without a rand dependency.
struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        self.0
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }
    /// In [-1, 1), coarse so that some vectors repeat and some similarities tie.
    fn coarse(&mut self) -> f32 {
        self.below(9) as f32 / 4.0 - 1.0
    }
    fn fine(&mut self) -> f32 {
        (self.next() >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
}

const HOSTILE: [&str; 12] = [
    "a\"b",
    "<x>&amp;'y'",
    "]]>--><!--",
    "🦀🦀",
    "50%",
    "\\u0000",
    "\u{FFFE}",
    "\u{FFFF}x",
    "a\u{1}b",
    "tab\there\nnew\rline",
    "sp ace",
    "",
];

fn random_graph(rng: &mut Rng) -> Mapper {
    let pp_threshold = [-1.0, 0.0, 0.3, 0.9][rng.below(4)];
    let mut m = Mapper::new(MapperConfig { pp_threshold, object_threshold: [0.2, 0.6][rng.below(2)] });
    let (place_dim, object_dim) = (1 + rng.below(20), 1 + rng.below(6));
    for k in 0..rng.below(30) {
        let frame_id = match rng.below(3) {
            0 => format!("{}{k}", HOSTILE[rng.below(HOSTILE.len())]),
            1 => format!("{:03}", rng.below(1000)),
            _ => format!("frame-{k}"),
        };
        let fine = rng.below(2) == 0;
        let place = (0..place_dim).map(|_| if fine { rng.fine() } else { rng.coarse() }).collect();
        let detections = (0..rng.below(4))
            .map(|_| DetectionInput {
                bbox: [rng.fine() * 100.0 + 100.0, rng.fine() * 50.0 + 50.0, 210.0, 220.0],
                vector: (0..object_dim).map(|_| rng.coarse()).collect(),
                label: [None, Some(rng.below(19) as i64), Some(99)][rng.below(3)],
                score: [None, Some(rng.fine().abs())][rng.below(2)],
                uniq: (rng.below(2) == 0).then(|| HOSTILE[rng.below(HOSTILE.len())].to_string()),
            })
            .collect();
        let image_size = (1 + rng.below(4000) as u32, 1 + rng.below(3000) as u32);
        // A repeated random id is refused: the graph simply does without that frame.
        let _ = m.update(FrameInput { frame_id, place, detections, image_size });
    }
    m
}

fn written(write: impl FnOnce(&mut Vec<u8>) -> std::io::Result<()>) -> Vec<u8> {
    let mut out = Vec::new();
    write(&mut out).expect("writing into memory");
    out
}

#[test]
fn streamed_exports_equal_the_whole_document_builders() {
    let mut rng = Rng(0x9E37_79B9_7F4A_7C15);
    let mut edges_seen = 0;
    for case in 0..300 {
        let m = random_graph(&mut rng);
        let g = GraphExport::of(&m);
        edges_seen += g.place_edges();
        let same = |what: &str, ours: Vec<u8>, reference: Vec<u8>| {
            assert!(
                ours == reference,
                "case {case}: {what} differs\nours:      {}\nreference: {}",
                String::from_utf8_lossy(&ours),
                String::from_utf8_lossy(&reference)
            );
        };
        same("node-link", written(|w| g.write_node_link(w)), serde_json::to_vec(&node_link_json(&m)).unwrap());
        same("viewer graph", written(|w| g.write_viewer_graph(w)), serde_json::to_vec(&viewer_graph_json(&m)).unwrap());
        same("graphml", written(|w| g.write_graphml(w)), graphml(&m).into_bytes());
        let mut names = HashMap::new();
        for p in m.places() {
            if rng.below(3) == 0 {
                names.insert(p.frame_id.clone(), format!("{} {}.png", HOSTILE[rng.below(HOSTILE.len())], p.frame_id));
            }
        }
        same("pairs", written(|w| g.write_pairs(&names, w)), reference_pairs_txt(&m, &names).into_bytes());
        assert_eq!(pairs_txt(&m, &names), reference_pairs_txt(&m, &names));
        for pp_sim in [false, true] {
            let video_id = HOSTILE[rng.below(HOSTILE.len())];
            same(
                "results",
                written(|w| ResultsExport::of(&m, video_id, pp_sim).write(w)),
                serde_json::to_vec(&results_json(&m, video_id, pp_sim)).unwrap(),
            );
        }
    }
    assert!(edges_seen > 10_000, "the random graphs have too few edges to test ({edges_seen})");
}
