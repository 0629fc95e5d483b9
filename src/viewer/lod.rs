//! Level of detail for large graphs: `GET /v1/sessions/{id}/view/lod.json` answers every
//! node and every place-object link, but the place-place edges a page at a time, in one
//! fixed order, strongest first, so the viewer can draw a bounded first picture at once
//! and add edges while it is on screen. A session with 10,000 places can have a million
//! place edges (150 MB of node-link JSON); the first page is a few MB.
//!
//! The order ([`ranked_place_edges`]): an edge's rank is its position in the similarity
//! order of whichever of its two places ranks it higher. Rank 0 is every place's strongest
//! edge, so any prefix links each place to its nearest neighbours before it adds a second
//! edge anywhere; within a rank, stronger edges come first, ties by place indices. Pages of
//! one graph state are disjoint and together hold every edge once.
//!
//! The handler (`routes::view_lod`) runs [`lod_page`] on the session's graph.

use serde::{Deserialize, Serialize};
use serde_json::{json, Value};

use crate::graph::mapper::{Mapper, PlaceEdge};
use crate::graph::scene_graph::{detection_record, UNKNOWN_LABEL};

/// Place edges in a page when the request names no `limit`.
pub const DEFAULT_LOD_EDGES: usize = 20_000;
/// The largest page; a client wanting more asks for the next one.
pub const MAX_LOD_EDGES: usize = 200_000;

#[derive(Debug, Deserialize)]
pub struct LodQuery {
    /// Place edges to skip in the ranked order; 0 (the default) also answers the nodes
    /// and the place-object links.
    pub offset: Option<usize>,
    /// Place edges to answer, at most [`MAX_LOD_EDGES`]; default [`DEFAULT_LOD_EDGES`].
    pub limit: Option<usize>,
}

impl LodQuery {
    /// `(offset, limit)` with the defaults; a message for a limit over the maximum.
    pub fn page(&self) -> Result<(usize, usize), String> {
        let limit = self.limit.unwrap_or(DEFAULT_LOD_EDGES);
        if limit > MAX_LOD_EDGES {
            return Err(format!("limit must be at most {MAX_LOD_EDGES}, got {limit}"));
        }
        Ok((self.offset.unwrap_or(0), limit))
    }
}

/// A place-place edge by place indices, `a < b`, with its rank (see the module doc).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RankedEdge {
    pub a: u32,
    pub b: u32,
    pub similarity: f32,
    pub rank: u32,
}

fn ranked_order(x: &RankedEdge, y: &RankedEdge) -> std::cmp::Ordering {
    x.rank.cmp(&y.rank).then(y.similarity.total_cmp(&x.similarity)).then(x.a.cmp(&y.a)).then(x.b.cmp(&y.b))
}

/// The first `take` place edges of `mapper` in ranked order (see the module doc), and how
/// many place edges it has in all.
///
/// Round r holds the edges whose better rank is r: each place's r-th strongest edge, less
/// those an earlier round (or the other end, in this round) already gave. So the first
/// `take` edges need only each place's strongest few neighbours: a partial selection per
/// place, O(E) for E edges, widened (x4) and redone only when those run out before `take`.
/// (At 10,000 places and a million edges, in a debug build: 0.1 s for the first 20,000
/// edges, 2 s for all of them.)
pub fn ranked_place_edges(mapper: &Mapper, take: usize) -> (usize, Vec<RankedEdge>) {
    let places = mapper.places();
    let total = place_edge_count(mapper);
    let take = take.min(total);
    let max_degree = places.iter().map(|p| p.edges.len()).max().unwrap_or(0);
    // A round adds at most one edge per place, and typically about half that: a first
    // guess at the rounds `take` needs, so the lists are rarely widened.
    let mut width = (2 * take / places.len().max(1) + 2).max(4);
    loop {
        let width_now = width.min(max_degree);
        let top: Vec<Vec<(f32, u32)>> = places.iter().map(|p| strongest(&p.edges, width_now)).collect();
        let ranked = rounds(&top, take);
        if ranked.len() >= take || width_now == max_degree {
            return (total, ranked);
        }
        width *= 4;
    }
}

/// Place-place edges of the graph, each counted once.
pub fn place_edge_count(mapper: &Mapper) -> usize {
    mapper.places().iter().enumerate().map(|(i, p)| p.edges.iter().filter(|e| e.other > i).count()).sum()
}

fn by_strength(x: &(f32, u32), y: &(f32, u32)) -> std::cmp::Ordering {
    y.0.total_cmp(&x.0).then(x.1.cmp(&y.1))
}

/// A place's `width` strongest neighbours (similarity, place), strongest first, ties by index.
fn strongest(edges: &[PlaceEdge], width: usize) -> Vec<(f32, u32)> {
    let mut all: Vec<(f32, u32)> = edges.iter().map(|e| (e.similarity, e.other as u32)).collect();
    if width == 0 {
        return Vec::new();
    }
    if all.len() > width {
        all.select_nth_unstable_by(width - 1, by_strength);
        all.truncate(width);
    }
    all.sort_unstable_by(by_strength);
    all
}

/// Rounds over the places' strongest-neighbour lists until `take` edges are found or the
/// lists run out.
fn rounds(top: &[Vec<(f32, u32)>], take: usize) -> Vec<RankedEdge> {
    let width = top.iter().map(Vec::len).max().unwrap_or(0);
    let mut out = Vec::with_capacity(take);
    let mut seen = std::collections::HashSet::with_capacity(take);
    for rank in 0..width {
        let start = out.len();
        for (i, list) in top.iter().enumerate() {
            let Some(&(similarity, j)) = list.get(rank) else { continue };
            let (a, b) = if (i as u32) < j { (i as u32, j) } else { (j, i as u32) };
            if seen.insert((a, b)) {
                out.push(RankedEdge { a, b, similarity, rank: rank as u32 });
            }
        }
        out[start..].sort_unstable_by(ranked_order);
        if out.len() >= take {
            out.truncate(take);
            break;
        }
    }
    out
}

/// Which part of the ranked order a response holds.
#[derive(Debug, Serialize)]
pub struct LodPage {
    /// Place-place edges in the graph.
    pub place_edges: usize,
    pub offset: usize,
    /// Place-place edges in this response.
    pub returned: usize,
    /// The offset of the next page; None when this page holds the last edge.
    pub next_offset: Option<usize>,
}

// Typed rather than `Value`s: a 10,000-place first page is built and written in half the
// time. Fields in the order of `node_link_json`.
#[derive(Debug, Serialize)]
#[serde(untagged)]
enum Node {
    Place(PlaceOut),
    Object(Value),
}

#[derive(Debug, Serialize)]
struct PlaceOut {
    id: String,
    #[serde(rename = "type")]
    kind: &'static str,
    index: usize,
    frame_id: String,
    image_size: [u32; 2],
}

#[derive(Debug, Serialize)]
#[serde(untagged)]
enum Link {
    Object(ObjectLink),
    Place(PlaceLink),
}

#[derive(Debug, Serialize)]
struct ObjectLink {
    source: String,
    target: String,
    #[serde(rename = "type")]
    kind: &'static str,
    bbox: [i64; 4],
    label: i64,
    score: f64,
}

#[derive(Debug, Serialize)]
struct PlaceLink {
    source: String,
    target: String,
    #[serde(rename = "type")]
    kind: &'static str,
    /// Widened as the node-link export writes it, so both routes give the same numbers.
    similarity: f64,
}

/// The answer: node-link JSON (as `view/graph.json`, with `nodes` and the place-object
/// links only on the first page) plus `lod`.
#[derive(Debug, Serialize)]
pub struct LodGraph {
    directed: bool,
    multigraph: bool,
    graph: Value,
    #[serde(skip_serializing_if = "Option::is_none")]
    nodes: Option<Vec<Node>>,
    /// Place-object links (first page only), then this page's place-place edges.
    links: Vec<Link>,
    lod: LodPage,
}

/// Nodes (places with their image sizes, objects with their appearances) and place-object
/// links, in the layout of [`crate::graph::scene_graph::node_link_json`].
fn nodes_and_object_links(mapper: &Mapper) -> (Vec<Node>, Vec<Link>) {
    let places = mapper.places();
    let mut nodes = Vec::with_capacity(places.len() + mapper.objects().len());
    let mut links = Vec::new();
    for (i, place) in places.iter().enumerate() {
        nodes.push(Node::Place(PlaceOut {
            id: format!("place:{i}"),
            kind: "place",
            index: i,
            frame_id: place.frame_id.clone(),
            image_size: [place.image_size.0, place.image_size.1],
        }));
    }
    for obj in mapper.objects() {
        let first = detection_record(&obj.appearances[0]);
        let appearances: Vec<Value> = obj
            .appearances
            .iter()
            .map(|a| json!({"frame_id": places[a.place].frame_id, "place_index": a.place, "bbox": a.bbox}))
            .collect();
        nodes.push(Node::Object(json!({
            "id": format!("object:{}", obj.id), "type": "object", "object_id": obj.id,
            "label": obj.label().unwrap_or(UNKNOWN_LABEL), "uniq": first.uniq, "appearances": appearances,
        })));
        for a in &obj.appearances {
            let d = detection_record(a);
            links.push(Link::Object(ObjectLink {
                source: format!("place:{}", a.place),
                target: format!("object:{}", obj.id),
                kind: "place-object",
                bbox: d.bbox,
                label: d.label,
                score: d.score,
            }));
        }
    }
    (nodes, links)
}

/// The answer for one page: `limit` place edges from `offset` in ranked order, with the
/// nodes and place-object links when `offset` is 0. About 0.1 s at 10,000 places and a
/// million edges (debug build), all of it reading `mapper`.
pub fn lod_page(mapper: &Mapper, offset: usize, limit: usize) -> LodGraph {
    let first_page = (offset == 0).then(|| nodes_and_object_links(mapper));
    // A page past the end costs no ranking.
    let (total, ranked) = match place_edge_count(mapper) {
        total if offset >= total => (total, Vec::new()),
        _ => ranked_place_edges(mapper, offset.saturating_add(limit)),
    };
    let page: Vec<PlaceLink> = ranked
        .get(offset..)
        .unwrap_or_default()
        .iter()
        .map(|e| PlaceLink {
            source: format!("place:{}", e.a),
            target: format!("place:{}", e.b),
            kind: "place-place",
            similarity: f64::from(e.similarity),
        })
        .collect();
    let end = offset.saturating_add(page.len());
    let lod = LodPage { place_edges: total, offset, returned: page.len(), next_offset: (end < total).then_some(end) };
    let (nodes, mut links) = match first_page {
        Some((nodes, links)) => (Some(nodes), links),
        None => (None, Vec::new()),
    };
    links.extend(page.into_iter().map(Link::Place));
    LodGraph { directed: false, multigraph: false, graph: json!({}), nodes, links, lod }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::mapper::{FrameInput, MapperConfig};
    use std::collections::HashMap;

    /// Places on an arc, `place i = [cos(i * step), sin(i * step)]`, plus `extra` places
    /// repeating earlier ones (equal similarities: ties).
    fn arc(n: usize, step: f32, extra: usize) -> Mapper {
        let mut m = Mapper::new(MapperConfig { pp_threshold: 0.5, object_threshold: 0.5 });
        for i in 0..n + extra {
            let t = (i % n) as f32 * step;
            m.update(FrameInput {
                frame_id: format!("f{i}"),
                place: vec![t.cos(), t.sin()],
                detections: vec![],
                image_size: (4, 3),
            })
            .unwrap();
        }
        m
    }

    /// The order by its definition: every edge's rank at both ends from full sorts.
    fn reference(m: &Mapper) -> Vec<RankedEdge> {
        let mut rank_at: HashMap<(u32, u32), u32> = HashMap::new();
        for (i, p) in m.places().iter().enumerate() {
            let mut order: Vec<(f32, u32)> = p.edges.iter().map(|e| (e.similarity, e.other as u32)).collect();
            order.sort_by(by_strength);
            for (r, &(_, j)) in order.iter().enumerate() {
                let key = ((i as u32).min(j), (i as u32).max(j));
                let slot = rank_at.entry(key).or_insert(u32::MAX);
                *slot = (*slot).min(r as u32);
            }
        }
        let mut all: Vec<RankedEdge> = m
            .places()
            .iter()
            .enumerate()
            .flat_map(|(i, p)| p.edges.iter().filter(move |e| e.other > i).map(move |e| (i as u32, e)))
            .map(|(a, e)| RankedEdge {
                a,
                b: e.other as u32,
                similarity: e.similarity,
                rank: rank_at[&(a, e.other as u32)],
            })
            .collect();
        all.sort_by(ranked_order);
        all
    }

    #[test]
    fn every_prefix_is_the_head_of_the_defined_order() {
        for m in [arc(40, 0.05, 0), arc(60, 0.03, 25)] {
            let want = reference(&m);
            for take in [0, 1, 7, 40, 100, want.len() - 1, want.len(), want.len() + 5] {
                let (total, head) = ranked_place_edges(&m, take);
                assert_eq!(total, want.len());
                assert_eq!(head, want[..take.min(want.len())], "take {take}");
            }
        }
    }

    #[test]
    fn the_first_round_holds_each_place_strongest_edge() {
        let m = arc(50, 0.04, 0);
        let (_, all) = ranked_place_edges(&m, usize::MAX);
        let rank0: Vec<&RankedEdge> = all.iter().take_while(|e| e.rank == 0).collect();
        assert!(rank0.len() < all.len());
        for (i, p) in m.places().iter().enumerate() {
            let best = p.edges.iter().map(|e| e.similarity).fold(f32::MIN, f32::max);
            let i = i as u32;
            assert!(
                rank0.iter().any(|e| (e.a == i || e.b == i) && e.similarity == best),
                "place {i}'s strongest edge is not in rank 0"
            );
        }
    }
}
