//! Rectangular linear sum assignment with the exact semantics of
//! `scipy.optimize.linear_sum_assignment` (scipy >= 1.4).
//!
//! The published mapper and evaluator both call scipy, and with ties (identical boxes,
//! equal similarities, zero scores) several optimal assignments exist. Reproducing the
//! published numbers therefore needs scipy's particular optimum, not just any optimum, so
//! this is a line-by-line port of scipy's shortest augmenting path solver (Crouse 2016,
//! `rectangular_lsap.cpp`): same transposition rule, same column scan order, same
//! tie-breaking rule, same dual updates.

use thiserror::Error;

/// Why an assignment could not be computed.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum AssignmentError {
    #[error("cost matrix has {len} entries, expected {nrows} x {ncols} = {}", nrows * ncols)]
    ShapeMismatch { len: usize, nrows: usize, ncols: usize },
    #[error("cost matrix entry ({row}, {col}) is not finite: {value}")]
    NonFinite { row: usize, col: usize, value: f64 },
}

/// Solves the assignment problem for a row-major `nrows x ncols` cost matrix.
///
/// Returns `min(nrows, ncols)` pairs `(row, col)` sorted by row, like scipy's
/// `(row_ind, col_ind)`. With `maximize` the total is maximised instead of minimised.
/// Non-finite entries are rejected (scipy accepts `+inf` as "forbidden"; the callers here
/// never need that and a non-finite similarity always means a bug upstream).
pub fn linear_sum_assignment(
    cost: &[f64],
    nrows: usize,
    ncols: usize,
    maximize: bool,
) -> Result<Vec<(usize, usize)>, AssignmentError> {
    if cost.len() != nrows * ncols {
        return Err(AssignmentError::ShapeMismatch { len: cost.len(), nrows, ncols });
    }
    if let Some(k) = cost.iter().position(|c| !c.is_finite()) {
        return Err(AssignmentError::NonFinite { row: k / ncols, col: k % ncols, value: cost[k] });
    }
    if nrows == 0 || ncols == 0 {
        return Ok(Vec::new());
    }

    // scipy solves the wide problem; a tall matrix is transposed first.
    let transpose = ncols < nrows;
    let (nr, nc) = if transpose { (ncols, nrows) } else { (nrows, ncols) };
    let sign = if maximize { -1.0 } else { 1.0 };
    let mut work = vec![0.0; nr * nc];
    for i in 0..nrows {
        for j in 0..ncols {
            let value = sign * cost[i * ncols + j];
            if transpose {
                work[j * nc + i] = value;
            } else {
                work[i * nc + j] = value;
            }
        }
    }

    let col4row = ShortestAugmentingPath::new(&work, nr, nc).solve();

    let mut pairs: Vec<(usize, usize)> = if transpose {
        // Rows of the transposed problem are the original columns.
        col4row.iter().enumerate().map(|(c, &r)| (r, c)).collect()
    } else {
        col4row.iter().enumerate().map(|(r, &c)| (r, c)).collect()
    };
    // scipy argsorts by original row; rows are distinct, so a stable sort agrees.
    pairs.sort_by_key(|&(r, _)| r);
    Ok(pairs)
}

/// State of scipy's solver for a wide (`nr <= nc`) finite cost matrix.
struct ShortestAugmentingPath<'a> {
    cost: &'a [f64],
    nr: usize,
    nc: usize,
    u: Vec<f64>,
    v: Vec<f64>,
    shortest_path_costs: Vec<f64>,
    path: Vec<usize>,
    col4row: Vec<usize>,
    row4col: Vec<Option<usize>>,
    sr: Vec<bool>,
    sc: Vec<bool>,
    remaining: Vec<usize>,
}

impl<'a> ShortestAugmentingPath<'a> {
    fn new(cost: &'a [f64], nr: usize, nc: usize) -> Self {
        Self {
            cost,
            nr,
            nc,
            u: vec![0.0; nr],
            v: vec![0.0; nc],
            shortest_path_costs: vec![f64::INFINITY; nc],
            path: vec![usize::MAX; nc],
            col4row: vec![usize::MAX; nr],
            row4col: vec![None; nc],
            sr: vec![false; nr],
            sc: vec![false; nc],
            remaining: vec![0; nc],
        }
    }

    fn solve(mut self) -> Vec<usize> {
        for cur_row in 0..self.nr {
            let (sink, min_val) = self.augmenting_path(cur_row);

            // Dual update, in scipy's order (it affects rounding, hence later ties).
            self.u[cur_row] += min_val;
            for i in 0..self.nr {
                if self.sr[i] && i != cur_row {
                    self.u[i] += min_val - self.shortest_path_costs[self.col4row[i]];
                }
            }
            for j in 0..self.nc {
                if self.sc[j] {
                    self.v[j] -= min_val - self.shortest_path_costs[j];
                }
            }

            // Flip the alternating path ending at the sink.
            let mut j = sink;
            loop {
                let i = self.path[j];
                self.row4col[j] = Some(i);
                std::mem::swap(&mut self.col4row[i], &mut j);
                if i == cur_row {
                    break;
                }
            }
        }
        self.col4row
    }

    /// Dijkstra-like search from `start` to the nearest free column; returns (sink, length).
    fn augmenting_path(&mut self, start: usize) -> (usize, f64) {
        let nc = self.nc;
        let mut min_val = 0.0;
        let mut num_remaining = nc;
        // Reverse order makes a constant matrix solve to the identity (scipy #11602).
        for (it, slot) in self.remaining.iter_mut().enumerate() {
            *slot = nc - it - 1;
        }
        self.sr.fill(false);
        self.sc.fill(false);
        self.shortest_path_costs.fill(f64::INFINITY);

        let mut i = start;
        loop {
            let mut index = usize::MAX;
            let mut lowest = f64::INFINITY;
            self.sr[i] = true;

            for it in 0..num_remaining {
                let j = self.remaining[it];
                let r = min_val + self.cost[i * nc + j] - self.u[i] - self.v[j];
                if r < self.shortest_path_costs[j] {
                    self.path[j] = i;
                    self.shortest_path_costs[j] = r;
                }
                // Among equally short columns prefer a free one: it ends the search.
                let spc = self.shortest_path_costs[j];
                if spc < lowest || (spc == lowest && self.row4col[j].is_none()) {
                    lowest = spc;
                    index = it;
                }
            }

            // Finite costs on a wide matrix always leave a reachable free column.
            min_val = lowest;
            let j = self.remaining[index];
            self.sc[j] = true;
            num_remaining -= 1;
            self.remaining[index] = self.remaining[num_remaining];
            match self.row4col[j] {
                None => return (j, min_val),
                Some(row) => i = row,
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn constant_matrix_gives_identity() {
        let pairs = linear_sum_assignment(&[1.0; 9], 3, 3, false).unwrap();
        assert_eq!(pairs, vec![(0, 0), (1, 1), (2, 2)]);
    }

    #[test]
    fn tall_matrix_returns_pairs_sorted_by_row() {
        // Column 0 is cheapest for row 2, column 1 for row 0.
        let cost = [5.0, 1.0, 9.0, 9.0, 0.0, 9.0];
        let pairs = linear_sum_assignment(&cost, 3, 2, false).unwrap();
        assert_eq!(pairs, vec![(0, 1), (2, 0)]);
    }

    #[test]
    fn maximize_picks_largest_total() {
        let cost = [0.1, 0.9, 0.8, 0.2];
        assert_eq!(linear_sum_assignment(&cost, 2, 2, true).unwrap(), vec![(0, 1), (1, 0)]);
        assert_eq!(linear_sum_assignment(&cost, 2, 2, false).unwrap(), vec![(0, 0), (1, 1)]);
    }

    /// Tie cases whose expected pairs came from scipy 1.17.1
    /// (`scipy.optimize.linear_sum_assignment(np.array(cost, dtype=float), maximize=...)`).
    #[test]
    fn tie_breaking_matches_scipy() {
        type Case = (&'static [&'static [f64]], bool, &'static [(usize, usize)]);
        let cases: [Case; 8] = [
            (&[&[0.0, 0.0, 0.0], &[0.0, 0.0, 0.0]], false, &[(0, 0), (1, 1)]),
            (&[&[1.0, 1.0], &[1.0, 1.0], &[1.0, 1.0]], false, &[(0, 0), (1, 1)]),
            (&[&[0.0, 0.5, 0.0], &[0.5, 0.0, 0.5], &[0.0, 0.0, 0.0]], false, &[(0, 0), (1, 1), (2, 2)]),
            (&[&[1.0, 0.0, 1.0, 0.0], &[0.0, 1.0, 0.0, 1.0], &[1.0, 1.0, 0.0, 0.0]], true, &[(0, 0), (1, 3), (2, 1)]),
            (
                &[&[0.5, 0.5, 1.0], &[0.5, 0.5, 1.0], &[1.0, 0.5, 0.5], &[0.0, 0.0, 0.0]],
                true,
                &[(0, 1), (1, 2), (2, 0)],
            ),
            (
                &[&[0.0, 1.0, 0.5, 0.5, 1.0], &[1.0, 0.0, 0.5, 0.0, 1.0], &[0.5, 0.5, 0.5, 0.5, 0.5]],
                false,
                &[(0, 0), (1, 1), (2, 2)],
            ),
            (&[&[0.0, 0.0], &[0.0, 1.0], &[1.0, 0.0], &[0.0, 0.0], &[1.0, 1.0]], true, &[(1, 1), (2, 0)]),
            (
                &[
                    &[1.0, 1.0, 0.0, 0.0, 1.0, 0.0],
                    &[0.0, 1.0, 1.0, 0.0, 0.0, 1.0],
                    &[1.0, 0.0, 1.0, 1.0, 0.0, 0.0],
                    &[0.0, 0.0, 0.0, 1.0, 1.0, 1.0],
                    &[1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
                ],
                false,
                &[(0, 3), (1, 0), (2, 1), (3, 2), (4, 4)],
            ),
        ];
        for (rows, maximize, expected) in cases {
            let cost: Vec<f64> = rows.iter().flat_map(|r| r.iter().copied()).collect();
            let got = linear_sum_assignment(&cost, rows.len(), rows[0].len(), maximize).unwrap();
            assert_eq!(got, expected, "{rows:?} maximize={maximize}");
        }
    }

    /// Best total over every injective assignment of the smaller side.
    fn brute_force(cost: &[f64], nrows: usize, ncols: usize, maximize: bool) -> f64 {
        fn go(
            cost: &[f64],
            nrows: usize,
            ncols: usize,
            row: usize,
            used: &mut Vec<bool>,
            transpose: bool,
            maximize: bool,
        ) -> f64 {
            let (outer, inner) = if transpose { (ncols, nrows) } else { (nrows, ncols) };
            if row == outer {
                return 0.0;
            }
            let mut best = if maximize { f64::NEG_INFINITY } else { f64::INFINITY };
            for k in 0..inner {
                if used[k] {
                    continue;
                }
                used[k] = true;
                let c = if transpose { cost[k * ncols + row] } else { cost[row * ncols + k] };
                let total = c + go(cost, nrows, ncols, row + 1, used, transpose, maximize);
                best = if maximize { best.max(total) } else { best.min(total) };
                used[k] = false;
            }
            best
        }
        let transpose = ncols < nrows;
        let inner = nrows.max(ncols);
        go(cost, nrows, ncols, 0, &mut vec![false; inner], transpose, maximize)
    }

    fn matrix(values: &'static [f64]) -> impl proptest::strategy::Strategy<Value = (usize, usize, Vec<f64>)> {
        use proptest::prelude::*;
        (1usize..=5, 1usize..=6).prop_flat_map(move |(r, c)| {
            (Just(r), Just(c), proptest::collection::vec(proptest::sample::select(values), r * c))
        })
    }

    fn check_optimal(
        r: usize,
        c: usize,
        cost: &[f64],
        maximize: bool,
    ) -> Result<(), proptest::test_runner::TestCaseError> {
        use proptest::prelude::*;
        let pairs = linear_sum_assignment(cost, r, c, maximize).unwrap();
        prop_assert_eq!(pairs.len(), r.min(c));
        prop_assert!(pairs.windows(2).all(|w| w[0].0 < w[1].0), "rows sorted and distinct");
        let mut cols: Vec<usize> = pairs.iter().map(|p| p.1).collect();
        cols.sort_unstable();
        cols.dedup();
        prop_assert_eq!(cols.len(), pairs.len(), "columns distinct");
        let total: f64 = pairs.iter().map(|&(i, j)| cost[i * c + j]).sum();
        let best = brute_force(cost, r, c, maximize);
        prop_assert!((total - best).abs() < 1e-9, "total {} vs brute force {}", total, best);
        Ok(())
    }

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(2000))]

        #[test]
        fn optimal_with_many_ties((r, c, cost) in matrix(&[0.0, 0.5, 1.0]), maximize: bool) {
            check_optimal(r, c, &cost, maximize)?;
        }

        #[test]
        fn optimal_on_general_values(
            (r, c, cost) in matrix(&[-2.5, -1.0, 0.0, 0.1, 0.3, 0.7, 1.0, 3.25, 10.0]),
            maximize: bool,
        ) {
            check_optimal(r, c, &cost, maximize)?;
        }
    }

    #[test]
    fn empty_and_invalid_inputs() {
        assert!(linear_sum_assignment(&[], 0, 4, false).unwrap().is_empty());
        assert!(linear_sum_assignment(&[], 3, 0, true).unwrap().is_empty());
        assert!(matches!(
            linear_sum_assignment(&[0.0, f64::NAN], 1, 2, false),
            Err(AssignmentError::NonFinite { row: 0, col: 1, .. })
        ));
        assert!(matches!(linear_sum_assignment(&[f64::INFINITY], 1, 1, false), Err(AssignmentError::NonFinite { .. })));
        assert!(matches!(
            linear_sum_assignment(&[0.0; 5], 2, 3, false),
            Err(AssignmentError::ShapeMismatch { len: 5, .. })
        ));
    }
}
