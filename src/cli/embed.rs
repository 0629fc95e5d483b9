//! `msg-server embed`: place and object vectors of one video's frames in the fixture
//! layout, to diff against the published code.

use anyhow::{Context, Result};
use std::collections::HashMap;
use std::path::PathBuf;

use super::args::ModelArgs;
use super::infer::mapper_config;
use super::video::{run_video, DetectionSource};
use crate::eval::dataset::GtVideo;

#[derive(clap::Args, Debug)]
pub struct EmbedArgs {
    #[command(flatten)]
    pub model: ModelArgs,
    /// Folder of frames named `<anything>_<frame_id>.png` (e.g. `<vid>_frames/lowres_wide`).
    #[arg(long)]
    pub frames_dir: PathBuf,
    /// The video's refine_topo_gt.json (frame ids and GT boxes).
    #[arg(long)]
    pub gt: PathBuf,
    #[arg(long, default_value_t = 8)]
    pub batch: usize,
    /// Output .safetensors: place_embeddings, object_embeddings, object_offsets, boxes_224.
    #[arg(long)]
    pub out: PathBuf,
}

/// frame id -> file, from names like `41069025_589.877.png`.
fn frame_files(dir: &std::path::Path) -> Result<HashMap<String, PathBuf>> {
    let mut out = HashMap::new();
    for entry in std::fs::read_dir(dir).with_context(|| format!("{}: cannot list frames", dir.display()))? {
        let path = entry?.path();
        let Some(stem) = path.file_stem().and_then(|s| s.to_str()) else { continue };
        if let Some((_, id)) = stem.rsplit_once('_') {
            out.insert(id.to_string(), path.clone());
        }
    }
    Ok(out)
}

pub fn run(args: EmbedArgs) -> Result<()> {
    let (embedder, _device) = args.model.load_on_device()?;
    let text = std::fs::read_to_string(&args.gt).with_context(|| format!("{}: cannot read", args.gt.display()))?;
    let dir = args.gt.parent().map(|p| p.to_path_buf()).unwrap_or_default();
    let video_id = dir.file_name().and_then(|n| n.to_str()).unwrap_or("video").to_string();
    let gt = GtVideo::from_json_str(&video_id, &dir, &args.gt, &text)?;
    let files = frame_files(&args.frames_dir)?;
    if let Some(missing) = gt.frames.iter().find(|f| !files.contains_key(*f)) {
        anyhow::bail!("{}: no frame file for frame id {missing}", args.frames_dir.display());
    }
    let run = run_video(
        &embedder,
        &gt,
        &|f| files[f].clone(),
        &DetectionSource::GroundTruth,
        mapper_config(args.model.mode, None, None),
        args.batch,
    )?;
    run.embeddings.save(&args.out, embedder.output_dim())?;
    tracing::info!(frames = run.frames, seconds = run.seconds, "wrote {}", args.out.display());
    Ok(())
}
