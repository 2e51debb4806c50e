//! Inputs that broke a reader under `fuzz/` and hand-made hostile ones, kept in
//! `tests/fuzz-regressions/<target>/` (one folder per fuzz target). Every file goes through the
//! reader its target fuzzes and must come back as a value or an error that names the file,
//! never a panic; the hand-made ones also have their known outcome checked.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};

use stereoct_ingest::formats::vic3d::{self, PointCloud, ReadOptions};
use stereoct_ingest::{Grid, IngestError, Limits, Manifest, formats::tiffio};

/// What a reader gave back, kept for the outcome checks.
#[derive(Debug)]
enum Read {
    Cloud(PointCloud),
    Manifest(Box<Manifest>),
    Raster,
}

fn regressions(target: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fuzz-regressions")
        .join(target)
}

fn grid(nx: usize, ny: usize) -> Grid {
    Grid {
        origin_mm: [0.0, 0.0],
        spacing_mm: 0.24,
        nx,
        ny,
    }
}

/// The width and height a TIFF header claims, as the fuzz target takes its grid from them.
fn claimed_size(path: &Path) -> (usize, usize) {
    std::fs::File::open(path)
        .ok()
        .and_then(|f| tiff::decoder::Decoder::new(std::io::BufReader::new(f)).ok())
        .and_then(|mut d| d.dimensions().ok())
        .map_or((1, 1), |(w, h)| (w as usize, h as usize))
}

/// The reader `target` fuzzes, with the options the fuzz target passes.
fn read(target: &str, path: &Path) -> Result<Read, IngestError> {
    let limits = Limits::default();
    match target {
        "vic3d_csv" => {
            let opts = ReadOptions {
                keep_mm: Some([-100.0, 100.0, -100.0, 100.0]),
                need_pixels: false,
            };
            vic3d::read_csv(path, &opts, &limits).map(Read::Cloud)
        }
        "manifest" => Manifest::load(path).map(|m| {
            // What the pipeline derives from an accepted manifest must not overflow either.
            let _ = m.grid().len();
            Read::Manifest(Box::new(m))
        }),
        "tiff_f32_map" => {
            let (nx, ny) = claimed_size(path);
            tiffio::read_f32_map(path, &grid(nx, ny), &limits).map(|_| Read::Raster)
        }
        "gray8_mask" => {
            let g = tiffio::read_gray8(path, &limits)?;
            let m = tiffio::read_mask(path, &grid(g.width, g.height), &limits)?;
            assert_eq!(m.data, g.data, "{}", path.display());
            Ok(Read::Raster)
        }
        other => panic!("no reader for fuzz target {other}"),
    }
}

/// Every file of `target` through its reader; errors must name the file they are about.
fn read_all(target: &str) -> Vec<(String, Result<Read, String>)> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(regressions(target))
        .unwrap()
        .map(|e| e.unwrap().path())
        .collect();
    paths.sort();
    assert!(!paths.is_empty(), "no regression inputs for {target}");
    paths
        .iter()
        .map(|path| {
            let name = path.file_name().unwrap().to_string_lossy().into_owned();
            let got = read(target, path).map_err(|e| e.to_string());
            if let Err(msg) = &got {
                assert!(
                    msg.contains(&path.display().to_string()),
                    "{target}/{name}: the error does not name the file: {msg}"
                );
            }
            (name, got)
        })
        .collect()
}

/// The outcome of the file called `name`: an error containing `needle`, or (for "ok") a value.
fn outcome<'a>(got: &'a [(String, Result<Read, String>)], name: &str) -> &'a Result<Read, String> {
    &got.iter()
        .find(|(n, _)| n == name)
        .unwrap_or_else(|| panic!("regression input {name} is missing"))
        .1
}

fn assert_err(got: &[(String, Result<Read, String>)], name: &str, needle: &str) {
    match outcome(got, name) {
        Err(msg) => assert!(msg.contains(needle), "{name}: {msg}"),
        Ok(v) => panic!("{name}: expected an error containing {needle:?}, got {v:?}"),
    }
}

#[test]
fn vic3d_csv_inputs_are_read_or_refused_cleanly() {
    let got = read_all("vic3d_csv");
    // A 64 KiB parse chunk ending inside a two-byte character.
    match outcome(&got, "chunk-boundary-inside-utf8-char.csv") {
        Ok(Read::Cloud(c)) => assert_eq!((c.rows, c.xy.len()), (4000, 4000)),
        other => panic!("{other:?}"),
    }
    assert_err(
        &got,
        "million-columns.csv",
        "million-columns.csv:2:8: row has 3 fields, the header has 1000000",
    );
    // A million unnamed columns and no Z: refused, and the message stays short enough to read.
    match outcome(&got, "million-columns-no-z.csv") {
        Err(msg) => {
            assert!(msg.contains(":1:1: missing required column \"Z\""), "{msg}");
            assert!(msg.len() < 2_000, "{} bytes of error", msg.len());
        }
        other => panic!("{other:?}"),
    }
    assert_err(
        &got,
        "msvc-nan-spelling.csv",
        "msvc-nan-spelling.csv:4:11: column \"sigma\": expected a number, found \"1.#QNAN\"",
    );
    assert_err(
        &got,
        "overflow-to-inf-on-correlated-point.csv",
        "overflow-to-inf-on-correlated-point.csv:15:5: column \"Z\" is inf on a point whose sigma (0.01) says it correlated",
    );
    // NaN and infinity in every spelling Rust reads, on rows whose sigma drops them.
    match outcome(&got, "nan-inf-spellings-uncorrelated.csv") {
        Ok(Read::Cloud(c)) => {
            assert_eq!((c.rows, c.uncorrelated, c.xy.len()), (13, 10, 3));
            assert_eq!(c.z, vec![0.5, 0.25, 0.125]);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn manifest_inputs_are_read_or_refused_cleanly() {
    let got = read_all("manifest");
    // The TOML parser stops at its nesting limit, long before the stack would.
    for name in [
        "nested-arrays-100k.toml",
        "nested-inline-tables-50k.toml",
        "dotted-key-20k-deep.toml",
        "header-20k-deep.toml",
    ] {
        assert_err(&got, name, "max recursion depth met");
    }
    assert_err(
        &got,
        "300k-element-name.toml",
        "300k-element-name.toml:5:8:",
    );
    match outcome(&got, "one-mib-name.toml") {
        Ok(Read::Manifest(m)) => assert_eq!(m.name.len(), (1 << 20) + 34),
        other => panic!("{other:?}"),
    }
    assert_err(
        &got,
        "nan-spacing.toml",
        "grid_spacing_um must be positive, got NaN",
    );
    assert_err(
        &got,
        "inf-thickness.toml",
        "layer_thickness_um must be a finite non-negative number, got inf",
    );
    assert_err(
        &got,
        "negative-nan-baseline.toml",
        "calibration.baseline_mm must be positive, got NaN",
    );
    assert_err(
        &got,
        "region-1e300-at-tiny-spacing.toml",
        "at 1e-300 um gives more grid nodes than can be counted",
    );
    assert_err(
        &got,
        "width-255-placeholder.toml",
        "unknown placeholder {layer:0255}",
    );
}

#[test]
fn tiff_f32_map_inputs_are_read_or_refused_cleanly() {
    let got = read_all("tiff_f32_map");
    for name in ["claims-4g-square.tif", "claims-one-row-past-max-side.tif"] {
        assert_err(&got, name, "larger than allowed (limit exceeded)");
    }
    assert_err(
        &got,
        "float64-samples.tif",
        "expected 32-bit float samples, found 64-bit float",
    );
    for name in ["strip-claims-4gib.tif", "offsets-count-2to30.tif"] {
        assert_err(
            &got,
            name,
            "TIFF asks for more memory than allowed to decode it (limit exceeded)",
        );
    }
}

#[test]
fn gray8_mask_inputs_are_read_or_refused_cleanly() {
    let got = read_all("gray8_mask");
    assert_err(
        &got,
        "claims-4g-square.tif",
        "larger than allowed (limit exceeded)",
    );
    // The PNG decoder checks the sides against ours as it reads the header.
    for name in ["claims-2g-square.png", "claims-max-side-plus-one.png"] {
        assert_err(&got, name, "PNG: Image size exceeds limit (limit exceeded)");
    }
}
