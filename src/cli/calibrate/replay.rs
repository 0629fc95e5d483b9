//! Replaying the mapper over a video's stored model outputs: the model runs once, every
//! threshold pair after that costs only mapper updates and one evaluation.

use std::collections::HashMap;

use anyhow::{Context, Result};
use serde::Serialize;

use crate::cli::video::VideoRun;
use crate::eval::dataset::GtVideo;
use crate::eval::metrics::{evaluate_video, Prediction};
use crate::graph::mapper::{DetectionInput, FrameInput, Mapper, MapperConfig};
use crate::graph::scene_graph::results_json;

/// One video's mapper inputs, ready to replay under any thresholds.
pub struct ReplayVideo {
    pub gt: GtVideo,
    pub frames: Vec<FrameInput>,
}

/// The frames a run fed its mapper, rebuilt from the stored vectors (`run.embeddings`) and
/// the per-detection metadata its appearances keep (each detection is exactly one
/// appearance of one object).
pub fn frame_inputs(run: &VideoRun) -> Result<Vec<FrameInput>> {
    let emb = &run.embeddings;
    let mut meta = HashMap::new();
    for obj in run.mapper.objects() {
        for a in &obj.appearances {
            meta.insert((a.place, a.detection), a);
        }
    }
    run.mapper
        .places()
        .iter()
        .enumerate()
        .map(|(i, place)| {
            let (lo, hi) = (emb.offsets[i] as usize, emb.offsets[i + 1] as usize);
            let detections = (lo..hi)
                .map(|k| {
                    let a = meta
                        .get(&(i, k - lo))
                        .with_context(|| format!("frame {}: detection {} has no appearance", place.frame_id, k - lo))?;
                    Ok(DetectionInput {
                        bbox: emb.boxes_224[k],
                        vector: emb.objects[k].clone(),
                        label: a.label,
                        score: a.score,
                        uniq: a.uniq.clone(),
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            Ok(FrameInput {
                frame_id: place.frame_id.clone(),
                place: emb.place[i].clone(),
                detections,
                image_size: place.image_size,
            })
        })
        .collect()
}

pub fn replay(frames: &[FrameInput], config: MapperConfig) -> Result<Mapper> {
    let mut mapper = Mapper::new(config);
    for f in frames {
        mapper.update(f.clone()).with_context(|| format!("replaying frame {}", f.frame_id))?;
    }
    Ok(mapper)
}

/// Mean metrics over the videos at one threshold pair.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Scores {
    pub pp_iou: f64,
    pub po_iou: f64,
    pub graph_iou: f64,
}

pub fn score(videos: &[ReplayVideo], config: MapperConfig) -> Result<Scores> {
    let mut sum = Scores { pp_iou: 0.0, po_iou: 0.0, graph_iou: 0.0 };
    for v in videos {
        let mapper = replay(&v.frames, config)?;
        let prediction = Prediction::from_results(&results_json(&mapper, &v.gt.video_id, false), "calibrate");
        let m = evaluate_video(&v.gt, &prediction).with_context(|| format!("evaluating video {}", v.gt.video_id))?;
        sum.pp_iou += m.pp_iou;
        sum.po_iou += m.po_iou;
        sum.graph_iou += m.graph_iou;
    }
    let n = videos.len().max(1) as f64;
    Ok(Scores { pp_iou: sum.pp_iou / n, po_iou: sum.po_iou / n, graph_iou: sum.graph_iou / n })
}
