//! `stereoct correlate` on a rendered stereo pair: the CSV it writes, read back by ingest,
//! against the plane that made the images; and the errors and exit codes of bad input.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use stereoct_ingest::Limits;
use stereoct_ingest::formats::vic3d::{ReadOptions, read_csv};
use stereoct_stereo::calib_file::{to_toml, to_vic3d_xml};
use stereoct_stereo::camera::{Distortion, StereoPair};
use stereoct_stereo::render::{RenderParams, render_pair, write_tiff};

mod common;
use common::run;

const Z_MM: f64 = 0.25;

/// Writes cal.toml, cal.xml, L.tif and R.tif (300 x 220 px of a plane at Z = 0.25 mm).
fn scene(dir: &Path) {
    let pair = StereoPair::looking_down(11328.0, [300, 220], 600.0, 676.0, Distortion::default());
    std::fs::write(dir.join("cal.toml"), to_toml(&pair)).unwrap();
    std::fs::write(dir.join("cal.xml"), to_vic3d_xml(&pair).unwrap()).unwrap();
    let plane = |_: f64, _: f64| Z_MM;
    let [l, r] = render_pair(&pair, [300, 220], &plane, &RenderParams::speckle(21, 0.053)).unwrap();
    write_tiff(&dir.join("L.tif"), &l, 8).unwrap();
    write_tiff(&dir.join("R.tif"), &r, 8).unwrap();
}

fn p(dir: &Path, name: &str) -> String {
    dir.join(name).display().to_string()
}

#[test]
fn correlate_writes_points_ingest_reads() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d);
    // With cal.xml, the left-right check too: good matches hold when matched back.
    for (cal, lr) in [("cal.toml", None), ("cal.xml", Some("0.05"))] {
        let (cal_p, l, r, o) = (p(d, cal), p(d, "L.tif"), p(d, "R.tif"), p(d, "points.csv"));
        let mut a = vec![
            "correlate",
            "--calibration",
            &cal_p,
            "--left",
            &l,
            "--right",
            &r,
            "--out",
            &o,
            "--step",
            "8",
            "--json",
        ];
        if let Some(tol) = lr {
            a.extend(["--lr-check", tol]);
        }
        let (code, out, err) = run(&a);
        assert_eq!(code, 0, "{cal}: {err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        let matched = v["matched"].as_u64().unwrap();
        assert!(matched > 400, "{cal}: {out}");
        let rejected = v["lr_rejected"].as_u64().unwrap();
        match lr {
            None => assert_eq!(rejected, 0, "{out}"),
            Some(_) => assert!(rejected * 50 < matched, "{out}"),
        }
        let opts = ReadOptions {
            keep_mm: None,
            need_pixels: true,
        };
        let cloud = read_csv(&d.join("points.csv"), &opts, &Limits::default()).unwrap();
        assert_eq!(cloud.z.len() as u64, matched);
        assert_eq!(cloud.rows as u64, v["points"].as_u64().unwrap());
        let worst = cloud.z.iter().map(|z| (z - Z_MM).abs()).fold(0.0, f64::max);
        assert!(worst < 0.003, "{cal}: worst |Z - truth| {worst} mm");
    }
}

#[test]
fn an_unwritable_output_is_named_and_leaves_no_file() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d);
    let out = p(d, "missing/points.csv");
    let (code, _, err) = run(&[
        "correlate",
        "--calibration",
        &p(d, "cal.toml"),
        "--left",
        &p(d, "L.tif"),
        "--right",
        &p(d, "R.tif"),
        "--out",
        &out,
        "--step",
        "20",
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("points.csv"), "{err}");
    let left: Vec<_> = std::fs::read_dir(d)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with(".correlate-"))
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn correlate_bad_input_exit_codes() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d);
    let args = |cal: &str, left: &str, extra: &[&str]| -> (i32, String, String) {
        let mut a = vec![
            "correlate".to_string(),
            "--calibration".into(),
            p(d, cal),
            "--left".into(),
            p(d, left),
            "--right".into(),
            p(d, "R.tif"),
            "--out".into(),
            p(d, "o.csv"),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        run(&refs)
    };
    // A missing image: exit 1, naming it.
    let (code, _, err) = args("cal.toml", "missing.tif", &[]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("missing.tif"), "{err}");
    // A one-camera cal.xml: exit 1, naming it.
    let xml = std::fs::read_to_string(d.join("cal.xml")).unwrap();
    let cut = xml.find("  <camera id=\"1\">").unwrap();
    let end = xml.find(" </calibration>").unwrap();
    std::fs::write(d.join("one.xml"), format!("{}{}", &xml[..cut], &xml[end..])).unwrap();
    let (code, _, err) = args("one.xml", "L.tif", &[]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("one.xml") && err.contains("2 cameras"),
        "{err}"
    );
    // A blank image: exit 1, naming it.
    let blank = image::GrayImage::from_pixel(300, 220, image::Luma([90u8]));
    blank.save(d.join("blank.tif")).unwrap();
    let (code, _, err) = args("cal.toml", "blank.tif", &[]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("blank.tif") && err.contains("blank"), "{err}");
    // Images of another size than the calibration's sensor.
    let small = image::GrayImage::from_fn(200, 220, |x, y| {
        image::Luma([((x * 7 + y * 13) % 251) as u8])
    });
    small.save(d.join("small.tif")).unwrap();
    let (code, _, err) = args("cal.toml", "small.tif", &[]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("small.tif") && err.contains("200 x 220"),
        "{err}"
    );
    // A left-right check tolerance that is not a positive number: exit 2.
    let (code, _, err) = args("cal.toml", "L.tif", &["--lr-check", "0"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("left-right"), "{err}");
    // A region outside the image: exit 1; malformed options: exit 2.
    let (code, _, err) = args("cal.toml", "L.tif", &["--roi", "250,10,400,100"]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("not inside"), "{err}");
    let (code, _, err) = args("cal.toml", "L.tif", &["--roi", "1,2,3"]);
    assert_eq!(code, 2, "{err}");
    let (code, _, err) = args("cal.toml", "L.tif", &["--subset", "30"]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("odd"), "{err}");
}

#[test]
fn a_mask_selects_the_control_points_and_bad_masks_are_named() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d);
    let correlate = |mask: &str| {
        run(&[
            "correlate",
            "--calibration",
            &p(d, "cal.toml"),
            "--left",
            &p(d, "L.tif"),
            "--right",
            &p(d, "R.tif"),
            "--out",
            &p(d, "m.csv"),
            "--step",
            "8",
            "--mask",
            &p(d, mask),
            "--json",
        ])
    };
    // The area of interest: x in [100, 220), y in [40, 180); a hole of zeros around (160, 110).
    let aoi = image::GrayImage::from_fn(300, 220, |x, y| {
        let inside = (100..220).contains(&x) && (40..180).contains(&y);
        let hole = (150..170).contains(&x) && (100..120).contains(&y);
        image::Luma([if inside && !hole { 255 } else { 0 }])
    });
    aoi.save(d.join("aoi.png")).unwrap();
    let (code, out, err) = correlate("aoi.png");
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    // Lattice points on multiples of 8: x 104..=216 (15), y 40..=176 (18), less the hole's
    // x 152..=168 (3) by y 104..=112 (2).
    assert_eq!(v["points"], 15 * 18 - 3 * 2, "{out}");
    let [nx, ny] = [
        v["lattice"][0].as_u64().unwrap(),
        v["lattice"][1].as_u64().unwrap(),
    ];
    assert_eq!(v["masked"].as_u64().unwrap(), nx * ny - (15 * 18 - 3 * 2));
    assert!(v["matched"].as_u64().unwrap() > 250, "{out}");
    let opts = ReadOptions {
        keep_mm: None,
        need_pixels: true,
    };
    let cloud = read_csv(&d.join("m.csv"), &opts, &Limits::default()).unwrap();
    let worst = cloud.z.iter().map(|z| (z - Z_MM).abs()).fold(0.0, f64::max);
    assert!(worst < 0.003, "worst |Z - truth| {worst} mm");
    let text = std::fs::read_to_string(d.join("m.csv")).unwrap();
    for line in text.lines().skip(1) {
        let f: Vec<f64> = line.split(',').map(|t| t.parse().unwrap()).collect();
        let (x, y) = (f[0], f[1]);
        assert!(
            (104.0..=216.0).contains(&x) && (40.0..=176.0).contains(&y),
            "{line}"
        );
        assert!(
            !((152.0..=168.0).contains(&x) && (104.0..=112.0).contains(&y)),
            "{line}"
        );
    }

    // An area of interest away from every default seed (lattice columns 56, 152, 240 and
    // rows 48, 112, 176) is still matched, from seeds of its own.
    image::GrayImage::from_fn(300, 220, |x, y| {
        image::Luma([u8::from((64..140).contains(&x) && (56..100).contains(&y)) * 255])
    })
    .save(d.join("corner.png"))
    .unwrap();
    let (code, out, err) = correlate("corner.png");
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["points"], 10 * 6, "{out}");
    assert!(v["matched"].as_u64().unwrap() >= 55, "{out}");

    // A mask of another size, and one that selects nothing: exit 1, naming the mask.
    image::GrayImage::from_pixel(299, 220, image::Luma([255u8]))
        .save(d.join("narrow.png"))
        .unwrap();
    let (code, _, err) = correlate("narrow.png");
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("narrow.png") && err.contains("299 x 220"),
        "{err}"
    );
    image::GrayImage::from_pixel(300, 220, image::Luma([0u8]))
        .save(d.join("zero.png"))
        .unwrap();
    let (code, _, err) = correlate("zero.png");
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("zero.png") && err.contains("no control point"),
        "{err}"
    );
    assert!(!d.join("m.csv.partial").exists());
}

#[test]
fn informed_subsets_on_the_command_line_and_their_bad_input() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d);
    let correlate = |extra: &[&str]| {
        let mut a = vec![
            "correlate".to_string(),
            "--calibration".into(),
            p(d, "cal.toml"),
            "--left".into(),
            p(d, "L.tif"),
            "--right".into(),
            p(d, "R.tif"),
            "--out".into(),
            p(d, "i.csv"),
            "--step".into(),
            "8".into(),
        ];
        a.extend(extra.iter().map(|s| s.to_string()));
        let refs: Vec<&str> = a.iter().map(String::as_str).collect();
        run(&refs)
    };
    // Rich speckle on one plane: at a loose target the smallest subsets meet it, nothing
    // is clipped, and the plane comes back.
    let (code, out, err) = correlate(&[
        "--informed",
        "--min-subset",
        "11",
        "--target-sigma",
        "0.05",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["subset_px_used"][0], 11, "{out}");
    assert_eq!(v["subset_px"], 29, "{out}");
    assert_eq!(v["clipped"], 0, "{out}");
    let opts = ReadOptions {
        keep_mm: None,
        need_pixels: true,
    };
    let cloud = read_csv(&d.join("i.csv"), &opts, &Limits::default()).unwrap();
    let worst = cloud.z.iter().map(|z| (z - Z_MM).abs()).fold(0.0, f64::max);
    assert!(worst < 0.005, "worst |Z - truth| {worst} mm");
    // Its settings need --informed, and are checked: exit 2.
    let (code, _, err) = correlate(&["--min-subset", "11"]);
    assert_eq!(code, 2, "{err}");
    for bad in [
        ["--min-subset", "12"],
        ["--min-subset", "31"],
        ["--target-sigma", "0"],
    ] {
        let mut a = vec!["--informed"];
        a.extend(bad);
        let (code, _, err) = correlate(&a);
        assert_eq!(code, 2, "{bad:?}: {err}");
        assert!(err.contains("informed"), "{err}");
    }
    // A region image of another size: exit 1, naming it, and no CSV.
    std::fs::remove_file(d.join("i.csv")).unwrap();
    image::GrayImage::from_pixel(100, 100, image::Luma([255u8]))
        .save(d.join("regions.png"))
        .unwrap();
    let (code, _, err) = correlate(&["--informed", "--regions", &p(d, "regions.png")]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("regions.png") && err.contains("100 x 100"),
        "{err}"
    );
    assert!(!d.join("i.csv").exists());
}

/// `correlate` of the scene in `d` into `out`, with `extra` arguments.
fn correlate_args(d: &Path, out: &str, extra: &[&str]) -> Vec<String> {
    let mut a: Vec<String> = ["correlate", "--calibration"].map(String::from).to_vec();
    a.push(p(d, "cal.toml"));
    for (flag, file) in [("--left", "L.tif"), ("--right", "R.tif"), ("--out", out)] {
        a.extend([flag.to_string(), p(d, file)]);
    }
    a.extend(extra.iter().map(|s| s.to_string()));
    a
}

#[test]
#[ignore = "needs a GPU adapter: STEREOCT_REQUIRE_GPU=1 bash tests/run.sh runs it"]
fn gpu_backend_writes_the_cpu_points_and_refuses_informed_subsets() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d);
    let mut rows = Vec::new();
    for backend in ["cpu", "gpu"] {
        let a = correlate_args(
            d,
            &format!("{backend}.csv"),
            &["--backend", backend, "--json"],
        );
        let (code, out, err) = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
        assert_eq!(code, 0, "{backend}: {err}");
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        assert_eq!(v["backend"], backend, "{out}");
        let opts = ReadOptions {
            keep_mm: None,
            need_pixels: true,
        };
        rows.push(read_csv(&d.join(format!("{backend}.csv")), &opts, &Limits::default()).unwrap());
    }
    let (c, g) = (&rows[0], &rows[1]);
    assert!(c.z.len() > 400, "{} matched", c.z.len());
    assert_eq!(c.z.len(), g.z.len());
    let worst =
        c.z.iter()
            .zip(&g.z)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0, f64::max);
    // 1 um of Z is about 0.02 px of disparity here; the two paths agree to 1e-5 px.
    assert!(worst < 1e-3, "worst |Z cpu - Z gpu| {worst} mm");
    let a = correlate_args(d, "informed.csv", &["--backend", "gpu", "--informed"]);
    let (code, _, err) = run(&a.iter().map(String::as_str).collect::<Vec<_>>());
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("CPU only"), "{err}");
    assert!(!d.join("informed.csv").exists());
}

/// With no adapter (Vulkan only, and no driver for it), `--backend gpu` is a runtime error
/// that says so, and writes nothing.
#[test]
fn gpu_backend_without_an_adapter_says_so() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    scene(d);
    let out = common::bin()
        .args(correlate_args(d, "out.csv", &["--backend", "gpu"]))
        .env("WGPU_BACKEND", "vulkan")
        .env("VK_ICD_FILENAMES", d.join("no-driver.json"))
        .env("VK_DRIVER_FILES", d.join("no-driver.json"))
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("no GPU adapter"), "{err}");
    assert!(!d.join("out.csv").exists());
}
