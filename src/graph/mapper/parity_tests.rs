//! The mapper against a straightforward re-statement of its rules: every place compared
//! with every earlier place and every detection with every bank vector through
//! [`normalized_dot`] on the raw vectors, one pair at a time. The mapper's coded place
//! search and batched kernels must give the identical graph (edges, similarities, object
//! ids, bank vectors) bit for bit.

use proptest::prelude::*;

use super::*;

/// The rules, read off reference-semantics.md section 6, without any of the mapper's
/// caches or kernels.
#[derive(Default)]
struct Straightforward {
    places: Vec<Vec<f32>>,
    adjacency: Vec<Vec<(usize, u32)>>,
    bank: Vec<(Vec<f32>, usize)>,
    detection_objects: Vec<Vec<usize>>,
}

impl Straightforward {
    fn update(&mut self, config: MapperConfig, frame: &FrameInput) {
        let i = self.places.len();
        let norm = clamped_norm(&frame.place);
        self.adjacency.push(Vec::new());
        for (j, other) in self.places.iter().enumerate() {
            let s = normalized_dot(&frame.place, norm, other, clamped_norm(other));
            if s > config.pp_threshold {
                self.adjacency[i].push((j, s.to_bits()));
                self.adjacency[j].push((i, s.to_bits()));
            }
        }
        self.places.push(frame.place.clone());

        let (k, m) = (frame.detections.len(), self.bank.len());
        let mut sims = Vec::with_capacity(k * m);
        for det in &frame.detections {
            for (feature, _) in &self.bank {
                sims.push(normalized_dot(&det.vector, clamped_norm(&det.vector), feature, clamped_norm(feature)));
            }
        }
        let mut matched: Vec<Option<usize>> = vec![None; k];
        if m > 0 && k > 0 {
            let cost: Vec<f64> = sims.iter().map(|&s| f64::from(s)).collect();
            for (q, c) in linear_sum_assignment(&cost, k, m, true).unwrap() {
                if sims[q * m + c] > config.object_threshold {
                    matched[q] = Some(c);
                }
            }
        }
        let mut ids = vec![0; k];
        for q in 0..k {
            if let Some(c) = matched[q] {
                let (feature, count) = &mut self.bank[c];
                *count += 1;
                let n = *count as f32;
                for (b, &e) in feature.iter_mut().zip(&frame.detections[q].vector) {
                    *b = (*b * n + e) / (n + 1.0);
                }
                ids[q] = c;
            }
        }
        for q in 0..k {
            if matched[q].is_none() {
                ids[q] = self.bank.len();
                self.bank.push((frame.detections[q].vector.clone(), 1));
            }
        }
        self.detection_objects.push(ids);
    }
}

/// Vectors near a few shared directions, so similarities crowd around the thresholds, with
/// exact repeats (ties for the assignment) and zero vectors now and then.
fn vectors(dim: usize, n: usize) -> impl Strategy<Value = Vec<Vec<f32>>> {
    let centres = prop::collection::vec(prop::collection::vec(-1f32..1.0, dim), 1..4);
    let picks =
        prop::collection::vec((any::<prop::sample::Index>(), 0u8..10, prop::collection::vec(-1f32..1.0, dim)), n);
    (centres, picks, 0.05f32..2.0).prop_map(move |(centres, picks, spread)| {
        let mut out: Vec<Vec<f32>> = Vec::with_capacity(picks.len());
        for (pick, kind, noise) in picks {
            let v = match kind {
                0 => vec![0.0; dim],
                1 if !out.is_empty() => out[pick.index(out.len())].clone(),
                _ => centres[pick.index(centres.len())].iter().zip(&noise).map(|(&c, &e)| c + spread * e).collect(),
            };
            out.push(v);
        }
        out
    })
}

fn session() -> impl Strategy<Value = (MapperConfig, Vec<FrameInput>)> {
    (1usize..48, 1usize..40, 1usize..40, 0usize..5)
        .prop_flat_map(|(place_dim, object_dim, frames, max_dets)| {
            (
                -0.2f32..1.0,
                -0.2f32..1.0,
                vectors(place_dim, frames),
                vectors(object_dim, frames * max_dets),
                prop::collection::vec(0..=max_dets, frames),
            )
        })
        .prop_map(|(pp, obj, places, det_vectors, counts)| {
            let mut det_vectors = det_vectors.into_iter();
            let frames = places
                .into_iter()
                .zip(counts)
                .enumerate()
                .map(|(i, (place, count))| FrameInput {
                    frame_id: format!("f{i}"),
                    place,
                    detections: (0..count)
                        .map(|k| DetectionInput {
                            bbox: [k as f32, 0.0, 50.0, 60.0],
                            vector: det_vectors.next().expect("enough detection vectors"),
                            label: Some(k as i64),
                            score: None,
                            uniq: None,
                        })
                        .collect(),
                    image_size: (256, 192),
                })
                .collect();
            (MapperConfig { pp_threshold: pp, object_threshold: obj }, frames)
        })
}

proptest! {
    #[test]
    fn mapper_builds_the_straightforward_graph((config, frames) in session()) {
        let mut mapper = Mapper::new(config);
        let mut reference = Straightforward::default();
        for frame in &frames {
            let delta = mapper.update(frame.clone()).unwrap();
            reference.update(config, frame);
            let ids: Vec<usize> = delta.assignments.iter().map(|a| a.object_id).collect();
            prop_assert_eq!(&ids, reference.detection_objects.last().unwrap());
        }
        for (place, expected) in mapper.places().iter().zip(&reference.adjacency) {
            let edges: Vec<(usize, u32)> = place.edges.iter().map(|e| (e.other, e.similarity.to_bits())).collect();
            prop_assert_eq!(&edges, expected);
        }
        prop_assert_eq!(mapper.objects().len(), reference.bank.len());
        for (object, (feature, count)) in mapper.objects().iter().zip(&reference.bank) {
            prop_assert_eq!(&object.feature, feature);
            prop_assert_eq!(object.appearances.len(), *count);
        }
    }
}
