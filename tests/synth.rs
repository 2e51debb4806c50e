//! The synthetic build: deterministic, readable by name, and carrying every phenomenon it
//! claims, measured in the truth it writes.

#![allow(clippy::unwrap_used)]

use std::path::Path;

mod common;
use common::all_bytes;

use stereoct_ingest::formats::tiffio;
use stereoct_ingest::formats::vic3d::{self, ReadOptions};
use stereoct_ingest::synth::{self, SynthParams};
use stereoct_ingest::{Grid, Limits, Manifest, Map2};

const LAYERS: u32 = 8;

fn build(dir: &Path, hole_fraction: f64) -> Manifest {
    let params = SynthParams {
        layers: LAYERS,
        seed: 7,
        hole_fraction,
        ..SynthParams::default()
    };
    synth::synth(dir, &params, &|| {}).unwrap();
    Manifest::load(&dir.join("build.toml")).unwrap()
}

fn truth(dir: &Path, grid: &Grid, layer: u32, what: &str) -> Map2 {
    let p = dir.join(format!("truth/{layer:04}-{what}.tif"));
    tiffio::read_f32_map(&p, grid, &Limits::default()).unwrap()
}

fn anomalies(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("truth/anomalies.json")).unwrap()).unwrap()
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Median over x of (row at y) - mean(rows at y -+ off), in um: a line feature's amplitude.
fn line_amplitude_um(m: &Map2, grid: &Grid, y_mm: f64, off: usize) -> f64 {
    let j = ((y_mm - grid.origin_mm[1]) / grid.spacing_mm).round() as usize;
    median(
        (0..grid.nx)
            .map(|i| {
                let side = 0.5 * (m.get(i, j - off) + m.get(i, j + off)) as f64;
                (m.get(i, j) as f64 - side) * 1000.0
            })
            .collect(),
    )
}

#[test]
fn same_seed_same_bytes_and_other_seed_differs() {
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    let c = tempfile::tempdir().unwrap();
    let p = SynthParams {
        layers: 2,
        seed: 3,
        ..SynthParams::default()
    };
    synth::synth(a.path(), &p, &|| {}).unwrap();
    synth::synth(b.path(), &p, &|| {}).unwrap();
    synth::synth(c.path(), &SynthParams { seed: 4, ..p }, &|| {}).unwrap();
    let (fa, fb, fc) = (
        all_bytes(a.path()),
        all_bytes(b.path()),
        all_bytes(c.path()),
    );
    assert!(fa.len() >= 2 * 5 + 3, "{} files", fa.len());
    assert!(fa == fb, "same seed gave different bytes");
    let csv = |f: &[(String, Vec<u8>)]| {
        f.iter()
            .find(|(n, _)| n.ends_with("0002-fused.csv"))
            .unwrap()
            .1
            .clone()
    };
    assert_ne!(csv(&fa), csv(&fc), "another seed should give another build");
}

#[test]
fn phenomena_are_present_in_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let m = build(dir.path(), 0.02);
    let grid = m.grid();
    let an = anomalies(dir.path());

    // The header parses back by name, columns in a non-alphabetical order.
    let header = std::fs::read_to_string(dir.path().join("layers/0003-unfused.csv")).unwrap();
    let header = header.lines().next().unwrap().to_string();
    let names: Vec<String> = header
        .split(',')
        .map(|s| s.trim_matches('"').to_string())
        .collect();
    let mut sorted = names.clone();
    sorted.sort();
    assert_ne!(names, sorted);
    for need in ["x", "y", "X", "Y", "Z", "sigma"] {
        assert!(
            names.iter().any(|n| n == need),
            "{need} missing from {header}"
        );
    }

    // Densification inside the big extrusion (x 12..42, y 10..26): 50-200 um and parabolic
    // across its width, deepest in the middle.
    let layer = 3;
    let (u, f) = (
        truth(dir.path(), &grid, layer, "unfused"),
        truth(dir.path(), &grid, layer, "fused"),
    );
    let i = ((27.0 - grid.origin_mm[0]) / grid.spacing_mm) as usize;
    let mut ys = Vec::new();
    let mut ds = Vec::new();
    for j in 0..grid.ny {
        let y = grid.y_mm(j);
        if y > 10.2 && y < 25.8 {
            ys.push(y - 18.0);
            ds.push((u.get(i, j) - f.get(i, j)) as f64 * 1000.0);
        }
    }
    assert!(ds.iter().all(|d| (50.0..=200.0).contains(d)), "{ds:?}");
    // least-squares fit d = a + b y + c y^2
    let n = ys.len() as f64;
    let s = |p: i32| ys.iter().map(|y| y.powi(p)).sum::<f64>();
    let t = |p: i32| ys.iter().zip(&ds).map(|(y, d)| y.powi(p) * d).sum::<f64>();
    let a = [[n, s(1), s(2)], [s(1), s(2), s(3)], [s(2), s(3), s(4)]];
    let rhs = [t(0), t(1), t(2)];
    let det = |m: [[f64; 3]; 3]| {
        m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
    };
    let solve = |k: usize| {
        let mut mk = a;
        for r in 0..3 {
            mk[r][k] = rhs[r];
        }
        det(mk) / det(a)
    };
    let (c0, c2) = (solve(0), solve(2));
    let mean = ds.iter().sum::<f64>() / n;
    let ss_tot: f64 = ds.iter().map(|d| (d - mean).powi(2)).sum();
    let ss_res: f64 = ys
        .iter()
        .zip(&ds)
        .map(|(y, d)| (d - (c0 + solve(1) * y + c2 * y * y)).powi(2))
        .sum();
    assert!(c2 < 0.0 && c0 > 100.0, "centre {c0} um, curvature {c2}");
    assert!(
        1.0 - ss_res / ss_tot > 0.9,
        "not parabolic: R^2 = {}",
        1.0 - ss_res / ss_tot
    );

    // The gouge: only in its layers.
    let g = &an["gouge"];
    let (g0, g1) = (
        g["first_layer"].as_u64().unwrap() as u32,
        g["last_layer"].as_u64().unwrap() as u32,
    );
    let gy = g["y_mm"].as_f64().unwrap();
    assert!(
        g0 > 1 && g1 < LAYERS,
        "gouge layers {g0}..{g1} should sit inside the build"
    );
    let depth: Vec<f64> = (1..=LAYERS)
        .map(|l| line_amplitude_um(&truth(dir.path(), &grid, l, "unfused"), &grid, gy, 4))
        .collect();
    let clean: Vec<f64> = (1..=LAYERS)
        .filter(|l| !(g0..=g1).contains(l))
        .map(|l| depth[l as usize - 1])
        .collect();
    let clean_ref = median(clean.clone());
    for l in 1..=LAYERS {
        let rel = depth[l as usize - 1] - clean_ref;
        if (g0..=g1).contains(&l) {
            assert!(rel < -30.0, "layer {l}: gouge only {rel} um deep");
        } else {
            assert!(
                rel.abs() < 8.0,
                "layer {l}: {rel} um at the gouge outside its layers"
            );
        }
    }

    // Streaks grow over the build.
    for st in an["streaks"].as_array().unwrap() {
        let y = st["y_mm"].as_f64().unwrap();
        let first = line_amplitude_um(&truth(dir.path(), &grid, 1, "unfused"), &grid, y, 6);
        let last = line_amplitude_um(&truth(dir.path(), &grid, LAYERS, "unfused"), &grid, y, 6);
        assert!(
            last.abs() > 2.0 * first.abs() && last.abs() > 10.0,
            "streak at {y}: {first} -> {last} um"
        );
        assert_eq!(
            last.signum(),
            st["amplitude_last_um"].as_f64().unwrap().signum()
        );
    }

    // Holes: exactly the fraction asked for, with X, Y, Z zero as Vic-3D writes them.
    let text = std::fs::read_to_string(dir.path().join("layers/0004-fused.csv")).unwrap();
    let rows: Vec<&str> = text.lines().skip(1).collect();
    let holes = rows
        .iter()
        .filter(|r| r.split(',').nth(3) == Some("-1"))
        .count();
    let want = (0.02 * rows.len() as f64).round() as usize;
    assert_eq!(holes, want);
}

#[test]
fn left_image_separates_parts_and_surfaces_move() {
    let dir = tempfile::tempdir().unwrap();
    let m = build(dir.path(), 0.0);
    let grid = m.grid();
    let layer = 2;
    let opts = ReadOptions {
        keep_mm: None,
        need_pixels: true,
    };
    let fused = vic3d::read_csv(
        &dir.path().join("layers/0002-fused.csv"),
        &opts,
        &Limits::default(),
    )
    .unwrap();
    let unfused = vic3d::read_csv(
        &dir.path().join("layers/0002-unfused.csv"),
        &opts,
        &Limits::default(),
    )
    .unwrap();
    let img =
        tiffio::read_gray8(&dir.path().join("images/0002-left.tif"), &Limits::default()).unwrap();
    let mask = tiffio::read_gray8(
        &dir.path().join(format!("truth/{layer:04}-mask.tif")),
        &Limits::default(),
    )
    .unwrap();
    let (mut inter, mut union) = (0usize, 0usize);
    let px = fused.pixel.as_ref().unwrap();
    for (k, xy) in fused.xy.iter().enumerate() {
        let i = ((xy[0] - grid.origin_mm[0]) / grid.spacing_mm).round();
        let j = ((xy[1] - grid.origin_mm[1]) / grid.spacing_mm).round();
        if i < 0.0 || j < 0.0 || i >= grid.nx as f64 || j >= grid.ny as f64 {
            continue;
        }
        let truth = mask.data[j as usize * grid.nx + i as usize] != 0;
        let seen = img.data[px[k][1] as usize * img.width + px[k][0] as usize] >= 128;
        inter += usize::from(truth && seen);
        union += usize::from(truth || seen);
    }
    let iou = inter as f64 / union as f64;
    assert!(iou > 0.9, "IoU {iou}");

    // Same control point, different surface: world X, Y move with the height (parallax).
    let moved = fused
        .xy
        .iter()
        .zip(&unfused.xy)
        .filter(|(a, b)| (a[0] - b[0]).abs() > 0.02)
        .count();
    assert!(
        moved > 1000,
        "only {moved} points moved more than 20 um between surfaces"
    );
    assert!(
        fused
            .xy
            .iter()
            .zip(&unfused.xy)
            .all(|(a, b)| (a[0] - b[0]).abs() < 0.3)
    );
}

/// `--platform-mm W x H --grid-um G` sets the region and the grid: 203 x 135 mm at 144 um
/// writes what `--platform full` writes; another size and grid give their node counts;
/// what synth cannot make is a usage error that writes nothing.
#[test]
fn platform_mm_and_grid_um_set_the_region_and_the_grid() {
    let dir = tempfile::tempdir().unwrap();
    let out = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let synth = |name: &str, extra: &[&str]| {
        let o = out(name);
        let mut args = vec!["synth", "--out", o.as_str(), "--layers", "1"];
        args.extend_from_slice(&["--surfaces", "tiff", "--no-images"]);
        args.extend_from_slice(extra);
        common::run(&args)
    };
    let (code, _, err) = synth("full", &["--platform", "full"]);
    assert_eq!(code, 0, "{err}");
    let (code, _, err) = synth("mm", &["--platform-mm", "203x135", "--grid-um", "144"]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(
        all_bytes(&dir.path().join("full")),
        all_bytes(&dir.path().join("mm"))
    );
    let (code, stdout, err) = synth("other", &["--platform-mm", "150x80", "--grid-um", "96"]);
    assert_eq!(code, 0, "{err}");
    assert!(stdout.contains("grid 1563 x 833"), "{stdout}");
    let m = Manifest::load(&dir.path().join("other/build.toml")).unwrap();
    assert_eq!(
        (m.grid_spacing_um, m.region.x_mm),
        (96.0, [0.0, 1563.0 * 0.096])
    );
    for (extra, want) in [
        (
            &["--platform-mm", "203x135", "--grid-um", "100"][..],
            "multiples of",
        ),
        (
            &["--platform-mm", "90x135", "--grid-um", "144"],
            "102 x 76 mm",
        ),
        (
            &["--platform-mm", "203xa", "--grid-um", "144"],
            "expected WxH",
        ),
        (&["--platform-mm", "203x135"], "--grid-um"),
        (&["--grid-um", "144"], "--platform-mm"),
        (
            &[
                "--platform",
                "full",
                "--platform-mm",
                "203x135",
                "--grid-um",
                "144",
            ],
            "cannot be used",
        ),
    ] {
        let (code, _, err) = synth("bad", extra);
        assert_eq!(code, 2, "{extra:?}: {err}");
        assert!(err.contains(want), "{extra:?}: {err}");
        assert!(!dir.path().join("bad").exists(), "{extra:?} wrote output");
    }
}
