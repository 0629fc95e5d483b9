//! What the service enforces on sessions and frames, whatever route they came by.

use crate::model::detector::DetectorSettings;
use crate::model::embedder::Mode;

pub const DEFAULT_MAX_PIXELS: u64 = 4096 * 4096;
pub const DEFAULT_MAX_BOXES: usize = 256;
pub const DEFAULT_MAX_SESSIONS: usize = 1024;
pub const DEFAULT_EVENT_BUFFER: usize = 1024;

#[derive(Clone, Debug)]
pub struct Limits {
    /// The one model the server runs; sessions of another mode are refused.
    pub mode: Mode,
    /// Thresholds of a session that names none.
    pub pp_threshold: f32,
    pub object_threshold: f32,
    /// Largest image, in pixels (checked from the header, before decoding).
    pub max_pixels: u64,
    pub max_boxes: usize,
    /// Most frames in one request (counted before any is decoded).
    pub max_request_frames: usize,
    pub max_sessions: usize,
    /// Graph deltas kept per session for `/events` resumption.
    pub event_buffer: usize,
    /// What a session asking for model boxes looks for unless it says otherwise.
    pub detector: DetectorSettings,
}

impl Limits {
    /// Limits for `mode` with the published thresholds and the flags' defaults.
    pub fn for_mode(mode: Mode) -> Limits {
        let (pp_threshold, object_threshold) = mode.published_thresholds();
        Limits {
            mode,
            pp_threshold,
            object_threshold,
            max_pixels: DEFAULT_MAX_PIXELS,
            max_boxes: DEFAULT_MAX_BOXES,
            max_request_frames: crate::service::admission::DEFAULT_MAX_REQUEST_FRAMES,
            max_sessions: DEFAULT_MAX_SESSIONS,
            event_buffer: DEFAULT_EVENT_BUFFER,
            detector: DetectorSettings::default(),
        }
    }
}
