//! The errors of the stereo front end.

use std::path::PathBuf;

/// What went wrong; file errors name the file.
#[derive(Debug, thiserror::Error)]
pub enum StereoError {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        source: std::io::Error,
    },
    /// A calibration file whose content is wrong or incomplete.
    #[error("{}: {msg}", path.display())]
    Calibration { path: PathBuf, msg: String },
    /// An image that cannot be decoded or is unusable (blank, saturated, wrong size).
    #[error("{}: {msg}", path.display())]
    Image { path: PathBuf, msg: String },
    /// A calibration target file that is malformed or describes no usable target.
    #[error("{}: {msg}", path.display())]
    Target { path: PathBuf, msg: String },
    /// Inputs that do not fit together (image sizes, a region outside the image).
    #[error("{0}")]
    Input(String),
    /// The accelerator solving the propagation waves failed (no adapter, a device error).
    #[error("{0}")]
    Solver(String),
    /// Options that make no sense whatever the files hold.
    #[error("{0}")]
    Usage(String),
}

impl StereoError {
    pub(crate) fn calibration(path: &std::path::Path, msg: impl Into<String>) -> StereoError {
        StereoError::Calibration {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }

    pub(crate) fn image(path: &std::path::Path, msg: impl Into<String>) -> StereoError {
        StereoError::Image {
            path: path.to_path_buf(),
            msg: msg.into(),
        }
    }

    /// Whether the caller misused the options (exit 2) rather than gave bad files (exit 1).
    pub fn is_usage(&self) -> bool {
        matches!(self, StereoError::Usage(_))
    }
}

pub type Result<T, E = StereoError> = std::result::Result<T, E>;
