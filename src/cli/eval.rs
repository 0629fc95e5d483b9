//! `msg-server eval`: the published metrics of predictions against an MSG dataset.

use anyhow::Result;
use std::collections::BTreeMap;
use std::path::PathBuf;

use super::infer::prediction_file;
use crate::eval::dataset::{video_dirs, GtVideo};
use crate::eval::metrics::{evaluate_video, summarize, Prediction};

#[derive(clap::Args, Debug)]
pub struct EvalArgs {
    /// MSG-format dataset folder (ground truth).
    #[arg(long)]
    pub dataset: PathBuf,
    /// Folder with `<video>/results.json` (or `eval_results.json`) for every video.
    #[arg(long)]
    pub predictions: PathBuf,
}

pub fn run(args: EvalArgs) -> Result<()> {
    let mut videos = BTreeMap::new();
    let dirs = video_dirs(&args.dataset)?;
    if dirs.is_empty() {
        anyhow::bail!("{}: no video folders with refine_topo_gt.json", args.dataset.display());
    }
    for dir in dirs {
        let video = dir.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
        if !args.predictions.join(&video).is_dir() {
            tracing::warn!(%video, "no predictions for this video; not scored");
            continue;
        }
        let gt = GtVideo::load(&dir)?;
        let pred = Prediction::load(&prediction_file(&args.predictions, &gt.video_id)?)?;
        videos.insert(gt.video_id.clone(), evaluate_video(&gt, &pred)?);
    }
    if videos.is_empty() {
        anyhow::bail!("{}: no predictions for any video of {}", args.predictions.display(), args.dataset.display());
    }
    println!("{}", serde_json::to_string_pretty(&summarize(videos))?);
    Ok(())
}
