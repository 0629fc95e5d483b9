//! Node-link JSON (networkx `node_link_data` layout, undirected), written node by node and
//! link by link: a few hundred bytes in memory at a time, whatever the graph's size.

use std::io::{self, Write};

use serde::ser::{Serialize, Serializer};

use crate::graph::mapper::Appearance;
use crate::graph::scene_graph::snapshot::{GraphExport, PlaceCopy};
use crate::graph::scene_graph::{detection_record, UNKNOWN_LABEL};

/// `place:<index>`, serialised without building the string.
struct PlaceId(usize);

impl Serialize for PlaceId {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&format_args!("place:{}", self.0))
    }
}

/// `object:<id>`.
struct ObjectId(usize);

impl Serialize for ObjectId {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(&format_args!("object:{}", self.0))
    }
}

#[derive(serde::Serialize)]
struct PlaceNode<'a> {
    id: PlaceId,
    #[serde(rename = "type")]
    kind: &'static str,
    index: usize,
    frame_id: &'a str,
    /// The viewer's extra: original pixels, to draw boxes over a thumbnail.
    #[serde(skip_serializing_if = "Option::is_none")]
    image_size: Option<[u32; 2]>,
}

#[derive(serde::Serialize)]
struct ObjectNode<'a> {
    id: ObjectId,
    #[serde(rename = "type")]
    kind: &'static str,
    object_id: usize,
    label: i64,
    uniq: &'a str,
    appearances: Appearances<'a>,
}

struct Appearances<'a> {
    of: &'a [Appearance],
    places: &'a [PlaceCopy],
}

#[derive(serde::Serialize)]
struct AppearanceJson<'a> {
    frame_id: &'a str,
    place_index: usize,
    bbox: [i64; 4],
}

impl Serialize for Appearances<'_> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(self.of.iter().map(|a| AppearanceJson {
            frame_id: &self.places[a.place].frame_id,
            place_index: a.place,
            bbox: a.bbox,
        }))
    }
}

#[derive(serde::Serialize)]
struct PlaceLink {
    source: PlaceId,
    target: PlaceId,
    #[serde(rename = "type")]
    kind: &'static str,
    similarity: f64,
}

#[derive(serde::Serialize)]
struct ObjectLink {
    source: PlaceId,
    target: ObjectId,
    #[serde(rename = "type")]
    kind: &'static str,
    bbox: [i64; 4],
    label: i64,
    score: f64,
}

/// Writes JSON array elements with commas between them.
struct Elements {
    first: bool,
}

impl Elements {
    fn new() -> Elements {
        Elements { first: true }
    }

    fn write<W: Write, T: Serialize>(&mut self, w: &mut W, item: &T) -> io::Result<()> {
        if !std::mem::take(&mut self.first) {
            w.write_all(b",")?;
        }
        Ok(serde_json::to_writer(&mut *w, item)?)
    }
}

impl GraphExport {
    /// Node-link JSON: places, objects, then place-place and place-object links.
    /// Similarities are f32 values written as f64 (as a `serde_json::Value` holds them).
    pub fn write_node_link<W: Write>(&self, w: &mut W) -> io::Result<()> {
        self.node_link(w, false)
    }

    /// [`GraphExport::write_node_link`] with each place's original `image_size`, which the
    /// viewer needs to draw boxes (kept in original pixels) over a thumbnail.
    pub fn write_viewer_graph<W: Write>(&self, w: &mut W) -> io::Result<()> {
        self.node_link(w, true)
    }

    fn node_link<W: Write>(&self, w: &mut W, image_sizes: bool) -> io::Result<()> {
        w.write_all(br#"{"directed":false,"multigraph":false,"graph":{},"nodes":["#)?;
        let mut nodes = Elements::new();
        for (i, place) in self.places.iter().enumerate() {
            let image_size = image_sizes.then_some([place.image_size.0, place.image_size.1]);
            let node = PlaceNode { id: PlaceId(i), kind: "place", index: i, frame_id: &place.frame_id, image_size };
            nodes.write(w, &node)?;
        }
        for obj in &self.objects {
            let first = detection_record(&obj.appearances[0]);
            let node = ObjectNode {
                id: ObjectId(obj.id),
                kind: "object",
                object_id: obj.id,
                label: obj.label.unwrap_or(UNKNOWN_LABEL),
                uniq: &first.uniq,
                appearances: Appearances { of: &obj.appearances, places: &self.places },
            };
            nodes.write(w, &node)?;
        }
        w.write_all(br#"],"links":["#)?;
        let mut links = Elements::new();
        for i in 0..self.places.len() {
            for (other, similarity) in self.edges_from(i) {
                let link = PlaceLink {
                    source: PlaceId(i),
                    target: PlaceId(other),
                    kind: "place-place",
                    similarity: f64::from(similarity),
                };
                links.write(w, &link)?;
            }
        }
        for obj in &self.objects {
            for a in &obj.appearances {
                let d = detection_record(a);
                let link = ObjectLink {
                    source: PlaceId(a.place),
                    target: ObjectId(obj.id),
                    kind: "place-object",
                    bbox: d.bbox,
                    label: d.label,
                    score: d.score,
                };
                links.write(w, &link)?;
            }
        }
        w.write_all(b"]}")
    }
}
