//! Helpers shared by the integration tests: small hand-made builds and the CLI.
#![allow(dead_code, clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// The CLI, with no packed-volume cache: a test sees its own store read (tests of the
/// cache turn it on).
pub fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_stereoct"));
    c.env("STEREOCT_CACHE", "off");
    c
}

/// Runs the CLI and returns (exit code, stdout, stderr).
pub fn run(args: &[&str]) -> (i32, String, String) {
    let out: Output = bin().args(args).output().expect("run stereoct");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A manifest for a small build over `[0, nx*0.24) x [0, ny*0.24)` with these file keys.
pub fn manifest(layers: u32, nx: usize, ny: usize, drop_um: f64, files: &str) -> String {
    format!(
        r#"name = "hand-made"
material = "316L"
layer_thickness_um = 60.0
platform_drop_um = {drop_um}
grid_spacing_um = 240.0
first_layer = 1
last_layer = {layers}

[region]
x_mm = [0.0, {x1}]
y_mm = [0.0, {y1}]

[calibration]
baseline_mm = 676.0
focal_length_px = 11328.0
working_distance_mm = 600.0
reprojection_error_px = 0.064

[spread]
axis = "x"
first_direction = "+"
rule = "alternate"

[files]
{files}
"#,
        x1 = nx as f64 * 0.24,
        y1 = ny as f64 * 0.24,
    )
}

pub const CSV_FILES: &str = r#"unfused = "layers/{layer:04}-unfused.csv"
fused = "layers/{layer:04}-fused.csv""#;

/// Vic-3D style CSV of `f(X, Y)` on a slightly jittered lattice that covers the grid
/// with a margin (pixel x, y every 5 px).
pub fn csv_surface(nx: usize, ny: usize, f: impl Fn(f64, f64) -> f64) -> String {
    let mut s = String::from("\"x\",\"y\",\"Z\",\"sigma\",\"X\",\"Y\"\n");
    for j in 0..ny + 4 {
        for i in 0..nx + 4 {
            let jitter = |k: usize| ((k * 7919 % 13) as f64 / 13.0 - 0.5) * 0.03;
            let x = (i as f64 - 2.0) * 0.24 + jitter(i + 3 * j);
            let y = (j as f64 - 2.0) * 0.24 + jitter(2 * i + j + 1);
            s.push_str(&format!(
                "{},{},{:.7},0.01,{x:.6},{y:.6}\n",
                5 * i + 27,
                5 * j + 27,
                f(x, y)
            ));
        }
    }
    s
}

/// A build directory with `layers` layers of CSV surfaces from `unfused(layer, x, y)` and
/// `fused(layer, x, y)`.
pub fn csv_build(
    dir: &Path,
    layers: u32,
    nx: usize,
    ny: usize,
    unfused: impl Fn(u32, f64, f64) -> f64,
    fused: impl Fn(u32, f64, f64) -> f64,
) -> PathBuf {
    std::fs::create_dir_all(dir.join("layers")).unwrap();
    std::fs::write(
        dir.join("build.toml"),
        manifest(layers, nx, ny, 60.0, CSV_FILES),
    )
    .unwrap();
    for l in 1..=layers {
        let u = csv_surface(nx, ny, |x, y| unfused(l, x, y));
        let f = csv_surface(nx, ny, |x, y| fused(l, x, y));
        std::fs::write(dir.join(format!("layers/{l:04}-unfused.csv")), u).unwrap();
        std::fs::write(dir.join(format!("layers/{l:04}-fused.csv")), f).unwrap();
    }
    dir.to_path_buf()
}

/// Every file under `dir` with its bytes, sorted by path.
pub fn all_bytes(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).unwrap().display().to_string();
                out.push((rel, std::fs::read(&p).unwrap()));
            }
        }
    }
    out.sort();
    out
}

/// A fixture directory named `tag` under cargo's per-target scratch folder, emptied first.
/// A fixed name (not one per process) so that a shared fixture, which no test can remove
/// when its binary ends, is replaced by the next run instead of piling up.
pub fn fixture_dir(tag: &str) -> PathBuf {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("stereoct-{tag}"));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

/// A synthetic build of `layers` layers (seed `seed`) ingested into a store in
/// `fixture_dir(tag)`; returns the store's path.
pub fn synth_store(tag: &str, layers: u32, seed: u64) -> PathBuf {
    use stereoct_ingest::pipeline::{IngestOptions, ingest};
    use stereoct_ingest::synth::{self, SynthParams};
    let dir = fixture_dir(tag);
    let params = SynthParams {
        layers,
        seed,
        ..SynthParams::default()
    };
    synth::synth(&dir.join("build"), &params, &|| {}).unwrap();
    let mut opts = IngestOptions::new(dir.join("s.zarr"));
    opts.force = true;
    ingest(&dir.join("build"), &opts, &|| {}).unwrap();
    dir.join("s.zarr")
}
