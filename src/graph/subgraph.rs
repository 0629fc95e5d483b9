//! The neighbourhood of one node: every place and object within `hops` edges of it, over
//! place-place and place-object edges. Meant for handing a local part of the scene to a
//! reconstruction tool (image ids, and `pairs.txt` like [`crate::graph::scene_graph::pairs_txt`]).

use std::collections::{HashMap, VecDeque};
use std::fmt::Write as _;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::graph::frame_id::pairs_token;
use crate::graph::mapper::Mapper;

/// Where the neighbourhood starts.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "lowercase")]
pub enum SubgraphSeed {
    /// A place, by its frame id.
    Place {
        frame_id: String,
    },
    Object {
        object_id: usize,
    },
}

impl SubgraphSeed {
    /// Reads `object:<id>`, `frame:<frame id>`, or a bare frame id; a bare number that is
    /// no frame id but an object id means the object. The prefixes settle the one
    /// ambiguous case (a frame id that is also an object number).
    pub fn parse(node: &str, mapper: &Mapper) -> Result<SubgraphSeed, SubgraphError> {
        if let Some(id) = node.strip_prefix("object:") {
            let object_id = id.parse().map_err(|_| SubgraphError::UnknownNode(node.to_string()))?;
            return Ok(SubgraphSeed::Object { object_id });
        }
        if let Some(frame_id) = node.strip_prefix("frame:") {
            return Ok(SubgraphSeed::Place { frame_id: frame_id.to_string() });
        }
        if mapper.place_index(node).is_none() {
            if let Ok(object_id) = node.parse::<usize>() {
                if object_id < mapper.objects().len() {
                    return Ok(SubgraphSeed::Object { object_id });
                }
            }
        }
        Ok(SubgraphSeed::Place { frame_id: node.to_string() })
    }
}

#[derive(Debug, Clone, PartialEq, Eq, Error)]
pub enum SubgraphError {
    #[error("no node {0:?} in this graph (use a frame id, frame:<id> or object:<id>)")]
    UnknownNode(String),
    #[error("no frame {0:?} in this graph")]
    UnknownFrame(String),
    #[error("no object {0} in this graph ({1} objects)")]
    UnknownObject(usize, usize),
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SubgraphPlace {
    pub place_index: usize,
    pub frame_id: String,
    /// Edges from the seed.
    pub hops: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SubgraphObject {
    pub object_id: usize,
    pub hops: usize,
    /// Frames of the subgraph the object appears in, in place order.
    pub frame_ids: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct SubgraphPlaceEdge {
    pub source: String,
    pub target: String,
    pub similarity: f32,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Subgraph {
    pub seed: SubgraphSeed,
    pub hops: usize,
    /// In place (insertion) order.
    pub places: Vec<SubgraphPlace>,
    /// By object id.
    pub objects: Vec<SubgraphObject>,
    /// Place-place edges with both ends in the subgraph, earlier place as `source`.
    pub place_edges: Vec<SubgraphPlaceEdge>,
    /// The frame ids of `places`: the image list for a reconstruction tool.
    pub image_ids: Vec<String>,
}

impl Subgraph {
    /// hloc / COLMAP image pairs of the subgraph's place-place edges, one `a b` line each,
    /// names from `image_names` (frame id -> file name) falling back to the frame id.
    pub fn pairs_txt(&self, image_names: &HashMap<String, String>) -> String {
        // One token per name, so one edge is one `a b` line whatever was stored.
        let name = |id: &str| pairs_token(image_names.get(id).map_or(id, String::as_str)).into_owned();
        let mut out = String::new();
        for e in &self.place_edges {
            let _ = writeln!(out, "{} {}", name(&e.source), name(&e.target));
        }
        out
    }
}

#[derive(Clone, Copy, PartialEq, Eq, Hash)]
enum Node {
    Place(usize),
    Object(usize),
}

/// Places and objects within `hops` edges of `seed`, by breadth-first search.
pub fn subgraph(mapper: &Mapper, seed: &SubgraphSeed, hops: usize) -> Result<Subgraph, SubgraphError> {
    let places = mapper.places();
    let objects = mapper.objects();
    let start = match seed {
        SubgraphSeed::Place { frame_id } => {
            Node::Place(mapper.place_index(frame_id).ok_or_else(|| SubgraphError::UnknownFrame(frame_id.clone()))?)
        }
        SubgraphSeed::Object { object_id } if *object_id < objects.len() => Node::Object(*object_id),
        SubgraphSeed::Object { object_id } => return Err(SubgraphError::UnknownObject(*object_id, objects.len())),
    };

    // Objects seen at each place: the reverse of the appearance lists, built once.
    let mut objects_at: Vec<Vec<usize>> = vec![Vec::new(); places.len()];
    for o in objects {
        for a in &o.appearances {
            if objects_at[a.place].last() != Some(&o.id) {
                objects_at[a.place].push(o.id);
            }
        }
    }

    let mut place_hops: Vec<Option<usize>> = vec![None; places.len()];
    let mut object_hops: Vec<Option<usize>> = vec![None; objects.len()];
    let mut queue = VecDeque::from([(start, 0usize)]);
    match start {
        Node::Place(i) => place_hops[i] = Some(0),
        Node::Object(o) => object_hops[o] = Some(0),
    }
    while let Some((node, d)) = queue.pop_front() {
        if d == hops {
            continue;
        }
        let mut visit = |n: Node| {
            let slot = match n {
                Node::Place(i) => &mut place_hops[i],
                Node::Object(o) => &mut object_hops[o],
            };
            if slot.is_none() {
                *slot = Some(d + 1);
                queue.push_back((n, d + 1));
            }
        };
        match node {
            Node::Place(i) => {
                places[i].edges.iter().for_each(|e| visit(Node::Place(e.other)));
                objects_at[i].iter().for_each(|&o| visit(Node::Object(o)));
            }
            Node::Object(o) => objects[o].appearances.iter().for_each(|a| visit(Node::Place(a.place))),
        }
    }

    let in_places: Vec<SubgraphPlace> = place_hops
        .iter()
        .enumerate()
        .filter_map(|(i, h)| h.map(|hops| SubgraphPlace { place_index: i, frame_id: places[i].frame_id.clone(), hops }))
        .collect();
    let in_objects = object_hops
        .iter()
        .enumerate()
        .filter_map(|(o, h)| {
            let mut frame_ids: Vec<String> = Vec::new();
            for a in &objects[o].appearances {
                let id = &places[a.place].frame_id;
                if place_hops[a.place].is_some() && frame_ids.last() != Some(id) {
                    frame_ids.push(id.clone());
                }
            }
            h.map(|hops| SubgraphObject { object_id: o, hops, frame_ids })
        })
        .collect();
    let place_edges = in_places
        .iter()
        .flat_map(|p| {
            places[p.place_index].edges.iter().filter(|e| e.other > p.place_index && place_hops[e.other].is_some()).map(
                |e| SubgraphPlaceEdge {
                    source: p.frame_id.clone(),
                    target: places[e.other].frame_id.clone(),
                    similarity: e.similarity,
                },
            )
        })
        .collect();
    Ok(Subgraph {
        seed: seed.clone(),
        hops,
        image_ids: in_places.iter().map(|p| p.frame_id.clone()).collect(),
        places: in_places,
        objects: in_objects,
        place_edges,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::mapper::{DetectionInput, FrameInput, MapperConfig};

    fn det(vector: Vec<f32>) -> DetectionInput {
        DetectionInput { bbox: [0.0, 0.0, 10.0, 10.0], vector, label: None, score: None, uniq: None }
    }

    /// A hand-built graph. Places (unit vectors at the given angles, pp threshold cos 50°):
    /// p0 (0°) - p1 (40°) - p2 (80°) form a chain; p3 (180°) is apart from them.
    /// Objects (orthogonal vectors, so never merged across frames unless equal):
    /// o0 in p0 and p1 ("x"), o1 in p2 ("y"), o2 in p2 and p3 ("z").
    fn graph() -> Mapper {
        let mut m = Mapper::new(MapperConfig { pp_threshold: 50f32.to_radians().cos(), object_threshold: 0.9 });
        let x = vec![1.0, 0.0, 0.0];
        let y = vec![0.0, 1.0, 0.0];
        let z = vec![0.0, 0.0, 1.0];
        let place = |deg: f32| vec![deg.to_radians().cos(), deg.to_radians().sin()];
        let frames = [
            ("p0", place(0.0), vec![x.clone()]),
            ("p1", place(40.0), vec![x]),
            ("p2", place(80.0), vec![y, z.clone()]),
            ("p3", place(180.0), vec![z]),
        ];
        for (id, p, dets) in frames {
            m.update(FrameInput {
                frame_id: id.into(),
                place: p,
                detections: dets.into_iter().map(det).collect(),
                image_size: (256, 192),
            })
            .unwrap();
        }
        m
    }

    /// `(frame id, hops)` of the places and `(object id, hops)` of the objects.
    type Reached<'a> = (Vec<(&'a str, usize)>, Vec<(usize, usize)>);

    fn ids(s: &Subgraph) -> Reached<'_> {
        (
            s.places.iter().map(|p| (p.frame_id.as_str(), p.hops)).collect(),
            s.objects.iter().map(|o| (o.object_id, o.hops)).collect(),
        )
    }

    #[test]
    fn the_hand_built_graph_has_the_intended_edges() {
        let m = graph();
        let edges: Vec<Vec<usize>> = m.places().iter().map(|p| p.edges.iter().map(|e| e.other).collect()).collect();
        assert_eq!(edges, vec![vec![1], vec![0, 2], vec![1], vec![]]);
        let apps: Vec<Vec<usize>> =
            m.objects().iter().map(|o| o.appearances.iter().map(|a| a.place).collect()).collect();
        assert_eq!(apps, vec![vec![0, 1], vec![2], vec![2, 3]]);
    }

    #[test]
    fn bfs_counts_hops_over_both_edge_kinds() {
        let m = graph();
        let seed = SubgraphSeed::Place { frame_id: "p0".into() };
        let s1 = subgraph(&m, &seed, 1).unwrap();
        assert_eq!(ids(&s1), (vec![("p0", 0), ("p1", 1)], vec![(0, 1)]));
        let s2 = subgraph(&m, &seed, 2).unwrap();
        assert_eq!(ids(&s2), (vec![("p0", 0), ("p1", 1), ("p2", 2)], vec![(0, 1)]));
        // p3 is reached only through object 2 (p2 -> o2 -> p3).
        let s4 = subgraph(&m, &seed, 4).unwrap();
        assert_eq!(ids(&s4), (vec![("p0", 0), ("p1", 1), ("p2", 2), ("p3", 4)], vec![(0, 1), (1, 3), (2, 3)]));
        assert_eq!(s4.image_ids, vec!["p0", "p1", "p2", "p3"]);
        assert_eq!(s4.objects[2].frame_ids, vec!["p2", "p3"]);
        let pairs: Vec<(&str, &str)> = s4.place_edges.iter().map(|e| (e.source.as_str(), e.target.as_str())).collect();
        assert_eq!(pairs, vec![("p0", "p1"), ("p1", "p2")]);
        assert_eq!(s4.pairs_txt(&HashMap::from([("p1".to_string(), "b.png".to_string())])), "p0 b.png\nb.png p2\n");
    }

    #[test]
    fn objects_seed_and_object_frames_are_limited_to_the_subgraph() {
        let m = graph();
        let s = subgraph(&m, &SubgraphSeed::Object { object_id: 2 }, 1).unwrap();
        assert_eq!(ids(&s), (vec![("p2", 1), ("p3", 1)], vec![(2, 0)]));
        assert!(s.place_edges.is_empty());
        let s = subgraph(&m, &SubgraphSeed::Place { frame_id: "p3".into() }, 1).unwrap();
        assert_eq!(s.objects[0].frame_ids, vec!["p3"]);
    }

    #[test]
    fn zero_hops_is_the_seed_alone() {
        let m = graph();
        let s = subgraph(&m, &SubgraphSeed::Place { frame_id: "p1".into() }, 0).unwrap();
        assert_eq!(ids(&s), (vec![("p1", 0)], vec![]));
        assert!(s.pairs_txt(&HashMap::new()).is_empty());
    }

    #[test]
    fn unknown_nodes_are_errors() {
        let m = graph();
        assert_eq!(
            subgraph(&m, &SubgraphSeed::Place { frame_id: "nope".into() }, 1).unwrap_err(),
            SubgraphError::UnknownFrame("nope".into())
        );
        assert_eq!(
            subgraph(&m, &SubgraphSeed::Object { object_id: 3 }, 1).unwrap_err(),
            SubgraphError::UnknownObject(3, 3)
        );
        assert!(matches!(SubgraphSeed::parse("object:x", &m), Err(SubgraphError::UnknownNode(_))));
    }

    #[test]
    fn node_names_resolve_frames_first() {
        let m = graph();
        assert_eq!(SubgraphSeed::parse("p2", &m).unwrap(), SubgraphSeed::Place { frame_id: "p2".into() });
        assert_eq!(SubgraphSeed::parse("1", &m).unwrap(), SubgraphSeed::Object { object_id: 1 });
        assert_eq!(SubgraphSeed::parse("object:7", &m).unwrap(), SubgraphSeed::Object { object_id: 7 });
        assert_eq!(SubgraphSeed::parse("frame:1", &m).unwrap(), SubgraphSeed::Place { frame_id: "1".into() });
    }
}
