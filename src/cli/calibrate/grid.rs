//! Threshold grids given as `start:end:step` (or a single value) on the command line.

use std::str::FromStr;

use thiserror::Error;

/// More points than anyone plots; stops a typo (`0:1:0.00001`) from running for hours.
const MAX_POINTS: usize = 10_000;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum GridError {
    #[error("{0:?}: expected start:end:step or a single threshold")]
    Format(String),
    #[error("{0:?}: not a finite number")]
    Number(String),
    #[error("step must be positive, got {0}")]
    Step(f64),
    #[error("end {end} is below start {start}")]
    Reversed { start: f64, end: f64 },
    #[error("{points} thresholds, over the limit of {MAX_POINTS}")]
    TooMany { points: usize },
}

/// Thresholds `start, start+step, ..` up to `end` inclusive.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ThresholdGrid {
    pub start: f64,
    pub end: f64,
    pub step: f64,
}

fn number(s: &str) -> Result<f64, GridError> {
    s.trim().parse::<f64>().ok().filter(|v| v.is_finite()).ok_or_else(|| GridError::Number(s.to_string()))
}

impl FromStr for ThresholdGrid {
    type Err = GridError;

    fn from_str(s: &str) -> Result<Self, GridError> {
        let parts: Vec<&str> = s.split(':').collect();
        let grid = match parts.as_slice() {
            [one] => {
                let v = number(one)?;
                ThresholdGrid { start: v, end: v, step: 1.0 }
            }
            [a, b, step] => ThresholdGrid { start: number(a)?, end: number(b)?, step: number(step)? },
            _ => return Err(GridError::Format(s.to_string())),
        };
        grid.values().map(|_| grid)
    }
}

impl ThresholdGrid {
    /// The thresholds as the mapper compares them (f32). Each is computed from its index
    /// and rounded to 9 decimals, so `0.1:0.3:0.1` gives exactly the f32 of 0.3 at the end
    /// instead of 0.30000000000000004 drifting past it.
    pub fn values(&self) -> Result<Vec<f32>, GridError> {
        if self.step <= 0.0 {
            return Err(GridError::Step(self.step));
        }
        if self.end < self.start {
            return Err(GridError::Reversed { start: self.start, end: self.end });
        }
        let span = (self.end - self.start) / self.step;
        if span >= MAX_POINTS as f64 {
            return Err(GridError::TooMany { points: span as usize + 1 });
        }
        let n = (span + 1e-9).floor() as usize + 1;
        Ok((0..n).map(|i| ((self.start + i as f64 * self.step) * 1e9).round() / 1e9).map(|v| v as f32).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn values(s: &str) -> Vec<f32> {
        s.parse::<ThresholdGrid>().unwrap().values().unwrap()
    }

    #[test]
    fn steps_include_the_end_without_drift() {
        assert_eq!(values("0.1:0.3:0.1"), vec![0.1, 0.2, 0.3]);
        assert_eq!(values("0:1:0.25"), vec![0.0, 0.25, 0.5, 0.75, 1.0]);
        assert_eq!(values("0.579676:0.779676:0.1"), vec![0.579676, 0.679676, 0.779676]);
        assert_eq!(values("0.5"), vec![0.5]);
        assert_eq!(values("0:0.95:0.5"), vec![0.0, 0.5]);
    }

    #[test]
    fn bad_grids_are_rejected() {
        let err = |s: &str| s.parse::<ThresholdGrid>().unwrap_err();
        assert!(matches!(err("0:1"), GridError::Format(_)));
        assert!(matches!(err("a:1:0.1"), GridError::Number(_)));
        assert!(matches!(err("0:1:0"), GridError::Step(_)));
        assert!(matches!(err("1:0:0.1"), GridError::Reversed { .. }));
        assert!(matches!(err("0:1:0.00001"), GridError::TooMany { .. }));
        assert!(matches!(err("nan"), GridError::Number(_)));
    }
}
