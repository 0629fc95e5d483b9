//! The mapper's dot-product kernels.
//!
//! [`unit_dot`] fixes the arithmetic of every similarity (16 f32 lanes, products and sums
//! rounded separately, lanes summed in f64). The batched kernels here compute exactly that
//! per pair, bit for bit, only faster: on x86-64 the 16 lanes are one AVX-512 register or
//! two AVX2 ones (picked at run time; the portable loop is what other machines run) and
//! several rows share one pass over the query, so its loads and the loop are paid once per
//! 4 rows.
//!
//! [`code_dots`] is the integer part of the place prefilter (see
//! [`crate::graph::place_bank`]): exact i32 sums, so any order of summation gives the same.

/// Lanes of [`unit_dot`]'s accumulator: part of the arithmetic, not a tuning knob.
const LANES: usize = 16;

/// [`crate::graph::mapper::normalized_dot`] of two vectors already divided by their norms:
/// the same products in the same lanes and the same final sum, so bit for bit the same
/// similarity.
#[inline]
pub(crate) fn unit_dot(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if let Some(isa) = x86::Isa::detect() {
        return isa.dot1(a, b, &[]);
    }
    unit_dot_body(a, b)
}

#[inline(always)]
fn unit_dot_body(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let (ca, cb) = (a.chunks_exact(LANES), b.chunks_exact(LANES));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (xa, xb) in ca.zip(cb) {
        for l in 0..LANES {
            acc[l] += xa[l] * xb[l];
        }
    }
    finish(&acc, ra, rb)
}

/// The lanes summed in f64, plus the products past the last full group of lanes.
#[inline(always)]
fn finish(acc: &[f32; LANES], ra: &[f32], rb: &[f32]) -> f32 {
    finish_sum(acc.iter().map(|&v| f64::from(v)).sum::<f64>(), ra, rb)
}

/// What an empty f64 `sum()` starts from (its neutral element, -0.0 in current Rust), so a
/// hand-written running sum of the lanes is the iterator's bit for bit.
#[inline(always)]
fn sum_start() -> f64 {
    std::iter::empty::<f64>().sum()
}

/// [`finish`] after its lane sum.
#[inline(always)]
fn finish_sum(lanes: f64, ra: &[f32], rb: &[f32]) -> f32 {
    let mut tail = 0f32;
    for (&x, &y) in ra.iter().zip(rb) {
        tail += x * y;
    }
    (lanes + f64::from(tail)) as f32
}

/// `out[j] = unit_dot(a, row j)` for the `out.len()` rows of `a.len()` values in `rows`.
pub(crate) fn unit_dot_rows(a: &[f32], rows: &[f32], out: &mut [f32]) {
    let d = a.len();
    assert!(d > 0 && rows.len() == d * out.len(), "rows are {} x {d}", out.len());
    #[cfg(target_arch = "x86_64")]
    if let Some(isa) = x86::Isa::detect() {
        let mut quads = rows.chunks_exact(4 * d);
        let mut outs = out.chunks_exact_mut(4);
        for (q, o) in (&mut quads).zip(&mut outs) {
            let r: [&[f32]; 4] = std::array::from_fn(|i| &q[i * d..(i + 1) * d]);
            o.copy_from_slice(&isa.dot4(a, r, &[]));
        }
        for (row, o) in quads.remainder().chunks_exact(d).zip(outs.into_remainder()) {
            *o = isa.dot1(a, row, &[]);
        }
        return;
    }
    for (row, o) in rows.chunks_exact(d).zip(out) {
        *o = unit_dot_body(a, row);
    }
}

/// `out[q] = unit_dot(queries[q], row)`; every query has `row.len()` values. `ahead` is the
/// row the caller passes next (or empty), fetched into cache meanwhile.
pub(crate) fn unit_dot_queries(queries: &[Vec<f32>], row: &[f32], ahead: &[f32], out: &mut [f32]) {
    assert!(queries.len() == out.len() && queries.iter().all(|q| q.len() == row.len()));
    #[cfg(target_arch = "x86_64")]
    if let Some(isa) = x86::Isa::detect() {
        let mut quads = queries.chunks_exact(4);
        let mut outs = out.chunks_exact_mut(4);
        for (q, o) in (&mut quads).zip(&mut outs) {
            // unit_dot is symmetric bit for bit (IEEE products commute), so the row can lead.
            o.copy_from_slice(&isa.dot4(row, [&q[0], &q[1], &q[2], &q[3]], ahead));
        }
        for (q, o) in quads.remainder().iter().zip(outs.into_remainder()) {
            *o = isa.dot1(q, row, ahead);
        }
        return;
    }
    for (q, o) in queries.iter().zip(out) {
        *o = unit_dot_body(q, row);
    }
}

/// `out[i] = unit_dot(a, row selected[i])` of the rows of `a.len()` values in `rows`: a few
/// rows scattered through a large bank, each fetched into cache while the one two before
/// it is computed.
pub(crate) fn unit_dot_selected(a: &[f32], rows: &[f32], selected: &[usize], out: &mut [f32]) {
    let d = a.len();
    assert!(d > 0 && selected.len() == out.len() && selected.iter().all(|&j| (j + 1) * d <= rows.len()));
    let row = |j: usize| &rows[j * d..(j + 1) * d];
    #[cfg(target_arch = "x86_64")]
    if let Some(isa) = x86::Isa::detect() {
        for (i, (&j, o)) in selected.iter().zip(out.iter_mut()).enumerate() {
            let ahead = selected.get(i + 2).map_or(&[][..], |&k| row(k));
            *o = isa.dot1(a, row(j), ahead);
        }
        return;
    }
    for (&j, o) in selected.iter().zip(out) {
        *o = unit_dot_body(a, row(j));
    }
}

/// `out[j] = query · codes row j` (exact, in i32) for the rows of `query.len()` codes.
/// Codes are in [-127, 127] and the caller keeps `query.len() * 255 * 127` below
/// `i32::MAX`, so no sum can overflow.
pub(crate) fn code_dots(query: &[i8], codes: &[i8], out: &mut [i32]) {
    assert!(!query.is_empty() && codes.len() == query.len() * out.len());
    #[cfg(target_arch = "x86_64")]
    {
        if crate::model::kernels::cpu::has_avx512_vnni() {
            // SAFETY: the CPU has AVX-512F, BW and VNNI (BW implies F).
            return unsafe { x86::code_dots_vnni(query, codes, out) };
        }
        if crate::model::kernels::cpu::has_avx512bw() {
            // SAFETY: the CPU has AVX-512F and AVX-512BW (BW implies F).
            return unsafe { x86::code_dots_avx512(query, codes, out) };
        }
        if crate::model::kernels::cpu::has_avx2() {
            // SAFETY: the CPU has AVX2.
            return unsafe { x86::code_dots_avx2(query, codes, out) };
        }
    }
    code_dots_body(query, codes, out)
}

#[inline(always)]
fn code_dots_body(query: &[i8], codes: &[i8], out: &mut [i32]) {
    for (row, o) in codes.chunks_exact(query.len()).zip(out.iter_mut()) {
        *o = row.iter().zip(query).map(|(&c, &p)| i32::from(c) * i32::from(p)).sum();
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    /// A SIMD width of the f32 kernels that this CPU runs; both give
    /// [`super::unit_dot_body`]'s bits. Made only by [`Isa::detect`] and [`Isa::all`],
    /// which check the CPU, so holding one is the proof that its kernel may run.
    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    pub(super) struct Isa(Width);

    #[derive(Clone, Copy, Debug, PartialEq, Eq)]
    enum Width {
        /// The 16 lanes in one register.
        Avx512,
        /// The 16 lanes in two registers (lanes 0-7 and 8-15): the CPUs without AVX-512.
        Avx2,
    }

    impl Width {
        const WIDEST_FIRST: [Width; 2] = [Width::Avx512, Width::Avx2];

        fn on_this_cpu(self) -> bool {
            match self {
                Width::Avx512 => crate::model::kernels::cpu::has_avx512f(),
                Width::Avx2 => crate::model::kernels::cpu::has_avx2(),
            }
        }
    }

    impl Isa {
        /// The widest this CPU has, if any (no allocation: callers ask per vector pair).
        #[inline]
        pub(super) fn detect() -> Option<Isa> {
            Width::WIDEST_FIRST.into_iter().find(|w| w.on_this_cpu()).map(Isa)
        }

        /// Every width this CPU has, widest first (AVX-512 CPUs have AVX2 too), for tests.
        #[cfg(test)]
        pub(super) fn all() -> Vec<Isa> {
            Width::WIDEST_FIRST.into_iter().filter(|w| w.on_this_cpu()).map(Isa).collect()
        }

        /// [`super::unit_dot_body`] of `a` and `b`. `ahead` (the vector the caller reads
        /// next, or empty) is prefetched one cache line a step, so that rows scattered in
        /// memory arrive before they are needed.
        pub(super) fn dot1(self, a: &[f32], b: &[f32], ahead: &[f32]) -> f32 {
            let [s] = self.dots([b], a, ahead);
            s
        }

        /// [`Isa::dot1`] of `a` with four vectors, in one pass over `a`.
        pub(super) fn dot4(self, a: &[f32], b: [&[f32]; 4], ahead: &[f32]) -> [f32; 4] {
            self.dots(b, a, ahead)
        }

        fn dots<const R: usize>(self, b: [&[f32]; R], a: &[f32], ahead: &[f32]) -> [f32; R] {
            match self.0 {
                // SAFETY: an `Isa` exists only for a width the CPU was found to have.
                Width::Avx512 => unsafe { dots_avx512::<R>(a, b, ahead) },
                // SAFETY: as above.
                Width::Avx2 => unsafe { dots_avx2::<R>(a, b, ahead) },
            }
        }
    }

    /// The same multiply, then add, per lane (Rust never fuses them), then the same
    /// [`super::finish`], with the 16 lanes in one register.
    #[target_feature(enable = "avx512f")]
    unsafe fn dots_avx512<const R: usize>(a: &[f32], b: [&[f32]; R], ahead: &[f32]) -> [f32; R] {
        const LANES: usize = super::LANES;
        let d = a.len();
        let b = b.map(|r| &r[..d]);
        let body = d - d % LANES;
        let prefetch = ahead.len() >= d;
        let ahead = ahead.as_ptr();
        let mut acc = [_mm512_setzero_ps(); R];
        for c in (0..body).step_by(LANES) {
            if prefetch {
                // A hint only: it never faults, and `ahead` has d values.
                _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(c).cast());
            }
            // SAFETY: c + LANES <= body <= d, the length of `a` and of every `b[r]`.
            let x = unsafe { _mm512_loadu_ps(a.as_ptr().add(c)) };
            for r in 0..R {
                let y = unsafe { _mm512_loadu_ps(b[r].as_ptr().add(c)) };
                acc[r] = _mm512_add_ps(acc[r], _mm512_mul_ps(x, y));
            }
        }
        let mut lanes = [[0f32; LANES]; R];
        for r in 0..R {
            // SAFETY: `lanes[r]` holds 16 f32.
            unsafe { _mm512_storeu_ps(lanes[r].as_mut_ptr(), acc[r]) };
        }
        finish_rows(&lanes, a, b, body)
    }

    /// [`dots_avx512`] with lanes 0-7 and 8-15 of each accumulator in two AVX2 registers:
    /// every lane sees the same products and adds, so the same bits.
    #[target_feature(enable = "avx2")]
    unsafe fn dots_avx2<const R: usize>(a: &[f32], b: [&[f32]; R], ahead: &[f32]) -> [f32; R] {
        const LANES: usize = super::LANES;
        let d = a.len();
        let b = b.map(|r| &r[..d]);
        let body = d - d % LANES;
        let prefetch = ahead.len() >= d;
        let ahead = ahead.as_ptr();
        let mut lo = [_mm256_setzero_ps(); R];
        let mut hi = [_mm256_setzero_ps(); R];
        for c in (0..body).step_by(LANES) {
            if prefetch {
                // A hint only: it never faults, and `ahead` has d values.
                _mm_prefetch::<_MM_HINT_T0>(ahead.wrapping_add(c).cast());
            }
            // SAFETY: c + LANES <= body <= d, the length of `a` and of every `b[r]`.
            let (x0, x1) = unsafe { (_mm256_loadu_ps(a.as_ptr().add(c)), _mm256_loadu_ps(a.as_ptr().add(c + 8))) };
            for r in 0..R {
                let (y0, y1) =
                    unsafe { (_mm256_loadu_ps(b[r].as_ptr().add(c)), _mm256_loadu_ps(b[r].as_ptr().add(c + 8))) };
                lo[r] = _mm256_add_ps(lo[r], _mm256_mul_ps(x0, y0));
                hi[r] = _mm256_add_ps(hi[r], _mm256_mul_ps(x1, y1));
            }
        }
        let mut lanes = [[0f32; LANES]; R];
        for r in 0..R {
            // SAFETY: `lanes[r]` holds 16 f32: 8 from each register.
            unsafe {
                _mm256_storeu_ps(lanes[r].as_mut_ptr(), lo[r]);
                _mm256_storeu_ps(lanes[r].as_mut_ptr().add(8), hi[r]);
            }
        }
        finish_rows(&lanes, a, b, body)
    }

    /// super::finish's sums, lane by lane in the same order, with the R rows' chains
    /// interleaved: R sequential chains of 16 dependent adds took as long as the products.
    #[inline(always)]
    fn finish_rows<const R: usize>(
        lanes: &[[f32; super::LANES]; R],
        a: &[f32],
        b: [&[f32]; R],
        body: usize,
    ) -> [f32; R] {
        let mut sums = [super::sum_start(); R];
        #[allow(clippy::needless_range_loop)] // the lane loop outside is the point: R chains at once
        for l in 0..super::LANES {
            for r in 0..R {
                sums[r] += f64::from(lanes[r][l]);
            }
        }
        std::array::from_fn(|r| super::finish_sum(sums[r], &a[body..], &b[r][body..]))
    }

    /// 32 codes a step: sign-extended to i16, multiplied by the widened query and summed in
    /// pairs to i32 (`vpmaddwd`).
    #[target_feature(enable = "avx512f,avx512bw")]
    pub(super) unsafe fn code_dots_avx512(query: &[i8], codes: &[i8], out: &mut [i32]) {
        const STEP: usize = 32;
        let d = query.len();
        let body = d - d % STEP;
        let wide: Vec<i16> = query.iter().map(|&p| i16::from(p)).collect();
        for (row, o) in codes.chunks_exact(d).zip(out.iter_mut()) {
            let mut acc = _mm512_setzero_si512();
            for c in (0..body).step_by(STEP) {
                // SAFETY: c + STEP <= body <= d, the length of `row` and of `wide`.
                let (q, p) = unsafe {
                    (
                        _mm512_cvtepi8_epi16(_mm256_loadu_si256(row.as_ptr().add(c).cast())),
                        _mm512_loadu_si512(wide.as_ptr().add(c).cast()),
                    )
                };
                acc = _mm512_add_epi32(acc, _mm512_madd_epi16(p, q));
            }
            *o = _mm512_reduce_add_epi32(acc) + tail_dot(&query[body..], &row[body..]);
        }
    }

    /// 64 codes a step with `vpdpbusd` (unsigned x signed bytes, four products to each i32):
    /// the query's magnitudes are the unsigned side and its signs are moved onto the codes
    /// (negated where the query is negative; codes are never -128, so that cannot wrap).
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub(super) unsafe fn code_dots_vnni(query: &[i8], codes: &[i8], out: &mut [i32]) {
        const STEP: usize = 64;
        let d = query.len();
        let body = d - d % STEP;
        let magnitude: Vec<u8> = query[..body].iter().map(|p| p.unsigned_abs()).collect();
        let negative: Vec<__mmask64> = query[..body]
            .chunks_exact(STEP)
            .map(|c| c.iter().enumerate().fold(0u64, |m, (i, &p)| m | (u64::from(p < 0) << i)))
            .collect();
        let zero = _mm512_setzero_si512();
        for (row, o) in codes.chunks_exact(d).zip(out.iter_mut()) {
            let mut acc = _mm512_setzero_si512();
            for (step, &neg) in negative.iter().enumerate() {
                let c = step * STEP;
                // Four rows ahead, a line a step; a hint only, which never faults past the end.
                _mm_prefetch::<_MM_HINT_T0>(row.as_ptr().wrapping_add(4 * d + c).cast());
                // SAFETY: c + STEP <= body <= d, the length of `row`, and `magnitude` has body bytes.
                let (q, p) = unsafe {
                    (
                        _mm512_loadu_si512(row.as_ptr().add(c).cast()),
                        _mm512_loadu_si512(magnitude.as_ptr().add(c).cast()),
                    )
                };
                let signed = _mm512_mask_sub_epi8(q, neg, zero, q);
                acc = _mm512_dpbusd_epi32(acc, p, signed);
            }
            *o = _mm512_reduce_add_epi32(acc) + tail_dot(&query[body..], &row[body..]);
        }
    }

    /// 32 codes a step without AVX-512: the query's signs moved onto the codes
    /// (`vpsignb`; codes are never -128, so negating cannot wrap), multiplied by its
    /// magnitudes and summed in pairs to i16 (`vpmaddubsw`: at most 2 * 127 * 127, so it
    /// never saturates), then in pairs to i32 (`vpmaddwd` by ones). Exact, like the others.
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn code_dots_avx2(query: &[i8], codes: &[i8], out: &mut [i32]) {
        const STEP: usize = 32;
        let d = query.len();
        let body = d - d % STEP;
        let magnitude: Vec<u8> = query[..body].iter().map(|p| p.unsigned_abs()).collect();
        let ones = _mm256_set1_epi16(1);
        for (row, o) in codes.chunks_exact(d).zip(out.iter_mut()) {
            let mut acc = _mm256_setzero_si256();
            for c in (0..body).step_by(STEP) {
                // Four rows ahead, half a line a step; a hint only, which never faults.
                _mm_prefetch::<_MM_HINT_T0>(row.as_ptr().wrapping_add(4 * d + c).cast());
                // SAFETY: c + STEP <= body <= d, the length of `row` and of `query`, and
                // `magnitude` has body bytes.
                let (codes, signs, p) = unsafe {
                    (
                        _mm256_loadu_si256(row.as_ptr().add(c).cast()),
                        _mm256_loadu_si256(query.as_ptr().add(c).cast()),
                        _mm256_loadu_si256(magnitude.as_ptr().add(c).cast()),
                    )
                };
                let pairs = _mm256_maddubs_epi16(p, _mm256_sign_epi8(codes, signs));
                acc = _mm256_add_epi32(acc, _mm256_madd_epi16(pairs, ones));
            }
            let half = _mm_add_epi32(_mm256_castsi256_si128(acc), _mm256_extracti128_si256::<1>(acc));
            let quarter = _mm_add_epi32(half, _mm_unpackhi_epi64(half, half));
            let sum = _mm_cvtsi128_si32(_mm_add_epi32(quarter, _mm_shuffle_epi32::<0b01>(quarter)));
            *o = sum + tail_dot(&query[body..], &row[body..]);
        }
    }

    fn tail_dot(query: &[i8], row: &[i8]) -> i32 {
        row.iter().zip(query).map(|(&c, &p)| i32::from(c) * i32::from(p)).sum()
    }
}

/// Reproducible values in [-1, 1) (xorshift), for the graph module's tests.
#[cfg(test)]
pub(crate) fn test_stream(seed: u64) -> impl FnMut() -> f32 {
    let mut s = seed | 1;
    move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn batched_kernels_match_unit_dot_bit_for_bit() {
        let mut next = test_stream(7);
        for d in [1, 3, 15, 16, 17, 33, 64, 100, 1024, 1031] {
            for n in [0, 1, 3, 4, 5, 9] {
                let a: Vec<f32> = (0..d).map(|_| next() * 0.3).collect();
                let rows: Vec<f32> = (0..n * d).map(|_| next() * 0.05).collect();
                let mut out = vec![0f32; n];
                unit_dot_rows(&a, &rows, &mut out);
                let queries: Vec<Vec<f32>> = rows.chunks_exact(d).map(<[f32]>::to_vec).collect();
                let mut by_query = vec![0f32; n];
                unit_dot_queries(&queries, &a, &rows, &mut by_query);
                let picked: Vec<usize> = (0..n).rev().step_by(2).collect();
                let mut selected = vec![0f32; picked.len()];
                unit_dot_selected(&a, &rows, &picked, &mut selected);
                for (&j, s) in picked.iter().zip(&selected) {
                    assert_eq!(s.to_bits(), out[j].to_bits(), "selected d {d} n {n} j {j}");
                }
                for j in 0..n {
                    let want = unit_dot(&a, &rows[j * d..(j + 1) * d]).to_bits();
                    assert_eq!(out[j].to_bits(), want, "rows d {d} n {n} j {j}");
                    assert_eq!(by_query[j].to_bits(), want, "queries d {d} n {n} j {j}");
                }
                // The portable body is what machines without AVX2 run.
                for j in 0..n {
                    let portable = unit_dot_body(&a, &rows[j * d..(j + 1) * d]);
                    assert_eq!(portable.to_bits(), out[j].to_bits(), "portable d {d} n {n} j {j}");
                }
                // Every SIMD width this CPU has, whichever `detect` picked.
                #[cfg(target_arch = "x86_64")]
                for isa in x86::Isa::all() {
                    for (j, row) in rows.chunks_exact(d).enumerate() {
                        assert_eq!(isa.dot1(&a, row, &[]).to_bits(), out[j].to_bits(), "{isa:?} d {d} n {n} j {j}");
                    }
                    for (q, quad) in rows.chunks_exact(4 * d).enumerate() {
                        let r: [&[f32]; 4] = std::array::from_fn(|i| &quad[i * d..(i + 1) * d]);
                        let got = isa.dot4(&a, r, &rows);
                        for i in 0..4 {
                            assert_eq!(got[i].to_bits(), out[4 * q + i].to_bits(), "{isa:?} dot4 d {d} n {n}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn lane_sums_keep_signed_zeros_and_inexact_orders_of_the_scan() {
        // Signed-zero products, and lanes of wildly different magnitudes that make the f64
        // sum inexact, so that its order shows.
        let d = 48;
        let zeros = vec![-0.0f32; d];
        let mixed: Vec<f32> = (0..d).map(|i| if i % 3 == 0 { 1e-30 } else { 1.0 + i as f32 * 1e-7 }).collect();
        let huge: Vec<f32> = (0..d).map(|i| if i % 2 == 0 { 3e38 } else { -1e-38 * i as f32 }).collect();
        let rows: Vec<f32> = [vec![1.0f32; d], mixed.clone(), huge.clone(), vec![0.5; d]].concat();
        for a in [&zeros, &mixed, &huge] {
            let mut out = vec![0f32; 4];
            unit_dot_rows(a, &rows, &mut out);
            let queries: Vec<Vec<f32>> = rows.chunks_exact(d).map(<[f32]>::to_vec).collect();
            let mut by_query = vec![0f32; 4];
            unit_dot_queries(&queries, a, &[], &mut by_query);
            for j in 0..4 {
                let want = unit_dot_body(a, &rows[j * d..(j + 1) * d]).to_bits();
                assert_eq!((out[j].to_bits(), by_query[j].to_bits()), (want, want), "row {j}");
            }
        }
    }

    #[test]
    fn code_dots_are_exact() {
        let mut next = test_stream(11);
        for d in [1, 31, 32, 33, 63, 64, 65, 128, 1024, 1000] {
            let n = 5;
            let query: Vec<i8> = (0..d).map(|_| (next() * 127.0).round() as i8).collect();
            let codes: Vec<i8> = (0..n * d).map(|_| (next() * 127.0).round() as i8).collect();
            let mut out = vec![0i32; n];
            code_dots(&query, &codes, &mut out);
            let mut want = vec![0i32; n];
            code_dots_body(&query, &codes, &mut want);
            assert_eq!(out, want, "d {d}");
            // The AVX-512BW path, which CPUs with AVX-512 but no VNNI take, and the AVX2
            // one, which CPUs without AVX-512 take.
            #[cfg(target_arch = "x86_64")]
            if crate::model::kernels::cpu::has_avx512bw() {
                let mut bw = vec![0i32; n];
                // SAFETY: the CPU has AVX-512BW (checked just above).
                unsafe { x86::code_dots_avx512(&query, &codes, &mut bw) };
                assert_eq!(bw, want, "bw d {d}");
            }
            #[cfg(target_arch = "x86_64")]
            if crate::model::kernels::cpu::has_avx2() {
                let mut narrow = vec![0i32; n];
                // SAFETY: the CPU has AVX2 (checked just above).
                unsafe { x86::code_dots_avx2(&query, &codes, &mut narrow) };
                assert_eq!(narrow, want, "avx2 d {d}");
                let mut one = [0i32];
                // SAFETY: as above.
                unsafe { x86::code_dots_avx2(&vec![-127i8; d], &vec![-127i8; d], &mut one) };
                assert_eq!(one[0], 127 * 127 * d as i32, "avx2 extremes d {d}");
            }
            let extreme_q = vec![-127i8; d];
            let extreme_c = vec![-127i8; d];
            let mut one = [0i32];
            code_dots(&extreme_q, &extreme_c, &mut one);
            assert_eq!(one[0], 127 * 127 * d as i32);
        }
    }
}
