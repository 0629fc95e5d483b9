//! Running the model and the mapper over one MSG-format video, in the published frame
//! order, batched; shared by `infer` and `embed`.

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use crate::eval::dataset::GtVideo;
use crate::graph::mapper::{Mapper, MapperConfig};
use crate::model::aomsg::FrameVectors;
use crate::model::embedder::Embedder;
use crate::model::preprocess::{decode_image, BoxSource, RgbFrame};
use crate::model::weights::save_safetensors;
use crate::pipeline::{mapper_input, validate_detections, Detection, FrameSubmission};

/// Largest frame `infer` accepts (pixels); real MSG frames are 256 x 192.
const MAX_PIXELS: u64 = 64 << 20;
const MAX_BOXES: usize = 4096;

/// Where a video's detections come from.
pub enum DetectionSource {
    /// The GT boxes of `refine_topo_gt.json` (truncated like the published loader).
    GroundTruth,
    /// `{frame_id: [Detection]}`, e.g. read from a results.json-format file (float boxes).
    Detector(HashMap<String, Vec<Detection>>),
}

/// Reads detector boxes from a results.json-format file:
/// `{"detections": {frame_id: {obj_id: {"bbox": [..], "label"?, "score"?, "uniq"?}}}}`.
pub fn read_detections_file(path: &Path) -> Result<HashMap<String, Vec<Detection>>> {
    let text = std::fs::read_to_string(path).with_context(|| format!("{}: cannot read", path.display()))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).with_context(|| format!("{}: not valid JSON", path.display()))?;
    let dets = v
        .get("detections")
        .and_then(|d| d.as_object())
        .with_context(|| format!("{}: field \"detections\" missing or not an object", path.display()))?;
    let mut out = HashMap::new();
    for (frame, objs) in dets {
        let objs = objs
            .as_object()
            .with_context(|| format!("{}: field \"detections.{frame}\" is not an object", path.display()))?;
        let mut list = Vec::new();
        for (obj, d) in objs {
            // The published format allows a list of boxes per object; its evaluator takes the first.
            let d = if let Some(a) = d.as_array() { a.first().cloned().unwrap_or_default() } else { d.clone() };
            let det: Detection = serde_json::from_value(d).with_context(|| {
                format!("{}: field \"detections.{frame}.{obj}\" is not a detection", path.display())
            })?;
            list.push(det);
        }
        out.insert(frame.clone(), list);
    }
    Ok(out)
}

/// Model outputs of a video in the fixture layout (`expected/aomsg.safetensors`).
#[derive(Default)]
pub struct VideoEmbeddings {
    pub place: Vec<Vec<f32>>,
    pub objects: Vec<Vec<f32>>,
    pub offsets: Vec<i64>,
    pub boxes_224: Vec<[f32; 4]>,
}

impl VideoEmbeddings {
    fn push(&mut self, boxes: &[[f32; 4]], v: &FrameVectors) {
        if self.offsets.is_empty() {
            self.offsets.push(0);
        }
        self.place.push(v.place.clone());
        self.objects.extend(v.objects.iter().cloned());
        self.boxes_224.extend_from_slice(boxes);
        self.offsets.push(self.objects.len() as i64);
    }

    pub fn save(&self, path: &Path, dim: usize) -> Result<()> {
        let dev = Device::Cpu;
        let n = self.place.len();
        let k = self.objects.len();
        let mut t = HashMap::new();
        t.insert("place_embeddings".to_string(), Tensor::from_vec(self.place.concat(), (n, dim), &dev)?);
        t.insert("object_embeddings".to_string(), Tensor::from_vec(self.objects.concat(), (k, dim), &dev)?);
        let offsets = if self.offsets.is_empty() { vec![0] } else { self.offsets.clone() };
        t.insert("object_offsets".to_string(), Tensor::from_vec(offsets, n + 1, &dev)?);
        t.insert("boxes_224".to_string(), Tensor::from_vec(self.boxes_224.concat(), (k, 4), &dev)?);
        save_safetensors(path, &t).with_context(|| format!("{}: cannot write", path.display()))
    }
}

/// What one video run produced.
pub struct VideoRun {
    pub mapper: Mapper,
    pub embeddings: VideoEmbeddings,
    pub frames: usize,
    pub seconds: f64,
}

/// A frame's image, decoded.
pub fn read_frame(frame_path: &Path) -> Result<RgbFrame> {
    let bytes = std::fs::read(frame_path).with_context(|| format!("{}: cannot read frame", frame_path.display()))?;
    decode_image(&bytes, MAX_PIXELS).with_context(|| format!("{}: bad image", frame_path.display()))
}

/// One frame's submission: the image from `frame_path`, its detections from `source`.
fn load_frame(gt: &GtVideo, frame_path: &Path, frame: &str, source: &DetectionSource) -> Result<FrameSubmission> {
    let image = read_frame(frame_path)?;
    let size = (image.width as u32, image.height as u32);
    let (detections, box_source) = match source {
        DetectionSource::GroundTruth => {
            let dets = gt
                .gt_detections(frame, size)
                .with_context(|| format!("{}: frame {frame}", gt.dir.display()))?
                .into_iter()
                .map(|d| Detection {
                    bbox: d.bbox.map(|v| v as f32),
                    label: Some(d.label),
                    score: Some(1.0),
                    uniq: Some(d.uniq),
                })
                .collect();
            (dets, BoxSource::GroundTruth)
        }
        DetectionSource::Detector(map) => (map.get(frame).cloned().unwrap_or_default(), BoxSource::Detector),
    };
    validate_detections(&detections, image.width, image.height, MAX_BOXES)
        .with_context(|| format!("video {} frame {frame}: bad detection", gt.video_id))?;
    Ok(FrameSubmission { frame_id: frame.to_string(), image, detections, box_source })
}

/// Runs the model over the video's frames (sorted as strings, the published order) in
/// batches of `batch`, feeding the mapper in that order.
pub fn run_video(
    embedder: &Embedder,
    gt: &GtVideo,
    frame_path: &dyn Fn(&str) -> PathBuf,
    source: &DetectionSource,
    config: MapperConfig,
    batch: usize,
) -> Result<VideoRun> {
    let started = Instant::now();
    let mut mapper = Mapper::new(config);
    let mut embeddings = VideoEmbeddings::default();
    let total = gt.frames.len();
    for (chunk_no, chunk) in gt.frames.chunks(batch.max(1)).enumerate() {
        let subs = chunk.iter().map(|f| load_frame(gt, &frame_path(f), f, source)).collect::<Result<Vec<_>>>()?;
        let prepared: Vec<_> = subs.iter().map(|s| s.prepare()).collect();
        let vectors = embedder.embed(&prepared).with_context(|| format!("video {}: model failed", gt.video_id))?;
        for ((s, p), v) in subs.iter().zip(&prepared).zip(vectors) {
            embeddings.push(&p.boxes_224, &v);
            let input = mapper_input(&s.frame_id, s.image_size(), &s.detections, p, v);
            mapper.update(input).with_context(|| format!("video {} frame {}", gt.video_id, s.frame_id))?;
        }
        let done = (chunk_no * batch + chunk.len()).min(total);
        if chunk_no % 10 == 0 || done == total {
            let secs = started.elapsed().as_secs_f64();
            tracing::info!(video = %gt.video_id, done, total, frames_per_s = done as f64 / secs.max(1e-9), "progress");
        }
    }
    Ok(VideoRun { mapper, embeddings, frames: total, seconds: started.elapsed().as_secs_f64() })
}
