//! The published MSG metrics (reference-semantics.md section 7), reproduced to the last
//! detail that changes a number: object enumeration order, GIoU trajectory scores, scipy's
//! Hungarian tie-breaking, the column layout of the PO matrices, and the PP diagonal rule.
//! Recall@1 is defined by the published evaluator but not reported by it.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::fs;
use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::eval::dataset::{parse_box, GtVideo};
use crate::graph::assignment::{linear_sum_assignment, AssignmentError};
use crate::graph::scene_graph::{OrderedMap, ResultsJson};

#[derive(Debug, Error)]
pub enum MetricsError {
    #[error("{source_name}: {source}")]
    Io { source_name: String, source: std::io::Error },
    #[error("{source_name}: invalid JSON: {source}")]
    Json { source_name: String, source: serde_json::Error },
    #[error("{source_name}: field {field:?}: {message}")]
    Field { source_name: String, field: String, message: String },
    #[error("{source_name}: object matching failed: {source}")]
    Assignment { source_name: String, source: AssignmentError },
}

/// One predicted appearance; the evaluator only reads the box.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct PredictedBox {
    pub bbox: Vec<f64>,
}

/// The published evaluator also accepts a list per object and takes its first entry.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum PredictedEntry {
    One(PredictedBox),
    Many(Vec<PredictedBox>),
}

/// A prediction in `results.json` format, as the evaluator reads it.
#[derive(Debug, Clone, PartialEq, Deserialize)]
pub struct Prediction {
    /// Where it came from, for error messages.
    #[serde(skip)]
    pub source_name: String,
    #[serde(default)]
    pub video_id: Option<String>,
    #[serde(rename = "p-p")]
    pub pp: Vec<Vec<f64>>,
    #[serde(rename = "pp-sim", default)]
    pub pp_sim: Option<Vec<Vec<f64>>>,
    pub detections: OrderedMap<OrderedMap<PredictedEntry>>,
}

impl Prediction {
    pub fn from_json_str(text: &str, source_name: &str) -> Result<Self, MetricsError> {
        let mut p: Prediction = serde_json::from_str(text)
            .map_err(|source| MetricsError::Json { source_name: source_name.to_string(), source })?;
        p.source_name = source_name.to_string();
        Ok(p)
    }

    pub fn load(path: &Path) -> Result<Self, MetricsError> {
        let source_name = path.display().to_string();
        let text =
            fs::read_to_string(path).map_err(|source| MetricsError::Io { source_name: source_name.clone(), source })?;
        Self::from_json_str(&text, &source_name)
    }

    /// A prediction from this crate's own export, without a JSON round trip.
    pub fn from_results(results: &ResultsJson, source_name: &str) -> Self {
        let detections = results
            .detections
            .iter()
            .map(|(frame, objs)| {
                let objs = objs
                    .iter()
                    .map(|(id, d)| {
                        let bbox = d.bbox.iter().map(|&v| v as f64).collect();
                        (id.to_string(), PredictedEntry::One(PredictedBox { bbox }))
                    })
                    .collect();
                (frame.to_string(), OrderedMap(objs))
            })
            .collect();
        Self {
            source_name: source_name.to_string(),
            video_id: Some(results.video_id.clone()),
            pp: results.pp.clone(),
            pp_sim: results.pp_sim.clone(),
            detections: OrderedMap(detections),
        }
    }

    fn field_error(&self, field: &str, message: impl Into<String>) -> MetricsError {
        MetricsError::Field { source_name: self.source_name.clone(), field: field.to_string(), message: message.into() }
    }
}

/// Per-video metrics, named as the published evaluator names them.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct VideoMetrics {
    pub pp_iou: f64,
    pub po_iou: f64,
    pub graph_iou: f64,
    /// None when the prediction has no `pp-sim`.
    pub recall_at_1: Option<f64>,
    pub num_pred_obj: usize,
    pub num_unmatched_pred_obj: usize,
    pub num_gt_obj: usize,
}

/// Arithmetic means over videos.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MeanMetrics {
    pub pp_iou: f64,
    pub po_iou: f64,
    pub graph_iou: f64,
    /// None unless every video has a Recall@1.
    pub recall_at_1: Option<f64>,
    pub num_pred_obj: f64,
    pub num_unmatched_pred_obj: f64,
    pub num_gt_obj: f64,
    pub num_videos: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EvalReport {
    pub videos: BTreeMap<String, VideoMetrics>,
    pub mean: MeanMetrics,
}

/// Means over the videos (in id order); NaN-free only if every video's values are.
pub fn summarize(videos: BTreeMap<String, VideoMetrics>) -> EvalReport {
    let n = videos.len() as f64;
    let mean = |f: &dyn Fn(&VideoMetrics) -> f64| videos.values().map(f).sum::<f64>() / n;
    let recall = videos
        .values()
        .map(|v| v.recall_at_1)
        .collect::<Option<Vec<f64>>>()
        .filter(|r| !r.is_empty())
        .map(|r| r.iter().sum::<f64>() / n);
    let mean = MeanMetrics {
        pp_iou: mean(&|v| v.pp_iou),
        po_iou: mean(&|v| v.po_iou),
        graph_iou: mean(&|v| v.graph_iou),
        recall_at_1: recall,
        num_pred_obj: mean(&|v| v.num_pred_obj as f64),
        num_unmatched_pred_obj: mean(&|v| v.num_unmatched_pred_obj as f64),
        num_gt_obj: mean(&|v| v.num_gt_obj as f64),
        num_videos: videos.len(),
    };
    EvalReport { videos, mean }
}

/// Generalized IoU of two `[x1, y1, x2, y2]` boxes, with DETR's expression order in f64
/// (what the published `generalized_box_iou` computes on float64 tensors).
pub fn generalized_iou(a: &[f64; 4], b: &[f64; 4]) -> f64 {
    let area_a = (a[2] - a[0]) * (a[3] - a[1]);
    let area_b = (b[2] - b[0]) * (b[3] - b[1]);
    let iw = (a[2].min(b[2]) - a[0].max(b[0])).max(0.0);
    let ih = (a[3].min(b[3]) - a[1].max(b[1])).max(0.0);
    let inter = iw * ih;
    let union = area_a + area_b - inter;
    let iou = inter / union;
    let ew = (a[2].max(b[2]) - a[0].min(b[0])).max(0.0);
    let eh = (a[3].max(b[3]) - a[1].min(b[1])).max(0.0);
    let enclosing = ew * eh;
    iou - (enclosing - union) / enclosing
}

/// An object's boxes by frame, plus its frames in first-seen order.
struct Trajectory<'a> {
    frames: Vec<&'a str>,
    boxes: HashMap<&'a str, [f64; 4]>,
}

impl<'a> Trajectory<'a> {
    fn new() -> Self {
        Self { frames: Vec::new(), boxes: HashMap::new() }
    }
    fn insert(&mut self, frame: &'a str, bbox: [f64; 4]) {
        if self.boxes.insert(frame, bbox).is_none() {
            self.frames.push(frame);
        }
    }
}

/// Trajectories keyed by object, in order of first appearance (Python dict insertion order).
struct Trajectories<'a> {
    ids: Vec<&'a str>,
    tracks: Vec<Trajectory<'a>>,
    index: HashMap<&'a str, usize>,
}

impl<'a> Trajectories<'a> {
    fn new() -> Self {
        Self { ids: Vec::new(), tracks: Vec::new(), index: HashMap::new() }
    }
    fn insert(&mut self, object: &'a str, frame: &'a str, bbox: [f64; 4]) {
        let k = *self.index.entry(object).or_insert_with(|| {
            self.ids.push(object);
            self.tracks.push(Trajectory::new());
            self.tracks.len() - 1
        });
        self.tracks[k].insert(frame, bbox);
    }
}

fn check_ordered(bbox: &[f64; 4]) -> Result<(), String> {
    if bbox[2] >= bbox[0] && bbox[3] >= bbox[1] {
        Ok(())
    } else {
        Err(format!("box {bbox:?} has x2 < x1 or y2 < y1"))
    }
}

/// `sum(GIoU > 0 over shared frames) / (shared + pred-only + gt-only frames)`.
fn trajectory_score(gt: &Trajectory, pred: &Trajectory) -> Result<f64, String> {
    let mut shared = 0usize;
    let mut sum = 0.0;
    for frame in &gt.frames {
        if let Some(p) = pred.boxes.get(frame) {
            let g = &gt.boxes[frame];
            // The published GIoU asserts well-ordered boxes; it only sees shared frames.
            check_ordered(g)?;
            check_ordered(p)?;
            shared += 1;
            let giou = generalized_iou(g, p);
            if giou > 0.0 {
                sum += giou;
            }
        }
    }
    let gt_only = gt.frames.len() - shared;
    let pred_only = pred.frames.len() - shared;
    Ok(sum / (shared + gt_only + pred_only) as f64)
}

/// Intersection / union counts behind the IoUs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct IouCounts {
    pub pp_intersection: i64,
    pub pp_union: i64,
    pub po_intersection: i64,
    pub po_union: i64,
    pub po_residual: i64,
}

fn ratio(num: i64, den: i64) -> f64 {
    // 0/0 is NaN, as numpy gives.
    num as f64 / den as f64
}

fn pp_counts(gt: &GtVideo, pred: &[Vec<i64>]) -> (i64, i64) {
    let n = gt.pp.len();
    let (mut inter, mut union) = (0i64, 0i64);
    for (i, (gt_row, pred_row)) in gt.pp.iter().zip(pred).enumerate() {
        for (j, (&g, &p)) in gt_row.iter().zip(pred_row).enumerate() {
            // Both diagonals count as 1 and are then subtracted.
            let (g, p) = if i == j { (1, 1) } else { (g, p) };
            inter += g & p;
            union += g | p;
        }
    }
    (inter - n as i64, union - n as i64)
}

/// numpy `astype(int)` of the predicted `p-p`, after checking it is N x N.
fn pp_matrix(pred: &Prediction, n: usize) -> Result<Vec<Vec<i64>>, MetricsError> {
    if pred.pp.len() != n {
        return Err(pred.field_error("p-p", format!("expected {n} rows, got {}", pred.pp.len())));
    }
    pred.pp
        .iter()
        .enumerate()
        .map(|(i, row)| {
            if row.len() != n {
                return Err(pred.field_error("p-p", format!("row {i}: expected {n} columns, got {}", row.len())));
            }
            row.iter()
                .map(|&v| {
                    if v.is_finite() {
                        Ok(v as i64)
                    } else {
                        Err(pred.field_error("p-p", format!("row {i}: non-finite value")))
                    }
                })
                .collect()
        })
        .collect()
}

/// For each frame, the most similar other frame by `pp-sim` (ties go to the later index, as
/// a reversed stable argsort would pick); a hit when GT `p-p` links them. Mean over frames.
fn recall_at_1(gt: &GtVideo, pred: &Prediction) -> Result<Option<f64>, MetricsError> {
    let Some(sim) = &pred.pp_sim else {
        return Ok(None);
    };
    let n = gt.num_frames();
    if sim.len() != n || sim.iter().any(|r| r.len() != n) {
        return Err(pred.field_error("pp-sim", format!("expected a {n} x {n} matrix")));
    }
    if n == 0 {
        return Ok(Some(f64::NAN));
    }
    let mut hits = 0usize;
    for (i, row) in sim.iter().enumerate() {
        let mut best: Option<(usize, f32)> = None;
        for (j, &s) in row.iter().enumerate() {
            if j == i {
                continue;
            }
            // The published code reads pp-sim as float32.
            let s = s as f32;
            if s.is_nan() {
                return Err(pred.field_error("pp-sim", format!("row {i}: NaN")));
            }
            if best.is_none_or(|(_, b)| s >= b) {
                best = Some((j, s));
            }
        }
        if let Some((j, _)) = best {
            if gt.pp[i][j] == 1 {
                hits += 1;
            }
        }
    }
    Ok(Some(hits as f64 / n as f64))
}

/// Evaluates one prediction against its ground truth; returns the metrics and the counts.
pub fn evaluate_video_counts(gt: &GtVideo, pred: &Prediction) -> Result<(VideoMetrics, IouCounts), MetricsError> {
    let n = gt.num_frames();
    let pred_pp = pp_matrix(pred, n)?;

    // GT trajectories in annotation order.
    let mut gt_traj = Trajectories::new();
    for (frame, boxes) in &gt.annotations {
        for b in boxes {
            gt_traj.insert(&b.uid, frame, b.bbox);
        }
    }
    // Predicted trajectories in file order; rows must be known frames.
    let mut pred_traj = Trajectories::new();
    for (frame, objs) in pred.detections.iter() {
        if gt.frame_row(frame).is_none() {
            return Err(pred.field_error(&format!("detections.{frame}"), "frame is not a sampled frame of the video"));
        }
        for (obj, entry) in objs.iter() {
            let field = format!("detections.{frame}.{obj}");
            let first = match entry {
                PredictedEntry::One(b) => b,
                PredictedEntry::Many(list) => list.first().ok_or_else(|| pred.field_error(&field, "empty list"))?,
            };
            let bbox = parse_box(&first.bbox).map_err(|m| pred.field_error(&format!("{field}.bbox"), m))?;
            pred_traj.insert(obj, frame, bbox);
        }
    }

    // Score matrix and Hungarian matching on 1 - score.
    let (g, p) = (gt_traj.ids.len(), pred_traj.ids.len());
    let mut cost = Vec::with_capacity(g * p);
    for (gi, gt_track) in gt_traj.tracks.iter().enumerate() {
        for (pi, pred_track) in pred_traj.tracks.iter().enumerate() {
            let score = trajectory_score(gt_track, pred_track).map_err(|m| {
                pred.field_error(
                    "detections",
                    format!("GT object {} vs predicted object {}: {m}", gt_traj.ids[gi], pred_traj.ids[pi]),
                )
            })?;
            cost.push(1.0 - score);
        }
    }
    let pairs = linear_sum_assignment(&cost, g, p, false)
        .map_err(|source| MetricsError::Assignment { source_name: pred.source_name.clone(), source })?;
    let matched_preds: HashSet<usize> = pairs.iter().map(|&(_, c)| c).collect();
    let unmatched: Vec<usize> = (0..p).filter(|c| !matched_preds.contains(c)).collect();

    // Predicted PO: matched objects in GT-row order, then the unmatched ones.
    let pred_cols: Vec<usize> = pairs.iter().map(|&(_, c)| c).chain(unmatched.iter().copied()).collect();
    let mut pred_po = vec![vec![0u8; pred_cols.len()]; n];
    for (col, &k) in pred_cols.iter().enumerate() {
        for frame in &pred_traj.tracks[k].frames {
            pred_po[gt.frame_row(frame).expect("checked above")][col] = 1;
        }
    }
    // GT PO: matched GT columns in the same order, then the remaining columns ascending.
    let gt_po_orig = gt.po_matrix();
    let num_gt_cols = gt_po_orig.first().map_or(0, Vec::len);
    let matched_cols: Vec<usize> =
        pairs.iter().map(|&(r, _)| gt.column(gt_traj.ids[r]).expect("annotation uids are in obj2col")).collect();
    let gt_cols: Vec<usize> =
        matched_cols.iter().copied().chain((0..num_gt_cols).filter(|c| !matched_cols.contains(c))).collect();

    // Published: compare the first min(#gt cols, #pred cols) columns, count the rest as
    // residual (equal to "matched pairs" whenever every GT object is annotated somewhere).
    let min_col = gt_cols.len().min(pred_cols.len());
    let (mut po_i, mut po_u, mut po_r) = (0i64, 0i64, 0i64);
    for row in 0..n {
        for (k, &gc) in gt_cols.iter().enumerate() {
            let gv = i64::from(gt_po_orig[row][gc]);
            if k < min_col {
                let pv = i64::from(pred_po[row][k]);
                po_i += gv & pv;
                po_u += gv | pv;
            } else {
                po_r += gv;
            }
        }
        po_r += pred_po[row][min_col..].iter().map(|&v| i64::from(v)).sum::<i64>();
    }

    let (pp_i, pp_u) = pp_counts(gt, &pred_pp);
    let counts =
        IouCounts { pp_intersection: pp_i, pp_union: pp_u, po_intersection: po_i, po_union: po_u, po_residual: po_r };
    let metrics = VideoMetrics {
        pp_iou: ratio(pp_i, pp_u),
        po_iou: ratio(po_i, po_u + po_r),
        graph_iou: ratio(pp_i + po_i, pp_u + po_u + po_r),
        recall_at_1: recall_at_1(gt, pred)?,
        num_pred_obj: p,
        num_unmatched_pred_obj: unmatched.len(),
        num_gt_obj: gt.num_objects(),
    };
    Ok((metrics, counts))
}

pub fn evaluate_video(gt: &GtVideo, pred: &Prediction) -> Result<VideoMetrics, MetricsError> {
    evaluate_video_counts(gt, pred).map(|(m, _)| m)
}

/// Evaluates several videos and averages them.
pub fn evaluate<'a>(
    pairs: impl IntoIterator<Item = (&'a GtVideo, &'a Prediction)>,
) -> Result<EvalReport, MetricsError> {
    let mut videos = BTreeMap::new();
    for (gt, pred) in pairs {
        videos.insert(gt.video_id.clone(), evaluate_video(gt, pred)?);
    }
    Ok(summarize(videos))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gt() -> GtVideo {
        let text = r#"{
            "sampled_frames": ["1", "2", "3"],
            "p-p": [[0, 1, 0], [1, 0, 1], [0, 1, 0]],
            "obj2col": {"a": 0, "b": 1},
            "uidmap": {"chair": ["a", "b"]},
            "annotations": {"1": {"a": [0, 0, 10, 10]}, "2": {"a": [0, 0, 10, 10], "b": [20, 20, 30, 30]}}
        }"#;
        GtVideo::from_json_str("v", Path::new("v"), Path::new("gt.json"), text).unwrap()
    }

    fn pred(text: &str) -> Prediction {
        Prediction::from_json_str(text, "pred.json").unwrap()
    }

    #[test]
    fn giou_known_values() {
        assert_eq!(generalized_iou(&[0.0, 0.0, 2.0, 2.0], &[0.0, 0.0, 2.0, 2.0]), 1.0);
        // Disjoint unit squares 1 apart: IoU 0, enclosing 3, union 2 -> -1/3.
        assert!((generalized_iou(&[0.0, 0.0, 1.0, 1.0], &[2.0, 0.0, 3.0, 1.0]) + 1.0 / 3.0).abs() < 1e-15);
    }

    #[test]
    fn perfect_prediction_scores_one() {
        let p = pred(
            r#"{"p-p": [[1,1,0],[1,1,1],[0,1,1]], "pp-sim": [[1,0.9,0.1],[0.9,1,0.8],[0.1,0.8,1]],
            "detections": {"1": {"7": {"bbox": [0,0,10,10]}}, "2": {"7": {"bbox": [0,0,10,10]}, "3": {"bbox": [20,20,30,30]}}, "3": {}}}"#,
        );
        let (m, c) = evaluate_video_counts(&gt(), &p).unwrap();
        assert_eq!((m.pp_iou, m.po_iou, m.graph_iou), (1.0, 1.0, 1.0));
        assert_eq!(c, IouCounts { pp_intersection: 4, pp_union: 4, po_intersection: 3, po_union: 3, po_residual: 0 });
        assert_eq!(m.recall_at_1, Some(1.0));
        assert_eq!((m.num_pred_obj, m.num_unmatched_pred_obj, m.num_gt_obj), (2, 0, 2));
    }

    #[test]
    fn split_object_counts_residual_and_unmatched() {
        // GT "a" split into two predicted objects; "b" missed entirely.
        let p = pred(
            r#"{"p-p": [[0,0,0],[0,0,0],[0,0,0]],
            "detections": {"1": {"x": {"bbox": [0,0,10,10]}}, "2": {"y": [{"bbox": [0,0,10,10]}]}}}"#,
        );
        let (m, c) = evaluate_video_counts(&gt(), &p).unwrap();
        // Both preds score 0.5 against "a" and 0 against "b"; 2 x 2 -> both matched.
        assert_eq!(m.num_unmatched_pred_obj, 0);
        assert_eq!(c.pp_intersection, 0);
        assert_eq!(c.pp_union, 4);
        // scipy breaks the tie as a -> x, b -> y (checked with scipy 1.17.1).
        assert_eq!((c.po_intersection, c.po_union, c.po_residual), (2, 3, 0));
        assert_eq!(m.recall_at_1, None);
        assert!((m.graph_iou - 2.0 / 7.0).abs() < 1e-15);
    }

    #[test]
    fn malformed_predictions_name_the_field() {
        let g = gt();
        let e = evaluate_video(&g, &pred(r#"{"p-p": [[0]], "detections": {}}"#)).unwrap_err();
        assert_eq!(e.to_string(), r#"pred.json: field "p-p": expected 3 rows, got 1"#);
        let e =
            evaluate_video(&g, &pred(r#"{"p-p": [[0,0,0],[0,0,0],[0,0,0]], "detections": {"9": {}}}"#)).unwrap_err();
        assert!(e.to_string().contains(r#"field "detections.9""#));
        let e = evaluate_video(
            &g,
            &pred(r#"{"p-p": [[0,0,0],[0,0,0],[0,0,0]], "detections": {"1": {"0": {"bbox": [1,2]}}}}"#),
        )
        .unwrap_err();
        assert!(e.to_string().contains(r#"field "detections.1.0.bbox": box must have 4 numbers"#), "{e}");
        assert!(matches!(Prediction::from_json_str("[]", "x"), Err(MetricsError::Json { .. })));
    }

    #[test]
    fn summary_means_and_recall_presence() {
        let v = |pp: f64, r: Option<f64>| VideoMetrics {
            pp_iou: pp,
            po_iou: 0.5,
            graph_iou: 0.25,
            recall_at_1: r,
            num_pred_obj: 3,
            num_unmatched_pred_obj: 1,
            num_gt_obj: 2,
        };
        let s = summarize(BTreeMap::from([("a".into(), v(0.2, Some(1.0))), ("b".into(), v(0.4, Some(0.0)))]));
        assert!((s.mean.pp_iou - 0.3).abs() < 1e-15);
        assert_eq!(s.mean.recall_at_1, Some(0.5));
        let s = summarize(BTreeMap::from([("a".into(), v(0.2, Some(1.0))), ("b".into(), v(0.4, None))]));
        assert_eq!(s.mean.recall_at_1, None);
    }
}
