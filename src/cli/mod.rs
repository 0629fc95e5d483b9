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
    /// bf16 weights and activations, on CUDA only (candle has no CPU bf16 matmul); graphs
    /// agree with f32 only approximately.
    Bf16,
}

impl Precision {
    /// The dtype to run in on `device`; bf16 on the CPU is refused up front rather than
    /// failing at the first matmul.
    pub fn dtype_on(self, device: &candle_core::Device) -> anyhow::Result<candle_core::DType> {
        match self {
            Precision::F32 => Ok(candle_core::DType::F32),
            Precision::Bf16 if device.is_cpu() => {
                anyhow::bail!("--precision bf16 needs a CUDA device (build with --features cuda); the CPU path runs f32")
            }
            Precision::Bf16 => Ok(candle_core::DType::BF16),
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
