//! The stereo DIC front end: camera images -> calibration -> correlation -> point clouds.
//!
//! It owns the camera model ([`camera`]), the calibration files labs already have
//! ([`calib_file`]: stereoct TOML, Vic-3D `cal.xml`, OpenCV YAML), grey images ([`image`]),
//! the rendering of synthetic stereo pairs from a known surface ([`render`], for tests and
//! synth), and subset matching with triangulation to a Vic-3D-style point cloud
//! ([`correlate`]) with its timing table ([`bench`]). Calibration: target files ([`target`]) and synthetic target images
//! ([`target_set`]), feature detection ([`detect`]), Zhang's initialisation and the bundle
//! adjustment ([`calibrate`], on the small solver in [`lm`]).
//!
//! Dependency rule: this crate depends on neither the GPU nor the store; `ingest`, the
//! engine (its GPU [`correlate::WaveSolver`]) and the binary use it, never the other way
//! round.

pub mod bench;
pub mod calib_file;
pub mod calibrate;
pub mod camera;
pub mod correlate;
pub mod detect;
pub mod error;
pub mod homography;
pub mod image;
pub mod lm;
pub mod render;
pub mod target;
pub mod target_set;

pub use error::{Result, StereoError};
