//! When a layer's files are complete: present, and unchanged in size and modification time
//! for the settle time (or the layer's ready marker is there), so a file still being written
//! is never read.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use serde_json::Value;
use sha2::{Digest, Sha256};
use stereoct_ingest::Manifest;
use stereoct_ingest::pipeline;

/// What a file looked like when last seen: its size and modification time.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Stamp {
    pub len: u64,
    pub mtime: SystemTime,
}

/// A layer's files as seen together: the stamp of each, in [`pipeline::required_files`]
/// order. Two signatures are equal when no file changed between them.
pub type Signature = Vec<Stamp>;

fn stamp(path: &Path) -> Option<Stamp> {
    let meta = std::fs::metadata(path).ok()?;
    meta.is_file().then(|| Stamp {
        len: meta.len(),
        mtime: meta.modified().unwrap_or(SystemTime::UNIX_EPOCH),
    })
}

/// A complete layer: its files' signature and when the last of them was last written.
#[derive(Debug, Clone, PartialEq)]
pub struct Complete {
    pub signature: Signature,
    pub written: SystemTime,
}

/// Where a layer's files stand.
#[derive(Debug, Clone, PartialEq)]
pub enum FileState {
    /// Some file is not there yet.
    Missing,
    /// All there, but written too recently (or the ready marker is not there yet):
    /// unchanged for `unchanged`, and complete after `left` more if nothing changes
    /// (`None` while a ready marker is awaited).
    Settling {
        unchanged: Duration,
        left: Option<Duration>,
    },
    Complete(Complete),
}

/// Follows the files of a build's layers.
pub struct LayerFiles {
    build_dir: PathBuf,
    manifest: Manifest,
    settle: Duration,
    /// Per layer: the signature last seen and since when it has not changed.
    seen: HashMap<u32, (Signature, Instant)>,
}

impl LayerFiles {
    pub fn new(build_dir: &Path, manifest: &Manifest, settle: Duration) -> LayerFiles {
        LayerFiles {
            build_dir: build_dir.to_path_buf(),
            manifest: manifest.clone(),
            settle,
            seen: HashMap::new(),
        }
    }

    pub fn settle(&self) -> Duration {
        self.settle
    }

    pub fn paths(&self, layer: u32) -> Vec<PathBuf> {
        pipeline::required_files(&self.manifest, &self.build_dir, layer)
            .into_iter()
            .map(|(p, _)| p)
            .collect()
    }

    fn ready_marker(&self, layer: u32) -> Option<PathBuf> {
        let pattern = self.manifest.files.ready.as_ref()?;
        Some(Manifest::layer_path(&self.build_dir, pattern, layer))
    }

    /// The current signature of a layer's files, `None` while any is missing.
    pub fn signature(&self, layer: u32) -> Option<Signature> {
        self.paths(layer).iter().map(|p| stamp(p)).collect()
    }

    /// Whether layer `layer` is complete now: every file there and, unless its ready marker
    /// exists, unchanged for the settle time. Call it on every scan: it remembers when each
    /// signature was first seen.
    pub fn state(&mut self, layer: u32, now: Instant) -> FileState {
        let Some(signature) = self.signature(layer) else {
            self.seen.remove(&layer);
            return FileState::Missing;
        };
        let written = signature
            .iter()
            .map(|s| s.mtime)
            .max()
            .unwrap_or(SystemTime::UNIX_EPOCH);
        let marked = self.ready_marker(layer).is_some_and(|p| p.is_file());
        let since = match self.seen.get(&layer) {
            Some((seen, since)) if *seen == signature => *since,
            _ => {
                self.seen.insert(layer, (signature.clone(), now));
                now
            }
        };
        // With a marker the machine says when it is done; without, the files must be still.
        let settled = if self.manifest.files.ready.is_some() {
            marked
        } else {
            now.duration_since(since) >= self.settle
        };
        let unchanged = now.duration_since(since);
        if settled {
            FileState::Complete(Complete { signature, written })
        } else {
            FileState::Settling {
                unchanged,
                left: self
                    .manifest
                    .files
                    .ready
                    .is_none()
                    .then(|| self.settle.saturating_sub(unchanged)),
            }
        }
    }
}

/// Whether the files a stored layer was read from (its record's provenance: each input's
/// name, size and SHA-256) are still the files in the build directory.
pub fn matches_record(build_dir: &Path, provenance: &Value) -> bool {
    let mut inputs = Vec::new();
    collect_inputs(provenance, &mut inputs);
    !inputs.is_empty()
        && inputs.iter().all(|(file, len, sha)| {
            let path = build_dir.join(file);
            match std::fs::read(&path) {
                Ok(bytes) => {
                    bytes.len() as u64 == *len && format!("{:x}", Sha256::digest(&bytes)) == *sha
                }
                Err(_) => false,
            }
        })
}

fn collect_inputs(v: &Value, out: &mut Vec<(String, u64, String)>) {
    match v {
        Value::Object(map) => {
            if let (Some(Value::String(file)), Some(len), Some(Value::String(sha))) = (
                map.get("file"),
                map.get("bytes").and_then(Value::as_u64),
                map.get("sha256"),
            ) {
                out.push((file.clone(), len, sha.clone()));
            }
            map.values().for_each(|x| collect_inputs(x, out));
        }
        Value::Array(items) => items.iter().for_each(|x| collect_inputs(x, out)),
        _ => {}
    }
}
