//! The stored places' unit vectors, and the search for the ones a new place links to.
//!
//! Every new frame must find each earlier place whose [`unit_dot`] similarity is above the
//! threshold. Reading every stored f32 row is the whole cost of a frame at 10,000 places
//! (40 MB a frame at 1024 dimensions: memory bandwidth, not arithmetic), so each row also
//! keeps an 8-bit copy (a quarter of the bytes) and the error bound of that copy. The codes
//! give each similarity to within a proven margin; only rows that may be above the threshold
//! by that margin are read in f32 and compared exactly, so the edges and their similarities
//! are bit for bit those of the exhaustive scan ([`PlaceBank::linked_exhaustive`]).
//!
//! The bound, for the query `a = t·p + e_a` and a row `u = s·q + e_u` (scales `t`, `s`,
//! integer codes `p`, `q`): `a·u = s·t·(p·q) + s·(e_a·q) + a·e_u`, and by Cauchy-Schwarz
//! `|s·(e_a·q)| <= |e_a|·(|u| + |e_u|)` and `|a·e_u| <= |a|·|e_u|`. The f32 similarity
//! differs from the real `a·u` by its rounding, at most `(dim/16 + 18)·2^-24·|a|·|u|` for
//! [`unit_dot`]'s lanes; twice that is added, and 1e-12 for products that underflow. Norms of the residuals are computed in f64
//! from the stored codes, so the bound holds whatever the rounding of the quantisation.

use std::ops::Range;

use crate::graph::dot::{code_dots, unit_dot_rows, unit_dot_selected};
use crate::graph::row_buffer::RowBuffer;

/// Codes are in [-127, 127]; their i32 dot products (and [`code_dots`]'s partial sums of
/// magnitudes up to 255) must not overflow.
const CODE_MAX: f64 = 127.0;
const MAX_CODED_DIM: usize = (i32::MAX as usize) / (255 * 127);
/// Far above what products of f32 subnormals can lose (2^-149 each).
const UNDERFLOW: f64 = 1e-12;

/// Unit rows, row after row, with their 8-bit codes.
#[derive(Debug, Clone, Default)]
pub(crate) struct PlaceBank {
    dim: usize,
    units: RowBuffer<f32>,
    codes: RowBuffer<i8>,
    rows: Vec<RowCode>,
}

/// One row's quantisation: `unit ≈ scale · codes`.
#[derive(Debug, Clone, Copy)]
struct RowCode {
    scale: f32,
    /// `|unit|` and `|unit - scale · codes|`, in f64.
    norm: f64,
    residual: f64,
}

/// A vector's codes and the norms the bound needs.
struct Coded {
    scale: f32,
    codes: Vec<i8>,
    norm: f64,
    residual: f64,
}

fn quantize(v: &[f32]) -> Coded {
    let max = v.iter().fold(0f32, |m, &x| m.max(x.abs()));
    let scale = (f64::from(max) / CODE_MAX) as f32;
    let codes: Vec<i8> = if scale > 0.0 {
        v.iter().map(|&x| (f64::from(x) / f64::from(scale)).round().clamp(-CODE_MAX, CODE_MAX) as i8).collect()
    } else {
        vec![0; v.len()]
    };
    let (mut norm2, mut residual2) = (0f64, 0f64);
    for (&x, &c) in v.iter().zip(&codes) {
        let x = f64::from(x);
        let r = x - f64::from(scale) * f64::from(c);
        norm2 += x * x;
        residual2 += r * r;
    }
    Coded { scale, codes, norm: norm2.sqrt(), residual: residual2.sqrt() }
}

impl PlaceBank {
    pub(crate) fn len(&self) -> usize {
        self.rows.len()
    }

    /// Row `i` as stored (the f32 quotients every similarity multiplies).
    pub(crate) fn row(&self, i: usize) -> &[f32] {
        &self.units[i * self.dim..(i + 1) * self.dim]
    }

    /// Appends a unit row; every row has the first row's length.
    pub(crate) fn push(&mut self, unit: &[f32]) {
        if self.rows.is_empty() {
            self.dim = unit.len();
        }
        assert_eq!(unit.len(), self.dim, "place bank rows have one length");
        let coded = quantize(unit);
        self.units.extend_from_slice(unit);
        self.codes.extend_from_slice(&coded.codes);
        self.rows.push(RowCode { scale: coded.scale, norm: coded.norm, residual: coded.residual });
    }

    /// Every row `j` with `unit_dot(unit, row j) > threshold`, as `(j, similarity)`, in
    /// ascending `j`: what [`Self::linked_exhaustive`] gives, read through the codes.
    #[cfg(test)]
    pub(crate) fn linked(&self, unit: &[f32], threshold: f32) -> Vec<(usize, f32)> {
        self.search(unit, threshold).linked_in(0..self.len())
    }

    /// The search for `unit`'s links, to run over row ranges (see [`PlaceSearch::linked_in`]).
    pub(crate) fn search<'a>(&'a self, unit: &'a [f32], threshold: f32) -> PlaceSearch<'a> {
        let coded = !self.rows.is_empty() && self.dim <= MAX_CODED_DIM && unit.len() == self.dim;
        PlaceSearch { bank: self, unit, threshold, query: coded.then(|| quantize(unit)) }
    }

    /// The straightforward scan: every row's similarity, compared with the threshold.
    #[cfg(test)]
    pub(crate) fn linked_exhaustive(&self, unit: &[f32], threshold: f32) -> Vec<(usize, f32)> {
        let mut sims = vec![0f32; self.len()];
        if self.len() > 0 {
            unit_dot_rows(unit, &self.units, &mut sims);
        }
        sims.into_iter().enumerate().filter(|&(_, s)| s > threshold).collect()
    }
}

/// One new place's search of the bank, by row ranges: the ranges of a partition of the rows
/// give, concatenated, exactly [`PlaceBank::linked`].
pub(crate) struct PlaceSearch<'a> {
    bank: &'a PlaceBank,
    unit: &'a [f32],
    threshold: f32,
    /// The query's codes; None when the rows cannot be coded (then rows are scanned in f32).
    query: Option<Coded>,
}

impl PlaceSearch<'_> {
    /// The rows `j` in `rows` with `unit_dot(unit, row j) > threshold`, as `(j, similarity)`.
    pub(crate) fn linked_in(&self, rows: Range<usize>) -> Vec<(usize, f32)> {
        let bank = self.bank;
        let d = bank.dim;
        let Some(query) = &self.query else {
            let mut sims = vec![0f32; rows.len()];
            if !rows.is_empty() {
                unit_dot_rows(self.unit, &bank.units[rows.start * d..rows.end * d], &mut sims);
            }
            return rows.zip(sims).filter(|&(_, s)| s > self.threshold).collect();
        };
        let mut dots = vec![0i32; rows.len()];
        code_dots(&query.codes, &bank.codes[rows.start * d..rows.end * d], &mut dots);

        let threshold = f64::from(self.threshold);
        // f32::EPSILON is 2^-23: twice the 2^-24 per step of the rounding bound.
        let rounding = (d / 16 + 18) as f64 * f64::from(f32::EPSILON) * query.norm;
        let candidates: Vec<usize> = dots
            .iter()
            .zip(&bank.rows[rows.clone()])
            .zip(rows)
            .filter(|&((&dot, row), _)| {
                let estimate = f64::from(query.scale) * f64::from(row.scale) * f64::from(dot);
                let bound =
                    query.residual * (row.norm + row.residual) + query.norm * row.residual + rounding * row.norm;
                // The relative slack covers the f64 rounding of the estimate and of the bound.
                estimate + bound * (1.0 + 1e-9) + UNDERFLOW > threshold
            })
            .map(|(_, j)| j)
            .collect();
        let mut sims = vec![0f32; candidates.len()];
        unit_dot_selected(self.unit, &bank.units, &candidates, &mut sims);
        candidates.into_iter().zip(sims).filter(|&(_, s)| f64::from(s) > threshold).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::graph::dot::unit_dot;
    use proptest::prelude::*;

    /// `v / max(|v|, 1e-8)` in f32, as the mapper stores its rows.
    fn unit_of(v: &[f32]) -> Vec<f32> {
        let norm = (v.iter().map(|&x| f64::from(x) * f64::from(x)).sum::<f64>().sqrt().max(1e-8)) as f32;
        v.iter().map(|&x| x / norm).collect()
    }

    fn bank_of(rows: &[Vec<f32>]) -> PlaceBank {
        let mut bank = PlaceBank::default();
        for r in rows {
            bank.push(&unit_of(r));
        }
        bank
    }

    /// Vectors around a shared direction, so many similarities sit near any threshold.
    fn clustered(dim: usize, n: usize) -> impl Strategy<Value = Vec<Vec<f32>>> {
        (
            prop::collection::vec(-1f32..1.0, dim),
            prop::collection::vec(prop::collection::vec(-1f32..1.0, dim), n),
            0f32..3.0,
        )
            .prop_map(|(centre, noise, spread)| {
                noise.into_iter().map(|v| centre.iter().zip(v).map(|(&c, e)| c + spread * e).collect()).collect()
            })
    }

    proptest! {
        #[test]
        fn coded_search_finds_exactly_the_exhaustive_edges(
            (rows, query) in (1usize..80, 1usize..40).prop_flat_map(|(dim, n)| (clustered(dim, n), prop::collection::vec(-1f32..1.0, dim))),
            threshold in -1f32..1.0,
        ) {
            let bank = bank_of(&rows);
            let q = unit_of(&query);
            let fast = bank.linked(&q, threshold);
            let slow = bank.linked_exhaustive(&q, threshold);
            prop_assert_eq!(fast.len(), slow.len());
            for (f, s) in fast.iter().zip(&slow) {
                prop_assert_eq!((f.0, f.1.to_bits()), (s.0, s.1.to_bits()));
            }
        }
    }

    #[test]
    fn thresholds_at_the_exact_similarity_are_decided_like_the_scan() {
        // A threshold equal to a similarity must exclude it (strict >), and one ulp below
        // must include it: the margin must never drop a row the scan keeps.
        let rows: Vec<Vec<f32>> =
            (0..50).map(|i| (0..96).map(|k| ((i * 7 + k * 3) % 11) as f32 - 5.0).collect()).collect();
        let bank = bank_of(&rows);
        let q = bank.row(3).to_vec();
        for j in 0..bank.len() {
            let s = unit_dot(&q, bank.row(j));
            for t in [s, f32::from_bits(s.to_bits().wrapping_sub(1)), s.next_up()] {
                assert_eq!(bank.linked(&q, t), bank.linked_exhaustive(&q, t), "row {j} threshold {t}");
            }
        }
    }

    #[test]
    fn searches_by_row_ranges_join_into_the_whole_search() {
        let rows: Vec<Vec<f32>> =
            (0..40).map(|i| (0..24).map(|k| ((i * 5 + k * 7) % 13) as f32 - 6.0).collect()).collect();
        let bank = bank_of(&rows);
        for (q, t) in [(unit_of(&rows[4]), 0.1f32), (unit_of(&rows[9]), -0.2), (vec![0.0; 24], -0.5)] {
            let search = bank.search(&q, t);
            let pieces: Vec<(usize, f32)> =
                [0..0, 0..7, 7..8, 8..31, 31..40].into_iter().flat_map(|r| search.linked_in(r)).collect();
            assert_eq!(pieces, bank.linked_exhaustive(&q, t));
        }
    }

    #[test]
    fn zero_and_tiny_vectors_are_handled() {
        let rows = vec![vec![0.0; 20], vec![1e-30; 20], vec![1e-3; 20], (0..20).map(|k| k as f32).collect()];
        let bank = bank_of(&rows);
        for q in &rows {
            let u = unit_of(q);
            for t in [-1.0, -1e-9, 0.0, 1e-9, 0.5, 0.999_999] {
                assert_eq!(bank.linked(&u, t), bank.linked_exhaustive(&u, t));
            }
        }
    }
}
