//! Copies of a mapper's state for the exports. A server takes one under the session lock
//! and writes the export from it without the lock, so a client reading slowly never holds
//! up the session's frames. Each copies only what its formats print: [`GraphExport`] the
//! sparse graph (node-link, GraphML, pairs), [`ResultsExport`] the unit place vectors and
//! detections behind `results.json`'s dense matrices. The edges are 8 bytes each (14 MB
//! for the 1.8 M edges of a 2,010-frame session), where the mapper keeps 32 (both
//! directions, 16 bytes each); they and the unit vectors live off the heap (`off_heap`),
//! so RSS returns to its level once the export is over.

use crate::graph::mapper::{unit, Appearance, Mapper};
use crate::graph::scene_graph::off_heap::Words;
use crate::graph::scene_graph::{detections_by_row, sorted_places, OrderedMap, ResultsDetection};

/// A place as the sparse exports print it.
pub(super) struct PlaceCopy {
    pub(super) frame_id: String,
    pub(super) image_size: (u32, u32),
}

/// An object: its label (the mapper's vote) and its sightings.
pub(super) struct ObjectCopy {
    pub(super) id: usize,
    pub(super) label: Option<i64>,
    pub(super) appearances: Vec<Appearance>,
}

/// The places, place-place edges and objects of a mapper, as node-link, GraphML and pairs
/// print them.
pub struct GraphExport {
    pub(super) places: Vec<PlaceCopy>,
    /// Place `i`'s edges to later places are edges `edge_start[i]..edge_start[i + 1]`,
    /// in the mapper's order: every undirected edge once. Edge `e` is words `2e` (the
    /// other place) and `2e + 1` (the similarity's bits).
    edge_start: Vec<usize>,
    edges: Words,
    pub(super) objects: Vec<ObjectCopy>,
}

impl GraphExport {
    pub fn of(mapper: &Mapper) -> GraphExport {
        let places = mapper.places();
        let forward = |i: usize| places[i].edges.iter().filter(move |e| e.other > i);
        let mut edge_start = Vec::with_capacity(places.len() + 1);
        edge_start.push(0);
        for i in 0..places.len() {
            edge_start.push(edge_start[i] + forward(i).count());
        }
        let edges = Words::build(2 * edge_start[places.len()], |w| {
            for i in 0..places.len() {
                for e in forward(i) {
                    w.push(u32::try_from(e.other).expect("fewer than 2^32 places"));
                    w.push(e.similarity.to_bits());
                }
            }
        });
        GraphExport {
            places: places
                .iter()
                .map(|p| PlaceCopy { frame_id: p.frame_id.clone(), image_size: p.image_size })
                .collect(),
            edge_start,
            edges,
            objects: mapper
                .objects()
                .iter()
                .map(|o| ObjectCopy { id: o.id, label: o.label(), appearances: o.appearances.clone() })
                .collect(),
        }
    }

    /// Place `i`'s edges to later places: `(other place, similarity)`.
    pub(super) fn edges_from(&self, i: usize) -> impl Iterator<Item = (usize, f32)> + '_ {
        (self.edge_start[i]..self.edge_start[i + 1])
            .map(|e| (self.edges.get(2 * e) as usize, f32::from_bits(self.edges.get(2 * e + 1))))
    }

    pub fn place_edges(&self) -> usize {
        self.edges.len() / 2
    }
}

/// What the published `results.json` of a mapper is computed from: unit place vectors in
/// row (frame id) order, so each matrix row is one pass over contiguous memory, and each
/// row's detections.
pub struct ResultsExport {
    pub(super) video_id: String,
    pub(super) with_pp_sim: bool,
    pub(super) pp_threshold: f32,
    pub(super) dim: usize,
    /// Row after row, f32 bits.
    units: Words,
    /// Frame id and detections of each row.
    pub(super) rows: Vec<(String, OrderedMap<ResultsDetection>)>,
}

impl ResultsExport {
    /// As [`crate::graph::scene_graph::results_json`] with the same arguments.
    pub fn of(mapper: &Mapper, video_id: &str, with_pp_sim: bool) -> ResultsExport {
        let places = mapper.places();
        let order = sorted_places(mapper);
        let dim = places.first().map_or(0, |p| p.vector.len());
        let bits = order.iter().flat_map(|&p| unit(&places[p].vector, places[p].norm)).map(f32::to_bits);
        let units = Words::collect(order.len() * dim, bits);
        let rows = order
            .iter()
            .zip(detections_by_row(mapper, &order))
            .map(|(&p, d)| (places[p].frame_id.clone(), d))
            .collect();
        ResultsExport {
            video_id: video_id.to_string(),
            with_pp_sim,
            pp_threshold: mapper.config().pp_threshold,
            dim,
            units,
            rows,
        }
    }

    /// Row `r`'s unit place vector, into `out`.
    pub(super) fn unit_row(&self, r: usize, out: &mut Vec<f32>) {
        self.units.f32s_into(r * self.dim..(r + 1) * self.dim, out);
    }
}
