//! The scene graph: plain Rust data, no tensors.
//!
//! - [`assignment`]: scipy-compatible linear sum assignment (used by the mapper and the
//!   evaluator).
//! - [`frame_id`]: what a frame id may be (the rule every upload is checked against).
//! - [`mapper`]: the online place bank + object memory bank, one frame at a time.
//! - `place_bank`: the mapper's stored place rows and the coded search for a new place's
//!   edges; `object_bank`: the objects' unit rows and a frame's similarities to them;
//!   `bank_reads`: a frame's reads of both, in pieces on `parallel`'s two threads; `dot`:
//!   the bit-exact similarity kernels they use; `row_buffer`: the banks' buffers, on huge
//!   pages where the kernel has them.
//! - [`localize`]: a query image's nearest places and objects, read-only.
//! - [`subgraph`]: the places and objects within k hops of a node.
//! - [`scene_graph`]: exports of a mapper state (node-link JSON, the published
//!   `results.json`, GraphML, hloc `pairs.txt`) and the order-preserving JSON map type.

pub mod assignment;
mod bank_reads;
mod dot;
pub mod frame_id;
pub mod localize;
pub mod mapper;
mod object_bank;
mod parallel;
mod place_bank;
mod row_buffer;
pub mod scene_graph;
pub mod subgraph;

pub use assignment::{linear_sum_assignment, AssignmentError};
pub use mapper::{
    bbox_to_original, Appearance, DetectionAssignment, DetectionInput, FrameInput, GraphDelta, Mapper, MapperConfig,
    MapperError, ObjectTrack, PlaceEdge, PlaceEdgeDelta, PlaceNode,
};
pub use scene_graph::{OrderedMap, ResultsDetection, ResultsJson};
