//! `ingest` of a build given as stereo image pairs (`synth --stereo`): correlated,
//! triangulated and resampled like exported point clouds, against the build ingested from
//! the truth surfaces; `--keep-points`; and the manifest and file errors of image builds.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use stereoct_ingest::Map2;
use stereoct_ingest::store::{Channel, Store};
use stereoct_ingest::synth::SynthParams;
use stereoct_ingest::synth::stereo::{StereoParams, synth_stereo};

mod common;
use common::run;

/// Two layers seen by a 640 x 480 px pair at the dissertation's geometry (the middle
/// 37 x 26 mm of the sample, across the L-shaped extrusion, the comb and a rectangle).
const SIZE: [usize; 2] = [640, 480];

struct Built {
    _dir: tempfile::TempDir,
    build: PathBuf,
    images: PathBuf,
}

/// The stereo build, ingested from its images (points kept) once for all tests.
fn built() -> &'static Built {
    static B: OnceLock<Built> = OnceLock::new();
    B.get_or_init(|| {
        let dir = tempfile::tempdir().unwrap();
        let build = dir.path().join("build");
        let params = SynthParams {
            layers: 2,
            seed: 3,
            ..SynthParams::default()
        };
        let sp = StereoParams {
            size: Some(SIZE),
            target: false,
            ..StereoParams::default()
        };
        synth_stereo(&build, &params, &sp, &|| {}).unwrap();
        let images = dir.path().join("images.zarr");
        let (c, _, e) = run(&[
            "ingest",
            build.to_str().unwrap(),
            "--out",
            images.to_str().unwrap(),
            "--keep-points",
            build.join("points").to_str().unwrap(),
        ]);
        assert_eq!(c, 0, "{e}");
        Built {
            _dir: dir,
            build,
            images,
        }
    })
}

/// A copy of the build's manifest whose `[files]` section is `files`, in a new build
/// directory `dir` holding copies of `copy` (paths relative to the build).
fn rebuild(dir: &Path, files: &str, copy: &[String]) {
    let b = built();
    let text = std::fs::read_to_string(b.build.join("build.toml")).unwrap();
    let head = &text[..text.find("[files]").unwrap()];
    std::fs::create_dir_all(dir).unwrap();
    std::fs::write(dir.join("build.toml"), format!("{head}[files]\n{files}\n")).unwrap();
    for rel in copy {
        let to = dir.join(rel);
        std::fs::create_dir_all(to.parent().unwrap()).unwrap();
        std::fs::copy(b.build.join(rel), to).unwrap();
    }
}

/// RMS difference in um over the nodes where both maps have data, and that count.
fn rms_um(a: &Map2, b: &Map2) -> (f64, usize) {
    let (mut ss, mut n) = (0.0, 0);
    for (x, y) in a.data.iter().zip(&b.data) {
        if x.is_finite() && y.is_finite() {
            ss += ((*x as f64 - *y as f64) * 1000.0).powi(2);
            n += 1;
        }
    }
    ((ss / n.max(1) as f64).sqrt(), n)
}

/// The nodes within `r` nodes of a change of `mask`.
fn near_a_part_edge(mask: &stereoct_ingest::Mask2, r: usize) -> Vec<bool> {
    let (nx, ny) = (mask.nx, mask.ny);
    let mut out = vec![false; nx * ny];
    for j in 0..ny {
        for i in 0..nx {
            let v = mask.data[j * nx + i] != 0;
            let (i0, i1, j0, j1) = (
                i.saturating_sub(r),
                (i + r).min(nx - 1),
                j.saturating_sub(r),
                (j + r).min(ny - 1),
            );
            out[j * nx + i] =
                (j0..=j1).any(|jj| (i0..=i1).any(|ii| (mask.data[jj * nx + ii] != 0) != v));
        }
    }
    out
}

const CHANNELS: [(Channel, &str); 6] = [
    (Channel::Unfused, "unfused"),
    (Channel::Fused, "fused"),
    (Channel::Thickness, "T"),
    (Channel::Densification, "D"),
    (Channel::FusedThickness, "F"),
    (Channel::Height, "H"),
];

#[test]
fn a_build_from_images_matches_the_build_from_its_truth_surfaces() {
    let b = built();
    let tmp = tempfile::tempdir().unwrap();
    let truth_build = tmp.path().join("truth-build");
    let copy: Vec<String> = (1..=2)
        .flat_map(|l| ["unfused", "fused", "mask"].map(|w| format!("truth/{l:04}-{w}.tif")))
        .collect();
    rebuild(
        &truth_build,
        "unfused = \"truth/{layer:04}-unfused.tif\"\nfused = \"truth/{layer:04}-fused.tif\"\nmask = \"truth/{layer:04}-mask.tif\"",
        &copy,
    );
    let truth = tmp.path().join("truth.zarr");
    let (c, _, e) = run(&[
        "ingest",
        truth_build.to_str().unwrap(),
        "--out",
        truth.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{e}");
    let (got, want) = (
        Store::open(&b.images).unwrap(),
        Store::open(&truth).unwrap(),
    );
    for layer in 1..=2 {
        let near_edge = near_a_part_edge(&want.read_geometry(layer).unwrap(), 5);
        for (ch, name) in CHANNELS {
            let g = got.read_map(ch, layer).unwrap();
            let w = want.read_map(ch, layer).unwrap();
            let (rms, n) = rms_um(&g, &w);
            let mut away = g.clone();
            for (v, &e) in away.data.iter_mut().zip(&near_edge) {
                if e {
                    *v = f32::NAN;
                }
            }
            let (rms_away, n_away) = rms_um(&away, &w);
            eprintln!(
                "layer {layer} {name}: rms {rms:.2} um over {n} nodes, {rms_away:.2} um over the {n_away} more than 1.2 mm from a part edge"
            );
            // The pair sees about 37 x 26 mm of the 102 x 76 mm region: 150 x 105 nodes.
            assert!(n > 12_000 && n < 25_000, "layer {layer} {name}: {n} nodes");
            assert!(
                n_away > n / 2,
                "layer {layer} {name}: {n_away} of {n} nodes"
            );
            // Subsets of 1.5 mm round the 60-120 um part edges; away from them the error is
            // the matching noise. A mirrored axis, a wrong frame or a swapped camera is off
            // by tens to hundreds of um over the whole view (surfaces tilt, parts move).
            assert!(rms < 15.0, "layer {layer} {name}: rms {rms:.2} um");
            assert!(
                rms_away < 7.0,
                "layer {layer} {name}: rms {rms_away:.2} um off the edges"
            );
        }
        // The registered geometry (the fused left image, Otsu's threshold) against the truth.
        let (g, w) = (
            got.read_geometry(layer).unwrap(),
            want.read_geometry(layer).unwrap(),
        );
        let seen = got.read_map(Channel::Fused, layer).unwrap();
        let (mut inter, mut union) = (0, 0);
        for k in 0..g.data.len() {
            if seen.data[k].is_finite() {
                inter += usize::from(g.data[k] != 0 && w.data[k] != 0);
                union += usize::from(g.data[k] != 0 || w.data[k] != 0);
            }
        }
        let iou = inter as f64 / union.max(1) as f64;
        eprintln!("layer {layer}: geometry IoU {iou:.3} over {union} nodes");
        assert!(union > 500 && iou > 0.9, "IoU {iou} over {union}");
    }
}

#[test]
fn kept_points_reingest_to_the_same_values() {
    let b = built();
    let tmp = tempfile::tempdir().unwrap();
    let csv_build = tmp.path().join("csv-build");
    let copy: Vec<String> = (1..=2)
        .flat_map(|l| {
            [
                format!("points/{l:04}-unfused.csv"),
                format!("points/{l:04}-fused.csv"),
                format!("images/{l:04}-fused_0.tif"),
            ]
        })
        .collect();
    rebuild(
        &csv_build,
        "unfused = \"points/{layer:04}-unfused.csv\"\nfused = \"points/{layer:04}-fused.csv\"\nimage = \"images/{layer:04}-fused_0.tif\"\nimage_threshold = 128.0",
        &copy,
    );
    let head = std::fs::read_to_string(csv_build.join("points/0001-fused.csv")).unwrap();
    assert!(head.starts_with("\"x\",\"y\",\"X\",\"Y\",\"Z\",\"sigma\",\"q\",\"r\"\n"));
    let out = tmp.path().join("csv.zarr");
    let (c, _, e) = run(&[
        "ingest",
        csv_build.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{e}");
    let (a, k) = (Store::open(&b.images).unwrap(), Store::open(&out).unwrap());
    for layer in 1..=2 {
        for (ch, name) in CHANNELS {
            let (x, y) = (
                a.read_map(ch, layer).unwrap(),
                k.read_map(ch, layer).unwrap(),
            );
            let same = x
                .data
                .iter()
                .zip(&y.data)
                .all(|(p, q)| p.to_bits() == q.to_bits());
            assert!(same, "layer {layer} {name} differs");
        }
        let (x, y) = (
            a.read_geometry(layer).unwrap(),
            k.read_geometry(layer).unwrap(),
        );
        let differ = x.data.iter().zip(&y.data).filter(|(p, q)| p != q).count();
        assert_eq!(
            differ, 0,
            "layer {layer}: geometry differs at {differ} nodes"
        );
    }
}

/// Runs `ingest` on a copy of the build with `edit` applied to its manifest and returns
/// (exit code, stderr); the store must not appear on failure.
fn ingest_edited(edit: impl Fn(&Path, String) -> String) -> (i32, String, PathBuf) {
    ingest_edited_with(edit, &[], &[])
}

/// [`ingest_edited`] with more arguments and environment variables.
fn ingest_edited_with(
    edit: impl Fn(&Path, String) -> String,
    extra: &[&str],
    env: &[(&str, &Path)],
) -> (i32, String, PathBuf) {
    let b = built();
    let tmp = tempfile::tempdir().unwrap().keep();
    let dir = tmp.join("build");
    let mut copy = vec!["cal.xml".to_string()];
    for side in ["0", "1"] {
        for w in ["unfused", "fused"] {
            copy.push(format!("images/0001-{w}_{side}.tif"));
        }
    }
    let text = std::fs::read_to_string(b.build.join("build.toml")).unwrap();
    let files = &text[text.find("[files]").unwrap() + 8..];
    rebuild(&dir, files.trim_end(), &copy);
    let m = std::fs::read_to_string(dir.join("build.toml")).unwrap();
    std::fs::write(
        dir.join("build.toml"),
        edit(&dir, m.replace("last_layer = 2", "last_layer = 1")),
    )
    .unwrap();
    let out = tmp.join("s.zarr");
    let got = common::bin()
        .args([
            "ingest",
            dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ])
        .args(extra)
        .envs(env.iter().copied())
        .output()
        .unwrap();
    let (c, e) = (
        got.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&got.stderr).into_owned(),
    );
    if c != 0 {
        assert!(!out.exists(), "a failed ingest left {}", out.display());
    }
    (c, e, dir)
}

#[test]
fn image_builds_without_a_usable_calibration_fail_naming_the_file() {
    // No calibration file named.
    let (c, e, _) = ingest_edited(|_, m| m.replace("file = \"cal.xml\"\n", ""));
    assert_eq!(c, 1, "{e}");
    assert!(
        e.contains("build.toml:") && e.contains("stereo calibration"),
        "{e}"
    );
    // Named but not there.
    let (c, e, _) = ingest_edited(|d, m| {
        std::fs::remove_file(d.join("cal.xml")).unwrap();
        m
    });
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("cal.xml") && e.contains("missing"), "{e}");
    // A calibration that is not one.
    let (c, e, _) = ingest_edited(|d, m| {
        std::fs::write(d.join("cal.xml"), "<project><calibration/></project>").unwrap();
        m
    });
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("cal.xml"), "{e}");
}

#[test]
fn unreadable_or_mismatched_images_fail_naming_the_file() {
    let (c, e, _) = ingest_edited(|d, m| {
        std::fs::write(d.join("images/0001-fused_1.tif"), b"II*\0 not a tiff").unwrap();
        m
    });
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("images/0001-fused_1.tif"), "{e}");
    // A right image of another size than the left.
    let (c, e, _) = ingest_edited(|d, m| {
        let mut img = stereoct_stereo::image::GrayImage::filled(320, 240, 0.0);
        for (k, v) in img.data.iter_mut().enumerate() {
            *v = ((k * 37) % 251) as f32;
        }
        stereoct_stereo::render::write_tiff(&d.join("images/0001-unfused_1.tif"), &img, 8).unwrap();
        m
    });
    assert_eq!(c, 1, "{e}");
    assert!(
        e.contains("images/0001-unfused_0.tif") && e.contains("images/0001-unfused_1.tif"),
        "{e}"
    );
    assert!(e.contains("320 x 240"), "{e}");
    // The image missing altogether.
    let (c, e, _) = ingest_edited(|d, m| {
        std::fs::remove_file(d.join("images/0001-unfused_0.tif")).unwrap();
        m
    });
    assert_eq!(c, 1, "{e}");
    assert!(
        e.contains("images/0001-unfused_0.tif") && e.contains("unfused left image"),
        "{e}"
    );
}

#[test]
fn mixing_a_point_cloud_and_images_for_one_state_fails_with_the_line() {
    let (c, e, _) = ingest_edited(|_, m| {
        m.replace(
            "[files]\n",
            "[files]\nunfused = \"layers/{layer:04}-unfused.csv\"\n",
        )
    });
    assert_eq!(c, 1, "{e}");
    assert!(
        e.contains("build.toml:")
            && e.contains("files.unfused (a surface file) and files.unfused_left"),
        "{e}"
    );
    let line = e.split("build.toml:").nth(1).unwrap();
    assert!(line.starts_with(|ch: char| ch.is_ascii_digit()), "{e}");
}

/// Ingest speed from images: layers correlated two at a time (`--batch 2`, the default)
/// against one at a time (`--batch 1`, the two pairs of a layer still side by side and
/// each correlation parallel inside), interleaved. A 1400 x 1000 px pair (step 5, 29 px
/// subsets) is about 52,000 points.
/// `cargo test --test ingest_images bench -- --ignored --nocapture`
#[test]
#[ignore = "benchmark: prints the table, takes minutes"]
fn bench_ingest_from_images() {
    use stereoct_ingest::pipeline::{IngestOptions, ingest};
    let dir = tempfile::tempdir().unwrap();
    let build = dir.path().join("build");
    let layers = 4;
    let params = SynthParams {
        layers,
        seed: 9,
        ..SynthParams::default()
    };
    let sp = StereoParams {
        size: Some([1400, 1000]),
        target: false,
        ..StereoParams::default()
    };
    synth_stereo(&build, &params, &sp, &|| {}).unwrap();
    let runs = 3;
    let mut times: Vec<Vec<f64>> = vec![Vec::new(); 2];
    for run in 0..runs {
        for (case, batch) in [1usize, 2].into_iter().enumerate() {
            let mut opts = IngestOptions::new(dir.path().join(format!("s{run}-{batch}.zarr")));
            opts.batch = batch;
            let t = std::time::Instant::now();
            ingest(&build, &opts, &|| {}).unwrap();
            times[case].push(t.elapsed().as_secs_f64());
        }
    }
    println!("| layers at once | s per {layers} layers min / median / max | layers/s (median) |");
    println!("| --- | --- | --- |");
    for (case, batch) in [1, 2].into_iter().enumerate() {
        let t = &mut times[case];
        t.sort_by(f64::total_cmp);
        println!(
            "| {batch} | {:.2} / {:.2} / {:.2} | {:.3} |",
            t[0],
            t[t.len() / 2],
            t[t.len() - 1],
            layers as f64 / t[t.len() / 2]
        );
    }
}

#[test]
fn synth_stereo_is_deterministic_and_refuses_bad_options() {
    let tmp = tempfile::tempdir().unwrap();
    let params = SynthParams {
        layers: 1,
        seed: 11,
        ..SynthParams::default()
    };
    let sp = StereoParams {
        size: Some([96, 64]),
        bits: 12,
        ..StereoParams::default()
    };
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    synth_stereo(&a, &params, &sp, &|| {}).unwrap();
    synth_stereo(&b, &params, &sp, &|| {}).unwrap();
    for rel in [
        "build.toml",
        "cal.xml",
        "images/0001-unfused_0.tif",
        "images/0001-unfused_1.tif",
        "images/0001-fused_0.tif",
        "images/0001-fused_1.tif",
        "calibration/pose_01_0.tif",
        "calibration/pose_14_1.tif",
        "calibration/target.toml",
    ] {
        let (x, y) = (
            std::fs::read(a.join(rel)).unwrap(),
            std::fs::read(b.join(rel)).unwrap(),
        );
        assert!(x == y, "{rel} differs between two runs");
    }
    // 12 bits in 16-bit pixels, and the manifest names the true masks for the geometry.
    let img = stereoct_stereo::image::GrayImage::read(&a.join("images/0001-fused_0.tif")).unwrap();
    let max = img.data.iter().copied().fold(0.0f32, f32::max);
    assert!(max > 255.0 && max <= 4095.0, "max {max}");
    let m = std::fs::read_to_string(a.join("build.toml")).unwrap();
    assert!(
        m.contains("mask = \"truth/{layer:04}-mask.tif\"") && !m.contains("image ="),
        "{m}"
    );
    let out = tmp.path().join("c");
    for bad in [
        &["--bits", "10"][..],
        &["--stereo-size", "10x10"],
        &["--subset", "30"],
    ] {
        let mut args = vec![
            "synth",
            "--out",
            out.to_str().unwrap(),
            "--layers",
            "1",
            "--stereo",
        ];
        args.extend_from_slice(bad);
        let (c, _, e) = run(&args);
        assert_eq!(c, 2, "{bad:?}: {e}");
    }
    let (c, _, e) = run(&["synth", "--out", out.to_str().unwrap(), "--bits", "8"]);
    assert_eq!(c, 2, "--bits without --stereo: {e}");
}

/// `watch` takes an image build as `ingest` does: each pair correlated (while its files
/// settle), and the watched store is the batch one byte for byte.
#[test]
fn a_watched_image_build_equals_the_batch_ingest() {
    let b = built();
    let dir = tempfile::tempdir().unwrap();
    let watched = dir.path().join("watched.zarr");
    let (c, out, e) = run(&[
        "watch",
        b.build.to_str().unwrap(),
        "--store",
        watched.to_str().unwrap(),
        "--once",
        "--settle-ms",
        "300",
    ]);
    assert_eq!(c, 0, "{e}");
    let events: Vec<serde_json::Value> = out
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let layers: Vec<&serde_json::Value> = events.iter().filter(|e| e["event"] == "layer").collect();
    assert_eq!(layers.len(), 2, "{events:?}");
    assert!(layers.iter().all(|e| e["read_ahead"] == true), "{events:?}");
    assert!(
        layers.iter().all(|e| e["points"].as_u64().unwrap() > 1000),
        "{events:?}"
    );
    // The shared store kept its points (its records say where), so batch it again.
    let batched = dir.path().join("batched.zarr");
    let (c, _, e) = run(&[
        "ingest",
        b.build.to_str().unwrap(),
        "--out",
        batched.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{e}");
    let (a, z) = (common::all_bytes(&watched), common::all_bytes(&batched));
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|x| x.0.clone()).collect::<Vec<_>>();
    assert_eq!(names(&a), names(&z));
    for ((name, x), (_, y)) in a.iter().zip(&z) {
        assert!(x == y, "{name} differs from the batch ingest's");
    }
}

/// `correlate --json` of layer 1's pair of `state` in the shared build, with `extra` flags.
fn correlate_json(state: &str, extra: &[&str]) -> serde_json::Value {
    let b = built();
    let tmp = tempfile::tempdir().unwrap();
    let image = |side: &str| {
        b.build
            .join(format!("images/0001-{state}_{side}.tif"))
            .display()
            .to_string()
    };
    let (l, r) = (image("0"), image("1"));
    let cal = b.build.join("cal.xml").display().to_string();
    let out = tmp.path().join("p.csv").display().to_string();
    let mut args = vec![
        "correlate",
        "--calibration",
        &cal,
        "--left",
        &l,
        "--right",
        &r,
        "--out",
        &out,
        "--json",
    ];
    args.extend_from_slice(extra);
    let (c, o, e) = run(&args);
    assert_eq!(c, 0, "{e}");
    serde_json::from_str(&o).unwrap()
}

/// The `<tr>` of `layer`'s `state` in the report's stereo table: (matched, failed, sigma).
fn stereo_row(html: &str, layer: u32, state: &str) -> Option<(u64, u64, String)> {
    let at = html.find("id=\"stereo-table\"")?;
    let key = format!("<tr><td class=\"n\">{layer}</td><td>{state}</td>");
    let row = &html[at..][html[at..].find(&key)? + key.len()..];
    let row = &row[..row.find("</tr>")?];
    let cells: Vec<&str> = row
        .split("<td class=\"n\">")
        .skip(1)
        .map(|c| c.trim_end_matches("</td>"))
        .collect();
    // Subset / step, matched, failed, failed %, median sigma.
    Some((
        cells[1].parse().ok()?,
        cells[2].parse().ok()?,
        cells[4].to_string(),
    ))
}

#[test]
fn the_report_of_an_image_build_shows_its_calibration_and_matching() {
    let b = built();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("report");
    let (c, _, e) = run(&[
        "report",
        b.images.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-renders",
    ]);
    assert_eq!(c, 0, "{e}");
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert!(
        html.contains("<section id=\"stereo\">"),
        "no stereo section"
    );
    assert!(html.contains("href=\"#stereo\""));
    for state in ["unfused", "fused"] {
        let j = correlate_json(state, &[]);
        let (matched, failed, sigma) = stereo_row(&html, 1, state).unwrap();
        assert_eq!(matched, j["matched"].as_u64().unwrap(), "{state}");
        assert_eq!(failed, j["failed"].as_u64().unwrap(), "{state}");
        assert_eq!(
            sigma,
            format!("{:.4}", j["median_sigma_px"].as_f64().unwrap()),
            "{state}"
        );
        assert!(matched > 5000 && failed > 0, "{matched} {failed}");
    }
    assert!(stereo_row(&html, 2, "fused").is_some());
    // The true cameras: 676 mm apart, each 600 mm from the middle of what they see, so
    // 2 asin(338 / 600) = 68.57 degrees between them; the cal.xml gives no reprojection
    // error, so the uncertainty takes the manifest's 0.064 px: 600^2 (0.063 + 0.064) /
    // (676 x 11328 x ~1.0015) = 5.96 um.
    let cal = &html[html.find("<section id=\"stereo\">").unwrap()..];
    let cal = &cal[..cal.find("stereo-table").unwrap()];
    for want in [
        "676.00 mm",
        "68.57\u{b0}",
        "not in the file",
        "\u{b1}5.96 \u{b5}m",
        "cal.xml",
    ] {
        assert!(cal.contains(want), "{want} not in {cal}");
    }

    // A build of point clouds has no such section.
    let pc = tmp.path().join("pc");
    let (c, _, e) = run(&["synth", "--out", pc.to_str().unwrap(), "--layers", "1"]);
    assert_eq!(c, 0, "{e}");
    let store = tmp.path().join("pc.zarr");
    let (c, _, e) = run(&[
        "ingest",
        pc.to_str().unwrap(),
        "--out",
        store.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{e}");
    let out = tmp.path().join("pc-report");
    let (c, _, e) = run(&[
        "report",
        store.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-renders",
    ]);
    assert_eq!(c, 0, "{e}");
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    assert!(!html.contains("id=\"stereo\"") && !html.contains("#stereo"));
}

#[test]
fn a_correlation_area_in_the_manifest_selects_what_correlate_selects() {
    let (c, e, dir) = ingest_edited(|d, m| {
        // Zero on the left half of the area, so the mask and the ROI both cut.
        let mut mask = stereoct_stereo::image::GrayImage::filled(SIZE[0], SIZE[1], 0.0);
        for (k, v) in mask.data.iter_mut().enumerate() {
            if k % SIZE[0] >= 200 {
                *v = 255.0;
            }
        }
        stereoct_stereo::render::write_tiff(&d.join("aoi.tif"), &mask, 8).unwrap();
        format!("{m}\n[correlation]\nroi = [100, 120, 330, 300]\nmask = \"aoi.tif\"\n")
    });
    assert_eq!(c, 0, "{e}");
    let store = Store::open(&dir.parent().unwrap().join("s.zarr")).unwrap();
    let rec = &store.record(1).unwrap().provenance["files"];
    let mask = dir.join("aoi.tif").display().to_string();
    for state in ["unfused", "fused"] {
        let j = correlate_json(state, &["--roi", "100,120,330,300", "--mask", &mask]);
        let got = &rec[state]["correlation"];
        for k in ["matched", "failed", "masked", "lattice", "median_sigma_px"] {
            assert_eq!(got[k], j[k], "{state} {k}: {got} vs {j}");
        }
        // The ROI holds 47 x 37 lattice points, the mask keeps those at x >= 200.
        assert_eq!(j["lattice"], serde_json::json!([47, 37]));
        assert_eq!(j["masked"], 20 * 37);
        assert_eq!(got["roi"], serde_json::json!([100, 120, 330, 300]));
        assert_eq!(got["mask"]["file"], "aoi.tif");
    }
}

#[test]
fn a_bad_correlation_area_fails_naming_the_manifest_or_the_mask() {
    let with =
        |area: &'static str| move |_: &Path, m: String| format!("{m}\n[correlation]\n{area}\n");
    // A ROI reaching outside the 640 x 480 image: only the images tell.
    let (c, e, _) = ingest_edited(with("roi = [10, 10, 640, 200]"));
    assert_eq!(c, 1, "{e}");
    let line = |e: &str| {
        let at = e.find("build.toml:").unwrap() + "build.toml:".len();
        e[at..]
            .split(':')
            .take(2)
            .map(str::to_string)
            .collect::<Vec<_>>()
    };
    assert!(
        e.contains("640 x 480") && e.contains("correlation.roi"),
        "{e}"
    );
    let text = |dir: &Path| std::fs::read_to_string(dir.join("build.toml")).unwrap();
    let (_, _, dir) = ingest_edited(with("roi = [10, 10, 640, 200]"));
    let roi_line = text(&dir)
        .lines()
        .position(|l| l.starts_with("roi ="))
        .unwrap()
        + 1;
    assert_eq!(line(&e), vec![roi_line.to_string(), "1".to_string()], "{e}");
    // x0 > x1: refused when the manifest is read.
    let (c, e, _) = ingest_edited(with("roi = [300, 10, 200, 200]"));
    assert_eq!(c, 1, "{e}");
    assert_eq!(line(&e), vec![roi_line.to_string(), "1".to_string()], "{e}");
    // A negative or short ROI is not one.
    let (c, e, _) = ingest_edited(with("roi = [10, -1, 20, 20]"));
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("build.toml:"), "{e}");
    // A missing mask, a mask of another size, a mask outside the build.
    let (c, e, _) = ingest_edited(with("mask = \"aoi.png\""));
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("aoi.png") && !e.contains("build.toml:"), "{e}");
    let (c, e, _) = ingest_edited(|d: &Path, m: String| {
        let mask = stereoct_stereo::image::GrayImage::filled(320, 240, 255.0);
        stereoct_stereo::render::write_tiff(&d.join("aoi.tif"), &mask, 8).unwrap();
        format!("{m}\n[correlation]\nmask = \"aoi.tif\"\n")
    });
    assert_eq!(c, 1, "{e}");
    assert!(
        e.contains("aoi.tif") && e.contains("320 x 240") && e.contains("640 x 480"),
        "{e}"
    );
    let (c, e, _) = ingest_edited(with("mask = \"../aoi.png\""));
    assert_eq!(c, 1, "{e}");
    assert!(
        e.contains("build.toml:") && e.contains("correlation.mask"),
        "{e}"
    );
}

#[test]
fn a_correlation_area_in_a_build_of_point_clouds_is_refused_with_its_line() {
    let m = format!(
        "{}\n[correlation]\nroi = [0, 0, 10, 10]\n",
        common::manifest(1, 10, 10, 60.0, common::CSV_FILES)
    );
    let e = stereoct_ingest::Manifest::parse(&m, Path::new("build.toml"))
        .unwrap_err()
        .to_string();
    let at = m.lines().position(|l| l == "[correlation]").unwrap() + 1;
    assert!(
        e.contains(&format!("build.toml:{at}:1")) && e.contains("camera images"),
        "{e}"
    );
}

/// The main job from camera images: the calibration made from the target images synth
/// writes beside the build (not the true cal.xml), the build ingested with it.
#[test]
fn demo_stereo_calibrates_from_the_target_images_and_ingests_the_images() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let (c, o, e) = run(&[
        "demo",
        "--stereo",
        "--layers",
        "1",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(c, 0, "{o}\n{e}");
    let build = out.join("build");
    // The manifest correlates with the calibration made, and carries its figures.
    let m = stereoct_ingest::Manifest::load(&build.join("build.toml")).unwrap();
    assert_eq!(m.calibration.file.as_deref(), Some("calibrated.toml"));
    let made =
        stereoct_stereo::calib_file::read_calibration(&build.join("calibrated.toml")).unwrap();
    let truth = stereoct_stereo::calib_file::read_calibration(&build.join("cal.xml")).unwrap();
    let eps = made.reprojection_error_px.unwrap();
    assert!(eps > 0.0 && eps < 0.05, "reprojection {eps} px");
    assert_eq!(m.calibration.reprojection_error_px, eps);
    let db = made.baseline_mm() - truth.baseline_mm();
    assert!(
        db.abs() < 0.01 * truth.baseline_mm(),
        "baseline off by {db} mm"
    );
    // In the build's frame: the middle of the view projects where the truth puts it.
    let mid = nalgebra::Vector3::new(51.0, 38.0, 0.1);
    for k in 0..2 {
        let (a, b) = (
            made.cameras[k].project(&mid).unwrap(),
            truth.cameras[k].project(&mid).unwrap(),
        );
        assert!((a - b).norm() < 1.0, "camera {k}: {a} vs {b}");
    }
    assert!(
        o.contains("calibrate:") && o.contains("reprojection error"),
        "{o}"
    );
    assert!(
        o.contains("layer 1 unfused: ") && o.contains("points matched"),
        "{o}"
    );
    let store = Store::open(&out.join("build.zarr")).unwrap();
    assert_eq!(store.layers(), &[1]);
    let html = std::fs::read_to_string(out.join("report/index.html")).unwrap();
    assert!(html.contains("<section id=\"stereo\">") && html.contains("calibrated.toml"));
}

#[test]
fn informed_subsets_in_the_manifest_are_those_of_correlate() {
    let (c, e, dir) = ingest_edited(|_, m| {
        format!("{m}\n[correlation.informed]\nmin_px = 15\ntarget_sigma_px = 0.02\n")
    });
    assert_eq!(c, 0, "{e}");
    let store = Store::open(&dir.parent().unwrap().join("s.zarr")).unwrap();
    let rec = &store.record(1).unwrap().provenance["files"];
    for state in ["unfused", "fused"] {
        let j = correlate_json(
            state,
            &["--informed", "--min-subset", "15", "--target-sigma", "0.02"],
        );
        let got = &rec[state]["correlation"];
        for k in ["matched", "failed", "median_sigma_px"] {
            assert_eq!(got[k], j[k], "{state} {k}: {got} vs {j}");
        }
        assert_eq!(
            got["informed"]["subset_px_used"], j["subset_px_used"],
            "{state}"
        );
        assert_eq!(got["informed"]["clipped"], j["clipped"], "{state}");
        assert_eq!(got["informed"]["min_px"], 15);
    }
    // Settings correlate would refuse are refused with their line.
    let (c, e, _) = ingest_edited(|_, m| format!("{m}\n[correlation.informed]\nmin_px = 14\n"));
    assert_eq!(c, 1, "{e}");
    assert!(
        e.contains("build.toml:") && e.contains("correlation.informed") && e.contains("odd"),
        "{e}"
    );
    let (c, e, _) = ingest_edited(|_, m| format!("{m}\n[correlation.informed]\nmin = 15\n"));
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("build.toml:") && e.contains("min"), "{e}");
}

#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_backend_ingests_what_the_cpu_ingests() {
    let (c, e, dir) = ingest_edited_with(|_, m| m, &["--backend", "gpu"], &[]);
    assert_eq!(c, 0, "{e}");
    let gpu = Store::open(&dir.parent().unwrap().join("s.zarr")).unwrap();
    let cpu = Store::open(&built().images).unwrap();
    for (ch, name) in CHANNELS {
        let (g, c) = (gpu.read_map(ch, 1).unwrap(), cpu.read_map(ch, 1).unwrap());
        // The same points match, so the same nodes have data.
        let holes = |m: &Map2| m.data.iter().filter(|v| !v.is_finite()).count();
        assert_eq!(holes(&g), holes(&c), "{name}");
        let (rms, n) = rms_um(&g, &c);
        let max = g
            .data
            .iter()
            .zip(&c.data)
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .map(|(a, b)| (a - b).abs() * 1000.0)
            .fold(0f32, f32::max);
        assert!(
            n > 1000 && rms < 0.01 && max < 0.25,
            "{name}: {rms} um rms, {max} um at most over {n}"
        );
    }
    let (g, c) = (gpu.record(1).unwrap(), cpu.record(1).unwrap());
    for state in ["unfused", "fused"] {
        let (g, c) = (
            &g.provenance["files"][state]["correlation"],
            &c.provenance["files"][state]["correlation"],
        );
        assert_eq!(g["matched"], c["matched"], "{state}");
        assert_eq!(g["failed"], c["failed"], "{state}");
    }
}

#[test]
fn gpu_backend_without_an_adapter_or_with_informed_subsets_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let none = tmp.path().join("no-driver.json");
    let env = [
        ("WGPU_BACKEND", Path::new("vulkan")),
        ("VK_ICD_FILENAMES", none.as_path()),
        ("VK_DRIVER_FILES", none.as_path()),
    ];
    let (c, e, _) = ingest_edited_with(|_, m| m, &["--backend", "gpu"], &env);
    assert_eq!(c, 1, "{e}");
    assert!(
        e.contains("no GPU adapter") && e.contains("correlating") && e.contains("0001-"),
        "{e}"
    );
    // Informed subsets have no GPU path: a usage error before any image is read.
    let (c, e, _) = ingest_edited_with(
        |_, m| format!("{m}\n[correlation.informed]\nmin_px = 15\n"),
        &["--backend", "gpu"],
        &env,
    );
    assert_eq!(c, 2, "{e}");
    assert!(
        e.contains("correlation.informed") && e.contains("--backend gpu"),
        "{e}"
    );
}
