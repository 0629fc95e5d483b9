//! `msg-server detect`: GroundingDINO boxes for image files, as JSON keyed by frame id (the
//! file name without extension), in each image's own pixels.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use serde::Serialize;

use super::args::{ComputeArgs, PromptArgs};
use crate::model::detector::{Detector, DetectorSettings, FrameDetections};
use crate::model::preprocess::{decode_image, RgbFrame};
use crate::model::spec::load_detector;
use crate::model::weights::hub::DEFAULT_DETECTOR;

/// Largest image `detect` decodes, in pixels (the service's default limit).
const MAX_PIXELS: u64 = 4096 * 4096;

#[derive(clap::Args, Debug)]
pub struct DetectArgs {
    /// GroundingDINO: a local folder (config.json, model.safetensors, tokenizer.json) or a
    /// Hugging Face id (default: the pinned grounding-dino-tiny).
    #[arg(long, env = "MSG_DETECTOR", default_value = DEFAULT_DETECTOR)]
    pub detector: String,
    /// PNG or JPEG files.
    #[arg(long, num_args = 1.., required = true)]
    pub images: Vec<PathBuf>,
    #[command(flatten)]
    pub prompt: PromptArgs,
    /// Images per model call, as one zero-padded batch (the reference's batching); 1 runs
    /// each image alone.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    #[command(flatten)]
    pub compute: ComputeArgs,
    /// Write the JSON here instead of stdout.
    #[arg(long)]
    pub out: Option<PathBuf>,
}

#[derive(Debug, Serialize)]
pub struct DetectedBox {
    pub bbox: [f32; 4],
    pub score: f32,
    pub label: String,
    pub label_id: usize,
    pub text: String,
}

#[derive(Debug, Serialize)]
pub struct FrameOut {
    pub width: usize,
    pub height: usize,
    pub detections: Vec<DetectedBox>,
}

#[derive(Debug, Serialize)]
pub struct DetectReport {
    pub prompt: String,
    pub phrases: Vec<String>,
    pub box_threshold: f32,
    pub text_threshold: f32,
    pub frames: BTreeMap<String, FrameOut>,
}

impl From<FrameDetections> for FrameOut {
    fn from(f: FrameDetections) -> FrameOut {
        FrameOut {
            width: f.width,
            height: f.height,
            detections: f
                .detections
                .into_iter()
                .map(|d| DetectedBox {
                    bbox: d.bbox,
                    score: d.score,
                    label: d.label,
                    label_id: d.label_id,
                    text: d.text,
                })
                .collect(),
        }
    }
}

/// The frame id of an image file: its name without the extension.
pub fn frame_id_of(path: &Path) -> Result<String> {
    path.file_stem()
        .and_then(|s| s.to_str())
        .map(str::to_string)
        .with_context(|| format!("{}: no file name to use as the frame id", path.display()))
}

fn read_image(path: &Path) -> Result<RgbFrame> {
    let bytes = std::fs::read(path).with_context(|| format!("{}: cannot read", path.display()))?;
    decode_image(&bytes, MAX_PIXELS).with_context(|| format!("{}: not a usable image", path.display()))
}

/// Runs the detector over `images` (`batch` per call) and collects the report.
pub fn detect_files(
    detector: &Detector,
    images: &[PathBuf],
    settings: &DetectorSettings,
    batch: usize,
) -> Result<DetectReport> {
    let phrases = detector.phrases(settings)?;
    let mut ids = std::collections::HashSet::new();
    for path in images {
        let id = frame_id_of(path)?;
        if !ids.insert(id.clone()) {
            anyhow::bail!(
                "{}: frame id {id:?} given twice (frame ids are file names without extension)",
                path.display()
            );
        }
    }
    let mut frames = BTreeMap::new();
    for chunk in images.chunks(batch.max(1)) {
        let started = std::time::Instant::now();
        let decoded: Vec<RgbFrame> = chunk.iter().map(|p| read_image(p)).collect::<Result<_>>()?;
        let refs: Vec<&RgbFrame> = decoded.iter().collect();
        let found =
            if batch > 1 { detector.detect_batch(&refs, settings)? } else { detector.detect(&refs, settings)? };
        for (path, f) in chunk.iter().zip(found) {
            tracing::info!(image = %path.display(), boxes = f.detections.len(), ms = started.elapsed().as_millis() as u64, "detected");
            frames.insert(frame_id_of(path)?, FrameOut::from(f));
        }
    }
    Ok(DetectReport {
        prompt: settings.prompt.clone(),
        phrases,
        box_threshold: settings.box_threshold,
        text_threshold: settings.text_threshold,
        frames,
    })
}

pub fn run(args: DetectArgs) -> Result<()> {
    let settings = args.prompt.settings();
    let (device, numerics) = args.compute.resolve()?;
    let detector = load_detector(&args.detector, &device, args.prompt.detector_size, numerics)?;
    // Refuses a bad prompt or threshold before any image is read.
    detector.phrases(&settings)?;
    let report = detect_files(&detector, &args.images, &settings, args.batch)?;
    let text = serde_json::to_string_pretty(&report)?;
    match &args.out {
        Some(path) => std::fs::write(path, text + "\n").with_context(|| format!("{}: cannot write", path.display()))?,
        None => println!("{text}"),
    }
    Ok(())
}
