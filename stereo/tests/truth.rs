//! Truth round trips: render a stereo pair of a known surface, correlate it, and compare
//! the matches and heights with the geometry that made the images.

use nalgebra::Point2;
use stereoct_stereo::StereoError;
use stereoct_stereo::camera::{Distortion, StereoPair};
use stereoct_stereo::correlate::{CorrelateParams, Correlation, correlate};
use stereoct_stereo::image::GrayImage;
use stereoct_stereo::render::{HeightField, RenderParams, render_pair, surface_point};

const SIZE: [usize; 2] = [400, 300];

/// The dissertation's 35 mm set-up (600 mm, 676 mm baseline, f = 11328 px) on a small
/// sensor, with a little barrel distortion so undistortion is exercised.
fn pair() -> StereoPair {
    StereoPair::looking_down(
        11328.0,
        [SIZE[0] as u32, SIZE[1] as u32],
        600.0,
        676.0,
        Distortion {
            k1: -0.15,
            k2: 0.05,
            k3: 0.0,
            p1: 2e-4,
            p2: -1e-4,
        },
    )
}

fn mm_per_px() -> f64 {
    600.0 / 11328.0
}

/// Errors against the truth of the matched points.
struct Errors {
    disparity_rms_px: f64,
    z_rms_um: f64,
    z_max_um: f64,
    /// Matched points over those whose true match lies inside the right image.
    valid_fraction: f64,
}

fn errors(pair: &StereoPair, surface: &dyn HeightField, c: &Correlation) -> Errors {
    let (mut d2, mut z2, mut zmax, mut n, mut matchable) = (0.0, 0.0, 0.0f64, 0usize, 0usize);
    let half = CorrelateParams::default().subset_px as f64 / 2.0;
    for p in &c.points {
        let truth = surface_point(&pair.cameras[0], Point2::new(p.x, p.y), surface).expect("hits");
        let tr = pair.cameras[1].project(&truth).expect("in view");
        // Points whose right subset leaves the right image cannot match.
        let inside = tr.x >= half
            && tr.y >= half
            && tr.x <= SIZE[0] as f64 - 1.0 - half
            && tr.y <= SIZE[1] as f64 - 1.0 - half;
        matchable += usize::from(inside);
        if !p.is_valid() {
            continue;
        }
        d2 += (p.q - tr.x).powi(2) + (p.r - tr.y).powi(2);
        let dz = (p.world_mm[2] - truth.z) * 1000.0;
        z2 += dz * dz;
        zmax = zmax.max(dz.abs());
        n += 1;
    }
    assert!(n > 0, "no point matched");
    Errors {
        disparity_rms_px: (d2 / n as f64).sqrt(),
        z_rms_um: (z2 / n as f64).sqrt(),
        z_max_um: zmax,
        valid_fraction: n as f64 / matchable.max(1) as f64,
    }
}

/// The pointwise z uncertainty the existing model predicts for this set-up with a perfect
/// calibration: Z^2 min_dD / (B f) with min_dD = 1/16 px.
fn predicted_z_um() -> f64 {
    stereoct_ingest::uncertainty::z_error_um(600.0, 676.0, 11328.0, 0.063, 0.0)
}

fn run(surface: &dyn HeightField, bits: u8, seed: u64) -> (Correlation, Errors) {
    let pair = pair();
    let mut rp = RenderParams::speckle(seed, mm_per_px());
    rp.bits = bits;
    let [l, r] = render_pair(&pair, SIZE, surface, &rp).expect("renders");
    let c = correlate(&pair, &l, &r, &CorrelateParams::default()).expect("correlates");
    let e = errors(&pair, surface, &c);
    eprintln!(
        "bits {bits}: {} points, {:.1}% valid, disparity rms {:.4} px, Z rms {:.2} um, max {:.2} um (predicted {:.2} um), median sigma {:.4} px",
        c.points.len(),
        100.0 * e.valid_fraction,
        e.disparity_rms_px,
        e.z_rms_um,
        e.z_max_um,
        predicted_z_um(),
        c.median_sigma_px
    );
    (c, e)
}

#[test]
fn flat_plane_matches_the_truth() {
    let plane = |_: f64, _: f64| 0.1;
    let (c, e) = run(&plane, 8, 11);
    assert!(c.points.len() > 3000, "{} points", c.points.len());
    assert!(e.valid_fraction > 0.98, "{:.3} valid", e.valid_fraction);
    assert!(
        e.disparity_rms_px < 0.02,
        "disparity rms {} px",
        e.disparity_rms_px
    );
    assert!(e.z_rms_um < predicted_z_um(), "Z rms {} um", e.z_rms_um);
    // Failed points are written as Vic-3D writes them.
    for p in c.points.iter().filter(|p| !p.is_valid()) {
        assert_eq!((p.sigma, p.world_mm), (-1.0, [0.0; 3]));
    }
    // sigma is a position uncertainty of the order the truth shows, not a ZNCC.
    assert!(
        c.median_sigma_px > 0.0005 && c.median_sigma_px < 0.05,
        "{}",
        c.median_sigma_px
    );
}

#[test]
fn tilted_bumped_surface_matches_the_truth() {
    // A 1.1 degree tilt, a second tilt across, and a 50 um bump 3 mm wide.
    let surface = |x: f64, y: f64| {
        0.02 * x - 0.01 * y + 0.05 * (-((x - 1.0).powi(2) + (y + 0.5).powi(2)) / 18.0).exp()
    };
    let (_, e) = run(&surface, 8, 12);
    assert!(e.valid_fraction > 0.98, "{:.3} valid", e.valid_fraction);
    assert!(
        e.disparity_rms_px < 0.02,
        "disparity rms {} px",
        e.disparity_rms_px
    );
    assert!(e.z_rms_um < predicted_z_um(), "Z rms {} um", e.z_rms_um);
}

#[test]
fn twelve_bit_data_in_sixteen_bit_pixels_correlates_as_well() {
    let plane = |x: f64, _: f64| 0.01 * x;
    let (_, e8) = run(&plane, 8, 13);
    let (_, e12) = run(&plane, 12, 13);
    assert!(e12.disparity_rms_px < 0.02 && e12.valid_fraction > 0.98);
    // Finer quantisation never makes it worse by more than noise.
    assert!(e12.disparity_rms_px < e8.disparity_rms_px * 1.25 + 1e-3);
}

#[test]
fn a_wrong_calibration_is_caught_by_the_truth() {
    // The checks above can fail: with the right camera's focal length 0.5 % off, the
    // heights come out wrong by several times the predicted uncertainty.
    let plane = |_: f64, _: f64| 0.0;
    let truth = pair();
    let [l, r] =
        render_pair(&truth, SIZE, &plane, &RenderParams::speckle(5, mm_per_px())).expect("renders");
    let mut wrong = truth;
    wrong.cameras[1].intrinsics.fx *= 1.005;
    let c = correlate(&wrong, &l, &r, &CorrelateParams::default()).expect("correlates");
    let z_rms_um = {
        let v: Vec<f64> = c
            .points
            .iter()
            .filter(|p| p.is_valid())
            .map(|p| p.world_mm[2])
            .collect();
        (v.iter().map(|z| z * z).sum::<f64>() / v.len() as f64).sqrt() * 1000.0
    };
    assert!(z_rms_um > 5.0 * predicted_z_um(), "Z rms {z_rms_um} um");
}

#[test]
fn bad_inputs_give_clear_errors() {
    let pair = pair();
    let plane = |_: f64, _: f64| 0.0;
    let [l, r] =
        render_pair(&pair, SIZE, &plane, &RenderParams::speckle(1, mm_per_px())).expect("renders");
    let prm = CorrelateParams::default();
    // Different sizes.
    let small = GrayImage {
        width: 200,
        height: 300,
        data: r.data[..200 * 300].to_vec(),
    };
    let e = correlate(&pair, &l, &small, &prm).expect_err("sizes differ");
    assert!(
        e.to_string().contains("400 x 300") && e.to_string().contains("200 x 300"),
        "{e}"
    );
    // A calibration for another sensor.
    let mut other = pair;
    other.image_size = Some([4240, 2824]);
    let e = correlate(&other, &l, &r, &prm).expect_err("sensor size");
    assert!(e.to_string().contains("4240 x 2824"), "{e}");
    // Blank and saturated images.
    let blank = GrayImage::filled(400, 300, 17.0);
    let e = correlate(&pair, &l, &blank, &prm).expect_err("blank");
    assert!(
        e.to_string().contains("right image") && e.to_string().contains("blank"),
        "{e}"
    );
    let mut sat = l.clone();
    for v in sat.data.iter_mut().take(400 * 200) {
        *v = 255.0;
    }
    let e = correlate(&pair, &sat, &r, &prm).expect_err("saturated");
    assert!(e.to_string().contains("saturated"), "{e}");
    // A region outside the image, and nonsense options.
    let roi = CorrelateParams {
        roi: Some([350, 10, 450, 100]),
        ..prm
    };
    let e = correlate(&pair, &l, &r, &roi).expect_err("roi");
    assert!(e.to_string().contains("not inside"), "{e}");
    let even = CorrelateParams {
        subset_px: 30,
        ..prm
    };
    assert!(matches!(
        correlate(&pair, &l, &r, &even),
        Err(StereoError::Usage(_))
    ));
    // Uncorrelated images: no panic, every point failed or few matched.
    let other_tex =
        render_pair(&pair, SIZE, &plane, &RenderParams::speckle(99, mm_per_px())).expect("renders");
    let c = correlate(&pair, &l, &other_tex[1], &prm).expect("runs");
    assert!(
        c.matched * 10 < c.points.len(),
        "{} of {} matched",
        c.matched,
        c.points.len()
    );
}

#[test]
fn roi_limits_the_lattice_and_results_are_deterministic() {
    let pair = pair();
    let plane = |_: f64, _: f64| 0.0;
    let [l, r] =
        render_pair(&pair, SIZE, &plane, &RenderParams::speckle(2, mm_per_px())).expect("renders");
    let prm = CorrelateParams {
        roi: Some([100, 80, 200, 160]),
        step_px: 10,
        ..CorrelateParams::default()
    };
    let a = correlate(&pair, &l, &r, &prm).expect("correlates");
    assert_eq!(a.lattice, [11, 9]);
    assert!(
        a.points
            .iter()
            .all(|p| (100.0..=200.0).contains(&p.x) && (80.0..=160.0).contains(&p.y))
    );
    let b = correlate(&pair, &l, &r, &prm).expect("correlates");
    assert_eq!(a, b);
}

#[test]
fn ingest_reads_the_csv_as_it_is() {
    use stereoct_ingest::formats::vic3d::{ReadOptions, parse_csv};
    use stereoct_stereo::correlate::write_vic3d_csv;
    let pair = pair();
    let plane = |x: f64, _: f64| 0.2 + 0.01 * x;
    let [l, r] =
        render_pair(&pair, SIZE, &plane, &RenderParams::speckle(4, mm_per_px())).expect("renders");
    let prm = CorrelateParams {
        step_px: 10,
        ..CorrelateParams::default()
    };
    let c = correlate(&pair, &l, &r, &prm).expect("correlates");
    let mut buf = Vec::new();
    write_vic3d_csv(&mut buf, &c.points).expect("writes");
    let opts = ReadOptions {
        keep_mm: None,
        need_pixels: true,
    };
    let cloud =
        parse_csv(std::path::Path::new("points.csv"), &buf, &opts).expect("ingest reads it");
    assert_eq!(cloud.rows, c.points.len());
    assert_eq!(cloud.uncorrelated, c.failed);
    assert_eq!(cloud.z.len(), c.matched);
    let first = c.points.iter().find(|p| p.is_valid()).expect("one matched");
    assert!((cloud.z[0] - first.world_mm[2]).abs() < 1e-6);
    let px = cloud.pixel.as_ref().expect("pixels");
    assert_eq!(px[0], [first.x, first.y]);
}

#[test]
fn regions_cut_off_by_failed_points_are_seeded_again() {
    // One seed in the middle; a 60 px blank band in the left image to its right stops the
    // propagation, so the points beyond it need a seed of their own.
    let pair = pair();
    let plane = |_: f64, _: f64| 0.0;
    let [mut l, r] =
        render_pair(&pair, SIZE, &plane, &RenderParams::speckle(6, mm_per_px())).expect("renders");
    for y in 0..SIZE[1] {
        for x in 250..310 {
            l.data[y * SIZE[0] + x] = 80.0;
        }
    }
    let prm = CorrelateParams {
        seeds_per_side: 1,
        step_px: 8,
        ..CorrelateParams::default()
    };
    let c = correlate(&pair, &l, &r, &prm).expect("correlates");
    let beyond = |p: &&stereoct_stereo::correlate::MatchPoint| p.x > 330.0 && p.x < 360.0;
    let total = c.points.iter().filter(beyond).count();
    let matched = c
        .points
        .iter()
        .filter(beyond)
        .filter(|p| p.is_valid())
        .count();
    assert!(
        total > 0 && matched * 10 > total * 9,
        "{matched} of {total} beyond the band"
    );
    assert!(c.seeds >= 2, "{} seeds", c.seeds);
    // Inside the band nothing matches.
    assert!(
        c.points
            .iter()
            .filter(|p| p.x > 266.0 && p.x < 294.0)
            .all(|p| !p.is_valid())
    );
}

#[test]
fn informed_subsets_keep_part_edges_sharp_on_the_comb() {
    // Appendix C's comb at the dissertation's geometry: fused tracks 100 um below the
    // powder. Fixed 29 px subsets blur the 2.40 and 1.20 mm tracks (they straddle the
    // edges); informed subsets, clipped to the metal, recover both depths.
    let (table, scores) = stereoct_stereo::bench::subsets_table([1400, 1000]).expect("correlates");
    println!("{table}");
    let by = |name: &str| {
        scores
            .iter()
            .find(|s| s.name.starts_with(name))
            .expect(name)
    };
    let (fixed, informed) = (by("fixed 29"), by("informed"));
    let depth = |s: &stereoct_stereo::bench::SubsetScore, k: usize| s.depth_um[k].unwrap_or(0.0);
    // The scene is one where fixed subsets fail: the 1.20 mm track all but vanishes.
    assert!(depth(fixed, 1) < 50.0, "{table}");
    for k in [0, 1, 4] {
        assert!(
            (depth(informed, k) - 100.0).abs() < 10.0,
            "track {k}: {table}"
        );
    }
    assert!(informed.edge_rms_um < 0.6 * fixed.edge_rms_um, "{table}");
    assert!(
        informed.powder_rms_um < 1.0 && informed.rms_um < fixed.rms_um,
        "{table}"
    );
    // Smaller subsets on powder, the largest on smooth metal, and clipping at edges.
    let [lo, med, hi] = informed.subset_px;
    assert!(lo == 15 && med < 29 && hi == 55, "{table}");
    assert!(informed.clipped > 1000, "{table}");
    assert!(informed.fused_failed < 0.1, "{table}");
}
