//! Which model to run and how: the weights (local path or Hugging Face id), the mode, the
//! precision and the device, as plain values. The command line's flags for them
//! (`cli::args`) parse into these types, so each flag and its `MSG_*` environment twin mean
//! the same thing in every command, and this layer knows nothing of clap.

use candle_core::{DType, Device};

use super::detector::Detector;
use super::embedder::{Embedder, Mode};
use super::kernels::gemm::{self, GemmPrecision, Numerics};
use super::weights::hub::{self, DEFAULT_AOMSG, DEFAULT_DINOV2};

/// Numeric precision of the model weights and activations.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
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
    /// Every precision, in the order the command line lists them.
    pub const ALL: [Precision; 2] = [Precision::F32, Precision::Bf16];
    /// Their names, as `FromStr` reads and `Display` prints them.
    pub const NAMES: [&'static str; 2] = [Precision::F32.name(), Precision::Bf16.name()];

    pub const fn name(self) -> &'static str {
        match self {
            Precision::F32 => "f32",
            Precision::Bf16 => "bf16",
        }
    }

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

impl std::str::FromStr for Precision {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Precision::ALL
            .into_iter()
            .find(|p| p.name() == s)
            .ok_or_else(|| format!("{s:?}: expected {}", Precision::NAMES.join(" or ")))
    }
}

impl std::fmt::Display for Precision {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// `cpu`, `cuda` (the first GPU) or `cuda:N`.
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
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ComputeSpec {
    pub precision: Precision,
    pub device: DeviceSpec,
}

impl ComputeSpec {
    /// f32 on the CPU: the published numerics.
    pub const CPU_F32: ComputeSpec = ComputeSpec { precision: Precision::F32, device: DeviceSpec::Cpu };

    /// The device and the numerics on it; refuses a precision the device cannot run.
    pub fn resolve(&self) -> anyhow::Result<(Device, Numerics)> {
        let device = self.device.open()?;
        let numerics = self.precision.numerics_on(&device)?;
        Ok((device, numerics))
    }
}

/// The model a command or the server loads: `dinov2` and `aomsg` are local paths or
/// Hugging Face ids (fetched into the Hugging Face cache once).
#[derive(Clone, Debug, PartialEq)]
pub struct ModelSpec {
    /// A local folder (config.json + model.safetensors) or a Hugging Face model id.
    pub dinov2: String,
    /// A local file (.pth as published, or .safetensors) or a hub file spec
    /// (`hf://datasets/owner/name/path`). Unused in direct mode.
    pub aomsg: String,
    pub mode: Mode,
    pub compute: ComputeSpec,
}

impl ModelSpec {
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
    pub fn local(mode: Mode, dinov2_dir: &std::path::Path, aomsg_file: Option<&std::path::Path>) -> ModelSpec {
        ModelSpec {
            dinov2: dinov2_dir.display().to_string(),
            aomsg: aomsg_file.map_or_else(|| DEFAULT_AOMSG.to_string(), |p| p.display().to_string()),
            mode,
            compute: ComputeSpec::CPU_F32,
        }
    }

    /// The published weights from the Hugging Face hub, f32 on the CPU.
    pub fn published() -> ModelSpec {
        ModelSpec {
            dinov2: DEFAULT_DINOV2.to_string(),
            aomsg: DEFAULT_AOMSG.to_string(),
            mode: Mode::Aomsg,
            compute: ComputeSpec::CPU_F32,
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

    #[test]
    fn device_specs_parse() {
        assert_eq!("cpu".parse::<DeviceSpec>(), Ok(DeviceSpec::Cpu));
        assert_eq!("cuda".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(0)));
        assert_eq!("cuda:3".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(3)));
        assert!("gpu".parse::<DeviceSpec>().unwrap_err().contains("expected cpu, cuda or cuda:N"));
        assert!("cuda:x".parse::<DeviceSpec>().is_err());
        for spec in [DeviceSpec::Cpu, DeviceSpec::Cuda(0), DeviceSpec::Cuda(2)] {
            assert_eq!(spec.to_string().parse::<DeviceSpec>(), Ok(spec));
        }
    }

    #[test]
    fn precisions_parse_and_print_their_names() {
        for name in Precision::NAMES {
            assert_eq!(name.parse::<Precision>().unwrap().to_string(), name);
        }
        assert!("fp16".parse::<Precision>().unwrap_err().contains("expected f32 or bf16"));
    }

    #[test]
    fn the_published_spec_is_f32_on_the_cpu() {
        let spec = ModelSpec::published();
        assert_eq!((spec.dinov2.as_str(), spec.aomsg.as_str()), (DEFAULT_DINOV2, DEFAULT_AOMSG));
        assert_eq!((spec.mode, spec.compute), (Mode::Aomsg, ComputeSpec::CPU_F32));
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
