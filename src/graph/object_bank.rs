//! The object memory bank's unit vectors (`feature / clamped_norm(feature)`), row after row,
//! and a frame's detection similarities against them.
//!
//! One contiguous buffer, so a frame's pass over the bank (4 MB at 1,000 objects of 1,024
//! values) streams it with the prefetcher instead of chasing one allocation per object.

use std::ops::Range;

use crate::graph::dot::unit_dot_queries;
use crate::graph::row_buffer::RowBuffer;

#[derive(Debug, Clone, Default)]
pub(crate) struct ObjectBank {
    dim: usize,
    units: RowBuffer<f32>,
}

impl ObjectBank {
    pub(crate) fn len(&self) -> usize {
        self.units.len().checked_div(self.dim).unwrap_or(0)
    }

    fn row(&self, id: usize) -> &[f32] {
        &self.units[id * self.dim..(id + 1) * self.dim]
    }

    /// Appends object `len()`'s unit row; every row has the first row's length.
    pub(crate) fn push(&mut self, unit: &[f32]) {
        if self.units.is_empty() {
            self.dim = unit.len();
        }
        assert_eq!(unit.len(), self.dim, "object bank rows have one length");
        self.units.extend_from_slice(unit);
    }

    /// Replaces object `id`'s unit row (after its feature changed).
    pub(crate) fn set(&mut self, id: usize, unit: &[f32]) {
        let d = self.dim;
        self.units[id * d..(id + 1) * d].copy_from_slice(unit);
    }

    /// `unit_dot(queries[q], object c)` at `[q * len() + c]`. Object-major, so each bank row
    /// is read once for all queries.
    #[cfg(test)]
    pub(crate) fn similarities(&self, queries: &[Vec<f32>]) -> Vec<f32> {
        let (k, m) = (queries.len(), self.len());
        let mut sims = vec![0f32; k * m];
        self.scatter(0..m, &self.similarities_in(queries, 0..m), &mut sims);
        sims
    }

    /// The similarities of the objects in `objects` to every query, object-major:
    /// `[(c - objects.start) * K + q]`.
    pub(crate) fn similarities_in(&self, queries: &[Vec<f32>], objects: Range<usize>) -> Vec<f32> {
        let (k, m) = (queries.len(), self.len());
        let mut by_object = vec![0f32; objects.len() * k];
        if k == 0 {
            return by_object;
        }
        for (c, column) in objects.zip(by_object.chunks_exact_mut(k)) {
            let ahead = if c + 1 < m { self.row(c + 1) } else { &[][..] };
            unit_dot_queries(queries, self.row(c), ahead, column);
        }
        by_object
    }

    /// Writes [`Self::similarities_in`]'s `by_object` for `objects` into the K x M `sims`.
    pub(crate) fn scatter(&self, objects: Range<usize>, by_object: &[f32], sims: &mut [f32]) {
        let m = self.len();
        if m == 0 {
            return;
        }
        let k = sims.len() / m;
        for (c, column) in objects.zip(by_object.chunks_exact(k.max(1))) {
            for (q, &s) in column.iter().enumerate() {
                sims[q * m + c] = s;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::dot::unit_dot;

    #[test]
    fn similarities_are_unit_dot_of_every_pair_at_any_bank_size() {
        let mut next = crate::graph::dot::test_stream(13);
        let dim = 64;
        for m in [1, 5, 300] {
            let mut bank = ObjectBank::default();
            let rows: Vec<Vec<f32>> = (0..m).map(|_| (0..dim).map(|_| next()).collect()).collect();
            for r in &rows {
                bank.push(r);
            }
            let changed: Vec<f32> = (0..dim).map(|_| next()).collect();
            bank.set(m / 2, &changed);
            let queries: Vec<Vec<f32>> = (0..5).map(|_| (0..dim).map(|_| next()).collect()).collect();
            let sims = bank.similarities(&queries);
            assert_eq!(sims.len(), 5 * m);
            // Pieces scattered into one matrix give the same.
            let mut pieced = vec![f32::NAN; 5 * m];
            for r in [0..m / 3, m / 3..m / 2, m / 2..m] {
                bank.scatter(r.clone(), &bank.similarities_in(&queries, r), &mut pieced);
            }
            assert_eq!(
                pieced.iter().map(|s| s.to_bits()).collect::<Vec<_>>(),
                sims.iter().map(|s| s.to_bits()).collect::<Vec<_>>()
            );
            for (q, query) in queries.iter().enumerate() {
                for (c, row) in rows.iter().enumerate() {
                    let row = if c == m / 2 { &changed } else { row };
                    assert_eq!(sims[q * m + c].to_bits(), unit_dot(query, row).to_bits(), "m {m} q {q} c {c}");
                }
            }
        }
    }
}
