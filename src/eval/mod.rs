//! Evaluation against MSG-format ground truth.
//!
//! - [`dataset`]: reader for MSG-format video folders and dataset roots.
//! - [`metrics`]: the published metrics (PP / PO / graph IoU) plus Recall@1.

pub mod dataset;
pub mod metrics;
