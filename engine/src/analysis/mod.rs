//! Build analysis on the stored layers: per-layer statistics of the build variance metrics
//! and the anomaly detectors. Reads the store layer by layer; draws nothing itself.

pub mod detect;
pub mod info;
pub mod stats;
