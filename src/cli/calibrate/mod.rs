//! `msg-server calibrate`: picks the place and object thresholds on a labelled dataset.
//! The model runs once per video; the mapper is then replayed over each threshold of the
//! two grids and scored against the ground truth. PP IoU depends only on the place
//! threshold and PO IoU only on the object one, so each curve varies its own threshold
//! with the other held at the mode's published value.

pub mod grid;
pub mod plot;
pub mod replay;

use std::path::PathBuf;

use anyhow::{Context, Result};
use image::Rgb;
use serde::Serialize;

use self::grid::ThresholdGrid;
use self::plot::{LineChart, Series};
use self::replay::{frame_inputs, score, ReplayVideo, Scores};
use super::infer::{mapper_config, prediction_file};
use super::video::{read_detections_file, run_video, DetectionSource};
use crate::cli::args::ModelArgs;
use crate::eval::dataset::{video_dirs, GtVideo};
use crate::graph::mapper::MapperConfig;
use crate::model::embedder::Mode;

/// Width and height of calibration.png.
pub const PLOT_SIZE: (u32, u32) = (800, 500);
const PP_COLOR: Rgb<u8> = Rgb([31, 119, 180]);
const PO_COLOR: Rgb<u8> = Rgb([255, 127, 14]);

#[derive(clap::Args, Debug)]
pub struct CalibrateArgs {
    /// MSG-format dataset folder: one subfolder per video with refine_topo_gt.json.
    #[arg(long, env = "MSG_DATASET")]
    pub dataset: PathBuf,
    #[command(flatten)]
    pub model: ModelArgs,
    /// Detector boxes instead of GT: a folder with `<video>/results.json` (or
    /// `eval_results.json`) in results.json format.
    #[arg(long)]
    pub detections: Option<PathBuf>,
    /// Place thresholds to try, `start:end:step` (inclusive) or one value.
    #[arg(long, default_value = "0:1:0.05")]
    pub pp_thresholds: ThresholdGrid,
    /// Object thresholds to try, `start:end:step` (inclusive) or one value.
    #[arg(long, default_value = "0:1:0.05")]
    pub object_thresholds: ThresholdGrid,
    /// Frames per model batch.
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Output folder for calibration.json and calibration.png.
    #[arg(long)]
    pub out: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
pub struct CurvePoint {
    pub threshold: f32,
    #[serde(flatten)]
    pub scores: Scores,
}

/// One threshold varied, the other held.
#[derive(Debug, Clone, Serialize)]
pub struct Curve {
    /// The threshold held fixed while this curve varies the other.
    pub fixed_threshold: f32,
    pub points: Vec<CurvePoint>,
}

#[derive(Debug, Clone, Serialize)]
pub struct Best {
    pub pp_threshold: f32,
    pub pp_iou: f64,
    pub object_threshold: f32,
    pub po_iou: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct Calibration {
    pub mode: String,
    pub videos: Vec<String>,
    pub best: Best,
    /// PP IoU (and the others) against the place threshold.
    pub pp_curve: Curve,
    /// PO IoU (and the others) against the object threshold.
    pub object_curve: Curve,
    /// What the colours of calibration.png mean (it has no text).
    pub plot: serde_json::Value,
}

/// The first point with the highest `metric` (the lowest threshold on ties); NaN never wins.
fn argmax(points: &[CurvePoint], metric: impl Fn(&Scores) -> f64) -> Option<&CurvePoint> {
    points.iter().filter(|p| !metric(&p.scores).is_nan()).fold(None, |best: Option<&CurvePoint>, p| match best {
        Some(b) if metric(&b.scores) >= metric(&p.scores) => Some(b),
        _ => Some(p),
    })
}

fn curve(
    videos: &[ReplayVideo],
    thresholds: &[f32],
    config: impl Fn(f32) -> MapperConfig,
    fixed: f32,
) -> Result<Curve> {
    let points = thresholds
        .iter()
        .map(|&t| Ok(CurvePoint { threshold: t, scores: score(videos, config(t))? }))
        .collect::<Result<Vec<_>>>()?;
    Ok(Curve { fixed_threshold: fixed, points })
}

/// Sweeps both grids over already embedded videos.
pub fn calibrate(videos: &[ReplayVideo], mode: Mode, pp_grid: &[f32], object_grid: &[f32]) -> Result<Calibration> {
    let published = mapper_config(mode, None, None);
    let pp_curve =
        curve(videos, pp_grid, |t| MapperConfig { pp_threshold: t, ..published }, published.object_threshold)?;
    let object_curve =
        curve(videos, object_grid, |t| MapperConfig { object_threshold: t, ..published }, published.pp_threshold)?;
    let best_pp = argmax(&pp_curve.points, |s| s.pp_iou).context("no place threshold gave a finite PP IoU")?;
    let best_po = argmax(&object_curve.points, |s| s.po_iou).context("no object threshold gave a finite PO IoU")?;
    Ok(Calibration {
        mode: mode.to_string(),
        videos: videos.iter().map(|v| v.gt.video_id.clone()).collect(),
        best: Best {
            pp_threshold: best_pp.threshold,
            pp_iou: best_pp.scores.pp_iou,
            object_threshold: best_po.threshold,
            po_iou: best_po.scores.po_iou,
        },
        plot: serde_json::json!({
            "x": "threshold", "y": "IoU",
            "blue": "PP IoU vs place threshold", "orange": "PO IoU vs object threshold",
            "squares": "the best threshold of each curve",
        }),
        pp_curve,
        object_curve,
    })
}

/// The two curves on one chart: x the threshold, y the IoU (0 to the next tenth above the
/// highest value).
pub fn plot(c: &Calibration) -> LineChart {
    let pp: Vec<(f64, f64)> = c.pp_curve.points.iter().map(|p| (f64::from(p.threshold), p.scores.pp_iou)).collect();
    let po: Vec<(f64, f64)> = c.object_curve.points.iter().map(|p| (f64::from(p.threshold), p.scores.po_iou)).collect();
    let xs = pp.iter().chain(&po).map(|p| p.0);
    let (x0, x1) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| (a.min(x), b.max(x)));
    let y_top = pp.iter().chain(&po).map(|p| p.1).filter(|y| y.is_finite()).fold(0.0f64, f64::max);
    let y_top = ((y_top * 10.0).ceil() / 10.0).clamp(0.1, 1.0);
    LineChart {
        width: PLOT_SIZE.0,
        height: PLOT_SIZE.1,
        x_range: (x0, x1),
        y_range: (0.0, y_top),
        series: vec![
            Series { color: PP_COLOR, points: pp, marker: Some((f64::from(c.best.pp_threshold), c.best.pp_iou)) },
            Series { color: PO_COLOR, points: po, marker: Some((f64::from(c.best.object_threshold), c.best.po_iou)) },
        ],
    }
}

/// Runs the model over every video with frames and keeps what the mapper needs.
fn embed_videos(args: &CalibrateArgs) -> Result<Vec<ReplayVideo>> {
    let (embedder, _device) = args.model.load_on_device()?;
    let config = mapper_config(args.model.mode, None, None);
    let mut videos = Vec::new();
    for dir in video_dirs(&args.dataset)? {
        let gt = GtVideo::load(&dir)?;
        let probe = gt.frame_path("x");
        if !probe.parent().is_some_and(|d| d.is_dir()) {
            tracing::warn!(video = %gt.video_id, "skipped: no frames folder");
            continue;
        }
        let source = match &args.detections {
            None => DetectionSource::GroundTruth,
            Some(d) => DetectionSource::Detector(read_detections_file(&prediction_file(d, &gt.video_id)?)?),
        };
        let run = run_video(&embedder, &gt, &|f| gt.frame_path(f), &source, config, args.batch)?;
        tracing::info!(video = %gt.video_id, frames = run.frames, seconds = run.seconds, "embedded");
        let frames = frame_inputs(&run)?;
        videos.push(ReplayVideo { gt, frames });
    }
    if videos.is_empty() {
        anyhow::bail!("{}: no video has a frames folder (<vid>_frames/lowres_wide)", args.dataset.display());
    }
    Ok(videos)
}

pub fn run(args: CalibrateArgs) -> Result<()> {
    let pp_grid = args.pp_thresholds.values().context("--pp-thresholds")?;
    let object_grid = args.object_thresholds.values().context("--object-thresholds")?;
    let videos = embed_videos(&args)?;
    let calibration = calibrate(&videos, args.model.mode, &pp_grid, &object_grid)?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}: cannot create", args.out.display()))?;
    let json = serde_json::to_string_pretty(&calibration)?;
    let json_path = args.out.join("calibration.json");
    std::fs::write(&json_path, &json).with_context(|| format!("{}: cannot write", json_path.display()))?;
    let png_path = args.out.join("calibration.png");
    plot(&calibration).render().save(&png_path).with_context(|| format!("{}: cannot write", png_path.display()))?;
    println!("{json}");
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn point(threshold: f32, pp_iou: f64) -> CurvePoint {
        CurvePoint { threshold, scores: Scores { pp_iou, po_iou: 0.0, graph_iou: 0.0 } }
    }

    #[test]
    fn argmax_takes_the_first_highest_and_skips_nan() {
        let pts = vec![point(0.1, 0.2), point(0.2, f64::NAN), point(0.3, 0.5), point(0.4, 0.5)];
        assert_eq!(argmax(&pts, |s| s.pp_iou).unwrap().threshold, 0.3);
        assert!(argmax(&[point(0.1, f64::NAN)], |s| s.pp_iou).is_none());
    }
}
