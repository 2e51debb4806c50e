//! stereoct-ingest: the files a build produces -> the build-volume store.
//!
//! - [`manifest`]: the build description (`build.toml`): grid, files, calibration.
//! - [`formats`]: readers of point clouds (Vic-3D, DICe, ARAMIS), height maps and images.
//! - [`surface`]: the grid, resampling scattered points onto it, the build variance metrics.
//! - [`matching`]: what a layer's record keeps of its correlation from camera images.
//! - [`pipeline`]: one ingest run, input files to stored layers.
//! - [`store`]: the OME-Zarr store: one writer, crash-safe appends, checked chunks.
//! - [`synth`]: synthetic builds with their truth (and [`synth::stereo`], the same as
//!   stereo image pairs); [`uncertainty`]: the z uncertainty budget.
//!
//! No GPU code and no volume rendering live here, so tools that only read or write stores
//! do not pay for them. Builds of camera images are correlated with the stereo front end
//! (stereoct-stereo, which has no GPU code either); its camera model, correlation and
//! pair renderer are used from there, not repeated here.

pub mod error;
pub mod formats;
pub mod manifest;
pub mod matching;
pub mod pipeline;
pub mod store;
pub mod surface;
pub mod synth;
pub mod uncertainty;

pub use error::{IngestError, Limits, Result};
pub use manifest::Manifest;
pub use surface::grid::{Grid, Map2, Mask2};
