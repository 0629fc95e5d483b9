//! One scene session: its settings and its graph (the mapper), kept in one serialisable
//! struct so a durable store can save and restore it whole.

use serde::{Deserialize, Serialize};

use crate::graph::mapper::{FrameInput, GraphDelta, Mapper, MapperConfig, MapperError};
use std::sync::Arc;

use crate::model::detector::DetectorSettings;
use crate::model::embedder::Mode;
use crate::model::embedder::ModelIdentity;
use crate::model::preprocess::BoxSource;
use crate::service::error::ServiceError;
use crate::store::{RestoredSession, SessionMeta, StoreError};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SessionConfig {
    pub mode: Mode,
    pub pp_threshold: f32,
    pub object_threshold: f32,
    /// How client boxes are scaled to model space (ground truth is truncated like the
    /// published loader).
    pub box_source: BoxSource,
    /// Boxes from the in-process detector instead of the client (frames then carry none).
    /// Absent in sessions stored before the detector existed.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub detector: Option<DetectorSettings>,
    /// The model its vectors come from: recorded at creation, or with its first frame
    /// when it was created while the model was loading. Absent in sessions stored before
    /// identities were recorded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub model: Option<ModelIdentity>,
}

/// Where a session's boxes come from.
#[derive(Clone, Debug)]
pub enum FrameBoxes {
    /// Sent with each frame, scaled to model space as `BoxSource` says.
    Client(BoxSource),
    /// Found by the detector with these settings.
    Detector(Arc<DetectorSettings>),
}

impl SessionConfig {
    /// Refuses frames when the session's vectors come from another model than `server`.
    /// A session that recorded no model is checked by mode alone.
    pub fn check_model(&self, session: &str, server: &ModelIdentity) -> Result<(), ServiceError> {
        let detail = match &self.model {
            Some(own) => own.mismatch(server),
            None => (self.mode != server.mode).then(|| format!("mode {} vs {}", self.mode, server.mode)),
        };
        match detail {
            Some(detail) => Err(ServiceError::ModelMismatch { session: session.to_string(), detail }),
            None => Ok(()),
        }
    }

    pub fn boxes(&self) -> FrameBoxes {
        match &self.detector {
            Some(d) => FrameBoxes::Detector(Arc::new(d.clone())),
            None => FrameBoxes::Client(self.box_source),
        }
    }
}

/// Counters kept per session.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct SessionStats {
    pub frames: u64,
    pub detections: u64,
    /// Sum over frames of the model time of the batch each frame ran in.
    pub model_ms_total: f64,
    /// Sum over frames of the time each waited in the queue.
    pub queued_ms_total: f64,
    /// Time spent in mapper updates.
    pub mapper_ms_total: f64,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Session {
    pub id: String,
    pub config: SessionConfig,
    mapper: Mapper,
    pub stats: SessionStats,
    /// Unix milliseconds.
    pub created_at_ms: u64,
    pub updated_at_ms: Option<u64>,
}

pub fn now_ms() -> u64 {
    std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_millis() as u64)
}

impl Session {
    pub fn new(id: String, config: SessionConfig) -> Session {
        let mapper =
            Mapper::new(MapperConfig { pp_threshold: config.pp_threshold, object_threshold: config.object_threshold });
        Session { id, config, mapper, stats: SessionStats::default(), created_at_ms: now_ms(), updated_at_ms: None }
    }

    /// A session rebuilt from the store. Frame and detection counts come from the graph;
    /// the timing sums restart at zero (they describe this process's work).
    pub fn restored(r: RestoredSession) -> Result<Session, StoreError> {
        let config: SessionConfig = serde_json::from_str(&r.meta.settings).map_err(|e| StoreError::Corrupt {
            what: "session settings",
            detail: format!("session {:?}: {e}", r.meta.id),
        })?;
        let mapper = r.mapper;
        let stats = SessionStats {
            frames: mapper.places().len() as u64,
            detections: mapper.objects().iter().map(|o| o.appearances.len() as u64).sum(),
            ..SessionStats::default()
        };
        let updated_at_ms = (stats.frames > 0).then_some(r.last_active_ms);
        Ok(Session { id: r.meta.id, config, mapper, stats, created_at_ms: r.meta.created_at_ms, updated_at_ms })
    }

    /// What the store keeps of this session's settings.
    pub fn store_meta(&self) -> SessionMeta {
        SessionMeta {
            id: self.id.clone(),
            mapper: self.mapper.config(),
            settings: serde_json::to_string(&self.config).expect("the session config serialises"),
            created_at_ms: self.created_at_ms,
        }
    }

    pub fn mapper(&self) -> &Mapper {
        &self.mapper
    }

    pub fn contains_frame(&self, frame_id: &str) -> bool {
        self.mapper.place_index(frame_id).is_some()
    }

    /// Applies the frames of one request in order, all or nothing: if any frame is
    /// rejected the graph is left as it was before the first.
    pub fn apply(&mut self, frames: Vec<FrameInput>) -> Result<Vec<GraphDelta>, MapperError> {
        let started = std::time::Instant::now();
        // `update` is atomic per frame; only several frames need a snapshot to roll back.
        let snapshot = (frames.len() > 1).then(|| self.mapper.clone());
        let mut deltas = Vec::with_capacity(frames.len());
        let mut detections = 0;
        for frame in frames {
            detections += frame.detections.len() as u64;
            match self.mapper.update(frame) {
                Ok(d) => deltas.push(d),
                Err(e) => {
                    if let Some(s) = snapshot {
                        self.mapper = s;
                    }
                    return Err(e);
                }
            }
        }
        self.stats.frames += deltas.len() as u64;
        self.stats.detections += detections;
        self.stats.mapper_ms_total += started.elapsed().as_secs_f64() * 1e3;
        self.updated_at_ms = Some(now_ms());
        Ok(deltas)
    }
}
