//! stereoct-ingest: files -> build volumes.
//!
//! Reads the per-layer stereo measurements a build produces (Vic-3D point clouds or gridded
//! height maps, plus registered geometry), resamples them onto one regular grid, computes the
//! build variance metrics and writes the OME-Zarr build-volume store. No GPU code lives here.

pub mod error;
pub mod grid;
pub mod manifest;
pub mod metrics;
mod outliers;
pub mod pipeline;
pub mod resample;
pub mod store;
pub mod synth;
pub mod tiffio;
pub mod uncertainty;
pub mod vic3d;

pub use error::{IngestError, Limits, Result};
pub use grid::{Grid, Map2, Mask2};
pub use manifest::Manifest;
