//! `stereoct verify`: every chunk and record of a store against its layer list.

use std::fs;
use std::path::{Path, PathBuf};

use serde::Serialize;

use super::{
    Channel, Slice, Store, StoreError, describe_layers, fsio, levels, lock, stale_siblings, tiles,
};

/// One thing wrong with a store: data that is missing, damaged or may be stale.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Problem {
    #[serde(skip_serializing_if = "Option::is_none")]
    pub layer: Option<u32>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub channel: Option<Channel>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub file: Option<PathBuf>,
    pub message: String,
}

/// What `verify` found.
#[derive(Debug, Clone, Serialize)]
pub struct Report {
    pub store: PathBuf,
    pub format_version: Option<u32>,
    pub layers: Vec<u32>,
    /// Layer-channel pairs read and checked (each at every level).
    pub checked: usize,
    /// Missing, damaged or stale data: the store is not as its layer list says.
    pub problems: Vec<Problem>,
    /// Harmless findings (left-over files of interrupted writes, a running writer).
    pub notes: Vec<String>,
}

impl Report {
    pub fn ok(&self) -> bool {
        self.problems.is_empty()
    }
}

/// Checks the store at `path`: its metadata, every listed layer's record and every chunk of
/// every channel at every level (present, decodable, crc32c as recorded; each level as
/// computed from level 0), and an unfinished rewrite. Never fails: what cannot be read is
/// a problem in the report.
pub fn verify(path: &Path) -> Report {
    let mut report = Report {
        store: path.to_path_buf(),
        format_version: None,
        layers: Vec::new(),
        checked: 0,
        problems: Vec::new(),
        notes: Vec::new(),
    };
    let writer = lock::live_writer(path);
    if let Some(h) = &writer {
        report
            .notes
            .push(format!("being written by {h}: findings may change"));
    }
    for dir in stale_siblings(path) {
        report.notes.push(format!(
            "{} was left by an interrupted write; the next writer removes it",
            dir.display()
        ));
    }
    let store = match Store::open(path) {
        Ok(s) => s,
        Err(e) => {
            report.problems.push(problem_of(&e));
            return report;
        }
    };
    report.format_version = Some(store.format_version());
    report.layers = store.layers().to_vec();
    if let Some(r) = store.rewrite() {
        let message = match &writer {
            Some(_) => format!(
                "a rewrite of {} is in progress ({})",
                r.describe(),
                r.command
            ),
            None => format!(
                "an interrupted rewrite of {} ({}): their metrics may be stale; `stereoct ingest --append` resumes it",
                r.describe(),
                r.command
            ),
        };
        report.problems.push(Problem {
            layer: r.layers.first().copied(),
            channel: None,
            file: None,
            message,
        });
    }
    for &layer in store.layers() {
        let has_sums = store.record(layer).is_some_and(|r| r.checksums.is_some());
        if !has_sums {
            report.notes.push(format!(
                "layer {layer} was written before format 3: no content checksums to check"
            ));
        }
        for channel in Channel::ALL {
            report.checked += 1;
            report
                .problems
                .extend(check_levels(&store, layer, channel).iter().map(problem_of));
        }
    }
    let unlisted = unlisted_chunk_layers(&store);
    if !unlisted.is_empty() {
        report.notes.push(format!(
            "chunks of unlisted {} from an interrupted append; the next ingest of those layers overwrites them",
            describe_layers(&unlisted)
        ));
    }
    let temps = temp_files(path);
    if !temps.is_empty() {
        report.notes.push(format!(
            "{} temporary file(s) of interrupted writes (e.g. {}); the next writer removes them",
            temps.len(),
            temps[0].display()
        ));
    }
    report
}

/// Every level of one channel of one layer: each as recorded, and levels above 0 as
/// computed from level 0 (a record and chunks that agree with each other but not with the
/// layer's level 0 are as wrong as a damaged chunk).
fn check_levels(store: &Store, layer: u32, channel: Channel) -> Vec<StoreError> {
    let base = match store.read_checked(layer, 0, &[channel]) {
        Ok(mut s) => s.pop(),
        Err(e) => return vec![e],
    };
    let mut errors: Vec<StoreError> = base
        .iter()
        .filter_map(|s| tiles::check_tiles(store, layer, 0, channel, s))
        .collect();
    let count = store.level_count();
    let grid = store.header().grid;
    let want: Vec<String> = match &base {
        Some(Slice::F32(v)) => levels::float_levels(v, grid.nx, grid.ny, count)
            .iter()
            .map(|l| super::crc_f32(l))
            .collect(),
        Some(Slice::U8(v)) => levels::mask_levels(v, grid.nx, grid.ny, count)
            .iter()
            .map(|l| super::crc_u8(l))
            .collect(),
        None => Vec::new(),
    };
    for (level, want) in (1..count).zip(want) {
        match store.read_checked(layer, level, &[channel]) {
            Err(e) => errors.push(e),
            Ok(slices) => {
                errors.extend(
                    slices
                        .first()
                        .and_then(|s| tiles::check_tiles(store, layer, level, channel, s)),
                );
                let got = slices.first().map(Slice::crc).unwrap_or_default();
                if got != want {
                    errors.push(StoreError::ChecksumMismatch {
                        path: store.path().to_path_buf(),
                        layer,
                        channel,
                        detail: format!(
                            "level {level}: crc32c {got}, computed from level 0 {want}: the level is not level 0 downsampled (re-ingesting the layer repairs it)"
                        ),
                    });
                }
            }
        }
    }
    errors
}

fn problem_of(e: &StoreError) -> Problem {
    let (layer, channel, file) = match e {
        StoreError::MissingChunk {
            layer,
            channel,
            file,
            ..
        }
        | StoreError::DamagedChunk {
            layer,
            channel,
            file,
            ..
        } => (Some(*layer), Some(*channel), Some(file.clone())),
        StoreError::ChecksumMismatch { layer, channel, .. } => (Some(*layer), Some(*channel), None),
        _ => (None, None, None),
    };
    Problem {
        layer,
        channel,
        file,
        message: e.to_string(),
    }
}

/// Layers whose chunks are on disk but which the store does not list.
fn unlisted_chunk_layers(store: &Store) -> Vec<u32> {
    let first = store.header().first_layer;
    let chunks = format!("{}/0/c", Channel::Unfused.name());
    let mut layers: Vec<u32> = store
        .storage
        .child_names(&chunks)
        .unwrap_or_default()
        .iter()
        .filter_map(|name| name.parse::<u32>().ok())
        .filter_map(|z| first.checked_add(z))
        .filter(|l| store.layers().binary_search(l).is_err())
        .collect();
    layers.sort_unstable();
    layers
}

/// Temporary files that interrupted writers left anywhere inside the store.
pub(crate) fn temp_files(path: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        for entry in fs::read_dir(dir)
            .into_iter()
            .flatten()
            .filter_map(|e| e.ok())
        {
            let p = entry.path();
            let name = entry.file_name();
            let name = name.to_string_lossy();
            if entry.file_type().is_ok_and(|t| t.is_dir()) {
                walk(&p, out);
            } else if name.starts_with(fsio::TMP_PREFIX) || name.starts_with(".zarr.json.tmp") {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    if !super::is_remote(path) {
        walk(path, &mut out);
    }
    out.sort();
    out
}
