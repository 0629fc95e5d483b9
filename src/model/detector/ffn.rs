//! The detector's feed-forward blocks (`fc2(act(fc1(x)))`: Swin's MLPs with GELU, the
//! encoder's, text enhancer's and decoder's FFNs with ReLU) as one [`Mlp`], which an MKL build
//! runs a row block at a time so the 4x- or 8x-wide hidden activations stay in cache instead
//! of being allocated, written and read back whole (146 MB per encoder layer at 800x1066).

use std::sync::Arc;

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use crate::model::kernels::dense::{Dense, Mlp};
use crate::model::kernels::gemm::{Activation, GemmPrecision};

/// Shared, so the layers that hold one stay `Clone`.
#[derive(Clone)]
pub struct FeedForward(Arc<Mlp>);

impl FeedForward {
    /// `nn.Linear(dim, hidden)` under `fc1`, `nn.Linear(hidden, dim)` under `fc2`.
    pub fn new(
        fc1: VarBuilder,
        fc2: VarBuilder,
        dim: usize,
        hidden: usize,
        act: Activation,
        gemm: GemmPrecision,
    ) -> Result<Self> {
        Ok(Self(Arc::new(Mlp {
            fc1: Dense::linear(fc1, dim, hidden, gemm)?,
            act,
            fc2: Dense::linear(fc2, hidden, dim, gemm)?,
        })))
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.0.forward(x)
    }
}

impl std::fmt::Debug for FeedForward {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FeedForward").field("act", &self.0.act).finish_non_exhaustive()
    }
}
