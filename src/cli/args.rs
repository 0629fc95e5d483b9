//! The flags every model-loading command shares: which weights (`ModelArgs`), where and in
//! which precision (`ComputeArgs`), and what the detector looks for (`PromptArgs`). Each
//! parses into the model layer's plain types, so a flag and its `MSG_*` environment twin
//! mean the same thing in `serve`, `infer`, `embed`, `calibrate`, `detect` and `bench`.

use clap::builder::{PossibleValuesParser, TypedValueParser};

use crate::model::detector::{self, DetectorSettings};
use crate::model::embedder::{Embedder, Mode};
use crate::model::spec::{ComputeSpec, DeviceSpec, ModelSpec, Precision};
use crate::model::weights::hub::{DEFAULT_AOMSG, DEFAULT_DINOV2};

/// Where the model runs and in which precision.
#[derive(clap::Args, Clone, Debug)]
pub struct ComputeArgs {
    /// `f32` (published numerics) or `bf16` (bf16 GEMMs: on the CPU needs an mkl build).
    #[arg(
        long,
        env = "MSG_PRECISION",
        default_value = "f32",
        value_parser = PossibleValuesParser::new(Precision::NAMES).try_map(|s| s.parse::<Precision>())
    )]
    pub precision: Precision,
    /// `cpu`, `cuda` or `cuda:N` (CUDA needs the `cuda` build feature).
    #[arg(long, env = "MSG_DEVICE", default_value = "cpu")]
    pub device: DeviceSpec,
}

impl ComputeArgs {
    pub fn spec(&self) -> ComputeSpec {
        ComputeSpec { precision: self.precision, device: self.device }
    }

    /// The device and the numerics on it; refuses a precision the device cannot run.
    pub fn resolve(&self) -> anyhow::Result<(candle_core::Device, crate::model::kernels::gemm::Numerics)> {
        self.spec().resolve()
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
    pub fn spec(&self) -> ModelSpec {
        ModelSpec {
            dinov2: self.dinov2.clone(),
            aomsg: self.aomsg.clone(),
            mode: self.mode,
            compute: self.compute.spec(),
        }
    }

    /// Opens the device and loads the model on it ([`ModelSpec::load_on_device`]).
    pub fn load_on_device(&self) -> anyhow::Result<(Embedder, candle_core::Device)> {
        self.spec().load_on_device()
    }
}

/// For tools and tests that build a command's arguments from a spec they already have.
impl From<ModelSpec> for ModelArgs {
    fn from(spec: ModelSpec) -> ModelArgs {
        ModelArgs {
            dinov2: spec.dinov2,
            aomsg: spec.aomsg,
            mode: spec.mode,
            compute: ComputeArgs { precision: spec.compute.precision, device: spec.compute.device },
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

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        model: ModelArgs,
        #[command(flatten)]
        prompt: PromptArgs,
    }

    #[test]
    fn model_flags_default_to_the_published_weights() {
        let cli = Cli::try_parse_from(["x"]).unwrap();
        assert_eq!(cli.model.spec(), ModelSpec::published());
        let cli = Cli::try_parse_from(["x", "--mode", "direct", "--device", "cuda:1", "--precision", "bf16"]).unwrap();
        assert_eq!(
            (cli.model.mode, cli.model.compute.device, cli.model.compute.precision),
            (Mode::Direct, DeviceSpec::Cuda(1), Precision::Bf16)
        );
        assert_eq!(ModelArgs::from(cli.model.spec()).spec(), cli.model.spec());
    }

    #[test]
    fn a_precision_outside_the_list_is_refused_with_the_list() {
        let err = Cli::try_parse_from(["x", "--precision", "fp16"]).err().expect("refused").to_string();
        assert!(err.contains("f32") && err.contains("bf16"), "{err}");
    }

    #[test]
    fn prompt_flags_default_to_the_papers_detector_settings() {
        let cli = Cli::try_parse_from(["x"]).unwrap();
        let settings = cli.prompt.settings();
        assert_eq!(settings.prompt, detector::DEFAULT_PROMPT);
        assert_eq!(settings.box_threshold, detector::DEFAULT_BOX_THRESHOLD);
        assert_eq!(settings.text_threshold, detector::DEFAULT_TEXT_THRESHOLD);
        assert_eq!(cli.prompt.detector_size, detector::DEFAULT_SHORTEST_EDGE);
    }
}
