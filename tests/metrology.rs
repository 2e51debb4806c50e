//! The dissertation's measurement claims as tests: the closed-form uncertainty (Tables 2.1
//! and 3.1, figure 2.6), the platform-drop experiment (figure 2.8, appendix A), the spatial
//! convolution simulation (figure 3.13, appendix C); and `stereoct uncertainty` and
//! `stereoct maps` through the binary.

#![allow(clippy::unwrap_used)]

use std::path::Path;
use std::process::Command;

use stereoct_ingest::uncertainty::{
    self, ConvolutionParams, FIGURE_2_8_DROPS, PlatformDropParams, StereoSetup, Uncertainty,
};

fn run(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_stereoct"))
        .args(args)
        .output()
        .unwrap();
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// Rounds to one decimal, as the dissertation quotes its figures.
fn r1(v: f64) -> f64 {
    (v * 10.0).round() / 10.0
}

// ---------------------------------------------------------------------------------------------
// Closed form

#[test]
fn table_2_1_both_set_ups() {
    let hi = StereoSetup::TABLE_2_1_115MM.z_error_um();
    let lo = StereoSetup::TABLE_2_1_35MM.z_error_um();
    // 600^2 * 0.136 / (687 * 51521) mm and 600^2 * 0.127 / (676 * 11328) mm.
    assert!((hi - 1.3833).abs() < 1e-3, "{hi}");
    assert!((lo - 5.9705).abs() < 1e-3, "{lo}");
    assert_eq!(r1(hi), 1.4);
    assert_eq!(r1(lo), 6.0);
    // The free function is the same formula.
    let f = uncertainty::z_error_um(600.0, 687.0, 51521.0, 0.063, 0.073);
    assert_eq!(f, hi);
}

#[test]
fn table_3_1_sensor_units() {
    let w = uncertainty::z_error_sensor_um(600.0, 676.0, 35.0, 3.1, 0.063, 0.064);
    assert!((w - 5.990).abs() < 2e-3, "{w}");
    assert_eq!(r1(w), 6.0);
    let f_px = uncertainty::focal_length_px(35.0, 3.1);
    assert!((f_px - 11290.3).abs() < 0.1, "{f_px}");
}

#[test]
fn metric_and_platform_terms() {
    let setup = StereoSetup {
        focal_length_px: uncertainty::focal_length_px(35.0, 3.1),
        ..StereoSetup::TABLE_2_1_35MM
    };
    let u = Uncertainty::new(&setup, Some(60.0));
    assert_eq!(u.metric_error_um, 2.0 * u.z_error_um);
    assert_eq!(r1(u.metric_error_um), 12.0);
    let p = u.platform_error_um.unwrap();
    assert!((p - 0.12).abs() < 1e-12, "{p}");
    assert_eq!(r1(p), 0.1);
    let with = u.metric_error_with_platform_um.unwrap();
    assert!((with - (u.metric_error_um + 0.12)).abs() < 1e-12);
    assert_eq!(r1(with), 12.1);
    // Without a known drop there is no platform term.
    let none = Uncertainty::new(&setup, None);
    assert_eq!(none.metric_error_with_platform_um, None);
}

/// Figure 2.6: a 50 mm working-distance error moves the 35 mm set-up by about 1 um and the
/// 115 mm one by about 0.3 um. The figure's 115 mm curve is the nominal lens (f = 115 mm /
/// 3.1 um = 37097 px, B = 687 mm, eps = 0.073 px): +0.33 / -0.31 um. With the calibrated
/// 51521 px of Table 2.1 the same error moves it by only 0.24 um, which also stays under
/// the text's 0.3 um.
#[test]
fn figure_2_6_working_distance_sensitivity() {
    let wide = StereoSetup {
        focal_length_px: uncertainty::focal_length_px(35.0, 3.1),
        ..StereoSetup::TABLE_2_1_35MM
    };
    let tele = StereoSetup {
        focal_length_px: uncertainty::focal_length_px(115.0, 3.1),
        ..StereoSetup::TABLE_2_1_115MM
    };
    for dz in [50.0, -50.0] {
        let w = wide.z_error_shift_um(dz);
        let t = tele.z_error_shift_um(dz);
        assert!((w.abs() - 1.0).abs() <= 0.1, "35 mm, {dz} mm: {w}");
        assert!((t.abs() - 0.3).abs() <= 0.05, "115 mm, {dz} mm: {t}");
        assert_eq!(w.signum(), dz.signum());
        let calibrated = StereoSetup::TABLE_2_1_115MM.z_error_shift_um(dz);
        assert!((0.2..0.3).contains(&calibrated.abs()), "{calibrated}");
    }
    // The derivative matches the finite difference and the linearised 50 mm shift.
    for s in [wide, tele] {
        let d = s.z_error_sensitivity_um_per_mm();
        let fd = (s.z_error_shift_um(0.01) - s.z_error_shift_um(-0.01)) / 0.02;
        assert!((d - fd).abs() < 1e-6 * d.max(1.0), "{d} {fd}");
        assert!((d * 50.0 - s.z_error_shift_um(50.0)).abs() < 0.05 * d * 50.0);
    }
    // Out-of-plane powder-bed variation (a few hundred um) changes nothing measurable.
    assert!(wide.z_error_shift_um(0.3).abs() < 0.01);
}

// ---------------------------------------------------------------------------------------------
// Figure 2.8 / appendix A: the platform-drop experiment

#[test]
fn figure_2_8_platform_drops_recovered_within_bounds() {
    let p = PlatformDropParams::default();
    assert_eq!(p.nx * p.ny, 8892);
    let exp = uncertainty::simulate_platform_drop(&p);
    let again = uncertainty::simulate_platform_drop(&p);
    assert_eq!(exp, again, "not deterministic");
    let z_e = p.setup.z_error_um();
    assert_eq!(r1(z_e), 1.4);
    for (d, dropped) in FIGURE_2_8_DROPS.iter().zip(&exp.measured) {
        let dz = uncertainty::recover_drop_um(&exp.reference, dropped);
        assert_eq!(dz.len(), 8892);
        let (mean, std) = uncertainty::mean_std(&dz);
        // The stated noise: means and spreads within 0.03 um of the figure's.
        assert!(
            (mean - d.measured_mean_um).abs() < 0.03,
            "{} um: mean {mean}",
            d.drop_um
        );
        assert!(
            (std - d.measured_std_um).abs() < 0.03,
            "{} um: std {std}",
            d.drop_um
        );
        // Every point, outliers included, inside the closed-form bounds of appendix A:
        // drop +- 2 Z_e(Z + drop), the uncertainty of a difference of two maps.
        let bound = uncertainty::drop_bound_um(&p.setup, d.drop_um);
        assert!((bound - 2.0 * z_e).abs() < 1e-3, "{bound}");
        let worst = dz
            .iter()
            .map(|v| (v - d.drop_um).abs())
            .fold(0.0f64, f64::max);
        assert!(
            worst <= bound,
            "{} um: worst {worst} > {bound}",
            d.drop_um
        );
        // "Most measurements were accurate within +-Z_e/2."
        let inside = dz
            .iter()
            .filter(|v| (*v - d.drop_um).abs() <= 0.5 * z_e)
            .count() as f64
            / dz.len() as f64;
        assert!(inside > 0.5, "{} um: {inside}", d.drop_um);
        println!(
            "drop {:>4} um: mean {mean:6.2} std {std:4.2} worst {worst:4.2} (bound {bound:4.2}), {:.0} % within Z_e/2",
            d.drop_um,
            100.0 * inside
        );
    }
    // The maps really are measurements: they differ from the surface and from each other.
    assert_ne!(exp.reference, exp.surface);
    assert_ne!(exp.measured[0], exp.reference);
}

// ---------------------------------------------------------------------------------------------
// Figure 3.13 / appendix C: spatial convolution

/// As written (sigma 1 px, 55-px window, every 5 px): the 50-, 25- and 10-px steps keep at
/// least 97 % of their 100 um depth; the 5-px step keeps under 96 % (it is under-predicted)
/// but is still detected (over 50 %).
#[test]
fn figure_3_13_step_depths() {
    let p = ConvolutionParams::default();
    let sim = uncertainty::simulate_spatial_convolution(&p);
    assert_eq!(sim.surface_mm.len(), 2126);
    assert_eq!(sim.sample_px.len(), 415);
    assert!(sim.powder_level_mm.abs() < 0.002, "{}", sim.powder_level_mm);
    // The texture spans 45 um around its mean.
    let powder: Vec<f64> = sim.surface_mm.iter().copied().filter(|v| *v > -0.05).collect();
    let (lo, hi) = powder
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), v| (a.min(*v), b.max(*v)));
    assert!(hi - lo > 0.044 && hi - lo < 0.045, "{lo} {hi}");
    let mut kept = Vec::new();
    for s in &sim.steps {
        let k = sim.depth_kept(s);
        println!(
            "step {} ({} px): true {:.1} um, reconstructed {:.1} um ({:.1} %)",
            s.label,
            s.width_px,
            sim.true_depth_um(s),
            sim.reconstructed_depth_um(s),
            100.0 * k
        );
        kept.push(k);
    }
    assert!(kept[0] >= 0.97, "A {}", kept[0]);
    assert!(kept[1] >= 0.97, "B {}", kept[1]);
    assert!(kept[2] >= 0.97, "C {}", kept[2]);
    assert!(kept[3] < 0.96 && kept[3] > 0.5, "D {}", kept[3]);
    // The 10-px step reaches full depth at a single sample only ("a singularity at its
    // base"); the 50-px step holds it over many.
    let at_depth = |s: &uncertainty::Step| {
        sim.sample_px
            .iter()
            .zip(&sim.reconstructed_mm)
            .filter(|(c, v)| (s.start..=s.end).contains(*c) && **v < -0.099)
            .count()
    };
    assert!(at_depth(&sim.steps[0]) >= 8);
    assert!(at_depth(&sim.steps[2]) <= 2);
    // The particle texture is not resolved: reconstruction of the powder is aliased, not
    // averaged away (sigma 1 px keeps most of its spread).
    let recon_powder: Vec<f64> = sim
        .sample_px
        .iter()
        .zip(&sim.reconstructed_mm)
        .filter(|(c, _)| sim.steps.iter().all(|s| c.abs_diff(s.start.min(s.end)) > 40))
        .map(|(_, v)| *v)
        .collect();
    let (_, spread) = uncertainty::mean_std(&recon_powder);
    assert!(spread > 0.006, "{spread}");
}

/// Why the appendix's window is kept as written: a Gaussian spread over the whole 55-px
/// subset (sigma = 55/6 px) would flatten the 10-px step to about half its depth, against
/// the text ("reconstructed with accurate magnitude").
#[test]
fn figure_3_13_wide_window_would_contradict_the_text() {
    let p = ConvolutionParams {
        sigma_px: 55.0 / 6.0,
        ..ConvolutionParams::default()
    };
    let sim = uncertainty::simulate_spatial_convolution(&p);
    let c = sim.depth_kept(&sim.steps[2]);
    let d = sim.depth_kept(&sim.steps[3]);
    assert!(c < 0.65, "C {c}");
    assert!(d < 0.4, "D {d}");
    assert!(sim.depth_kept(&sim.steps[0]) > 0.97);
}
