//! Readers of the files a build produces: point-cloud exports of stereo DIC software
//! (Vic-3D, DICe, ARAMIS), gridded height maps and images (TIFF, PNG), and the check that
//! drops single-point spikes before a cloud is resampled.

pub(crate) mod outliers;
pub mod tiffio;
pub mod vic3d;
