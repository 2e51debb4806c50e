//! `stereoct synth --stream`: a synthetic build written layer by layer at a cadence, each
//! file in several pieces with pauses between them, as a machine writes over a share, so a
//! watcher sees files half-written.

use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use stereoct_ingest::pipeline;
use stereoct_ingest::synth::{self, SynthParams, SynthSummary};

use crate::{CmdResult, Failure};

/// Pieces each layer file is written in.
const PIECES: usize = 4;
/// The longest pause between two pieces of a file.
const MAX_PAUSE: Duration = Duration::from_millis(250);

fn io_fail(path: &Path, e: std::io::Error) -> Failure {
    Failure::Runtime(anyhow::anyhow!("{}: {e}", path.display()))
}

/// Every file under `dir`, relative to `base`.
fn walk(dir: &Path, base: &Path, out: &mut Vec<PathBuf>) -> std::io::Result<()> {
    for entry in fs::read_dir(dir)? {
        let path = entry?.path();
        if path.is_dir() {
            walk(&path, base, out)?;
        } else if let Ok(rel) = path.strip_prefix(base) {
            out.push(rel.to_path_buf());
        }
    }
    Ok(())
}

/// Copies `from` to `to` in [`PIECES`] pieces, flushed, with `pause` between them.
fn trickle(from: &Path, to: &Path, pause: Duration) -> Result<(), Failure> {
    let bytes = fs::read(from).map_err(|e| io_fail(from, e))?;
    if let Some(dir) = to.parent() {
        fs::create_dir_all(dir).map_err(|e| io_fail(dir, e))?;
    }
    let mut f = fs::File::create(to).map_err(|e| io_fail(to, e))?;
    let piece = bytes.len().div_ceil(PIECES).max(1);
    for (k, chunk) in bytes.chunks(piece).enumerate() {
        if k > 0 {
            std::thread::sleep(pause);
        }
        f.write_all(chunk).map_err(|e| io_fail(to, e))?;
        f.flush().map_err(|e| io_fail(to, e))?;
    }
    Ok(())
}

/// Synthesises the build beside `out`, then writes it into `out`: the files that belong to
/// no layer first (`build.toml` last of them), then each layer's files, one layer per
/// `interval`.
pub fn run(out: &Path, params: &SynthParams, interval: Duration) -> Result<SynthSummary, Failure> {
    let parent = out
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    fs::create_dir_all(parent).map_err(|e| io_fail(parent, e))?;
    let staging = tempfile::Builder::new()
        .prefix(".synth-stream-")
        .tempdir_in(parent)
        .map_err(|e| io_fail(parent, e))?;
    let summary = synth::synth(staging.path(), params, &|| {})?;
    let manifest = pipeline::load_manifest(staging.path())?;
    let layer_files: Vec<Vec<PathBuf>> = (manifest.first_layer..=manifest.last_layer)
        .map(|l| {
            pipeline::required_files(&manifest, staging.path(), l)
                .into_iter()
                .filter_map(|(p, _)| p.strip_prefix(staging.path()).ok().map(Path::to_path_buf))
                .collect()
        })
        .collect();
    let mut all = Vec::new();
    walk(staging.path(), staging.path(), &mut all).map_err(|e| io_fail(staging.path(), e))?;
    all.sort();
    let manifest_name = PathBuf::from("build.toml");
    let mut rest: Vec<&PathBuf> = all
        .iter()
        .filter(|p| **p != manifest_name && !layer_files.iter().flatten().any(|l| l == *p))
        .collect();
    rest.push(&manifest_name);
    for rel in rest {
        trickle(&staging.path().join(rel), &out.join(rel), Duration::ZERO)?;
    }
    // Pauses stay well inside `watch`'s default settle time (1 s): a writer that stops for
    // longer mid-file looks finished to any settle rule, and needs `[files] ready` markers.
    let pause = (interval / (2 * PIECES as u32)).min(MAX_PAUSE);
    for (k, files) in layer_files.iter().enumerate() {
        if k > 0 {
            std::thread::sleep(interval);
        }
        for rel in files {
            trickle(&staging.path().join(rel), &out.join(rel), pause)?;
        }
        eprintln!("synth: layer {} written", manifest.first_layer + k as u32);
    }
    Ok(SynthSummary {
        dir: out.to_path_buf(),
        ..summary
    })
}

/// `synth --stream`, with the summary as `synth` prints it.
pub fn run_cmd(out: &Path, params: &SynthParams, interval_s: f64) -> CmdResult {
    if !(interval_s.is_finite() && (0.0..=3600.0).contains(&interval_s)) {
        return Err(Failure::Usage(format!(
            "--interval must be between 0 and 3600 seconds, got {interval_s}"
        )));
    }
    let s = run(out, params, Duration::from_secs_f64(interval_s))?;
    println!("streamed {} layers to {}", s.layers, s.dir.display());
    Ok(())
}
