//! Localisation of a query image against a built graph: which places does it look like, and
//! which known objects are its boxes? A read-only mirror of one [`Mapper::update`] step: the
//! same cosine arithmetic and the same one-to-one assignment, but nothing is stored.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::graph::assignment::{linear_sum_assignment, AssignmentError};
use crate::graph::mapper::{clamped_norm, normalized_dot, Mapper};

#[derive(Debug, Clone, PartialEq, Error)]
pub enum LocalizeError {
    #[error("{what} is empty")]
    EmptyVector { what: String },
    #[error("{what} contains a non-finite value")]
    NonFinite { what: String },
    #[error("place vector has dimension {got}, the graph uses {expected}")]
    PlaceDimension { expected: usize, got: usize },
    #[error("query box {query}: vector has dimension {got}, the graph uses {expected}")]
    ObjectDimension { query: usize, expected: usize, got: usize },
    #[error("assignment failed: {0}")]
    Assignment(#[from] AssignmentError),
}

/// A stored place ranked against the query.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct PlaceMatch {
    pub place_index: usize,
    pub frame_id: String,
    pub similarity: f32,
}

/// Where one query box went in the one-to-one assignment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct ObjectMatch {
    /// Index of the box in the query.
    pub query: usize,
    /// The object the assignment paired it with; None when the graph has no objects or
    /// there were more boxes than objects and this one was left out.
    pub object_id: Option<usize>,
    pub similarity: Option<f32>,
    /// Whether the mapper would have joined the box to that object (similarity strictly
    /// above the graph's object threshold) rather than starting a new one.
    pub above_threshold: bool,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
pub struct Localization {
    /// The `k` most similar places, most similar first (ties: earlier place first).
    pub places: Vec<PlaceMatch>,
    /// One entry per query box, in query order.
    pub objects: Vec<ObjectMatch>,
}

fn check(what: &str, v: &[f32]) -> Result<(), LocalizeError> {
    if v.is_empty() {
        return Err(LocalizeError::EmptyVector { what: what.into() });
    }
    if v.iter().any(|x| !x.is_finite()) {
        return Err(LocalizeError::NonFinite { what: what.into() });
    }
    Ok(())
}

fn validate(mapper: &Mapper, place: &[f32], objects: &[Vec<f32>]) -> Result<(), LocalizeError> {
    check("place vector", place)?;
    if let Some(p) = mapper.places().first() {
        if p.vector.len() != place.len() {
            return Err(LocalizeError::PlaceDimension { expected: p.vector.len(), got: place.len() });
        }
    }
    let object_dim = mapper.objects().first().map(|o| o.feature.len());
    for (q, v) in objects.iter().enumerate() {
        check(&format!("query box {q} vector"), v)?;
        if let Some(expected) = object_dim {
            if v.len() != expected {
                return Err(LocalizeError::ObjectDimension { query: q, expected, got: v.len() });
            }
        }
    }
    Ok(())
}

/// Ranks the places by similarity to `place` (top `k`) and assigns `objects` one-to-one to
/// the object bank as the mapper would. The mapper is only read.
pub fn localize(mapper: &Mapper, place: &[f32], objects: &[Vec<f32>], k: usize) -> Result<Localization, LocalizeError> {
    validate(mapper, place, objects)?;
    Ok(Localization { places: rank_places(mapper, place, k), objects: match_objects(mapper, objects)? })
}

fn rank_places(mapper: &Mapper, place: &[f32], k: usize) -> Vec<PlaceMatch> {
    let norm = clamped_norm(place);
    let mut ranked: Vec<PlaceMatch> = mapper
        .places()
        .iter()
        .enumerate()
        .map(|(i, p)| PlaceMatch {
            place_index: i,
            frame_id: p.frame_id.clone(),
            similarity: normalized_dot(place, norm, &p.vector, p.norm),
        })
        .collect();
    // Stable sort keeps the earlier place first on equal similarity.
    ranked.sort_by(|a, b| b.similarity.total_cmp(&a.similarity));
    ranked.truncate(k);
    ranked
}

fn match_objects(mapper: &Mapper, queries: &[Vec<f32>]) -> Result<Vec<ObjectMatch>, LocalizeError> {
    let bank = mapper.objects();
    let threshold = mapper.config().object_threshold;
    let mut out: Vec<ObjectMatch> = (0..queries.len())
        .map(|query| ObjectMatch { query, object_id: None, similarity: None, above_threshold: false })
        .collect();
    if bank.is_empty() || queries.is_empty() {
        return Ok(out);
    }
    let m = bank.len();
    let bank_norms: Vec<f32> = bank.iter().map(|o| clamped_norm(&o.feature)).collect();
    let sims: Vec<f32> = queries
        .iter()
        .flat_map(|q| {
            let qn = clamped_norm(q);
            bank.iter().zip(&bank_norms).map(move |(o, &on)| normalized_dot(q, qn, &o.feature, on))
        })
        .collect();
    let cost: Vec<f64> = sims.iter().map(|&s| f64::from(s)).collect();
    for (q, c) in linear_sum_assignment(&cost, queries.len(), m, true)? {
        let s = sims[q * m + c];
        out[q].object_id = Some(c);
        out[q].similarity = Some(s);
        out[q].above_threshold = s > threshold;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::mapper::{DetectionInput, FrameInput, MapperConfig};

    fn det(vector: Vec<f32>) -> DetectionInput {
        DetectionInput { bbox: [0.0, 0.0, 10.0, 10.0], vector, label: None, score: None, uniq: None }
    }

    fn frame(id: &str, place: Vec<f32>, dets: Vec<Vec<f32>>) -> FrameInput {
        FrameInput {
            frame_id: id.into(),
            place,
            detections: dets.into_iter().map(det).collect(),
            image_size: (256, 192),
        }
    }

    /// Three places at 0, 60 and 120 degrees; objects along x and y.
    fn graph() -> Mapper {
        let mut m = Mapper::new(MapperConfig { pp_threshold: 0.3, object_threshold: 0.5 });
        let deg = |d: f32| vec![d.to_radians().cos(), d.to_radians().sin()];
        m.update(frame("a", deg(0.0), vec![vec![1.0, 0.0]])).unwrap();
        m.update(frame("b", deg(60.0), vec![vec![0.0, 1.0]])).unwrap();
        m.update(frame("c", deg(120.0), vec![])).unwrap();
        m
    }

    #[test]
    fn ranks_places_by_cosine_and_keeps_k() {
        let m = graph();
        let loc = localize(&m, &[0.9, 0.5], &[], 2).unwrap();
        let ids: Vec<&str> = loc.places.iter().map(|p| p.frame_id.as_str()).collect();
        // 0.9,0.5 is at ~29 degrees: nearer to a (0) and b (60) than c (120).
        assert_eq!(ids.len(), 2);
        assert!(ids.contains(&"a") && ids.contains(&"b"));
        assert!(loc.places[0].similarity >= loc.places[1].similarity);
        // Same rule as the stored edges: a query equal to a stored place scores like it.
        let same = localize(&m, &m.places()[1].vector, &[], 3).unwrap();
        assert_eq!(same.places[0].frame_id, "b");
        let to_a = same.places.iter().find(|p| p.frame_id == "a").unwrap();
        assert_eq!(to_a.similarity, m.place_similarity(1, 0));
    }

    #[test]
    fn boxes_are_assigned_one_to_one_with_the_threshold_flag() {
        let m = graph();
        // Both boxes resemble object 0 (x); one-to-one forces the second onto object 1.
        let loc = localize(&m, &[1.0, 0.0], &[vec![1.0, 0.1], vec![1.0, 0.05]], 1).unwrap();
        let ids: Vec<Option<usize>> = loc.objects.iter().map(|o| o.object_id).collect();
        assert_eq!(ids, vec![Some(1), Some(0)]);
        let pair = &loc.objects[0];
        assert!(!pair.above_threshold, "{pair:?}");
        assert!(loc.objects[1].above_threshold);
        // More boxes than objects: the leftover gets nothing.
        let three = vec![vec![1.0, 0.0], vec![0.0, 1.0], vec![-1.0, 0.0]];
        let loc = localize(&m, &[1.0, 0.0], &three, 1).unwrap();
        assert_eq!(loc.objects.iter().filter(|o| o.object_id.is_none()).count(), 1);
    }

    #[test]
    fn assignment_agrees_with_what_the_mapper_would_do() {
        let m = graph();
        let boxes = vec![vec![0.2, 1.0], vec![1.0, -0.1]];
        let loc = localize(&m, &[0.0, 1.0], &boxes, 1).unwrap();
        let mut applied = m.clone();
        let delta = applied.update(frame("q", vec![0.0, 1.0], boxes)).unwrap();
        for (o, a) in loc.objects.iter().zip(&delta.assignments) {
            assert_eq!(o.similarity, a.similarity);
            assert_eq!(o.above_threshold, !a.created);
            if o.above_threshold {
                assert_eq!(o.object_id, Some(a.object_id));
            }
        }
    }

    #[test]
    fn the_mapper_is_unchanged() {
        let m = graph();
        let before = m.clone();
        localize(&m, &[0.3, 0.7], &[vec![1.0, 0.0], vec![0.0, 1.0]], 5).unwrap();
        assert_eq!(m, before);
    }

    #[test]
    fn empty_graph_gives_empty_matches() {
        let m = Mapper::new(MapperConfig::default());
        let loc = localize(&m, &[1.0], &[vec![1.0]], 3).unwrap();
        assert!(loc.places.is_empty());
        assert_eq!(loc.objects[0].object_id, None);
    }

    #[test]
    fn bad_queries_are_rejected() {
        let m = graph();
        assert!(matches!(
            localize(&m, &[1.0, 0.0, 0.0], &[], 1),
            Err(LocalizeError::PlaceDimension { expected: 2, got: 3 })
        ));
        assert!(matches!(
            localize(&m, &[1.0, 0.0], &[vec![1.0]], 1),
            Err(LocalizeError::ObjectDimension { query: 0, .. })
        ));
        assert!(matches!(localize(&m, &[f32::NAN, 0.0], &[], 1), Err(LocalizeError::NonFinite { .. })));
        assert!(matches!(localize(&m, &[], &[], 1), Err(LocalizeError::EmptyVector { .. })));
    }
}
