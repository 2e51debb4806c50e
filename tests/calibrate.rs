//! `stereoct calibrate` on rendered target image sets: the calibration it writes against
//! the cameras that made the images, and the errors and exit codes of bad input.

#![allow(clippy::unwrap_used)]

use std::path::Path;

use stereoct_stereo::calib_file::read_calibration;
use stereoct_stereo::render::{RenderParams, render_pair, write_tiff};
use stereoct_stereo::target::TargetSpec;
use stereoct_stereo::target_set::{TargetSetParams, synth_target_set, write_target_set};

mod common;
use common::run;

/// Writes a rendered set of `views` poses into `dir` with `bits`-bit data in TIFFs of
/// `container` bits.
fn target_set(
    dir: &Path,
    spec: TargetSpec,
    views: usize,
    bits: u8,
    container: u8,
) -> TargetSetParams {
    let mut p = TargetSetParams::standard(spec.clone());
    p.views = views;
    p.render.bits = bits;
    let set = synth_target_set(&p).unwrap();
    write_target_set(dir, &set, &spec, container).unwrap();
    p
}

fn s(p: &Path) -> String {
    p.display().to_string()
}

fn calibrate(dir: &Path, target: &Path, out: &Path, extra: &[&str]) -> (i32, String, String) {
    let mut a = vec![
        "calibrate".to_string(),
        s(dir),
        "--target".into(),
        s(target),
        "--out".into(),
        s(out),
    ];
    a.extend(extra.iter().map(|x| x.to_string()));
    let refs: Vec<&str> = a.iter().map(String::as_str).collect();
    run(&refs)
}

/// No temporary or partial calibration left in `dir`.
fn no_leftovers(dir: &Path, out: &str) {
    let left: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.starts_with(".calibrate-") || n == out)
        .collect();
    assert!(left.is_empty(), "{left:?}");
}

#[test]
fn calibrate_recovers_the_cameras_that_rendered_the_target() {
    let tmp = tempfile::tempdir().unwrap();
    let imgs = tmp.path().join("imgs");
    // 12-bit data in 16-bit TIFFs, as many DIC cameras write it.
    let params = target_set(&imgs, TargetSpec::standard_dot_grid(), 12, 12, 16);
    let out = tmp.path().join("cal.toml");
    let (code, stdout, err) = calibrate(&imgs, &imgs.join("target.toml"), &out, &["--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let rms = v["reprojection_error_px"].as_f64().unwrap();
    assert!(rms < 0.05, "{stdout}");
    assert_eq!(v["poses_used"].as_u64(), Some(12), "{stdout}");
    assert_eq!(v["views"].as_array().unwrap().len(), 12);
    let cal = read_calibration(&out).unwrap();
    let truth = read_calibration(&imgs.join("truth.toml")).unwrap();
    for k in 0..2 {
        let (a, b) = (&cal.cameras[k].intrinsics, &truth.cameras[k].intrinsics);
        assert!(
            (a.fx / b.fx - 1.0).abs() < 1e-3,
            "camera {k}: {a:?} vs {b:?}"
        );
    }
    let base = v["baseline_mm"].as_f64().unwrap();
    assert!((base / truth.baseline_mm() - 1.0).abs() < 1e-3, "{base}");
    // 676 mm at 600 mm: the optical axes meet at about 68 degrees.
    let angle = v["camera_angle_deg"].as_f64().unwrap();
    assert!((angle - 68.6).abs() < 1.0, "{angle}");
    // The uncertainty model's z error at this set-up: Z^2 (0.063 + eps) / (B f).
    let z = v["z_uncertainty_um"].as_f64().unwrap();
    let d = v["working_distance_mm"].as_f64().unwrap();
    let f = v["focal_length_px"][0].as_f64().unwrap();
    let expect = d * d * (0.063 + rms)
        / (base * (f + v["focal_length_px"][1].as_f64().unwrap()) / 2.0)
        * 1000.0;
    assert!(
        (z - expect).abs() < 1e-6 * expect && z > 10.0 && z < 40.0,
        "{z} vs {expect}"
    );
    assert!((d - 600.0).abs() < 60.0, "{d}");
    assert_eq!(cal.image_size, Some([640, 480]));
    assert!(
        cal.reprojection_error_px
            .is_some_and(|e| (e - rms).abs() < 1e-12)
    );

    // A Vic-3D cal.xml: no tangential terms, the same cameras within the tolerance.
    let xml = tmp.path().join("cal.xml");
    let (code, stdout, err) = calibrate(&imgs, &imgs.join("target.toml"), &xml, &[]);
    assert_eq!(code, 0, "{err}");
    assert!(
        stdout.contains("reprojection error") && stdout.contains("baseline"),
        "{stdout}"
    );
    let x = read_calibration(&xml).unwrap();
    assert_eq!(x.cameras[0].distortion.p1, 0.0);
    assert!((x.cameras[0].intrinsics.fx / truth.cameras[0].intrinsics.fx - 1.0).abs() < 2e-3);

    // --platform: the bare bed (Z = 0 of the rendering's world), speckled, seen by the same
    // cameras; the levelled world puts the cameras at their true heights above it.
    let bed = params.world_pair();
    let flat = |_: f64, _: f64| 0.0;
    let speckle = RenderParams::speckle(5, params.distance_mm / params.focal_px);
    let [l, r] = render_pair(&bed, params.size, &flat, &speckle).unwrap();
    // Among the target images: it is recognised as the platform, not a failed pose.
    write_tiff(&imgs.join("bed_0.tif"), &l, 8).unwrap();
    write_tiff(&imgs.join("bed_1.tif"), &r, 8).unwrap();
    let lev = tmp.path().join("levelled.toml");
    let (code, stdout, err) = calibrate(
        &imgs,
        &imgs.join("target.toml"),
        &lev,
        &["--platform", &s(&imgs.join("bed_0.tif")), "--json"],
    );
    assert_eq!(code, 0, "{err}");
    assert!(!err.contains("bed_0"), "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert!(v["platform"]["points"].as_u64().unwrap() > 2000, "{stdout}");
    assert!(v["platform"]["rms_um"].as_f64().unwrap() < 20.0, "{stdout}");
    let cal = read_calibration(&lev).unwrap();
    for k in 0..2 {
        let (got, want) = (cal.cameras[k].centre().z, bed.cameras[k].centre().z);
        assert!(
            (got - want).abs() < 0.3,
            "camera {k} at {got} mm, truth {want} mm"
        );
    }
    // A platform image that is not there is named.
    let (code, _, err) = calibrate(
        &imgs,
        &imgs.join("target.toml"),
        &lev,
        &["--platform", &s(&imgs.join("nope_0.tif"))],
    );
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("nope_0.tif"), "{err}");
}

#[test]
fn calibrate_warns_on_few_poses_and_reports_skipped_images() {
    let tmp = tempfile::tempdir().unwrap();
    let imgs = tmp.path().join("imgs");
    target_set(&imgs, TargetSpec::standard_checkerboard(), 5, 8, 8);
    // One right image that shows no target is reported and skipped, not fatal.
    let noise =
        image::GrayImage::from_fn(640, 480, |x, y| image::Luma([(40 + x / 4 + y / 8) as u8]));
    noise.save(imgs.join("pose_03_1.tif")).unwrap();
    let out = tmp.path().join("cal.toml");
    let (code, stdout, err) = calibrate(&imgs, &imgs.join("target.toml"), &out, &["--json"]);
    assert_eq!(code, 0, "{err}");
    assert!(
        err.contains("pose_03_1.tif") && err.contains("target not found"),
        "{err}"
    );
    assert!(err.contains("warning: only 4 poses"), "{err}");
    let v: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["poses_used"].as_u64(), Some(4));
    assert_eq!(v["skipped"].as_array().unwrap().len(), 1);
    assert!(v["views"][2]["rms_px"][1].is_null(), "{stdout}");
    // An output that cannot be written is named, and nothing is left behind.
    let (code, _, err) = calibrate(
        &imgs,
        &imgs.join("target.toml"),
        &tmp.path().join("missing/cal.toml"),
        &[],
    );
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("missing/cal.toml"), "{err}");
    no_leftovers(tmp.path(), "missing");
}

#[test]
fn calibrate_bad_input_exit_codes() {
    let tmp = tempfile::tempdir().unwrap();
    let d = tmp.path();
    let target = d.join("target.toml");
    std::fs::write(&target, TargetSpec::standard_dot_grid().to_toml()).unwrap();
    let out = d.join("cal.toml");
    // A smooth ramp: a usable image with no target in it.
    let pattern = |w: u32, h: u32| {
        image::GrayImage::from_fn(w, h, |x, y| image::Luma([(30 + x / 3 + y / 4) as u8]))
    };

    // The target in no pose: exit 1, naming the directory and each skipped image.
    let none = d.join("none");
    std::fs::create_dir(&none).unwrap();
    for k in 0..2 {
        pattern(320, 240)
            .save(none.join(format!("a_{k}.tif")))
            .unwrap();
    }
    let (code, _, err) = calibrate(&none, &target, &out, &[]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("none") && err.contains("not found by both cameras in any pose"),
        "{err}"
    );
    assert!(err.contains("a_0.tif") && err.contains("a_1.tif"), "{err}");
    no_leftovers(d, "cal.toml");

    // Left and right of different sizes.
    let sizes = d.join("sizes");
    std::fs::create_dir(&sizes).unwrap();
    pattern(320, 240).save(sizes.join("a_0.tif")).unwrap();
    pattern(300, 240).save(sizes.join("a_1.tif")).unwrap();
    let (code, _, err) = calibrate(&sizes, &target, &out, &[]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("a_1.tif") && err.contains("300 x 240"),
        "{err}"
    );

    // A blank image.
    let blank = d.join("blank");
    std::fs::create_dir(&blank).unwrap();
    pattern(320, 240).save(blank.join("a_0.tif")).unwrap();
    image::GrayImage::from_pixel(320, 240, image::Luma([90u8]))
        .save(blank.join("a_1.tif"))
        .unwrap();
    let (code, _, err) = calibrate(&blank, &target, &out, &[]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("a_1.tif") && err.contains("blank"), "{err}");

    // A left image without its right one.
    let lonely = d.join("lonely");
    std::fs::create_dir(&lonely).unwrap();
    pattern(320, 240).save(lonely.join("a_0.tif")).unwrap();
    let (code, _, err) = calibrate(&lonely, &target, &out, &[]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("a_0.tif") && err.contains("a_1.tif"), "{err}");

    // No pairs at all, and a directory that does not exist.
    let (code, _, err) = calibrate(
        &target.parent().unwrap().join("missing"),
        &target,
        &out,
        &[],
    );
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("missing"), "{err}");
    let empty = d.join("empty");
    std::fs::create_dir(&empty).unwrap();
    let (code, _, err) = calibrate(&empty, &target, &out, &[]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("no stereo image pairs"), "{err}");

    // A bad target file: its name, line and column.
    let bad = d.join("bad-target.toml");
    std::fs::write(
        &bad,
        "kind = \"dot-grid\"\nrows = \"ten\"\ncols = 14\npitch_mm = 12.0\n",
    )
    .unwrap();
    let (code, _, err) = calibrate(&none, &bad, &out, &[]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("bad-target.toml") && err.contains("line 2, column 8"),
        "{err}"
    );
    let bad2 = d.join("bad2.toml");
    std::fs::write(
        &bad2,
        "kind = \"checkerboard\"\nrows = 8\ncols = 10\npitch_mm = 5.0\n",
    )
    .unwrap();
    let (code, _, err) = calibrate(&none, &bad2, &out, &[]);
    assert_eq!(code, 1, "{err}");
    assert!(
        err.contains("bad2.toml") && err.contains("one even and one odd"),
        "{err}"
    );

    // Usage errors: exit 2.
    let (code, _, err) = calibrate(&none, &target, &d.join("cal.yml"), &[]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains(".toml") && err.contains(".xml"), "{err}");
    let (code, _, err) = calibrate(
        &none,
        &target,
        &out,
        &["--platform", &s(&d.join("bed.tif"))],
    );
    assert_eq!(code, 2, "{err}");
    assert!(
        err.contains("bed.tif") && err.contains("NAME_0.tif"),
        "{err}"
    );
    let (code, _, err) = run(&["calibrate", &s(&none), "--out", &s(&out)]);
    assert_eq!(code, 2, "{err}");
    assert!(err.contains("--target"), "{err}");
    no_leftovers(d, "cal.toml");
}

#[test]
fn synth_writes_a_stereo_target_set_with_its_truth() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("set");
    let (code, out, err) = run(&[
        "synth",
        "--out",
        &s(&dir),
        "--stereo-target",
        "checkerboard",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["poses"].as_u64(), Some(14));
    let spec = TargetSpec::read(&dir.join("target.toml")).unwrap();
    assert_eq!(spec, TargetSpec::standard_checkerboard());
    let truth = read_calibration(&dir.join("truth.toml")).unwrap();
    assert!((truth.baseline_mm() - 676.0).abs() < 1e-6);
    for k in 0..2 {
        let img = image::open(dir.join(format!("pose_14_{k}.tif"))).unwrap();
        assert_eq!((img.width(), img.height()), (640, 480));
        assert!(matches!(img, image::DynamicImage::ImageLuma8(_)));
    }
    assert!(!dir.join("pose_15_0.tif").exists());
}

/// The hollow-marker set `synth` writes, calibrated through the files alone: its
/// target.toml says `marker = "hollow"`, and the result matches truth.toml.
#[test]
fn a_hollow_marker_target_calibrates_from_its_files() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("set");
    let (code, _, err) = run(&["synth", "--out", &s(&dir), "--stereo-target", "hollow-dots"]);
    assert_eq!(code, 0, "{err}");
    let text = std::fs::read_to_string(dir.join("target.toml")).unwrap();
    assert!(text.contains("marker = \"hollow\""), "{text}");
    let out = tmp.path().join("cal.toml");
    let (code, report, err) = calibrate(&dir, &dir.join("target.toml"), &out, &["--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(&report).unwrap();
    let rms = v["reprojection_error_px"]
        .as_f64()
        .expect("reprojection error");
    assert!(rms < 0.05, "reprojection {rms} px");
    assert_eq!(v["poses_used"].as_u64(), Some(14), "{report}");
    let (got, truth) = (
        read_calibration(&out).unwrap(),
        read_calibration(&dir.join("truth.toml")).unwrap(),
    );
    for k in 0..2 {
        let (a, b) = (&got.cameras[k].intrinsics, &truth.cameras[k].intrinsics);
        assert!(
            (a.fx - b.fx).abs() / b.fx < 1e-3,
            "camera {k}: {} vs {}",
            a.fx,
            b.fx
        );
    }
    assert!((got.baseline_mm() - truth.baseline_mm()).abs() < 0.5);
}
