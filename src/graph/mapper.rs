//! Online scene-graph construction (reference-semantics.md section 6).
//!
//! Each frame brings one place vector and K detection vectors. Places are linked when their
//! cosine similarity exceeds `pp_threshold`; detections are matched one-to-one against the
//! object memory bank (as it was before the frame) with scipy's assignment, accepted above
//! `object_threshold`, and otherwise start new objects.
//!
//! Arithmetic follows torch in f32 where the published code runs in f32 (cosine similarity,
//! running-mean bank update, box rescaling), so thresholds and box truncation land on the
//! same side as the published run.
//!
//! Place edges are computed for the new row only (O(N·D) per frame) and stored as
//! adjacency lists; no N x N matrix exists outside the `results.json` export.

use std::collections::HashMap;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::graph::assignment::{linear_sum_assignment, AssignmentError};
use crate::graph::bank_reads::{self, BankReads};
pub(crate) use crate::graph::dot::unit_dot;
use crate::graph::object_bank::ObjectBank;
use crate::graph::place_bank::PlaceBank;

/// torch's `cosine_similarity` default eps; norms are clamped to it.
const COSINE_EPS: f64 = 1e-8;
/// The published model works on 224 x 224 inputs; boxes arrive in that space.
const MODEL_SIZE: f64 = 224.0;

/// Similarity thresholds (both strict `>`), compared in f32 like the published code.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MapperConfig {
    pub pp_threshold: f32,
    pub object_threshold: f32,
}

impl Default for MapperConfig {
    /// The published AoMSG thresholds.
    fn default() -> Self {
        Self { pp_threshold: 0.3, object_threshold: 0.2 }
    }
}

/// One detection of a frame, as the model saw it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionInput {
    /// `[x1, y1, x2, y2]` in the 224 x 224 model input space.
    pub bbox: [f32; 4],
    pub vector: Vec<f32>,
    pub label: Option<i64>,
    pub score: Option<f32>,
    /// `"<class>:<source id>"`; see [`crate::graph::scene_graph`] for the default.
    pub uniq: Option<String>,
}

/// One frame for [`Mapper::update`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FrameInput {
    pub frame_id: String,
    pub place: Vec<f32>,
    pub detections: Vec<DetectionInput>,
    /// Original image `(width, height)` in pixels, to map boxes back from 224 space.
    pub image_size: (u32, u32),
}

#[derive(Debug, Clone, PartialEq, Error)]
pub enum MapperError {
    #[error("frame {frame_id:?} was already added to this graph")]
    DuplicateFrame { frame_id: String },
    #[error("frame {frame_id:?}: place vector has dimension {got}, the graph uses {expected}")]
    PlaceDimension { frame_id: String, expected: usize, got: usize },
    #[error("frame {frame_id:?}: detection {detection} vector has dimension {got}, the graph uses {expected}")]
    ObjectDimension { frame_id: String, detection: usize, expected: usize, got: usize },
    #[error("frame {frame_id:?}: {what} is empty")]
    EmptyVector { frame_id: String, what: String },
    #[error("frame {frame_id:?}: {what} contains a non-finite value")]
    NonFinite { frame_id: String, what: String },
    #[error("frame {frame_id:?}: image size {width}x{height} must be positive")]
    ImageSize { frame_id: String, width: u32, height: u32 },
    #[error("frame {frame_id:?}: assignment failed: {source}")]
    Assignment { frame_id: String, source: AssignmentError },
}

/// A place (one frame) in the graph.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlaceNode {
    pub frame_id: String,
    pub image_size: (u32, u32),
    pub vector: Vec<f32>,
    /// `max(||vector||, eps)`, kept so each new row costs one pass per stored place.
    pub norm: f32,
    /// Neighbours with similarity above the threshold (never itself), in insertion order.
    pub edges: Vec<PlaceEdge>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PlaceEdge {
    pub other: usize,
    pub similarity: f32,
}

/// One sighting of an object.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Appearance {
    pub place: usize,
    /// Index of the detection within its frame.
    pub detection: usize,
    pub bbox_224: [f32; 4],
    /// Box in original pixels, truncated as the published rescaler does.
    pub bbox: [i64; 4],
    pub label: Option<i64>,
    pub score: Option<f32>,
    pub uniq: Option<String>,
}

/// An object: its memory-bank vector (running mean) and its appearances.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ObjectTrack {
    pub id: usize,
    pub feature: Vec<f32>,
    pub appearances: Vec<Appearance>,
}

impl ObjectTrack {
    /// The object's label: the most frequent label of its detections (ties: the one seen
    /// first); None when no detection had one.
    pub fn label(&self) -> Option<i64> {
        let mut counts: Vec<(i64, usize)> = Vec::new();
        for label in self.appearances.iter().filter_map(|a| a.label) {
            match counts.iter_mut().find(|(l, _)| *l == label) {
                Some((_, n)) => *n += 1,
                None => counts.push((label, 1)),
            }
        }
        // max_by_key keeps the last maximum: reversed, that is the first seen.
        counts.into_iter().rev().max_by_key(|&(_, n)| n).map(|(l, _)| l)
    }
}

/// Where one detection of the frame went.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DetectionAssignment {
    pub detection: usize,
    pub object_id: usize,
    /// True when the detection started a new object.
    pub created: bool,
    /// Similarity to the bank vector it was assigned to (None if the bank was empty or the
    /// assignment left it out).
    pub similarity: Option<f32>,
}

/// A new place-place edge: the earlier place it links to and the similarity.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlaceEdgeDelta {
    pub other_index: usize,
    pub other_frame_id: String,
    pub similarity: f32,
}

/// What one [`Mapper::update`] changed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GraphDelta {
    pub place_index: usize,
    pub frame_id: String,
    pub place_edges: Vec<PlaceEdgeDelta>,
    /// One entry per detection, in detection order.
    pub assignments: Vec<DetectionAssignment>,
    pub objects_created: Vec<usize>,
    pub objects_extended: Vec<usize>,
}

/// The whole graph state; serialisable so a session can be persisted and continued exactly
/// (vectors are stored as f32, so a JSON round trip is lossless).
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(try_from = "MapperState")]
pub struct Mapper {
    config: MapperConfig,
    place_dim: Option<usize>,
    object_dim: Option<usize>,
    places: Vec<PlaceNode>,
    objects: Vec<ObjectTrack>,
    /// Derived from `places`; rebuilt on deserialisation.
    #[serde(skip)]
    frame_index: HashMap<String, usize>,
    /// Derived: every place's `vector / norm` (the f32 quotients the similarity multiplies),
    /// with the 8-bit codes that find a new place's edges without reading them all.
    #[serde(skip)]
    place_bank: PlaceBank,
    /// Derived: each object's `feature / clamped_norm(feature)`, updated when it changes
    /// (the bank's norms were recomputed in f64 for every object at every frame).
    #[serde(skip)]
    object_units: ObjectBank,
}

impl PartialEq for Mapper {
    fn eq(&self, other: &Self) -> bool {
        // `frame_index` is derived from `places`.
        self.config == other.config
            && self.place_dim == other.place_dim
            && self.object_dim == other.object_dim
            && self.places == other.places
            && self.objects == other.objects
    }
}

/// The serialised form, checked before it becomes a [`Mapper`].
#[derive(Deserialize)]
struct MapperState {
    config: MapperConfig,
    place_dim: Option<usize>,
    object_dim: Option<usize>,
    places: Vec<PlaceNode>,
    objects: Vec<ObjectTrack>,
}

impl TryFrom<MapperState> for Mapper {
    type Error = String;

    fn try_from(s: MapperState) -> Result<Self, String> {
        let n = s.places.len();
        let mut frame_index = HashMap::with_capacity(n);
        for (i, p) in s.places.iter().enumerate() {
            if frame_index.insert(p.frame_id.clone(), i).is_some() {
                return Err(format!("mapper state: frame {:?} appears twice", p.frame_id));
            }
            let bad_edge = p.edges.iter().any(|e| e.other >= n || e.other == i);
            if Some(p.vector.len()) != s.place_dim || bad_edge {
                return Err(format!("mapper state: place {i} is inconsistent"));
            }
        }
        for (id, o) in s.objects.iter().enumerate() {
            if o.id != id
                || Some(o.feature.len()) != s.object_dim
                || o.appearances.is_empty()
                || o.appearances.iter().any(|a| a.place >= n)
            {
                return Err(format!("mapper state: object {id} is inconsistent"));
            }
        }
        let mut place_bank = PlaceBank::default();
        for p in &s.places {
            place_bank.push(&unit(&p.vector, p.norm));
        }
        let mut object_units = ObjectBank::default();
        for o in &s.objects {
            object_units.push(&unit(&o.feature, clamped_norm(&o.feature)));
        }
        Ok(Self {
            config: s.config,
            place_dim: s.place_dim,
            object_dim: s.object_dim,
            places: s.places,
            objects: s.objects,
            frame_index,
            place_bank,
            object_units,
        })
    }
}

impl Mapper {
    pub fn new(config: MapperConfig) -> Self {
        Self {
            config,
            place_dim: None,
            object_dim: None,
            places: Vec::new(),
            objects: Vec::new(),
            frame_index: HashMap::new(),
            place_bank: PlaceBank::default(),
            object_units: ObjectBank::default(),
        }
    }

    pub fn config(&self) -> MapperConfig {
        self.config
    }

    /// Places in insertion order; the index is the place index used everywhere.
    pub fn places(&self) -> &[PlaceNode] {
        &self.places
    }

    /// Objects by id (`objects()[id].id == id`).
    pub fn objects(&self) -> &[ObjectTrack] {
        &self.objects
    }

    pub fn place_index(&self, frame_id: &str) -> Option<usize> {
        self.frame_index.get(frame_id).copied()
    }

    /// Cosine similarity of two stored places, computed exactly as for the edges.
    pub fn place_similarity(&self, a: usize, b: usize) -> f32 {
        unit_dot(self.place_bank.row(a), self.place_bank.row(b))
    }

    /// Adds one frame. Validates everything first, so a rejected frame changes nothing.
    pub fn update(&mut self, frame: FrameInput) -> Result<GraphDelta, MapperError> {
        self.validate(&frame)?;
        let FrameInput { frame_id, place, detections, image_size } = frame;

        let place_index = self.places.len();
        let norm = clamped_norm(&place);
        let place_unit = unit(&place, norm);
        let det_units: Vec<Vec<f32>> =
            detections.iter().map(|det| unit(&det.vector, clamped_norm(&det.vector))).collect();
        let BankReads { linked, sims } =
            bank_reads::read(&self.place_bank, &place_unit, self.config.pp_threshold, &self.object_units, &det_units);
        let bank_sims = BankSimilarities { units: det_units, sims };
        let place_edges = self.add_place(&frame_id, place, norm, place_unit, linked, image_size);

        let mut delta = GraphDelta {
            place_index,
            frame_id: frame_id.clone(),
            place_edges,
            assignments: Vec::with_capacity(detections.len()),
            objects_created: Vec::new(),
            objects_extended: Vec::new(),
        };
        self.assign_objects(&frame_id, place_index, image_size, detections, bank_sims, &mut delta)?;
        Ok(delta)
    }

    /// Whether [`Mapper::update`] would accept `frames`, in order, without changing
    /// anything: so a caller can make them durable first and apply them after, knowing the
    /// graph will take them.
    pub fn check(&self, frames: &[FrameInput]) -> Result<(), MapperError> {
        let mut dims = (self.place_dim, self.object_dim);
        let mut seen = std::collections::HashSet::new();
        for frame in frames {
            if !seen.insert(frame.frame_id.as_str()) {
                return Err(MapperError::DuplicateFrame { frame_id: frame.frame_id.clone() });
            }
            self.validate_with(frame, &mut dims)?;
        }
        Ok(())
    }

    fn validate(&self, frame: &FrameInput) -> Result<(), MapperError> {
        self.validate_with(frame, &mut (self.place_dim, self.object_dim))
    }

    /// Validates `frame` against the graph with `dims` (place, object vector sizes) as
    /// they would be by then; sets the ones still unknown.
    fn validate_with(&self, frame: &FrameInput, dims: &mut (Option<usize>, Option<usize>)) -> Result<(), MapperError> {
        let frame_id = &frame.frame_id;
        if self.frame_index.contains_key(frame_id) {
            return Err(MapperError::DuplicateFrame { frame_id: frame_id.clone() });
        }
        let (width, height) = frame.image_size;
        if width == 0 || height == 0 {
            return Err(MapperError::ImageSize { frame_id: frame_id.clone(), width, height });
        }
        check_vector(frame_id, "place vector", &frame.place)?;
        let expected = *dims.0.get_or_insert(frame.place.len());
        if frame.place.len() != expected {
            return Err(MapperError::PlaceDimension { frame_id: frame_id.clone(), expected, got: frame.place.len() });
        }
        let object_dim = &mut dims.1;
        for (k, det) in frame.detections.iter().enumerate() {
            check_vector(frame_id, &format!("detection {k} vector"), &det.vector)?;
            if det.bbox.iter().any(|v| !v.is_finite()) {
                return Err(MapperError::NonFinite { frame_id: frame_id.clone(), what: format!("detection {k} bbox") });
            }
            if det.score.is_some_and(|s| !s.is_finite()) {
                return Err(MapperError::NonFinite {
                    frame_id: frame_id.clone(),
                    what: format!("detection {k} score"),
                });
            }
            let expected = *object_dim.get_or_insert(det.vector.len());
            if det.vector.len() != expected {
                return Err(MapperError::ObjectDimension {
                    frame_id: frame_id.clone(),
                    detection: k,
                    expected,
                    got: det.vector.len(),
                });
            }
        }
        Ok(())
    }

    /// Stores the place and its edges to the earlier places `linked` (those above the
    /// threshold, found by [`bank_reads::read`]).
    fn add_place(
        &mut self,
        frame_id: &str,
        vector: Vec<f32>,
        norm: f32,
        new_unit: Vec<f32>,
        linked: Vec<(usize, f32)>,
        image_size: (u32, u32),
    ) -> Vec<PlaceEdgeDelta> {
        self.place_dim = Some(vector.len());
        let index = self.places.len();
        let mut edges = Vec::with_capacity(linked.len());
        let mut delta = Vec::with_capacity(linked.len());
        // Each edge lands in a random earlier place: its node, its edge list's end and its id
        // are three cache misses, fetched ahead in two stages (the node first, then what it
        // points to) so that they overlap instead of queueing.
        for (i, &(other, similarity)) in linked.iter().enumerate() {
            if let Some(&(far, _)) = linked.get(i + 2 * PREFETCH_AHEAD) {
                prefetch(&self.places[far]);
            }
            if let Some(&(near, _)) = linked.get(i + PREFETCH_AHEAD) {
                let node = &self.places[near];
                prefetch(node.edges.as_ptr().wrapping_add(node.edges.len()));
                prefetch(node.frame_id.as_ptr());
            }
            let existing = &mut self.places[other];
            edges.push(PlaceEdge { other, similarity });
            existing.edges.push(PlaceEdge { other: index, similarity });
            delta.push(PlaceEdgeDelta { other_index: other, other_frame_id: existing.frame_id.clone(), similarity });
        }
        self.places.push(PlaceNode { frame_id: frame_id.to_string(), image_size, vector, norm, edges });
        self.place_bank.push(&new_unit);
        self.frame_index.insert(frame_id.to_string(), index);
        delta
    }

    /// Matches the detections to objects, by their similarities to the bank as it was
    /// before this frame.
    fn assign_objects(
        &mut self,
        frame_id: &str,
        place: usize,
        image_size: (u32, u32),
        detections: Vec<DetectionInput>,
        bank_sims: BankSimilarities,
        delta: &mut GraphDelta,
    ) -> Result<(), MapperError> {
        let BankSimilarities { units: det_units, sims } = bank_sims;
        let k = detections.len();
        if k == 0 {
            return Ok(());
        }
        self.object_dim = Some(detections[0].vector.len());
        let m = self.objects.len();
        debug_assert_eq!(sims.len(), k * m);

        let mut target: Vec<Option<(usize, f32)>> = vec![None; k];
        let mut accepted = vec![false; k];
        if m > 0 {
            let cost: Vec<f64> = sims.iter().map(|&s| f64::from(s)).collect();
            let pairs = linear_sum_assignment(&cost, k, m, true)
                .map_err(|source| MapperError::Assignment { frame_id: frame_id.to_string(), source })?;
            for (q, c) in pairs {
                let s = sims[q * m + c];
                target[q] = Some((c, s));
                accepted[q] = s > self.config.object_threshold;
            }
        }

        let mut dets: Vec<Option<DetectionInput>> = detections.into_iter().map(Some).collect();
        let mut assignments: Vec<Option<DetectionAssignment>> = vec![None; k];
        // Matched detections first, in assignment (row) order, then new objects ascending.
        for q in 0..k {
            if let (true, Some((c, s))) = (accepted[q], target[q]) {
                let det = dets[q].take().expect("each detection is used once");
                self.extend_object(c, appearance(place, q, image_size, &det), &det.vector);
                delta.objects_extended.push(c);
                assignments[q] =
                    Some(DetectionAssignment { detection: q, object_id: c, created: false, similarity: Some(s) });
            }
        }
        for q in 0..k {
            if let Some(det) = dets[q].take() {
                let id = self.objects.len();
                let app = appearance(place, q, image_size, &det);
                self.object_units.push(&det_units[q]);
                self.objects.push(ObjectTrack { id, feature: det.vector, appearances: vec![app] });
                delta.objects_created.push(id);
                assignments[q] = Some(DetectionAssignment {
                    detection: q,
                    object_id: id,
                    created: true,
                    similarity: target[q].map(|(_, s)| s),
                });
            }
        }
        delta.assignments = assignments.into_iter().map(|a| a.expect("all assigned")).collect();
        Ok(())
    }

    /// Appends the sighting, then `bank = (bank*n + e)/(n+1)` with n = count after appending
    /// (the published weighting), in f32.
    fn extend_object(&mut self, id: usize, app: Appearance, vector: &[f32]) {
        let obj = &mut self.objects[id];
        obj.appearances.push(app);
        let n = obj.appearances.len() as f32;
        for (b, &e) in obj.feature.iter_mut().zip(vector) {
            *b = (*b * n + e) / (n + 1.0);
        }
        self.object_units.set(id, &unit(&obj.feature, clamped_norm(&obj.feature)));
    }
}

/// A frame's detections against the object bank before the frame.
struct BankSimilarities {
    /// Each detection's unit vector.
    units: Vec<Vec<f32>>,
    /// K x M, `[q * M + c]`, in f32 like torch.
    sims: Vec<f32>,
}

/// Edges between the prefetch of a place's node and its use (and again for what it points to).
const PREFETCH_AHEAD: usize = 8;

/// A hint to fetch `p`'s cache line; never faults, whatever `p` is.
#[inline(always)]
fn prefetch<T>(p: *const T) {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: prefetch is a hint that does not dereference or fault (SSE is baseline x86-64).
    unsafe {
        std::arch::x86_64::_mm_prefetch::<{ std::arch::x86_64::_MM_HINT_T0 }>(p.cast());
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = p;
}

fn appearance(place: usize, detection: usize, image_size: (u32, u32), det: &DetectionInput) -> Appearance {
    Appearance {
        place,
        detection,
        bbox_224: det.bbox,
        bbox: bbox_to_original(det.bbox, image_size),
        label: det.label,
        score: det.score,
        uniq: det.uniq.clone(),
    }
}

/// Maps a 224-space box to original pixels like the published `BBoxReScaler`: multiply by
/// an f32 ratio in f32, then truncate toward zero.
pub fn bbox_to_original(bbox: [f32; 4], (width, height): (u32, u32)) -> [i64; 4] {
    let rw = (f64::from(width) / MODEL_SIZE) as f32;
    let rh = (f64::from(height) / MODEL_SIZE) as f32;
    let ratios = [rw, rh, rw, rh];
    std::array::from_fn(|i| (bbox[i] * ratios[i]) as i64)
}

fn check_vector(frame_id: &str, what: &str, v: &[f32]) -> Result<(), MapperError> {
    if v.is_empty() {
        return Err(MapperError::EmptyVector { frame_id: frame_id.to_string(), what: what.to_string() });
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(MapperError::NonFinite { frame_id: frame_id.to_string(), what: what.to_string() });
    }
    Ok(())
}

/// `max(||v||, eps)` as torch clamps it (computed in f64, rounded to f32).
pub(crate) fn clamped_norm(v: &[f32]) -> f32 {
    let sq: f64 = v.iter().map(|&x| f64::from(x) * f64::from(x)).sum();
    sq.sqrt().max(COSINE_EPS) as f32
}

/// `v / norm` element by element, in f32: the factor of [`normalized_dot`].
pub(crate) fn unit(v: &[f32], norm: f32) -> Vec<f32> {
    v.iter().map(|&x| x / norm).collect()
}

/// torch >= 2: `sum((a / |a|) * (b / |b|))`; the quotients are f32 as in torch. The sum
/// runs in 16 independent f32 lanes (torch also reduces in vector lanes) so the compiler can
/// vectorise it: this loop is the O(N·D) cost of every new frame.
pub(crate) fn normalized_dot(a: &[f32], na: f32, b: &[f32], nb: f32) -> f32 {
    const LANES: usize = 16;
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (xa, xb) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += (xa[l] / na) * (xb[l] / nb);
        }
    }
    let mut tail = 0f32;
    for (&x, &y) in ra.iter().zip(rb) {
        tail += (x / na) * (y / nb);
    }
    (acc.iter().map(|&v| f64::from(v)).sum::<f64>() + f64::from(tail)) as f32
}

#[cfg(test)]
mod parity_tests;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cached_unit_vectors_give_bit_identical_similarities() {
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            (seed >> 40) as f32 / (1u64 << 23) as f32 - 1.0
        };
        for len in [1, 15, 16, 17, 48, 64, 1000, 1024] {
            for _ in 0..20 {
                let a: Vec<f32> = (0..len).map(|_| next() * 3.0).collect();
                let b: Vec<f32> = (0..len).map(|_| next() * 0.01).collect();
                let (na, nb) = (clamped_norm(&a), clamped_norm(&b));
                let slow = normalized_dot(&a, na, &b, nb);
                let fast = unit_dot(&unit(&a, na), &unit(&b, nb));
                assert_eq!(slow.to_bits(), fast.to_bits(), "len {len}");
            }
        }
    }

    fn det(vector: Vec<f32>) -> DetectionInput {
        DetectionInput { bbox: [0.0, 0.0, 112.0, 112.0], vector, label: Some(3), score: None, uniq: None }
    }

    fn frame(id: &str, place: Vec<f32>, dets: Vec<DetectionInput>) -> FrameInput {
        FrameInput { frame_id: id.into(), place, detections: dets, image_size: (256, 192) }
    }

    fn mapper() -> Mapper {
        Mapper::new(MapperConfig { pp_threshold: 0.5, object_threshold: 0.5 })
    }

    #[test]
    fn first_frame_creates_objects_in_detection_order() {
        let mut m = mapper();
        let d = m.update(frame("1", vec![1.0, 0.0], vec![det(vec![1.0, 0.0]), det(vec![0.0, 1.0])])).unwrap();
        assert_eq!(d.objects_created, vec![0, 1]);
        assert!(d.place_edges.is_empty());
        assert_eq!(m.objects()[1].appearances[0].bbox, [0, 0, 128, 96]);
    }

    #[test]
    fn matching_uses_bank_before_frame_and_running_mean() {
        let mut m = mapper();
        m.update(frame("1", vec![1.0, 0.0], vec![det(vec![1.0, 0.0])])).unwrap();
        // Two detections similar to object 0: only one may join, the other is new.
        let d = m.update(frame("2", vec![1.0, 0.1], vec![det(vec![1.0, 0.2]), det(vec![1.0, 0.0])])).unwrap();
        assert_eq!(d.objects_extended, vec![0]);
        assert_eq!(d.objects_created, vec![1]);
        assert_eq!(d.assignments[1].object_id, 0);
        assert!(d.assignments[0].created);
        // (2*old + e)/3 with old = e = [1, 0].
        assert_eq!(m.objects()[0].feature, vec![1.0, 0.0]);
        assert_eq!(d.place_edges.len(), 1);
        assert_eq!(m.places()[0].edges[0].other, 1);
    }

    #[test]
    fn running_mean_weights_by_count_after_append() {
        let mut m = Mapper::new(MapperConfig { pp_threshold: 0.5, object_threshold: -2.0 });
        m.update(frame("1", vec![1.0], vec![det(vec![3.0, 0.0])])).unwrap();
        m.update(frame("2", vec![1.0], vec![det(vec![0.0, 3.0])])).unwrap();
        assert_eq!(m.objects()[0].feature, vec![2.0, 1.0]);
        m.update(frame("3", vec![1.0], vec![det(vec![0.0, 6.0])])).unwrap();
        // n = 3 after appending: (3*[2,1] + [0,6]) / 4.
        assert_eq!(m.objects()[0].feature, vec![1.5, 2.25]);
    }

    #[test]
    fn thresholds_are_strict() {
        let mut m = Mapper::new(MapperConfig { pp_threshold: 1.0, object_threshold: 1.0 });
        m.update(frame("1", vec![1.0, 0.0], vec![det(vec![1.0, 0.0])])).unwrap();
        let d = m.update(frame("2", vec![1.0, 0.0], vec![det(vec![1.0, 0.0])])).unwrap();
        assert!(d.place_edges.is_empty());
        assert_eq!(d.objects_created, vec![1]);
    }

    #[test]
    fn empty_frames_leave_the_bank_empty() {
        let mut m = mapper();
        m.update(frame("1", vec![1.0], vec![])).unwrap();
        assert!(m.objects().is_empty());
        let d = m.update(frame("2", vec![1.0], vec![det(vec![1.0])])).unwrap();
        assert_eq!(d.objects_created, vec![0]);
        assert_eq!(d.assignments[0].similarity, None);
    }

    #[test]
    fn invalid_frames_are_rejected_without_changes() {
        let mut m = mapper();
        m.update(frame("1", vec![1.0, 0.0], vec![det(vec![1.0, 0.0])])).unwrap();
        let before = m.clone();
        let cases = [
            frame("1", vec![1.0, 0.0], vec![]),
            frame("2", vec![1.0], vec![]),
            frame("2", vec![1.0, f32::NAN], vec![]),
            frame("2", vec![1.0, 0.0], vec![det(vec![1.0])]),
            frame("2", vec![1.0, 0.0], vec![det(vec![f32::INFINITY, 0.0])]),
            frame("2", vec![], vec![]),
        ];
        let errors: Vec<MapperError> = cases.into_iter().map(|f| m.update(f).unwrap_err()).collect();
        assert!(matches!(errors[0], MapperError::DuplicateFrame { .. }));
        assert!(matches!(errors[1], MapperError::PlaceDimension { expected: 2, got: 1, .. }));
        assert!(matches!(errors[2], MapperError::NonFinite { .. }));
        assert!(matches!(errors[3], MapperError::ObjectDimension { detection: 0, expected: 2, got: 1, .. }));
        assert!(matches!(errors[4], MapperError::NonFinite { .. }));
        assert!(matches!(errors[5], MapperError::EmptyVector { .. }));
        assert_eq!(m, before);
    }

    #[test]
    fn serde_round_trip_continues_identically() {
        let frames: Vec<FrameInput> = (0..6)
            .map(|i| {
                let t = i as f32;
                frame(
                    &format!("{i}"),
                    vec![t.cos(), t.sin(), 0.3],
                    vec![det(vec![1.0, t * 0.1, 0.0]), det(vec![0.0, 1.0, t * 0.2])],
                )
            })
            .collect();
        let mut live = mapper();
        for f in &frames[..3] {
            live.update(f.clone()).unwrap();
        }
        let mut restored: Mapper = serde_json::from_str(&serde_json::to_string(&live).unwrap()).unwrap();
        for f in &frames[3..] {
            assert_eq!(live.update(f.clone()).unwrap(), restored.update(f.clone()).unwrap());
        }
        assert_eq!(restored, live);
        assert_eq!(restored.place_index("4"), Some(4));
        assert!(restored.update(frames[0].clone()).is_err());
    }

    #[test]
    fn inconsistent_saved_state_is_rejected() {
        let mut m = mapper();
        m.update(frame("1", vec![1.0, 0.0], vec![det(vec![1.0, 0.0])])).unwrap();
        let mut state = serde_json::to_value(&m).unwrap();
        state["objects"][0]["appearances"][0]["place"] = serde_json::json!(7);
        let err = serde_json::from_value::<Mapper>(state).unwrap_err();
        assert!(err.to_string().contains("object 0 is inconsistent"), "{err}");
    }

    #[test]
    fn bbox_rescale_matches_f32_truncation() {
        // 182 * 224/256 -> 159 in 224 space; back: 159 * (256/224 in f32) = 181.71... -> 181.
        assert_eq!(bbox_to_original([159.0, 0.0, 222.0, 56.0], (256, 192)), [181, 0, 253, 48]);
    }
}
