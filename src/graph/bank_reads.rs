//! One frame's reads of the banks: the new place's links among the stored places, and the
//! detections' similarities to the object bank as it was before the frame. Both are split
//! into pieces of rows that the mapper's two threads share ([`parallel::map_pieces`]).

use std::ops::Range;

use crate::graph::object_bank::ObjectBank;
use crate::graph::parallel;
use crate::graph::place_bank::PlaceBank;

/// What a frame's reads found.
pub(crate) struct BankReads {
    /// Earlier places above the threshold, `(index, similarity)`, ascending.
    pub linked: Vec<(usize, f32)>,
    /// K x M, `[q * M + c]`: detection `q` against object `c`, in f32 like torch.
    pub sims: Vec<f32>,
}

enum Piece {
    Places(Range<usize>),
    Objects(Range<usize>),
}

enum Found {
    Links(Vec<(usize, f32)>),
    Similarities(Range<usize>, Vec<f32>),
}

/// `n` split into consecutive ranges of `per` (at least one).
fn ranges(n: usize, per: usize) -> impl Iterator<Item = Range<usize>> {
    let per = per.max(1);
    (0..n).step_by(per).map(move |lo| lo..(lo + per).min(n))
}

/// Reads both banks for one frame: `place` (unit) against `places` with `threshold`, and
/// each of `detections` (units) against `objects`.
pub(crate) fn read(
    places: &PlaceBank,
    place: &[f32],
    threshold: f32,
    objects: &ObjectBank,
    detections: &[Vec<f32>],
) -> BankReads {
    // About PIECE_BYTES each: place rows by their 8-bit codes, objects by their f32 rows
    // (as long as a detection's vector); with no detections there are no objects to read.
    let (objects_read, object_dim) = match detections.first() {
        Some(d) => (objects.len(), d.len()),
        None => (0, 1),
    };
    let pieces: Vec<Piece> = ranges(objects_read, parallel::PIECE_BYTES / (4 * object_dim.max(1)))
        .map(Piece::Objects)
        .chain(ranges(places.len(), parallel::PIECE_BYTES / place.len().max(1)).map(Piece::Places))
        .collect();
    let search = places.search(place, threshold);
    let found = parallel::map_pieces(&pieces, |piece| match piece {
        Piece::Places(rows) => Found::Links(search.linked_in(rows.clone())),
        Piece::Objects(ids) => Found::Similarities(ids.clone(), objects.similarities_in(detections, ids.clone())),
    });
    let mut reads = BankReads { linked: Vec::new(), sims: vec![0f32; detections.len() * objects.len()] };
    for f in found {
        match f {
            Found::Links(links) => reads.linked.extend(links),
            Found::Similarities(ids, by_object) => objects.scatter(ids, &by_object, &mut reads.sims),
        }
    }
    reads
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_partition_in_order() {
        for (n, per) in [(0, 3), (1, 4), (10, 3), (10, 10), (10, 0)] {
            let flat: Vec<usize> = ranges(n, per).flatten().collect();
            assert_eq!(flat, (0..n).collect::<Vec<_>>());
        }
    }

    #[test]
    fn pieced_reads_equal_the_whole_reads() {
        let mut next = crate::graph::dot::test_stream(11);
        // Enough rows for several pieces of each kind.
        let dim = 256;
        let (n_places, n_objects) = (parallel::PIECE_BYTES / dim * 3 + 5, parallel::PIECE_BYTES / (4 * dim) * 2 + 9);
        let centre: Vec<f32> = (0..dim).map(|_| next()).collect();
        let mut places = PlaceBank::default();
        for _ in 0..n_places {
            let v: Vec<f32> = centre.iter().map(|&c| c + next()).collect();
            let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
            places.push(&v.iter().map(|x| x / norm).collect::<Vec<_>>());
        }
        let mut objects = ObjectBank::default();
        for _ in 0..n_objects {
            objects.push(&(0..dim).map(|_| next()).collect::<Vec<_>>());
        }
        let query = places.row(3).to_vec();
        let detections: Vec<Vec<f32>> = (0..4).map(|_| (0..dim).map(|_| next()).collect()).collect();
        for _ in 0..3 {
            let reads = read(&places, &query, 0.3, &objects, &detections);
            assert!(reads.linked.len() > 1);
            assert_eq!(reads.linked, places.linked_exhaustive(&query, 0.3));
            let bits = |v: &[f32]| v.iter().map(|s| s.to_bits()).collect::<Vec<_>>();
            assert_eq!(bits(&reads.sims), bits(&objects.similarities(&detections)));
        }
        let no_detections = read(&places, &query, 0.3, &objects, &[]);
        assert!(no_detections.sims.is_empty());
    }
}
