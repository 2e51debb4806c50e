//! Truth round trips of the calibration: render target images through a known stereo pair,
//! find the features, calibrate, and compare with the cameras that made the images.

use nalgebra::Vector3;
use stereoct_stereo::calibrate::{CalibrateOptions, Calibration, ViewFeatures, calibrate};
use stereoct_stereo::camera::StereoPair;
use stereoct_stereo::detect::detect;
use stereoct_stereo::target::TargetSpec;
use stereoct_stereo::target_set::{TargetSet, TargetSetParams, synth_target_set};

/// Detection error of every image against the true projections (rms px), and the features.
fn detect_all(p: &TargetSetParams, set: &TargetSet) -> (Vec<ViewFeatures>, Vec<[Option<f64>; 2]>) {
    let world = p.world_pair();
    let mut errors = Vec::new();
    let views = set
        .images
        .iter()
        .enumerate()
        .map(|(v, imgs)| {
            let mut err = [None, None];
            let cameras = [0, 1].map(|k| {
                let f = match detect(&imgs[k], &p.spec) {
                    Ok(f) => f,
                    Err(e) => {
                        println!("pose {:02} camera {k}: {e}", v + 1);
                        return None;
                    }
                };
                let s2: f64 = f
                    .iter()
                    .map(|f| {
                        let w = set.poses[v].apply(&Vector3::new(f.xy_mm.x, f.xy_mm.y, 0.0));
                        let t = world.cameras[k].project(&w).expect("in front");
                        (t - f.px).norm_squared()
                    })
                    .sum();
                err[k] = Some((s2 / f.len() as f64).sqrt());
                Some(f)
            });
            errors.push(err);
            ViewFeatures {
                name: format!("pose_{:02}", v + 1),
                cameras,
            }
        })
        .collect();
    (views, errors)
}

/// The calibration's cameras against the truth: relative focal error, principal point
/// error (px), rotation error of the stereo pose (deg), baseline error (relative).
fn compare(truth: &StereoPair, c: &Calibration) {
    for k in 0..2 {
        let (a, b) = (&c.pair.cameras[k].intrinsics, &truth.cameras[k].intrinsics);
        let dfx = (a.fx - b.fx).abs() / b.fx;
        let dfy = (a.fy - b.fy).abs() / b.fy;
        println!(
            "camera {k}: fx {:.2} (truth {:.2}), fy {:.2} ({:.2}), cx {:.2} ({:.2}), cy {:.2} ({:.2}), k1 {:.4} ({:.4})",
            a.fx,
            b.fx,
            a.fy,
            b.fy,
            a.cx,
            b.cx,
            a.cy,
            b.cy,
            c.pair.cameras[k].distortion.k1,
            truth.cameras[k].distortion.k1
        );
        assert!(
            dfx < 1e-3 && dfy < 1e-3,
            "camera {k}: focal off by {dfx:.2e}/{dfy:.2e}"
        );
        assert!(
            (a.cx - b.cx).abs() < 2.0 && (a.cy - b.cy).abs() < 2.0,
            "camera {k}: {a:?} vs {b:?}"
        );
    }
    let (rc, tc) = c.pair.right_from_left();
    let (rt, tt) = truth.right_from_left();
    let angle = ((rc * rt.transpose()).trace() - 1.0) / 2.0;
    let angle_deg = angle.clamp(-1.0, 1.0).acos().to_degrees();
    let db = (tc.norm() - tt.norm()).abs() / tt.norm();
    println!("stereo pose: rotation off by {angle_deg:.4} deg, baseline off by {db:.2e}");
    assert!(angle_deg < 0.05, "stereo rotation off by {angle_deg} deg");
    assert!(db < 1e-3, "baseline off by {db}");
    // The world is the first pose's target frame: the cameras sit where the truth has them.
    for k in 0..2 {
        let d = (c.pair.cameras[k].centre() - truth.cameras[k].centre()).norm();
        println!("camera {k} centre off by {d:.3} mm");
        assert!(d < 1e-3 * 600.0, "camera {k} centre off by {d} mm");
    }
}

fn round_trip(spec: TargetSpec) {
    let p = TargetSetParams::standard(spec);
    let set = synth_target_set(&p).expect("renders");
    let (views, errors) = detect_all(&p, &set);
    for (v, e) in errors.iter().enumerate() {
        println!("pose {:02}: detection rms vs truth {:?} px", v + 1, e);
    }
    let found = errors.iter().flatten().flatten().count();
    assert!(
        found >= 2 * p.views - 2,
        "found the target in only {found} images"
    );
    let worst = errors
        .iter()
        .flatten()
        .flatten()
        .fold(0.0f64, |a, &b| a.max(b));
    assert!(worst < 0.05, "worst image's detection rms {worst} px");
    let c = calibrate(
        &views,
        [p.size[0] as u32, p.size[1] as u32],
        &CalibrateOptions::default(),
    )
    .expect("calibrates");
    println!(
        "reprojection {:.4} px, {} iterations, coverage {:?}, warnings {:?}",
        c.rms_px,
        c.iterations,
        c.coverage,
        c.warnings()
    );
    assert!(c.rms_px < 0.05, "reprojection {} px", c.rms_px);
    compare(&set.truth, &c);
}

#[test]
fn dot_grid_truth_round_trip() {
    round_trip(TargetSpec::standard_dot_grid());
}

/// Hollow markers (rings the size of a dot) instead of larger dots: found, labelled and
/// centred as accurately, and the calibration as good.
#[test]
fn hollow_marker_truth_round_trip() {
    round_trip(TargetSpec::standard_hollow_dot_grid());
}

/// The three rings themselves are found and centred (the round trip would pass without
/// them): each within 0.03 px of its true projection in every image.
#[test]
fn hollow_markers_are_centred_like_dots() {
    let spec = TargetSpec::standard_hollow_dot_grid();
    let mut p = TargetSetParams::standard(spec.clone());
    p.views = 4;
    p.partial_views = 0;
    let set = synth_target_set(&p).expect("renders");
    let world = p.world_pair();
    for (v, imgs) in set.images.iter().enumerate() {
        for (k, img) in imgs.iter().enumerate() {
            let feats = detect(img, &spec).expect("found");
            let markers: Vec<_> = feats
                .iter()
                .filter(|f| spec.is_marker(f.row, f.col))
                .collect();
            assert_eq!(markers.len(), 3, "pose {v} camera {k}");
            for f in markers {
                let w = set.poses[v].apply(&Vector3::new(f.xy_mm.x, f.xy_mm.y, 0.0));
                let e = (world.cameras[k].project(&w).expect("in front") - f.px).norm();
                assert!(
                    e < 0.03,
                    "pose {v} camera {k} marker {:?}: {e} px",
                    [f.row, f.col]
                );
            }
        }
    }
}

/// A file that says "hollow" for a plate with large markers, and the reverse, finds no
/// markers: the reason names the marker style.
#[test]
fn the_wrong_marker_style_is_refused_with_the_reason() {
    let large = TargetSpec::standard_dot_grid();
    let hollow = TargetSpec::standard_hollow_dot_grid();
    for (drawn, read) in [(&large, &hollow), (&hollow, &large)] {
        let mut p = TargetSetParams::standard(drawn.clone());
        p.views = 1;
        p.partial_views = 0;
        let set = synth_target_set(&p).expect("renders");
        detect(&set.images[0][0], drawn).expect("the right style finds it");
        let e = detect(&set.images[0][0], read).expect_err("wrong style");
        assert!(e.contains("marker style"), "{e}");
    }
}

#[test]
fn checkerboard_truth_round_trip() {
    round_trip(TargetSpec::standard_checkerboard());
}

/// Black dots on a white plate, and a checkerboard pushed half out of the image: the dots
/// are found as accurately; the board is refused with the reason.
#[test]
fn black_dots_and_a_partial_checkerboard() {
    let mut spec = TargetSpec::standard_dot_grid();
    spec.dots = stereoct_stereo::target::DotColour::Black;
    let mut p = TargetSetParams::standard(spec);
    p.views = 3;
    let set = synth_target_set(&p).expect("renders");
    let (_, errors) = detect_all(&p, &set);
    for e in errors.iter().flatten() {
        let e = e.expect("found");
        assert!(e < 0.03, "black dots: {e} px");
    }
    let mut p = TargetSetParams::standard(TargetSpec::standard_checkerboard());
    p.views = 1;
    p.partial_views = 1;
    let set = synth_target_set(&p).expect("renders");
    let e = detect(&set.images[0][0], &p.spec).expect_err("partly outside");
    assert!(e.contains("whole checkerboard"), "{e}");
}

/// Centroid of the image of a dot (a polygon of its projected rim) minus the image of its
/// centre: the bias a centroid taken in the image would have.
fn image_centroid_bias(
    cam: &stereoct_stereo::camera::Camera,
    pose: &stereoct_stereo::target_set::Pose,
    centre: nalgebra::Vector2<f64>,
    radius_mm: f64,
) -> f64 {
    let rim: Vec<nalgebra::Point2<f64>> = (0..720)
        .map(|i| {
            let a = i as f64 * std::f64::consts::TAU / 720.0;
            let p = centre + nalgebra::Vector2::new(a.cos(), a.sin()) * radius_mm;
            cam.project(&pose.apply(&Vector3::new(p.x, p.y, 0.0)))
                .expect("in front")
        })
        .collect();
    let (mut area, mut cx, mut cy) = (0.0, 0.0, 0.0);
    for i in 0..rim.len() {
        let (a, b) = (rim[i], rim[(i + 1) % rim.len()]);
        let cross = a.x * b.y - b.x * a.y;
        area += cross;
        cx += (a.x + b.x) * cross;
        cy += (a.y + b.y) * cross;
    }
    let c = nalgebra::Point2::new(cx / (3.0 * area), cy / (3.0 * area));
    let truth = cam
        .project(&pose.apply(&Vector3::new(centre.x, centre.y, 0.0)))
        .expect("in front");
    (c - truth).norm()
}

/// A close, wide-angle view of a steeply tilted grid, where a centroid taken in the image
/// would be off by a tenth of a pixel or more: the centres refined in the target plane
/// are not.
#[test]
fn dot_centres_carry_no_perspective_bias() {
    let mut p = TargetSetParams::standard(TargetSpec::standard_dot_grid());
    p.views = 2;
    p.partial_views = 0;
    p.focal_px = 700.0;
    p.distance_mm = 260.0;
    p.baseline_mm = 120.0;
    p.max_tilt_deg = 40.0;
    let set = synth_target_set(&p).expect("renders");
    let world = p.world_pair();
    let (views, errors) = detect_all(&p, &set);
    let mut worst_bias: f64 = 0.0;
    for (v, view) in views.iter().enumerate() {
        for (k, (found, e)) in view.cameras.iter().zip(errors[v]).enumerate() {
            let f = found.as_ref().expect("found");
            assert!(f.len() > 100, "pose {v} camera {k}: {} dots", f.len());
            let e = e.expect("found");
            assert!(e < 0.03, "pose {v} camera {k}: {e} px rms");
            for d in f {
                let r = if p.spec.is_marker(d.row, d.col) {
                    p.spec.marker_diameter_mm()
                } else {
                    p.spec.dot_diameter_mm()
                } / 2.0;
                worst_bias = worst_bias.max(image_centroid_bias(
                    &world.cameras[k],
                    &set.poses[v],
                    d.xy_mm,
                    r,
                ));
            }
        }
    }
    println!("worst image-centroid bias {worst_bias:.3} px; detection rms {errors:?}");
    assert!(
        worst_bias > 0.1,
        "the set-up is not steep enough to test: {worst_bias}"
    );
}
