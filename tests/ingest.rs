//! `stereoct ingest` and `stereoct info`: metrics, accuracy against the truth, in-situ
//! appends, and every kind of bad input.

#![allow(clippy::unwrap_used, clippy::needless_range_loop)]

use std::path::Path;

use stereoct_ingest::formats::tiffio;
use stereoct_ingest::pipeline::{IngestOptions, ingest};
use stereoct_ingest::store::{Channel, Store};
use stereoct_ingest::synth::{self, SurfaceFormat, SynthParams};
use stereoct_ingest::{Limits, Manifest, Map2};

mod common;
use common::{all_bytes, csv_build, manifest, run};

fn map(nx: usize, ny: usize, f: impl Fn(usize, usize) -> f32) -> Map2 {
    let mut m = Map2::filled(nx, ny, 0.0);
    for j in 0..ny {
        for i in 0..nx {
            m.set(i, j, f(i, j));
        }
    }
    m
}

const TIFF_FILES: &str = r#"unfused = "u{layer}.tif"
fused = "f{layer}.tif"
platform = "platform.tif""#;

#[test]
fn metrics_exact_on_hand_made_gridded_maps() {
    let dir = tempfile::tempdir().unwrap();
    let (nx, ny) = (6, 4);
    // Multiples of 1/1024 mm: every formula is exact in f32.
    let q = |v: i32| v as f32 / 1024.0;
    let platform = map(nx, ny, |i, _| q(i as i32 - 2));
    let zu = |l: u32| map(nx, ny, move |i, j| q(10 * l as i32 + i as i32 - j as i32));
    let zf = |l: u32| {
        map(nx, ny, move |i, j| {
            if l == 2 && (i, j) == (3, 1) {
                f32::NAN
            } else {
                q(-(60 + 5 * l as i32) + 2 * j as i32 - i as i32)
            }
        })
    };
    tiffio::write_f32_map(&dir.path().join("platform.tif"), &platform).unwrap();
    for l in 1..=3 {
        tiffio::write_f32_map(&dir.path().join(format!("u{l}.tif")), &zu(l)).unwrap();
        tiffio::write_f32_map(&dir.path().join(format!("f{l}.tif")), &zf(l)).unwrap();
    }
    // 62.5 um = 64/1024 mm
    std::fs::write(
        dir.path().join("build.toml"),
        manifest(3, nx, ny, 62.5, TIFF_FILES),
    )
    .unwrap();
    let out = dir.path().join("s.zarr");
    ingest(dir.path(), &IngestOptions::new(&out), &|| {}).unwrap();
    let store = Store::open(&out).unwrap();
    assert_eq!(store.layers(), &[1, 2, 3]);
    let dz = 64.0 / 1024.0;
    let mut h_prev = vec![0f64; nx * ny];
    for l in 1..=3u32 {
        let (u, f) = (zu(l), zf(l));
        let fb = if l == 1 { platform.clone() } else { zf(l - 1) };
        let t = store.read_map(Channel::Thickness, l).unwrap();
        let d = store.read_map(Channel::Densification, l).unwrap();
        let ft = store.read_map(Channel::FusedThickness, l).unwrap();
        let h = store.read_map(Channel::Height, l).unwrap();
        assert_eq!(store.read_map(Channel::Unfused, l).unwrap().data, u.data);
        for k in 0..nx * ny {
            let want_t = u.data[k] as f64 - fb.data[k] as f64 + dz;
            let want_d = u.data[k] as f64 - f.data[k] as f64;
            let want_f = want_t - want_d;
            let want_h = h_prev[k] + want_f;
            let same = |got: f32, want: f64| (got.is_nan() && want.is_nan()) || got as f64 == want;
            assert!(
                same(t.data[k], want_t),
                "T layer {l} at {k}: {} vs {want_t}",
                t.data[k]
            );
            assert!(same(d.data[k], want_d), "D layer {l} at {k}");
            assert!(same(ft.data[k], want_f), "F layer {l} at {k}");
            assert!(
                same(h.data[k], want_h),
                "H layer {l} at {k}: {} vs {want_h}",
                h.data[k]
            );
            h_prev[k] = want_h;
        }
    }
    // The NaN of layer 2's fused surface: D and F of layer 2, T of layer 3, and H from
    // layer 2 on are all "no data".
    let k = nx + 3;
    assert!(store.read_map(Channel::Densification, 2).unwrap().data[k].is_nan());
    assert!(store.read_map(Channel::Thickness, 3).unwrap().data[k].is_nan());
    assert!(!store.read_map(Channel::Densification, 3).unwrap().data[k].is_nan());
    assert!(store.read_map(Channel::Height, 3).unwrap().data[k].is_nan());
}

/// Error statistics (um) of `got` against `truth`, over nodes where both have data.
fn error_um(got: &Map2, truth: &Map2) -> (f64, f64, usize) {
    let (mut ss, mut max, mut n) = (0.0, 0.0f64, 0);
    for (g, t) in got.data.iter().zip(&truth.data) {
        if g.is_finite() && t.is_finite() {
            let e = (*g as f64 - *t as f64).abs() * 1000.0;
            ss += e * e;
            max = max.max(e);
            n += 1;
        }
    }
    ((ss / n as f64).sqrt(), max, n)
}

#[test]
fn resampled_surfaces_match_the_truth() {
    let dir = tempfile::tempdir().unwrap();
    let params = SynthParams {
        layers: 2,
        seed: 5,
        ..SynthParams::default()
    };
    synth::synth(dir.path(), &params, &|| {}).unwrap();
    let out = dir.path().join("s.zarr");
    ingest(dir.path(), &IngestOptions::new(&out), &|| {}).unwrap();
    let store = Store::open(&out).unwrap();
    let m = Manifest::load(&dir.path().join("build.toml")).unwrap();
    let g = m.grid();
    for (ch, what) in [(Channel::Unfused, "unfused"), (Channel::Fused, "fused")] {
        let got = store.read_map(ch, 2).unwrap();
        let truth = tiffio::read_f32_map(
            &dir.path().join(format!("truth/0002-{what}.tif")),
            &g,
            &Limits::default(),
        )
        .unwrap();
        let (rms, max, n) = error_um(&got, &truth);
        let nan = got.data.iter().filter(|v| v.is_nan()).count() as f64 / got.data.len() as f64;
        eprintln!(
            "{what}: rms {rms:.2} um, max {max:.1} um over {n} nodes, {:.2}% no data",
            nan * 100.0
        );
        // The points carry 2.5 um of measurement noise; sharp part edges dominate the rest.
        // scipy's cubic griddata on the same points: see tests/python/test_accuracy_vs_scipy.py.
        assert!(rms < 6.0, "{what}: rms {rms} um");
        assert!(nan < 0.02, "{what}: {nan} no data");
        assert!(n > g.len() * 9 / 10);
    }
    // Registered geometry against the true mask.
    let geo = store.read_geometry(2).unwrap();
    let truth =
        tiffio::read_gray8(&dir.path().join("truth/0002-mask.tif"), &Limits::default()).unwrap();
    let (mut inter, mut union) = (0, 0);
    for (a, b) in geo.data.iter().zip(&truth.data) {
        inter += usize::from(*a != 0 && *b != 0);
        union += usize::from(*a != 0 || *b != 0);
    }
    let iou = inter as f64 / union as f64;
    assert!(iou > 0.9, "geometry IoU {iou}");
}

#[test]
fn append_equals_one_go_and_reingest_is_idempotent() {
    let dir = tempfile::tempdir().unwrap();
    let params = SynthParams {
        layers: 4,
        seed: 2,
        surfaces: SurfaceFormat::Tiff,
        ..SynthParams::default()
    };
    synth::synth(dir.path(), &params, &|| {}).unwrap();
    let whole = dir.path().join("whole.zarr");
    ingest(dir.path(), &IngestOptions::new(&whole), &|| {}).unwrap();

    let parts = dir.path().join("parts.zarr");
    let (c, _, e) = run(&[
        "ingest",
        dir.path().to_str().unwrap(),
        "--out",
        parts.to_str().unwrap(),
        "--layers",
        "1..2",
    ]);
    assert_eq!(c, 0, "{e}");
    // Appending out of sequence is refused before anything is written.
    let (c, _, e) = run(&[
        "ingest",
        dir.path().to_str().unwrap(),
        "--out",
        parts.to_str().unwrap(),
        "--append",
        "--layers",
        "4..4",
    ]);
    assert_eq!(c, 2, "{e}");
    assert!(e.contains("layer 4 needs layer 3 in the store"), "{e}");
    let (c, _, e) = run(&[
        "ingest",
        dir.path().to_str().unwrap(),
        "--out",
        parts.to_str().unwrap(),
        "--append",
        "--layers",
        "3..4",
    ]);
    assert_eq!(c, 0, "{e}");
    let (a, b) = (Store::open(&whole).unwrap(), Store::open(&parts).unwrap());
    assert_eq!(a.layers(), b.layers());
    for ch in Channel::FLOAT {
        for l in 1..=4 {
            let (x, y) = (a.read_map(ch, l).unwrap(), b.read_map(ch, l).unwrap());
            assert!(
                x.data
                    .iter()
                    .zip(&y.data)
                    .all(|(p, q)| p.to_bits() == q.to_bits()),
                "{ch} layer {l}"
            );
        }
    }
    // Re-ingesting a layer in the middle gives the same bytes, and recomputes those above.
    let before = all_bytes(&parts);
    let (c, out, e) = run(&[
        "ingest",
        dir.path().to_str().unwrap(),
        "--out",
        parts.to_str().unwrap(),
        "--append",
        "--layers",
        "2",
        "--json",
    ]);
    assert_eq!(c, 0, "{e}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["layers_recomputed"], serde_json::json!([3, 4]));
    assert!(all_bytes(&parts) == before, "re-ingest changed bytes");
}

#[test]
fn interrupted_ingest_lists_only_complete_layers() {
    let dir = tempfile::tempdir().unwrap();
    let b = csv_build(
        dir.path(),
        3,
        10,
        8,
        |l, x, _| 0.001 * l as f64 + 0.002 * x,
        |l, _, y| -0.05 - 0.001 * (l as f64) * y,
    );
    // Layer 3 is corrupt: the run fails there, after layers 1 and 2 are written.
    std::fs::write(
        b.join("layers/0003-fused.csv"),
        "\"X\",\"Y\",\"Z\"\n1,2,oops\n",
    )
    .unwrap();
    let out = dir.path().join("s.zarr");
    let mut opts = IngestOptions::new(&out);
    opts.batch = 1;
    // A new store is all or nothing: nothing at the path, nothing left beside it.
    let e = ingest(&b, &opts, &|| {}).unwrap_err().to_string();
    assert!(e.contains("0003-fused.csv:2:5"), "{e}");
    assert!(!out.exists());
    let left: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
    // Appending stops at the bad layer with the good ones listed.
    opts.layers = Some((1, 2));
    ingest(&b, &opts, &|| {}).unwrap();
    opts.layers = Some((3, 3));
    opts.append = true;
    let e = ingest(&b, &opts, &|| {}).unwrap_err().to_string();
    assert!(e.contains("0003-fused.csv:2:5"), "{e}");
    let store = Store::open(&out).unwrap();
    assert_eq!(store.layers(), &[1, 2]);
    let u = store.read_map(Channel::Unfused, 2).unwrap();
    // Z = 0.002 + 0.002 X at node (5, 0): X = 1.2 mm (linear, so cubic reproduces it)
    assert!((u.get(5, 0) - 0.0044).abs() < 1e-6, "{}", u.get(5, 0));
    assert!(store.read_map(Channel::Unfused, 3).is_err());
}

fn ok_build(dir: &Path) -> std::path::PathBuf {
    csv_build(
        dir,
        2,
        10,
        8,
        |_, x, y| 0.01 * x - 0.005 * y,
        |_, x, _| -0.08 + 0.001 * x,
    )
}

/// Runs ingest on a build with one fault; it must exit 1, name `needle`, and leave no
/// store that claims the failed layer.
fn assert_fails(build: &Path, extra: &[&str], code: i32, needle: &[&str]) {
    let out = build.join("s.zarr");
    let mut args = vec![
        "ingest",
        build.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    let (c, _, e) = run(&args);
    assert_eq!(c, code, "exit code for {needle:?}: {e}");
    assert!(!e.contains("panicked"), "{e}");
    for n in needle {
        assert!(e.contains(n), "expected {n:?} in: {e}");
    }
    if out.exists()
        && let Ok(s) = Store::open(&out)
    {
        assert!(
            s.layers().len() < 2,
            "a failed ingest left a complete-looking store"
        );
    }
}

fn with_file(name: &str, contents: &str, needle: &[&str]) {
    let dir = tempfile::tempdir().unwrap();
    let b = ok_build(dir.path());
    std::fs::write(b.join(name), contents).unwrap();
    assert_fails(&b, &[], 1, needle);
}

#[test]
fn bad_csv_files() {
    with_file(
        "layers/0001-unfused.csv",
        "\"X\",\"Y\",\"sigma\"\n1,2,0\n",
        &["0001-unfused.csv:1:1", "missing required column \"Z\""],
    );
    with_file(
        "layers/0002-fused.csv",
        "\"X\",\"Y\",\"Z\"\n1,2,0.1\n1,2.5,x1\n",
        &["0002-fused.csv:3:7", "expected a number"],
    );
    with_file(
        "layers/0001-fused.csv",
        "",
        &["0001-fused.csv", "empty file"],
    );
    with_file(
        "layers/0001-fused.csv",
        "\"X\",\"Y\",\"Z\",\"sigma\"\r\n",
        &["0001-fused.csv", "header only"],
    );
    with_file(
        "layers/0001-fused.csv",
        "X,Y,Z,sigma\n0,0,0,-1\n0,0,0,-1\n",
        &["0001-fused.csv", "no correlated points"],
    );
    with_file(
        "layers/0001-fused.csv",
        "X,Y,Z,sigma\n0,0,0,0\n1,0,NaN,0.01\n",
        &["0001-fused.csv:3:5", "NaN"],
    );
    with_file(
        "layers/0001-fused.csv",
        "X,Y,Z,sigma\n0,0,0,0\n1,0,inf,0.01\n",
        &["0001-fused.csv:3:5", "inf"],
    );
    with_file(
        "layers/0001-fused.csv",
        "X,Y,Z\n0,0,0\n1,0,0\n0,0,0.1\n",
        &["0001-fused.csv:4:1", "duplicate point"],
    );
    with_file(
        "layers/0001-fused.csv",
        "X,Y,Z\n100,100,0\n101,100,0\n100,101,0\n",
        &[
            "0001-fused.csv",
            "0 correlated points inside the region",
            "3 outside",
        ],
    );
}

#[test]
fn missing_layers_and_files() {
    let dir = tempfile::tempdir().unwrap();
    let b = ok_build(dir.path());
    std::fs::remove_file(b.join("layers/0002-fused.csv")).unwrap();
    assert_fails(
        &b,
        &[],
        1,
        &["0002-fused.csv", "layer 2 fused surface file is missing"],
    );
    // Fewer layers on disk than the manifest says: the first absent one is named, and
    // nothing is written.
    let dir = tempfile::tempdir().unwrap();
    let b = ok_build(dir.path());
    let m = std::fs::read_to_string(b.join("build.toml"))
        .unwrap()
        .replace("last_layer = 2", "last_layer = 5");
    std::fs::write(b.join("build.toml"), m).unwrap();
    assert_fails(
        &b,
        &[],
        1,
        &[
            "0003-unfused.csv",
            "layer 3 unfused surface file is missing",
        ],
    );
    assert!(!b.join("s.zarr").exists());
    // No manifest at all.
    let dir = tempfile::tempdir().unwrap();
    assert_fails(dir.path(), &[], 1, &["build.toml", "no build manifest"]);
}

#[test]
fn bad_tiffs_and_masks() {
    let (nx, ny) = (10, 8);
    let setup = |files: &str| {
        let dir = tempfile::tempdir().unwrap();
        let b = ok_build(dir.path());
        std::fs::write(b.join("build.toml"), manifest(2, nx, ny, 60.0, files)).unwrap();
        for l in 1..=2 {
            tiffio::write_f32_map(&b.join(format!("u{l}.tif")), &Map2::filled(nx, ny, 0.0))
                .unwrap();
            tiffio::write_f32_map(&b.join(format!("f{l}.tif")), &Map2::filled(nx, ny, -0.1))
                .unwrap();
        }
        dir
    };
    let files = "unfused = \"u{layer}.tif\"\nfused = \"f{layer}.tif\"";
    // Wrong size.
    let dir = setup(files);
    tiffio::write_f32_map(&dir.path().join("f2.tif"), &Map2::filled(nx + 1, ny, 0.0)).unwrap();
    assert_fails(
        dir.path(),
        &[],
        1,
        &["f2.tif", "map is 11 x 8 but the grid is 10 x 8"],
    );
    // Wrong type.
    let dir = setup(files);
    tiffio::write_gray8(&dir.path().join("u1.tif"), nx, ny, &vec![3; nx * ny]).unwrap();
    assert_fails(
        dir.path(),
        &[],
        1,
        &["u1.tif", "expected 32-bit float samples, found 8-bit"],
    );
    // Wrong band count.
    let dir = setup(files);
    let rgb = image::RgbImage::new(nx as u32, ny as u32);
    rgb.save(dir.path().join("u1.tif")).unwrap();
    assert_fails(dir.path(), &[], 1, &["u1.tif", "3 bands"]);
    // Not a TIFF.
    let dir = setup(files);
    std::fs::write(dir.path().join("u1.tif"), b"II*\0garbage").unwrap();
    assert_fails(dir.path(), &[], 1, &["u1.tif", "not a readable TIFF"]);
    // Mask of the wrong size.
    let dir = setup(&format!("{files}\nmask = \"m{{layer}}.png\""));
    for l in 1..=2 {
        image::GrayImage::new(nx as u32, ny as u32 + 2)
            .save(dir.path().join(format!("m{l}.png")))
            .unwrap();
    }
    assert_fails(
        dir.path(),
        &[],
        1,
        &["m1.png", "mask is 10 x 10 but the grid is 10 x 8"],
    );
}

#[test]
fn absurd_dimensions_are_capped() {
    // A TIFF header claiming 100000 x 100000 pixels must not be allocated.
    let dir = tempfile::tempdir().unwrap();
    let b = ok_build(dir.path());
    let mut tif = Vec::new();
    tif.extend_from_slice(b"II*\0\x08\0\0\0");
    let entries: [(u16, u16, u32, u32); 8] = [
        (256, 4, 1, 100_000), // width
        (257, 4, 1, 100_000), // height
        (258, 3, 1, 32),      // bits per sample
        (259, 3, 1, 1),       // no compression
        (262, 3, 1, 1),       // black is zero
        (273, 4, 1, 200),     // strip offset
        (279, 4, 1, 4),       // strip byte count
        (339, 3, 1, 3),       // float samples
    ];
    tif.extend_from_slice(&(entries.len() as u16).to_le_bytes());
    for (tag, ty, n, v) in entries {
        tif.extend_from_slice(&tag.to_le_bytes());
        tif.extend_from_slice(&ty.to_le_bytes());
        tif.extend_from_slice(&n.to_le_bytes());
        tif.extend_from_slice(&v.to_le_bytes());
    }
    tif.extend_from_slice(&[0; 4]);
    tif.resize(204, 0);
    std::fs::write(b.join("platform.tif"), &tif).unwrap();
    let m = std::fs::read_to_string(b.join("build.toml"))
        .unwrap()
        .replace("[files]\n", "[files]\nplatform = \"platform.tif\"\n");
    std::fs::write(b.join("build.toml"), m).unwrap();
    assert_fails(&b, &[], 1, &["platform.tif"]);
    // And a manifest whose region asks for an absurd grid.
    let m = std::fs::read_to_string(b.join("build.toml"))
        .unwrap()
        .replace("platform = \"platform.tif\"\n", "")
        .replace("x_mm = [0.0, 2.4]", "x_mm = [0.0, 1e9]");
    std::fs::write(b.join("build.toml"), &m).unwrap();
    assert_fails(&b, &[], 1, &["build.toml", "limit exceeded"]);
    // Both sides absurd: their product would overflow; still a clear error, no panic.
    let m: String = m
        .lines()
        .map(|l| {
            if l.starts_with("y_mm") {
                "y_mm = [0.0, 1e15]"
            } else {
                l
            }
        })
        .collect::<Vec<_>>()
        .join("\n");
    assert!(m.contains("1e15"), "the manifest has no y range");
    std::fs::write(b.join("build.toml"), &m).unwrap();
    assert_fails(
        &b,
        &[],
        1,
        &["build.toml", "more grid nodes than can be counted"],
    );
}

#[test]
fn manifest_typo_and_store_exists() {
    let dir = tempfile::tempdir().unwrap();
    let b = ok_build(dir.path());
    let good = std::fs::read_to_string(b.join("build.toml")).unwrap();
    std::fs::write(
        b.join("build.toml"),
        good.replace("platform_drop_um", "platfrom_drop_um"),
    )
    .unwrap();
    assert_fails(
        &b,
        &[],
        1,
        &[
            "build.toml:4:1",
            "unknown field `platfrom_drop_um`",
            "did you mean `platform_drop_um`?",
        ],
    );
    // A huge file in the manifest's place is refused before it is read whole.
    let mut huge = good.clone();
    huge.push_str(&"# padding\n".repeat(1_700_000));
    std::fs::write(b.join("build.toml"), &huge).unwrap();
    assert_fails(&b, &[], 1, &["build.toml", "more than 16777216 bytes"]);
    std::fs::write(b.join("build.toml"), &good).unwrap();

    let out = b.join("s.zarr");
    let (c, _, e) = run(&[
        "ingest",
        b.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{e}");
    let before = all_bytes(&out);
    let (c, _, e) = run(&[
        "ingest",
        b.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 1);
    assert!(
        e.contains("s.zarr") && e.contains("already exists; use --append"),
        "{e}"
    );
    assert!(
        all_bytes(&out) == before,
        "a refused ingest touched the store"
    );
    let (c, _, e) = run(&[
        "ingest",
        b.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--force",
    ]);
    assert_eq!(c, 0, "{e}");
    // A directory that is not a store is never replaced, even with --force.
    let other = dir.path().join("precious");
    std::fs::create_dir_all(&other).unwrap();
    std::fs::write(other.join("notes.txt"), "keep me").unwrap();
    let (c, _, _) = run(&[
        "ingest",
        b.to_str().unwrap(),
        "--out",
        other.to_str().unwrap(),
        "--force",
    ]);
    assert_eq!(c, 1);
    assert!(other.join("notes.txt").exists());
}

#[test]
fn usage_errors_exit_2() {
    let dir = tempfile::tempdir().unwrap();
    let b = ok_build(dir.path());
    let out = b.join("s.zarr");
    let (b, o) = (b.to_str().unwrap(), out.to_str().unwrap());
    for args in [
        vec!["ingest", b, "--out", o, "--layers", "5..3"],
        vec!["ingest", b, "--out", o, "--layers", "1..9"],
        vec!["ingest", b, "--out", o, "--interp", "spline"],
        vec!["ingest", b],
        vec!["frobnicate"],
    ] {
        let (c, _, e) = run(&args);
        assert_eq!(c, 2, "{args:?}: {e}");
        assert!(!out.exists());
    }
}

#[test]
fn info_reports_the_store() {
    let dir = tempfile::tempdir().unwrap();
    let b = ok_build(dir.path());
    let out = b.join("s.zarr");
    let (c, _, e) = run(&[
        "ingest",
        b.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{e}");
    let (c, text, e) = run(&["info", out.to_str().unwrap(), "--json"]);
    assert_eq!(c, 0, "{e}");
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["layers"], serde_json::json!([1, 2]));
    assert_eq!(v["grid"], serde_json::json!([2, 8, 10]));
    assert_eq!(v["spacing_mm"], serde_json::json!([0.06, 0.24, 0.24]));
    assert_eq!(v["origin_mm"], serde_json::json!([0.0, 0.0, 0.0]));
    let ch = v["channels"].as_array().unwrap();
    assert_eq!(ch.len(), 6);
    let d = ch.iter().find(|c| c["name"] == "densification").unwrap();
    // D = (0.01 X - 0.005 Y) - (-0.08 + 0.001 X) = 0.08 + 0.009 X - 0.005 Y on the grid
    let (lo, hi) = (0.08 - 0.005 * 7.0 * 0.24, 0.08 + 0.009 * 9.0 * 0.24);
    assert!((d["min_mm"].as_f64().unwrap() - lo).abs() < 1e-5, "{d}");
    assert!((d["max_mm"].as_f64().unwrap() - hi).abs() < 1e-5, "{d}");
    assert!((v["calibration"]["z_error_um"].as_f64().unwrap() - 5.97).abs() < 0.01);
    let (c, text, _) = run(&["info", out.to_str().unwrap()]);
    assert_eq!(c, 0);
    assert!(
        text.contains("10 x 8 nodes at 0.240 mm") && text.contains("densification"),
        "{text}"
    );
    let (c, _, e) = run(&["info", dir.path().to_str().unwrap()]);
    assert_eq!(c, 1);
    assert!(e.contains("not a stereoct store"), "{e}");
}

#[test]
fn a_reader_that_closes_the_pipe_ends_info_quietly_with_sigpipes_status() {
    let dir = tempfile::tempdir().unwrap();
    let b = csv_build(
        dir.path(),
        2,
        12,
        9,
        |l, _, _| 0.06 * f64::from(l),
        |l, _, _| 0.06 * f64::from(l) - 0.03,
    );
    let store = dir.path().join("s.zarr");
    let (code, _, err) = run(&[
        "ingest",
        b.to_str().unwrap(),
        "--out",
        store.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    // The reader is gone before the command starts.
    let (reader, writer) = std::io::pipe().unwrap();
    drop(reader);
    let out = common::bin()
        .args(["info", store.to_str().unwrap()])
        .stdout(writer)
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(141), "{err}");
    assert!(err.is_empty(), "{err}");
}
