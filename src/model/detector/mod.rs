//! GroundingDINO in process: the detector that gives object nodes their boxes when a client
//! sends only frames. It reproduces Hugging Face transformers' `GroundingDinoForObjectDetection`
//! with its processor and `post_process_grounded_object_detection` (the contract:
//! `../shared/docs/grounding-dino.md`; parity: `tests/it/detector/`).
//!
//! One module per stage, each a candle `struct` with `new(vb, cfg)` and `forward` over the hub
//! checkpoint's tensor names: [`linear`] (`nn.Linear` on the fastest GEMM), [`attention`] (the plain multi-head attention), [`preprocess`] (resize, normalise, pad), [`text`] (tokens,
//! per-phrase masks and positions), [`bert`], [`swin`] (its attention core: [`window_attention`]), [`neck`] (input projections),
//! [`position`] (sine embeddings), [`ms_deform_attn`] (the multi-scale deformable attention
//! kernel), [`encoder`] (fusion, text enhancer, deformable layers), [`query_selection`]
//! (two-stage), [`decoder`], [`heads`], [`postprocess`] (what a detection is), and [`model`]
//! (loading, the whole forward pass). [`Detector`] is what the rest of msg-server uses.

pub mod attention;
pub mod bert;
pub mod config;
pub mod decoder;
pub mod encoder;
pub mod ffn;
#[cfg(msg_mkl)]
pub mod fusion_attention;
pub mod heads;
pub mod linear;
pub mod model;
pub mod ms_deform_attn;
pub mod neck;
pub mod norm;
pub mod position;
pub mod postprocess;
pub mod preprocess;
pub mod query_selection;
pub mod swin;
pub mod text;
pub mod window_attention;
pub mod windows;

use std::path::Path;

use candle_core::Device;

pub use model::{DetectError, FrameDetections, GroundingDino, LoadError};
pub use postprocess::{Detection, Thresholds};

use crate::model::kernels::gemm::GemmPrecision;
use crate::model::preprocess::RgbFrame;

/// The paper's ARKitScenes classes, the prompt its "w/ GDino" results use.
pub const DEFAULT_PROMPT: &str = "cabinet . refrigerator . shelf . stove . bed . sink . washer . toilet . bathtub . \
                                  oven . dishwasher . fireplace . stool . chair . table . tv_monitor . sofa .";
pub const DEFAULT_BOX_THRESHOLD: f32 = 0.35;
pub const DEFAULT_TEXT_THRESHOLD: f32 = 0.25;
/// The processor's shortest edge (`preprocessor_config.json`), the published setting.
pub const DEFAULT_SHORTEST_EDGE: usize = 800;

/// What to look for and how sure the detector must be.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DetectorSettings {
    pub prompt: String,
    pub box_threshold: f32,
    pub text_threshold: f32,
}

impl Default for DetectorSettings {
    fn default() -> Self {
        DetectorSettings {
            prompt: DEFAULT_PROMPT.to_string(),
            box_threshold: DEFAULT_BOX_THRESHOLD,
            text_threshold: DEFAULT_TEXT_THRESHOLD,
        }
    }
}

impl DetectorSettings {
    pub fn thresholds(&self) -> Thresholds {
        Thresholds { box_threshold: self.box_threshold, text_threshold: self.text_threshold }
    }
}

/// The loaded detector: GroundingDINO and the tokenizer of its checkpoint.
pub struct Detector {
    model: GroundingDino,
}

impl Detector {
    /// Loads a Hugging Face GroundingDINO folder (`config.json`, `model.safetensors`,
    /// `tokenizer.json`); `shortest_edge` overrides the processor's (speed against accuracy);
    /// `gemm` is the projections' arithmetic.
    pub fn load(dir: &Path, device: &Device, shortest_edge: usize, gemm: GemmPrecision) -> Result<Detector, LoadError> {
        let mut model = GroundingDino::load(dir, device, gemm)?;
        model.set_shortest_edge(shortest_edge);
        Ok(Detector { model })
    }

    pub fn model(&self) -> &GroundingDino {
        &self.model
    }

    /// Checks a prompt and thresholds without running the model: the prompt's phrases, or
    /// the reason it cannot be used (empty, over 256 tokens, thresholds outside (0, 1)).
    pub fn phrases(&self, settings: &DetectorSettings) -> Result<Vec<String>, DetectError> {
        model::check_thresholds(&settings.thresholds())?;
        Ok(self.model.prompt(&settings.prompt)?.phrases)
    }

    /// Detections for each frame, each run alone (a batch of one, as the reference runs a
    /// single image): boxes in the frame's own pixels, clipped to it.
    pub fn detect(
        &self,
        frames: &[&RgbFrame],
        settings: &DetectorSettings,
    ) -> Result<Vec<FrameDetections>, DetectError> {
        let images: Vec<preprocess::Rgb8> = frames.iter().map(|f| rgb8(f)).collect();
        self.model.detect(&images, &settings.prompt, settings.thresholds())
    }

    /// Detections for all frames run as one zero-padded batch (as the reference processor
    /// does with a list of images).
    pub fn detect_batch(
        &self,
        frames: &[&RgbFrame],
        settings: &DetectorSettings,
    ) -> Result<Vec<FrameDetections>, DetectError> {
        let images: Vec<preprocess::Rgb8> = frames.iter().map(|f| rgb8(f)).collect();
        self.model.detect_batch(&images, &settings.prompt, settings.thresholds())
    }
}

fn rgb8(frame: &RgbFrame) -> preprocess::Rgb8 {
    preprocess::Rgb8 { width: frame.width, height: frame.height, data: frame.data.clone() }
}
