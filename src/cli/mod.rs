//! Command-line front ends over the library: each subcommand's arguments and its run
//! function. `main.rs` only dispatches.

pub mod bench;
pub mod calibrate;
pub mod embed;
pub mod eval;
pub mod infer;
pub mod video;

use clap::ValueEnum;

/// Numeric precision of the model weights and activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 throughout: the published numerics (parity-tested).
    F32,
    /// bf16 weights and activations: faster where the CPU has bf16 units; graphs agree
    /// with f32 only approximately (see README).
    Bf16,
}

impl Precision {
    pub fn dtype(self) -> candle_core::DType {
        match self {
            Precision::F32 => candle_core::DType::F32,
            Precision::Bf16 => candle_core::DType::BF16,
        }
    }
}

/// The compute device: CPU, or the first CUDA GPU when built with `--features cuda`.
pub fn device() -> anyhow::Result<candle_core::Device> {
    #[cfg(feature = "cuda")]
    {
        return Ok(candle_core::Device::new_cuda(0)?);
    }
    #[allow(unreachable_code)]
    Ok(candle_core::Device::Cpu)
}
