//! Exports of a [`Mapper`] state, and the published `results.json` types.
//!
//! Every export is written incrementally into an `io::Write` from a copy of the mapper's
//! state ([`GraphExport`], [`ResultsExport`]; `snapshot`), so a server can stream it
//! without the session lock and without the document in memory:
//! - [`GraphExport::write_node_link`]: networkx-style node-link graph (places, objects,
//!   typed links); [`GraphExport::write_viewer_graph`] adds place image sizes.
//! - [`ResultsExport::write`]: the published mapper output read by the published
//!   evaluator, row by row. It is the only export with N x N matrices, because that
//!   evaluator expects them. [`results_json`] builds the same document as a value.
//! - [`GraphExport::write_graphml`]: the same graph as GraphML.
//! - [`GraphExport::write_pairs`]: hloc / COLMAP image pairs, one line per place-place edge.

#[cfg(test)]
mod equivalence;
mod graphml;
mod node_link;
mod off_heap;
mod pairs;
mod results;
mod snapshot;

pub use snapshot::{GraphExport, ResultsExport};

use std::collections::HashMap;
use std::fmt;
use std::marker::PhantomData;

use serde::de::{Deserialize, Deserializer, MapAccess, Visitor};
use serde::ser::{Serialize, SerializeMap, Serializer};

use crate::graph::mapper::{Appearance, Mapper};

/// Class vocabulary of the published ARKitScenes configuration: `label` ints index it.
pub const CLASS_NAMES: [&str; 19] = [
    "background",
    "bathtub",
    "bed",
    "cabinet",
    "chair",
    "dishwasher",
    "fireplace",
    "oven",
    "refrigerator",
    "shelf",
    "sink",
    "sofa",
    "stool",
    "stove",
    "table",
    "toilet",
    "tv_monitor",
    "washer",
    "unknown",
];
/// Label written when a detection carries none.
pub const UNKNOWN_LABEL: i64 = 18;
/// Source id the published code writes for detector (non ground-truth) boxes.
pub const DETECTOR_SOURCE_ID: i64 = 1;

pub fn class_name(label: i64) -> Option<&'static str> {
    usize::try_from(label).ok().and_then(|i| CLASS_NAMES.get(i).copied())
}

pub fn class_label(name: &str) -> Option<i64> {
    CLASS_NAMES.iter().position(|c| *c == name).map(|i| i as i64)
}

/// A JSON object that keeps its keys in document order.
///
/// The published evaluator iterates Python dicts, whose order is the file's order, and that
/// order decides Hungarian tie-breaking; serde_json's default map sorts keys, so this type
/// (de)serialises entries as a list in the order they appear.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct OrderedMap<V>(pub Vec<(String, V)>);

impl<V> OrderedMap<V> {
    pub fn new() -> Self {
        Self(Vec::new())
    }
    pub fn len(&self) -> usize {
        self.0.len()
    }
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
    pub fn iter(&self) -> impl Iterator<Item = (&str, &V)> {
        self.0.iter().map(|(k, v)| (k.as_str(), v))
    }
    pub fn keys(&self) -> impl Iterator<Item = &str> {
        self.0.iter().map(|(k, _)| k.as_str())
    }
    /// Linear lookup; build a `HashMap` for repeated queries on large maps.
    pub fn get(&self, key: &str) -> Option<&V> {
        self.0.iter().find(|(k, _)| k == key).map(|(_, v)| v)
    }
    pub fn push(&mut self, key: String, value: V) {
        self.0.push((key, value));
    }
}

impl<V: Serialize> Serialize for OrderedMap<V> {
    fn serialize<S: Serializer>(&self, serializer: S) -> Result<S::Ok, S::Error> {
        let mut map = serializer.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            map.serialize_entry(k, v)?;
        }
        map.end()
    }
}

impl<'de, V: Deserialize<'de>> Deserialize<'de> for OrderedMap<V> {
    fn deserialize<D: Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct OrderedVisitor<V>(PhantomData<V>);
        impl<'de, V: Deserialize<'de>> Visitor<'de> for OrderedVisitor<V> {
            type Value = OrderedMap<V>;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a JSON object")
            }
            fn visit_map<A: MapAccess<'de>>(self, mut access: A) -> Result<Self::Value, A::Error> {
                let mut entries = Vec::with_capacity(access.size_hint().unwrap_or(0));
                while let Some((k, v)) = access.next_entry::<String, V>()? {
                    // A repeated key overwrites in place, as a Python dict does.
                    match entries.iter_mut().find(|(key, _): &&mut (String, V)| *key == k) {
                        Some(slot) => slot.1 = v,
                        None => entries.push((k, v)),
                    }
                }
                Ok(OrderedMap(entries))
            }
        }
        deserializer.deserialize_map(OrderedVisitor(PhantomData))
    }
}

/// The published `results.json` (what its mapper writes and its evaluator reads).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ResultsJson {
    pub video_id: String,
    /// N x N 0/1 in sorted frame order; floats, as the published `tolist()` writes them.
    #[serde(rename = "p-p")]
    pub pp: Vec<Vec<f64>>,
    /// `{frame_id: {object_id: detection}}`, every frame present, object ids ascending.
    pub detections: OrderedMap<OrderedMap<ResultsDetection>>,
    /// N x N cosine similarities (f32 values widened to f64).
    #[serde(rename = "pp-sim", default, skip_serializing_if = "Option::is_none")]
    pub pp_sim: Option<Vec<Vec<f64>>>,
}

#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ResultsDetection {
    pub bbox: [i64; 4],
    /// Written as an int. Read leniently: the published run writes `14.0` for every
    /// detection of a batch that contained a frame without boxes (torch promotes the padded
    /// label tensor to float there), which is the same label.
    #[serde(deserialize_with = "integral_number")]
    pub label: i64,
    pub score: f64,
    pub uniq: String,
}

/// An integer, or a float with no fractional part.
fn integral_number<'de, D: Deserializer<'de>>(deserializer: D) -> Result<i64, D::Error> {
    let n = serde_json::Number::deserialize(deserializer)?;
    if let Some(i) = n.as_i64() {
        return Ok(i);
    }
    match n.as_f64() {
        Some(f) if f.fract() == 0.0 && f.abs() < 9.0e15 => Ok(f as i64),
        _ => Err(serde::de::Error::custom(format!("expected an integer label, got {n}"))),
    }
}

/// Places ordered by frame id as strings: the published row order.
fn sorted_places(mapper: &Mapper) -> Vec<usize> {
    let mut order: Vec<usize> = (0..mapper.places().len()).collect();
    order.sort_by(|&a, &b| mapper.places()[a].frame_id.cmp(&mapper.places()[b].frame_id));
    order
}

/// A sighting as the exports write it: the label (unknown when it had none), the box in
/// original pixels, the score (1 when it had none) and the `uniq` (a default from the label).
pub fn detection_record(app: &Appearance) -> ResultsDetection {
    let label = app.label.unwrap_or(UNKNOWN_LABEL);
    let uniq =
        app.uniq.clone().unwrap_or_else(|| format!("{}:{DETECTOR_SOURCE_ID}", class_name(label).unwrap_or("unknown")));
    ResultsDetection { bbox: app.bbox, label, score: app.score.map_or(1.0, f64::from), uniq }
}

/// Each row's detections, `{object_id: detection}`, for places in `order`.
fn detections_by_row(mapper: &Mapper, order: &[usize]) -> Vec<OrderedMap<ResultsDetection>> {
    let mut per_row: Vec<OrderedMap<ResultsDetection>> = (0..order.len()).map(|_| OrderedMap::new()).collect();
    let mut row_of = vec![0; order.len()];
    for (row, &p) in order.iter().enumerate() {
        row_of[p] = row;
    }
    // Objects in id order, so each frame's keys come out ascending like the published dict.
    for obj in mapper.objects() {
        for app in &obj.appearances {
            per_row[row_of[app.place]].push(obj.id.to_string(), detection_record(app));
        }
    }
    per_row
}

/// The published `results.json`. `with_pp_sim` adds the similarity matrix, as the
/// published inference does (`save_pp_sim=True`). O(N² · D): export only.
pub fn results_json(mapper: &Mapper, video_id: &str, with_pp_sim: bool) -> ResultsJson {
    let order = sorted_places(mapper);
    let threshold = mapper.config().pp_threshold;
    let mut pp = Vec::with_capacity(order.len());
    let mut sims = Vec::with_capacity(if with_pp_sim { order.len() } else { 0 });
    for &a in &order {
        let row: Vec<f32> = order.iter().map(|&b| mapper.place_similarity(a, b)).collect();
        pp.push(row.iter().map(|&s| if s > threshold { 1.0 } else { 0.0 }).collect());
        if with_pp_sim {
            sims.push(row.iter().map(|&s| f64::from(s)).collect());
        }
    }

    let detections = OrderedMap(
        order
            .iter()
            .zip(detections_by_row(mapper, &order))
            .map(|(&p, dets)| (mapper.places()[p].frame_id.clone(), dets))
            .collect(),
    );
    ResultsJson { video_id: video_id.to_string(), pp, detections, pp_sim: with_pp_sim.then_some(sims) }
}

/// [`GraphExport::write_pairs`] as a string, for graphs known to be small.
pub fn pairs_txt(mapper: &Mapper, image_names: &HashMap<String, String>) -> String {
    let mut out = Vec::new();
    GraphExport::of(mapper).write_pairs(image_names, &mut out).expect("writing into memory");
    String::from_utf8(out).expect("pairs are UTF-8")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::mapper::{DetectionInput, FrameInput, MapperConfig};

    fn small_graph() -> Mapper {
        let mut m = Mapper::new(MapperConfig { pp_threshold: 0.5, object_threshold: 0.5 });
        let det = |v: Vec<f32>, uniq: Option<&str>| DetectionInput {
            bbox: [10.0, 20.0, 100.0, 200.0],
            vector: v,
            label: Some(3),
            score: Some(0.5),
            uniq: uniq.map(str::to_string),
        };
        // Inserted out of order: exports must sort rows by frame id.
        for (id, place, dets) in [
            ("b<&>", vec![1.0, 0.0], vec![det(vec![1.0, 0.0], Some("cab\"inet:0"))]),
            ("a", vec![1.0, 0.1], vec![det(vec![0.0, 1.0], None), det(vec![1.0, 0.1], None)]),
            ("c", vec![0.0, 1.0], vec![]),
        ] {
            m.update(FrameInput { frame_id: id.into(), place, detections: dets, image_size: (256, 192) }).unwrap();
        }
        m
    }

    #[test]
    fn labels_read_from_integral_floats() {
        let d: ResultsDetection =
            serde_json::from_str(r#"{"bbox": [1, 2, 3, 4], "label": 14.0, "score": 1.0, "uniq": "table:15"}"#).unwrap();
        assert_eq!(d.label, 14);
        assert!(serde_json::from_str::<ResultsDetection>(
            r#"{"bbox": [1, 2, 3, 4], "label": 1.5, "score": 1.0, "uniq": "x"}"#
        )
        .is_err());
        assert_eq!(
            serde_json::to_string(&d).unwrap(),
            r#"{"bbox":[1,2,3,4],"label":14,"score":1.0,"uniq":"table:15"}"#
        );
    }

    #[test]
    fn ordered_map_keeps_document_order() {
        let m: OrderedMap<i32> = serde_json::from_str(r#"{"b": 1, "a": 2, "10": 3, "2": 4}"#).unwrap();
        assert_eq!(m.keys().collect::<Vec<_>>(), vec!["b", "a", "10", "2"]);
        assert_eq!(serde_json::to_string(&m).unwrap(), r#"{"b":1,"a":2,"10":3,"2":4}"#);
    }

    #[test]
    fn results_json_rows_sorted_by_frame_and_objects_ascending() {
        let r = results_json(&small_graph(), "vid", true);
        let frames: Vec<&str> = r.detections.keys().collect();
        assert_eq!(frames, vec!["a", "b<&>", "c"]);
        assert_eq!(r.pp, vec![vec![1.0, 1.0, 0.0], vec![1.0, 1.0, 0.0], vec![0.0, 0.0, 1.0]]);
        let a = r.detections.get("a").unwrap();
        assert_eq!(a.keys().collect::<Vec<_>>(), vec!["0", "1"]);
        assert_eq!(a.get("0").unwrap().uniq, "cabinet:1");
        assert_eq!(a.get("0").unwrap().bbox, [11, 17, 114, 171]);
        let sim = r.pp_sim.unwrap();
        assert_eq!(sim[0][1], sim[1][0]);
        let text = serde_json::to_string(&r.detections).unwrap();
        assert!(text.starts_with(r#"{"a":{"0":{"bbox":[11,17,114,171],"label":3,"score":0.5"#), "{text}");
    }

    #[test]
    fn pairs_and_graphml_and_node_link() {
        let m = small_graph();
        let names = HashMap::from([("a".to_string(), "img_a.png".to_string())]);
        assert_eq!(pairs_txt(&m, &names), "b<&> img_a.png\n");
        let export = GraphExport::of(&m);
        let mut g = Vec::new();
        export.write_graphml(&mut g).unwrap();
        let g = String::from_utf8(g).unwrap();
        assert!(g.contains("b&lt;&amp;&gt;") && g.contains("cab&quot;inet:0"));
        assert!(!g.contains("b<&>"));
        let mut nl = Vec::new();
        export.write_node_link(&mut nl).unwrap();
        let nl: serde_json::Value = serde_json::from_slice(&nl).unwrap();
        let links = nl["links"].as_array().unwrap();
        assert_eq!(links.iter().filter(|l| l["type"] == "place-place").count(), 1);
        assert_eq!(links.iter().filter(|l| l["type"] == "place-object").count(), 3);
        assert_eq!(nl["nodes"].as_array().unwrap().len(), 3 + 2);
    }
}
