//! `msg-server infer`: the published inference over a dataset folder, writing
//! `<out>/<video>/results.json` and `<out>/<video>/embeddings.safetensors`.

use anyhow::{Context, Result};
use std::path::PathBuf;

use super::args::{ModelArgs, PromptArgs};
use super::video::{read_detections_file, run_video, DetectionSource};
use crate::eval::dataset::{video_dirs, GtVideo};
use crate::graph::mapper::MapperConfig;
use crate::graph::scene_graph::ResultsExport;
use crate::model::detector::{Detector, DetectorSettings};
use crate::model::embedder::Mode;
use crate::model::spec::load_detector;
use crate::pipeline::Detection;

#[derive(clap::Args, Debug)]
pub struct InferArgs {
    /// MSG-format dataset folder: one subfolder per video with refine_topo_gt.json.
    #[arg(long)]
    pub dataset: PathBuf,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Place similarity threshold (strict); default: the mode's published value.
    #[arg(long)]
    pub pp_threshold: Option<f32>,
    /// Object similarity threshold (strict); default: the mode's published value.
    #[arg(long)]
    pub object_threshold: Option<f32>,
    /// Detector boxes instead of GT: a folder with `<video>/results.json` (or
    /// `eval_results.json`) in results.json format.
    #[arg(long, conflicts_with = "detector")]
    pub detections: Option<PathBuf>,
    /// Boxes from GroundingDINO run on every frame (a local folder or a Hugging Face id):
    /// the same as `--detections` with those boxes; they are written to
    /// `<out>/<video>/detections.json` (the `detect` format, keyed by frame id).
    #[arg(long)]
    pub detector: Option<String>,
    #[command(flatten)]
    pub prompt: PromptArgs,
    /// Frames per model batch.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn mapper_config(mode: Mode, pp: Option<f32>, obj: Option<f32>) -> MapperConfig {
    let (dp, dobj) = mode.published_thresholds();
    MapperConfig { pp_threshold: pp.unwrap_or(dp), object_threshold: obj.unwrap_or(dobj) }
}

/// `<dir>/<video>/results.json`, or the published detector's `eval_results.json`.
pub fn prediction_file(dir: &std::path::Path, video: &str) -> Result<PathBuf> {
    for name in ["results.json", "eval_results.json"] {
        let p = dir.join(video).join(name);
        if p.is_file() {
            return Ok(p);
        }
    }
    anyhow::bail!("{}: no results.json or eval_results.json for video {video}", dir.join(video).display())
}

pub fn run(args: InferArgs) -> Result<()> {
    let (device, numerics) = args.model.compute.resolve()?;
    let embedder = args.model.spec().load(&device, numerics)?;
    let settings = args.prompt.settings();
    let detector = match &args.detector {
        Some(spec) => {
            let d = load_detector(spec, &device, args.prompt.detector_size, numerics)?;
            // A bad prompt or threshold is refused before any video runs.
            d.phrases(&settings)?;
            Some(d)
        }
        None => None,
    };
    let config = mapper_config(args.model.mode, args.pp_threshold, args.object_threshold);
    let dirs = video_dirs(&args.dataset)?;
    if dirs.is_empty() {
        anyhow::bail!("{}: no video folders with refine_topo_gt.json", args.dataset.display());
    }
    let mut written = 0;
    for dir in dirs {
        let gt = GtVideo::load(&dir)?;
        let frames_dir = gt.frame_path("x");
        let frames_dir = frames_dir.parent().unwrap_or(&dir);
        if !frames_dir.is_dir() {
            // Annotation-only videos (as in the released mini-val) have no frames to run on.
            tracing::warn!(video = %gt.video_id, "skipped: no frames folder {}", frames_dir.display());
            continue;
        }
        written += 1;
        let out = args.out.join(&gt.video_id);
        std::fs::create_dir_all(&out).with_context(|| format!("{}: cannot create", out.display()))?;
        let source = match (&args.detections, &detector) {
            (Some(d), _) => DetectionSource::Detector(read_detections_file(&prediction_file(d, &gt.video_id)?)?),
            (None, Some(detector)) => DetectionSource::Detector(detect_video(detector, &gt, &settings, &out)?),
            (None, None) => DetectionSource::GroundTruth,
        };
        let run = run_video(&embedder, &gt, &|f| gt.frame_path(f), &source, config, args.batch)?;
        let path = out.join("results.json");
        write_results(&ResultsExport::of(&run.mapper, &gt.video_id, true), &path)
            .with_context(|| format!("{}: cannot write", path.display()))?;
        run.embeddings.save(&out.join("embeddings.safetensors"), embedder.output_dim())?;
        tracing::info!(
            video = %gt.video_id,
            frames = run.frames,
            objects = run.mapper.objects().len(),
            seconds = run.seconds,
            frames_per_s = run.frames as f64 / run.seconds.max(1e-9),
            "wrote {}", out.display()
        );
    }
    if written == 0 {
        anyhow::bail!("{}: no video has a frames folder (<vid>_frames/lowres_wide)", args.dataset.display());
    }
    Ok(())
}

/// Row by row: a long video's N x N matrices never sit in memory whole.
fn write_results(results: &ResultsExport, path: &std::path::Path) -> std::io::Result<()> {
    use std::io::Write as _;
    let mut w = std::io::BufWriter::new(std::fs::File::create(path)?);
    results.write(&mut w)?;
    w.flush()
}

/// GroundingDINO boxes for every frame of a video (each frame alone), as the mapper's
/// detections ([`Detection::from_detector`]), and
/// the same boxes written to `<out>/detections.json` in the `detect` format.
fn detect_video(
    detector: &Detector,
    gt: &GtVideo,
    settings: &DetectorSettings,
    out: &std::path::Path,
) -> Result<std::collections::HashMap<String, Vec<Detection>>> {
    let started = std::time::Instant::now();
    let mut boxes = std::collections::HashMap::new();
    let mut frames = std::collections::BTreeMap::new();
    for frame in &gt.frames {
        let path = gt.frame_path(frame);
        let image = super::video::read_frame(&path)?;
        let found = detector.detect(&[&image], settings)?.pop().context("the detector returned no frame")?;
        boxes.insert(
            frame.to_string(),
            found.detections.iter().map(|d| Detection::from_detector(d.bbox, d.score, &d.label)).collect(),
        );
        frames.insert(frame.to_string(), super::detect::FrameOut::from(found));
    }
    let report = super::detect::DetectReport {
        prompt: settings.prompt.clone(),
        phrases: detector.phrases(settings)?,
        box_threshold: settings.box_threshold,
        text_threshold: settings.text_threshold,
        frames,
    };
    let path = out.join("detections.json");
    std::fs::write(&path, serde_json::to_vec_pretty(&report)?)
        .with_context(|| format!("{}: cannot write", path.display()))?;
    tracing::info!(video = %gt.video_id, frames = gt.frames.len(), seconds = started.elapsed().as_secs_f64(), "detector boxes written to {}", path.display());
    Ok(boxes)
}
