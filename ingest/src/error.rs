//! The ingest error type: every variant names the file it is about.

use std::path::PathBuf;

/// Anything that stops reading a build or writing its store.
#[derive(Debug, thiserror::Error)]
pub enum IngestError {
    /// The file could not be read or written at all.
    // The io error is part of the message, not a separate cause, so it prints once.
    #[error("{}: {err}", path.display())]
    Io { path: PathBuf, err: std::io::Error },
    /// A text file breaks its format at a known place (1-based line and column).
    #[error("{}:{line}:{column}: {msg}", path.display())]
    Text {
        path: PathBuf,
        line: usize,
        column: usize,
        msg: String,
    },
    /// A file breaks its format somewhere a line and column do not describe (binary, whole file).
    #[error("{}: {msg}", path.display())]
    Format { path: PathBuf, msg: String },
    /// A file asks for more than the [`crate::Limits`] allow.
    #[error("{}: {msg} (limit exceeded)", path.display())]
    Limits { path: PathBuf, msg: String },
    /// The manifest names a file for a layer and it is not there.
    #[error("{}: layer {layer} {role} file is missing", path.display())]
    MissingFile {
        path: PathBuf,
        layer: u32,
        role: &'static str,
    },
    /// The store could not be created, opened or written.
    #[error(transparent)]
    Store(#[from] crate::store::StoreError),
    /// The request itself makes no sense (not the files).
    #[error("{0}")]
    Usage(String),
    /// The GPU asked for could not do the work (none there, out of memory, lost).
    #[error("{0}")]
    Device(String),
}

impl IngestError {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> IngestError {
        IngestError::Io {
            path: path.into(),
            err: source,
        }
    }

    pub fn format(path: impl Into<PathBuf>, msg: impl Into<String>) -> IngestError {
        IngestError::Format {
            path: path.into(),
            msg: msg.into(),
        }
    }

    /// The input file the error is about (`None` for store, usage and device errors).
    pub fn input_path(&self) -> Option<&std::path::Path> {
        match self {
            IngestError::Io { path, .. }
            | IngestError::Text { path, .. }
            | IngestError::Format { path, .. }
            | IngestError::Limits { path, .. }
            | IngestError::MissingFile { path, .. } => Some(path),
            IngestError::Store(_) | IngestError::Usage(_) | IngestError::Device(_) => None,
        }
    }

    /// Whether the fault is in how the command was called rather than in the data.
    pub fn is_usage(&self) -> bool {
        matches!(self, IngestError::Usage(_))
    }
}

pub type Result<T, E = IngestError> = std::result::Result<T, E>;

/// Caps on what an input may make us allocate, whatever its header claims.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Limits {
    /// Largest grid or image side, in samples.
    pub max_side: usize,
    /// Largest number of samples in one 2-D map or image.
    pub max_samples: usize,
    /// Largest text file read, in bytes.
    pub max_text_bytes: u64,
    /// Largest number of layers in one build.
    pub max_layers: u32,
}

impl Limits {
    /// Reads a whole input file, refusing one larger than `max_text_bytes` before reading.
    pub fn read_file(&self, path: &std::path::Path) -> Result<Vec<u8>> {
        let meta = std::fs::metadata(path).map_err(|e| IngestError::io(path, e))?;
        if meta.len() > self.max_text_bytes {
            return Err(IngestError::Limits {
                path: path.to_path_buf(),
                msg: format!(
                    "file is {} bytes, more than {}",
                    meta.len(),
                    self.max_text_bytes
                ),
            });
        }
        std::fs::read(path).map_err(|e| IngestError::io(path, e))
    }
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_side: 65_536,
            max_samples: 100_000_000,
            max_text_bytes: 4 << 30,
            max_layers: 100_000,
        }
    }
}
