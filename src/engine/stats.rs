//! Lock-free counters the engine updates per batch and `/metrics` reads.

use std::sync::atomic::{AtomicU64, Ordering};

/// A Prometheus-style cumulative histogram with fixed upper bounds.
#[derive(Debug)]
pub struct Histogram {
    bounds: Vec<f64>,
    /// One count per bound plus the `+Inf` bucket (not cumulative; summed when rendered).
    counts: Vec<AtomicU64>,
    sum_bits: AtomicU64,
    count: AtomicU64,
}

impl Histogram {
    pub fn new(bounds: &[f64]) -> Histogram {
        Histogram {
            bounds: bounds.to_vec(),
            counts: (0..=bounds.len()).map(|_| AtomicU64::new(0)).collect(),
            sum_bits: AtomicU64::new(0f64.to_bits()),
            count: AtomicU64::new(0),
        }
    }

    pub fn observe(&self, value: f64) {
        let i = self.bounds.iter().position(|&b| value <= b).unwrap_or(self.bounds.len());
        self.counts[i].fetch_add(1, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
        let mut cur = self.sum_bits.load(Ordering::Relaxed);
        loop {
            let next = (f64::from_bits(cur) + value).to_bits();
            match self.sum_bits.compare_exchange_weak(cur, next, Ordering::Relaxed, Ordering::Relaxed) {
                Ok(_) => break,
                Err(actual) => cur = actual,
            }
        }
    }

    /// `(upper bound, cumulative count)` per bucket, ending with `+Inf`; then sum, count.
    pub fn snapshot(&self) -> (Vec<(f64, u64)>, f64, u64) {
        let mut acc = 0;
        let mut buckets = Vec::with_capacity(self.counts.len());
        for (i, c) in self.counts.iter().enumerate() {
            acc += c.load(Ordering::Relaxed);
            buckets.push((self.bounds.get(i).copied().unwrap_or(f64::INFINITY), acc));
        }
        (buckets, f64::from_bits(self.sum_bits.load(Ordering::Relaxed)), self.count.load(Ordering::Relaxed))
    }
}

#[derive(Debug)]
pub struct EngineStats {
    pub frames_total: AtomicU64,
    pub batches_total: AtomicU64,
    pub jobs_skipped_total: AtomicU64,
    pub model_errors_total: AtomicU64,
    /// Frames per `embed` call.
    pub batch_size: Histogram,
    /// Seconds per batch (all `embed` calls of it).
    pub batch_seconds: Histogram,
    /// Frames the detector ran on.
    pub detector_frames_total: AtomicU64,
    /// Seconds per detector run (one frame).
    pub detector_seconds: Histogram,
}

impl Default for EngineStats {
    fn default() -> Self {
        EngineStats {
            frames_total: AtomicU64::new(0),
            batches_total: AtomicU64::new(0),
            jobs_skipped_total: AtomicU64::new(0),
            model_errors_total: AtomicU64::new(0),
            batch_size: Histogram::new(&[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0]),
            batch_seconds: Histogram::new(&[0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0]),
            detector_frames_total: AtomicU64::new(0),
            detector_seconds: Histogram::new(&[0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 25.0, 60.0]),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn histogram_buckets_are_cumulative() {
        let h = Histogram::new(&[1.0, 2.0]);
        for v in [0.5, 1.5, 1.7, 9.0] {
            h.observe(v);
        }
        let (buckets, sum, count) = h.snapshot();
        assert_eq!(buckets.iter().map(|b| b.1).collect::<Vec<_>>(), vec![1, 3, 4]);
        assert!(buckets[2].0.is_infinite());
        assert_eq!(count, 4);
        assert!((sum - 12.7).abs() < 1e-9);
    }
}
