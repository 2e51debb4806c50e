//! stereoct-engine: the store -> images, numbers and files for reviewers.
//!
//! - [`render`]: transfer functions, scenes, the wgpu raymarcher and its CPU reference (the
//!   oracle every GPU test compares against), turned into annotated images.
//! - [`figures`]: colormaps, drawing primitives, annotations, layer maps and plots.
//! - [`analysis`]: per-layer statistics and the anomaly detectors.
//! - [`report`]: the self-contained HTML build report (uses all of the above).
//! - [`export`]: Drishti, VTK, NRRD, ImageJ TIFF and raw writers.
//!
//! It reads builds only through `stereoct_ingest::store` and never writes a store. The GPU
//! dependency (wgpu) lives here and nowhere else; analysis, figures and exports do not use it.

pub mod analysis;
pub mod correlate_gpu;
pub mod export;
pub mod figures;
pub mod render;
pub mod report;
