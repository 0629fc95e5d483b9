//! Which model to run and how: the weights (local path or Hugging Face id), the mode, the
//! precision and the device. One clap struct, [`ModelArgs`], is flattened into every command
//! that loads the model (`serve`, `infer`, `embed`, `calibrate`), and [`ComputeArgs`] into
//! `bench`, so each flag and its `MSG_*` environment twin mean the same thing everywhere.

use candle_core::{DType, Device};

use super::detector::{self, Detector, DetectorSettings};
use super::embedder::{Embedder, Mode};
use super::kernels::gemm::{self, GemmPrecision, Numerics};
use super::weights::hub::{self, DEFAULT_AOMSG, DEFAULT_DINOV2};

/// Numeric precision of the model weights and activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, serde::Serialize, serde::Deserialize)]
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
    pub fn numerics_on(self, device: &Device) -> anyhow::Result<Numerics> {
        match self {
            Precision::F32 => Ok(Numerics::from(DType::F32)),
            Precision::Bf16 if device.is_cpu() => match gemm::unavailable_reason(GemmPrecision::Bf16) {
                Some(why) => anyhow::bail!("--precision bf16: {why}"),
                None => Ok(Numerics { dtype: DType::F32, gemm: GemmPrecision::Bf16 }),
            },
            Precision::Bf16 => Ok(Numerics::from(DType::BF16)),
        }
    }
}

/// `cpu`, `cuda` (the first GPU) or `cuda:N`, parsed once by clap.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum DeviceSpec {
    Cpu,
    Cuda(usize),
}

impl std::str::FromStr for DeviceSpec {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(DeviceSpec::Cpu),
            "cuda" => Ok(DeviceSpec::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(DeviceSpec::Cuda)
                .ok_or_else(|| format!("{s:?}: expected cpu, cuda or cuda:N")),
        }
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceSpec::Cpu => f.write_str("cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl DeviceSpec {
    /// Opens the device; CUDA needs a build with the `cuda` feature.
    pub fn open(self) -> anyhow::Result<Device> {
        match self {
            DeviceSpec::Cpu => Ok(Device::Cpu),
            DeviceSpec::Cuda(n) => Device::new_cuda(n).map_err(|e| anyhow::anyhow!("--device cuda:{n}: {e}")),
        }
    }
}

/// Where the model runs and in which precision.
#[derive(clap::Args, Clone, Debug)]
pub struct ComputeArgs {
    /// `f32` (published numerics) or `bf16` (bf16 GEMMs: on the CPU needs an mkl build).
    #[arg(long, env = "MSG_PRECISION", value_enum, default_value = "f32")]
    pub precision: Precision,
    /// `cpu`, `cuda` or `cuda:N` (CUDA needs the `cuda` build feature).
    #[arg(long, env = "MSG_DEVICE", default_value = "cpu")]
    pub device: DeviceSpec,
}

impl ComputeArgs {
    /// The device and the numerics on it; refuses a precision the device cannot run.
    pub fn resolve(&self) -> anyhow::Result<(Device, Numerics)> {
        let device = self.device.open()?;
        let numerics = self.precision.numerics_on(&device)?;
        Ok((device, numerics))
    }
}

/// The model a command loads. `--dinov2` and `--aomsg` take a local path or a Hugging Face
/// id for every command; ids are fetched into the Hugging Face cache once.
#[derive(clap::Args, Clone, Debug)]
pub struct ModelArgs {
    /// DINOv2 backbone: a local folder (config.json + model.safetensors) or a Hugging Face
    /// model id. dinov2-base for AoMSG, dinov2-small for the direct baseline.
    #[arg(long, env = "MSG_DINOV2", default_value = DEFAULT_DINOV2)]
    pub dinov2: String,
    /// AoMSG checkpoint: a local file (.pth as published, or .safetensors) or a hub file
    /// spec (`hf://datasets/owner/name/path`). Unused in direct mode.
    #[arg(long, env = "MSG_AOMSG", default_value = DEFAULT_AOMSG)]
    pub aomsg: String,
    /// `aomsg` (the published model) or `direct` (the SepMSG-Direct baseline).
    #[arg(long, env = "MSG_MODE", default_value = "aomsg")]
    pub mode: Mode,
    #[command(flatten)]
    pub compute: ComputeArgs,
}

impl ModelArgs {
    /// Resolves the weights (local, cached or downloaded) and loads them through
    /// [`Embedder::load`], the one loader: `serve` calls this on its engine thread, the
    /// other commands before they start.
    pub fn load(&self, device: &Device, numerics: Numerics) -> anyhow::Result<Embedder> {
        let dinov2_dir = hub::resolve_dinov2(&self.dinov2)?;
        let aomsg_file = match self.mode {
            Mode::Aomsg => Some(hub::resolve_aomsg(&self.aomsg)?),
            Mode::Direct => None,
        };
        Ok(Embedder::load(self.mode, &dinov2_dir, aomsg_file.as_deref(), device, numerics)?)
    }

    /// Opens the device and loads the model on it.
    pub fn load_on_device(&self) -> anyhow::Result<(Embedder, Device)> {
        let (device, numerics) = self.compute.resolve()?;
        Ok((self.load(&device, numerics)?, device))
    }

    /// A model spec for local weights (tests, tools that have already resolved paths).
    pub fn local(mode: Mode, dinov2_dir: &std::path::Path, aomsg_file: Option<&std::path::Path>) -> ModelArgs {
        ModelArgs {
            dinov2: dinov2_dir.display().to_string(),
            aomsg: aomsg_file.map_or_else(|| DEFAULT_AOMSG.to_string(), |p| p.display().to_string()),
            mode,
            compute: ComputeArgs { precision: Precision::F32, device: DeviceSpec::Cpu },
        }
    }
}

/// What the detector looks for: shared by `detect`, `infer --detector` and `serve` (the
/// default of sessions that ask for model boxes).
#[derive(clap::Args, Clone, Debug)]
pub struct PromptArgs {
    /// Class names separated by ` . ` (GroundingDINO's caption); default the paper's
    /// ARKitScenes classes.
    #[arg(long, env = "MSG_PROMPT", default_value = detector::DEFAULT_PROMPT)]
    pub prompt: String,
    /// Keep a box when its best token's probability is above this (strict), in (0, 1).
    #[arg(long, env = "MSG_BOX_THRESHOLD", default_value_t = detector::DEFAULT_BOX_THRESHOLD)]
    pub box_threshold: f32,
    /// A token joins a box's `text` when its probability is above this, in (0, 1).
    #[arg(long, env = "MSG_TEXT_THRESHOLD", default_value_t = detector::DEFAULT_TEXT_THRESHOLD)]
    pub text_threshold: f32,
    /// Shortest image edge the detector resizes to (published 800; the longest stays under
    /// 1333): smaller is faster and finds fewer small objects.
    #[arg(long, env = "MSG_DETECTOR_SIZE", default_value_t = detector::DEFAULT_SHORTEST_EDGE)]
    pub detector_size: usize,
}

impl PromptArgs {
    pub fn settings(&self) -> DetectorSettings {
        DetectorSettings {
            prompt: self.prompt.clone(),
            box_threshold: self.box_threshold,
            text_threshold: self.text_threshold,
        }
    }
}

/// Resolves a detector spec (local folder or Hugging Face id, fetched once into the cache)
/// and loads it with `numerics`' GEMM arithmetic: `--precision bf16` on the CPU gives the
/// detector's projections bf16 operands as it does the model's (PyTorch's bf16 autocast runs
/// `nn.Linear` so); elsewhere the detector stays f32.
pub fn load_detector(
    spec: &str,
    device: &Device,
    shortest_edge: usize,
    numerics: Numerics,
) -> anyhow::Result<Detector> {
    if shortest_edge < 32 {
        anyhow::bail!("--detector-size {shortest_edge}: must be at least 32 pixels");
    }
    let dir = hub::resolve_detector(spec)?;
    // The published file (by size or hub cache folder) must have the manifest's digest.
    super::weights::verify_if_published(&dir.join("model.safetensors"))?;
    let started = std::time::Instant::now();
    let detector = Detector::load(&dir, device, shortest_edge, numerics.gemm)?;
    tracing::info!(detector = %dir.display(), gemm = ?numerics.gemm, ms = started.elapsed().as_millis() as u64, "detector loaded");
    Ok(detector)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        model: ModelArgs,
    }

    #[test]
    fn device_specs_parse() {
        assert_eq!("cpu".parse::<DeviceSpec>(), Ok(DeviceSpec::Cpu));
        assert_eq!("cuda".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(0)));
        assert_eq!("cuda:3".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(3)));
        assert!("gpu".parse::<DeviceSpec>().unwrap_err().contains("expected cpu, cuda or cuda:N"));
        assert!("cuda:x".parse::<DeviceSpec>().is_err());
    }

    #[test]
    fn model_flags_default_to_the_published_weights() {
        let cli = Cli::try_parse_from(["x"]).unwrap();
        assert_eq!(cli.model.dinov2, DEFAULT_DINOV2);
        assert_eq!(cli.model.aomsg, DEFAULT_AOMSG);
        assert_eq!(cli.model.mode, Mode::Aomsg);
        assert_eq!(cli.model.compute.precision, Precision::F32);
        assert_eq!(cli.model.compute.device, DeviceSpec::Cpu);
        let cli = Cli::try_parse_from(["x", "--mode", "direct", "--device", "cuda:1", "--precision", "bf16"]).unwrap();
        assert_eq!(
            (cli.model.mode, cli.model.compute.device, cli.model.compute.precision),
            (Mode::Direct, DeviceSpec::Cuda(1), Precision::Bf16)
        );
    }

    #[test]
    fn f32_is_always_available_and_bf16_names_its_requirement() {
        assert_eq!(Precision::F32.numerics_on(&Device::Cpu).unwrap().dtype, DType::F32);
        if gemm::unavailable_reason(GemmPrecision::Bf16).is_some() {
            let err = Precision::Bf16.numerics_on(&Device::Cpu).unwrap_err().to_string();
            assert!(err.starts_with("--precision bf16:"), "{err}");
        }
    }
}
