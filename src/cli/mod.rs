//! Command-line front ends over the library: each subcommand's arguments and its run
//! function. `main.rs` only dispatches.

pub mod bench;
pub mod calibrate;
pub mod embed;
pub mod eval;
pub mod infer;
pub mod video;

use clap::ValueEnum;

use crate::model::gemm::{self, GemmPrecision, Numerics};

/// Numeric precision of the model weights and activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 throughout: the published numerics (parity-tested).
    F32,
    /// bf16 GEMMs: on the CPU the backbone's projections and attention products take
    /// bf16 inputs with f32 accumulation (MKL on AMX; needs an mkl build), everything else
    /// stays f32; on CUDA the whole model runs in bf16. Graphs agree with f32 only
    /// approximately (README, Performance).
    Bf16,
}

impl Precision {
    /// What to run in on `device`; a bf16 request this build or CPU cannot serve is refused
    /// up front rather than failing at the first matmul.
    pub fn numerics_on(self, device: &candle_core::Device) -> anyhow::Result<Numerics> {
        match self {
            Precision::F32 => Ok(Numerics::from(candle_core::DType::F32)),
            Precision::Bf16 if device.is_cpu() => match gemm::unavailable_reason(GemmPrecision::Bf16) {
                Some(why) => anyhow::bail!("--precision bf16: {why}"),
                None => Ok(Numerics { dtype: candle_core::DType::F32, gemm: GemmPrecision::Bf16 }),
            },
            Precision::Bf16 => Ok(Numerics::from(candle_core::DType::BF16)),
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
