//! Reader for MSG-format videos (reference-semantics.md section 7).
//!
//! A video folder `<vid>/` holds `refine_topo_gt.json`, the frames
//! `<vid>_frames/lowres_wide/<vid>_<ts>.png` and the poses `<vid>_frames/lowres_wide.traj`.
//! A dataset root holds video folders; every subfolder with a `refine_topo_gt.json` is a
//! video, in name order (the published `AppleDataHandler` order).
//!
//! JSON object order matters (GT objects are enumerated in annotation order and that order
//! feeds the Hungarian tie-breaking), so maps are read with [`OrderedMap`].

use std::collections::HashMap;
use std::fs;
use std::path::{Path, PathBuf};

use serde::Deserialize;
use thiserror::Error;

use crate::graph::scene_graph::{class_label, OrderedMap};
use crate::model::preprocess::{box_to_model_space, BoxSource};

pub const GT_FILE: &str = "refine_topo_gt.json";
/// `(width, height)` the published configuration assumes for every frame.
pub const PUBLISHED_IMAGE_SIZE: (u32, u32) = (256, 192);

#[derive(Debug, Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: invalid JSON: {source}")]
    Json { path: PathBuf, source: serde_json::Error },
    #[error("{path}: field {field:?}: {message}")]
    Field { path: PathBuf, field: String, message: String },
    #[error("{path}: line {line}: {message}")]
    Line { path: PathBuf, line: usize, message: String },
    #[error("{path}: no video folder with {GT_FILE} found")]
    NoVideos { path: PathBuf },
    #[error("frame {frame_id:?} is not a sampled frame of video {video_id}")]
    UnknownFrame { video_id: String, frame_id: String },
}

/// `refine_topo_gt.json` as stored.
#[derive(Debug, Clone, Deserialize)]
struct RawGt {
    sampled_frames: Vec<String>,
    #[serde(rename = "p-p")]
    pp: Vec<Vec<f64>>,
    obj2col: OrderedMap<f64>,
    uidmap: OrderedMap<Vec<String>>,
    #[serde(rename = "p-o", default)]
    po: Option<Vec<Vec<f64>>>,
    annotations: OrderedMap<OrderedMap<Vec<f64>>>,
    #[serde(default)]
    noobj_frames: Vec<String>,
    #[serde(default)]
    allsmall_frames: Vec<String>,
    #[serde(default)]
    meta: serde_json::Value,
}

/// One ground-truth object box in a frame.
#[derive(Debug, Clone, PartialEq)]
pub struct GtBox {
    pub uid: String,
    /// `[x1, y1, x2, y2]` in original pixels.
    pub bbox: [f64; 4],
}

/// A ground-truth box prepared as the published inference feeds it to the model.
#[derive(Debug, Clone, PartialEq)]
pub struct GtDetection {
    pub uid: String,
    /// `obj2col[uid]`, the "source id" in `uniq`.
    pub column: usize,
    pub class_name: String,
    /// Index into [`crate::graph::scene_graph::CLASS_NAMES`].
    pub label: i64,
    /// `"<class>:<column>"`, as the published mapper writes it.
    pub uniq: String,
    /// Original pixels.
    pub bbox: [f64; 4],
    /// Model input space, as the published dataset computes it: f32 scaling, truncated.
    pub bbox_224: [f32; 4],
}

/// One MSG-format video with its ground truth.
#[derive(Debug, Clone)]
pub struct GtVideo {
    pub video_id: String,
    pub dir: PathBuf,
    /// `sampled_frames` in file order (the row order of the stored `p-p`).
    pub sampled_frames: Vec<String>,
    /// `sampled_frames` sorted as strings: the published frame order.
    pub frames: Vec<String>,
    /// GT place adjacency as stored (`astype(int)` of the file values).
    pub pp: Vec<Vec<i64>>,
    /// Object uid -> GT column, in file order.
    pub obj2col: Vec<(String, usize)>,
    /// Class name -> uids, in file order.
    pub uidmap: Vec<(String, Vec<String>)>,
    /// Stored `p-o` (the evaluator rebuilds it, see [`GtVideo::po_matrix`]).
    pub stored_po: Option<Vec<Vec<i64>>>,
    /// frame id -> boxes, both in file order.
    pub annotations: Vec<(String, Vec<GtBox>)>,
    pub noobj_frames: Vec<String>,
    pub allsmall_frames: Vec<String>,
    pub meta: serde_json::Value,
    frame_rows: HashMap<String, usize>,
    annotation_index: HashMap<String, usize>,
    columns: HashMap<String, usize>,
    labels: HashMap<String, (String, i64)>,
}

fn field_error(path: &Path, field: &str, message: impl Into<String>) -> DatasetError {
    DatasetError::Field { path: path.to_path_buf(), field: field.to_string(), message: message.into() }
}

fn to_index(path: &Path, field: &str, v: f64) -> Result<usize, DatasetError> {
    if v.is_finite() && v >= 0.0 && v.fract() == 0.0 {
        Ok(v as usize)
    } else {
        Err(field_error(path, field, format!("expected a non-negative integer, got {v}")))
    }
}

/// numpy `astype(int)` of a 0/1 matrix, after checking its shape.
fn int_matrix(
    path: &Path,
    field: &str,
    m: &[Vec<f64>],
    rows: usize,
    cols: usize,
) -> Result<Vec<Vec<i64>>, DatasetError> {
    if m.len() != rows {
        return Err(field_error(path, field, format!("expected {rows} rows, got {}", m.len())));
    }
    m.iter()
        .enumerate()
        .map(|(i, row)| {
            if row.len() != cols {
                return Err(field_error(path, field, format!("row {i}: expected {cols} columns, got {}", row.len())));
            }
            row.iter()
                .map(|&v| {
                    if v.is_finite() {
                        Ok(v as i64)
                    } else {
                        Err(field_error(path, field, format!("row {i}: non-finite value")))
                    }
                })
                .collect()
        })
        .collect()
}

/// A box must be 4 finite numbers; the published code reads it as float64.
pub(crate) fn parse_box(v: &[f64]) -> Result<[f64; 4], String> {
    match v {
        [a, b, c, d] if v.iter().all(|x| x.is_finite()) => Ok([*a, *b, *c, *d]),
        [_, _, _, _] => Err("box has a non-finite coordinate".into()),
        _ => Err(format!("box must have 4 numbers, got {}", v.len())),
    }
}

impl GtVideo {
    /// Reads `<dir>/refine_topo_gt.json`; the video id is the folder name.
    pub fn load(dir: impl AsRef<Path>) -> Result<Self, DatasetError> {
        let dir = dir.as_ref();
        let path = dir.join(GT_FILE);
        let text = fs::read_to_string(&path).map_err(|source| DatasetError::Io { path: path.clone(), source })?;
        let video_id = dir.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        Self::from_json_str(&video_id, dir, &path, &text)
    }

    /// Parses ground truth text; `path` is only used in error messages.
    pub fn from_json_str(video_id: &str, dir: &Path, path: &Path, text: &str) -> Result<Self, DatasetError> {
        let raw: RawGt =
            serde_json::from_str(text).map_err(|source| DatasetError::Json { path: path.to_path_buf(), source })?;
        let n = raw.sampled_frames.len();

        let mut frames = raw.sampled_frames.clone();
        frames.sort();
        if let Some(w) = frames.windows(2).find(|w| w[0] == w[1]) {
            return Err(field_error(path, "sampled_frames", format!("frame {:?} is listed twice", w[0])));
        }
        let frame_rows: HashMap<String, usize> = frames.iter().enumerate().map(|(i, f)| (f.clone(), i)).collect();

        let pp = int_matrix(path, "p-p", &raw.pp, n, n)?;

        let mut obj2col = Vec::with_capacity(raw.obj2col.len());
        for (uid, &col) in raw.obj2col.iter() {
            obj2col.push((uid.to_string(), to_index(path, &format!("obj2col.{uid}"), col)?));
        }
        let columns: HashMap<String, usize> = obj2col.iter().cloned().collect();
        let num_columns = obj2col.iter().map(|(_, c)| c + 1).max().unwrap_or(0);
        let stored_po = match &raw.po {
            Some(po) => Some(int_matrix(path, "p-o", po, n, num_columns)?),
            None => None,
        };

        // Later classes win for a uid listed twice, as the published dict build does.
        let mut labels = HashMap::new();
        for (class, uids) in raw.uidmap.iter() {
            let label = class_label(class).ok_or_else(|| {
                field_error(path, &format!("uidmap.{class}"), "class is not in the published class list")
            })?;
            for uid in uids {
                labels.insert(uid.clone(), (class.to_string(), label));
            }
        }

        let mut annotations = Vec::with_capacity(raw.annotations.len());
        for (frame, boxes) in raw.annotations.iter() {
            if !frame_rows.contains_key(frame) {
                return Err(field_error(path, &format!("annotations.{frame}"), "frame is not in sampled_frames"));
            }
            let mut list = Vec::with_capacity(boxes.len());
            for (uid, b) in boxes.iter() {
                let field = format!("annotations.{frame}.{uid}");
                if !columns.contains_key(uid) {
                    return Err(field_error(path, &field, "object uid is not in obj2col"));
                }
                let bbox = parse_box(b).map_err(|m| field_error(path, &field, m))?;
                list.push(GtBox { uid: uid.to_string(), bbox });
            }
            annotations.push((frame.to_string(), list));
        }
        let annotation_index = annotations.iter().enumerate().map(|(i, (f, _))| (f.clone(), i)).collect();

        Ok(Self {
            video_id: video_id.to_string(),
            dir: dir.to_path_buf(),
            sampled_frames: raw.sampled_frames,
            frames,
            pp,
            obj2col,
            uidmap: raw.uidmap.0,
            stored_po,
            annotations,
            noobj_frames: raw.noobj_frames,
            allsmall_frames: raw.allsmall_frames,
            meta: raw.meta,
            frame_rows,
            annotation_index,
            columns,
            labels,
        })
    }

    pub fn num_frames(&self) -> usize {
        self.frames.len()
    }

    /// Number of GT objects (`len(obj2col)`, the published `num_gt_obj`).
    pub fn num_objects(&self) -> usize {
        self.obj2col.len()
    }

    /// Position of a frame in the sorted frame order.
    pub fn frame_row(&self, frame_id: &str) -> Option<usize> {
        self.frame_rows.get(frame_id).copied()
    }

    pub fn column(&self, uid: &str) -> Option<usize> {
        self.columns.get(uid).copied()
    }

    /// The frame's GT boxes in annotation order (empty for frames without annotations).
    pub fn boxes(&self, frame_id: &str) -> &[GtBox] {
        self.annotation_index.get(frame_id).map_or(&[], |&i| &self.annotations[i].1)
    }

    /// GT place-object matrix rebuilt from the annotations (rows: sorted frames, columns:
    /// `obj2col`), as the published evaluator does rather than trusting the stored `p-o`.
    pub fn po_matrix(&self) -> Vec<Vec<u8>> {
        let cols = self.obj2col.iter().map(|(_, c)| c + 1).max().unwrap_or(0);
        let mut po = vec![vec![0u8; cols]; self.num_frames()];
        for (frame, boxes) in &self.annotations {
            let row = self.frame_rows[frame];
            for b in boxes {
                po[row][self.columns[&b.uid]] = 1;
            }
        }
        po
    }

    /// `<dir>/<vid>_frames/lowres_wide/<vid>_<frame>.png`.
    pub fn frame_path(&self, frame_id: &str) -> PathBuf {
        self.dir
            .join(format!("{}_frames", self.video_id))
            .join("lowres_wide")
            .join(format!("{}_{frame_id}.png", self.video_id))
    }

    pub fn trajectory_path(&self) -> PathBuf {
        self.dir.join(format!("{}_frames", self.video_id)).join("lowres_wide.traj")
    }

    /// The frame's GT boxes as the published inference feeds them to the model: annotation
    /// order, label from `uidmap` + class list, `uniq = "<class>:<column>"`, and the box in
    /// 224 space as `(x * (224 / W) in f32) as int`.
    pub fn gt_detections(&self, frame_id: &str, image_size: (u32, u32)) -> Result<Vec<GtDetection>, DatasetError> {
        if self.frame_row(frame_id).is_none() {
            return Err(DatasetError::UnknownFrame { video_id: self.video_id.clone(), frame_id: frame_id.to_string() });
        }
        self.boxes(frame_id)
            .iter()
            .map(|b| {
                let (class_name, label) = self.labels.get(&b.uid).cloned().ok_or_else(|| {
                    field_error(&self.dir.join(GT_FILE), "uidmap", format!("object uid {:?} has no class", b.uid))
                })?;
                let column = self.columns[&b.uid];
                Ok(GtDetection {
                    uid: b.uid.clone(),
                    column,
                    uniq: format!("{class_name}:{column}"),
                    class_name,
                    label,
                    bbox: b.bbox,
                    bbox_224: box_to_model_space(
                        b.bbox.map(|v| v as f32),
                        image_size.0 as usize,
                        image_size.1 as usize,
                        BoxSource::GroundTruth,
                    ),
                })
            })
            .collect()
    }

    /// Camera poses from `lowres_wide.traj`.
    pub fn trajectory(&self) -> Result<Vec<TrajectoryPose>, DatasetError> {
        read_trajectory(&self.trajectory_path())
    }
}

/// Every video folder under `root` (subfolders with a `refine_topo_gt.json`), sorted by name.
pub fn video_dirs(root: impl AsRef<Path>) -> Result<Vec<PathBuf>, DatasetError> {
    let root = root.as_ref();
    let io = |source| DatasetError::Io { path: root.to_path_buf(), source };
    let mut dirs = Vec::new();
    for entry in fs::read_dir(root).map_err(io)? {
        let path = entry.map_err(io)?.path();
        if path.is_dir() && path.join(GT_FILE).is_file() {
            dirs.push(path);
        }
    }
    dirs.sort();
    if dirs.is_empty() {
        return Err(DatasetError::NoVideos { path: root.to_path_buf() });
    }
    Ok(dirs)
}

/// Loads every video of a dataset root, in name order.
pub fn load_dataset(root: impl AsRef<Path>) -> Result<Vec<GtVideo>, DatasetError> {
    video_dirs(root)?.iter().map(GtVideo::load).collect()
}

/// One line of `lowres_wide.traj`: the world->camera transform at `timestamp`.
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryPose {
    pub timestamp: f64,
    /// World->camera rotation (from the axis-angle vector).
    pub rotation: [[f64; 3]; 3],
    pub translation: [f64; 3],
}

impl TrajectoryPose {
    /// The camera pose (camera->world), the inverse of the stored transform.
    pub fn camera_to_world(&self) -> ([[f64; 3]; 3], [f64; 3]) {
        let r = self.rotation;
        let rt: [[f64; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| r[j][i]));
        let t = self.translation;
        let c = std::array::from_fn(|i| -(rt[i][0] * t[0] + rt[i][1] * t[1] + rt[i][2] * t[2]));
        (rt, c)
    }
}

/// Rodrigues' formula.
fn axis_angle_to_matrix(w: [f64; 3]) -> [[f64; 3]; 3] {
    let theta = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
    if theta < 1e-12 {
        return [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    }
    let k = [w[0] / theta, w[1] / theta, w[2] / theta];
    let (s, c) = theta.sin_cos();
    let v = 1.0 - c;
    [
        [c + k[0] * k[0] * v, k[0] * k[1] * v - k[2] * s, k[0] * k[2] * v + k[1] * s],
        [k[1] * k[0] * v + k[2] * s, c + k[1] * k[1] * v, k[1] * k[2] * v - k[0] * s],
        [k[2] * k[0] * v - k[1] * s, k[2] * k[1] * v + k[0] * s, c + k[2] * k[2] * v],
    ]
}

/// Reads `ts ax ay az tx ty tz` lines.
pub fn read_trajectory(path: &Path) -> Result<Vec<TrajectoryPose>, DatasetError> {
    let text = fs::read_to_string(path).map_err(|source| DatasetError::Io { path: path.to_path_buf(), source })?;
    let mut poses = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let values: Result<Vec<f64>, _> = line.split_whitespace().map(str::parse::<f64>).collect();
        let values =
            values.map_err(|e| DatasetError::Line { path: path.to_path_buf(), line: i + 1, message: e.to_string() })?;
        if values.len() != 7 || values.iter().any(|v| !v.is_finite()) {
            return Err(DatasetError::Line {
                path: path.to_path_buf(),
                line: i + 1,
                message: format!("expected 7 finite numbers, got {}", values.len()),
            });
        }
        poses.push(TrajectoryPose {
            timestamp: values[0],
            rotation: axis_angle_to_matrix([values[1], values[2], values[3]]),
            translation: [values[4], values[5], values[6]],
        });
    }
    Ok(poses)
}

/// The pose whose timestamp is closest to `timestamp` (frame ids are rounded timestamps).
pub fn nearest_pose(poses: &[TrajectoryPose], timestamp: f64) -> Option<&TrajectoryPose> {
    poses.iter().min_by(|a, b| (a.timestamp - timestamp).abs().total_cmp(&(b.timestamp - timestamp).abs()))
}

/// `2 * asin(min(||R1 - R2||_F / (2 sqrt 2), 1))`, the GT rotation distance in radians.
pub fn rotation_distance(a: &[[f64; 3]; 3], b: &[[f64; 3]; 3]) -> f64 {
    let mut sq = 0.0;
    for i in 0..3 {
        for j in 0..3 {
            sq += (a[i][j] - b[i][j]).powi(2);
        }
    }
    2.0 * (sq.sqrt() / (2.0 * 2f64.sqrt())).min(1.0).asin()
}

#[cfg(test)]
mod tests {
    use super::*;

    const GT: &str = r#"{
        "sampled_frames": ["2.0", "1.0", "3.0"],
        "p-p": [[0, 1, 0], [1, 0, 0], [0, 0, 0]],
        "obj2col": {"zz": 0, "aa": 1},
        "uidmap": {"cabinet": ["zz"], "sofa": ["aa"]},
        "p-o": [[1, 0], [1, 1], [0, 0]],
        "annotations": {"2.0": {"zz": [10, 20, 100, 120]}, "1.0": {"aa": [0, 0, 5, 5], "zz": [1, 2, 3, 4]}},
        "noobj_frames": ["3.0"], "allsmall_frames": [], "meta": {"rot_thres": 1.0}
    }"#;

    fn load(text: &str) -> Result<GtVideo, DatasetError> {
        GtVideo::from_json_str("v", Path::new("v"), Path::new("v/refine_topo_gt.json"), text)
    }

    #[test]
    fn reads_order_labels_and_po() {
        let v = load(GT).unwrap();
        assert_eq!(v.frames, vec!["1.0", "2.0", "3.0"]);
        assert_eq!(v.sampled_frames[0], "2.0");
        let dets = v.gt_detections("1.0", PUBLISHED_IMAGE_SIZE).unwrap();
        // Annotation order, not sorted by uid or column.
        assert_eq!(dets.iter().map(|d| d.uniq.as_str()).collect::<Vec<_>>(), vec!["sofa:1", "cabinet:0"]);
        assert_eq!((dets[0].label, dets[1].label), (11, 3));
        assert_eq!(v.po_matrix(), vec![vec![1, 1], vec![1, 0], vec![0, 0]]);
        let d = &v.gt_detections("2.0", PUBLISHED_IMAGE_SIZE).unwrap()[0];
        // 120 * (224/192 rounded to f32) is 139.9999957 in exact arithmetic, rounded to 140 in f32.
        assert_eq!(d.bbox_224, [8.0, 23.0, 87.0, 140.0]);
        assert!(v.gt_detections("3.0", PUBLISHED_IMAGE_SIZE).unwrap().is_empty());
        assert!(matches!(v.gt_detections("9.0", PUBLISHED_IMAGE_SIZE), Err(DatasetError::UnknownFrame { .. })));
    }

    #[test]
    fn errors_name_file_and_field() {
        let bad_pp = GT.replace(r#""p-p": [[0, 1, 0], [1, 0, 0], [0, 0, 0]]"#, r#""p-p": [[0, 1, 0]]"#);
        let e = load(&bad_pp).unwrap_err().to_string();
        assert_eq!(e, r#"v/refine_topo_gt.json: field "p-p": expected 3 rows, got 1"#);
        let bad_box = GT.replace("[10, 20, 100, 120]", "[10, 20, 100]");
        assert!(load(&bad_box)
            .unwrap_err()
            .to_string()
            .contains(r#"field "annotations.2.0.zz": box must have 4 numbers"#));
        let bad_uid = GT.replace(r#""aa": [0, 0, 5, 5]"#, r#""qq": [0, 0, 5, 5]"#);
        assert!(load(&bad_uid).unwrap_err().to_string().contains("not in obj2col"));
        let bad_class = GT.replace(r#""sofa": ["aa"]"#, r#""spaceship": ["aa"]"#);
        assert!(load(&bad_class).unwrap_err().to_string().contains("uidmap.spaceship"));
        assert!(matches!(load("{").unwrap_err(), DatasetError::Json { .. }));
    }

    #[test]
    fn rotation_distance_of_axis_angle() {
        let a = axis_angle_to_matrix([0.0, 0.0, 0.0]);
        let b = axis_angle_to_matrix([0.0, 0.0, 0.5]);
        assert!((rotation_distance(&a, &b) - 0.5).abs() < 1e-12);
        let pose = TrajectoryPose { timestamp: 0.0, rotation: b, translation: [1.0, 2.0, 3.0] };
        let (r, c) = pose.camera_to_world();
        // Applying world->camera to the camera centre gives the origin.
        let back: Vec<f64> =
            (0..3).map(|i| (0..3).map(|j| b[i][j] * c[j]).sum::<f64>() + 1.0 * [1.0, 2.0, 3.0][i]).collect();
        assert!(back.iter().all(|x| x.abs() < 1e-12), "{back:?} {r:?}");
    }
}
