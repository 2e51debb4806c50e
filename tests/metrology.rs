//! The dissertation's measurement claims as tests: the closed-form uncertainty (Tables 2.1
//! and 3.1, figure 2.6), the platform-drop experiment (figure 2.8, appendix A), the spatial
//! convolution simulation (figure 3.13, appendix C); and `stereoct uncertainty` and
//! `stereoct maps` through the binary.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{Value, json};
use stereoct_engine::figures::colormap::Colormap;
use stereoct_engine::figures::maps::{self, MapOptions};
use stereoct_ingest::store::{Channel, LayerData, Store, StoreHeader};
use stereoct_ingest::uncertainty::{
    self, ConvolutionParams, FIGURE_2_8_DROPS, PlatformDropParams, StereoSetup, Uncertainty,
};
use stereoct_ingest::{Grid, Manifest, Map2, Mask2};

fn run(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_stereoct"))
        .env("STEREOCT_CACHE", "off")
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
        assert!(worst <= bound, "{} um: worst {worst} > {bound}", d.drop_um);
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
    let powder: Vec<f64> = sim
        .surface_mm
        .iter()
        .copied()
        .filter(|v| *v > -0.05)
        .collect();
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
        .filter(|(c, _)| {
            sim.steps
                .iter()
                .all(|s| c.abs_diff(s.start.min(s.end)) > 40)
        })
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

// ---------------------------------------------------------------------------------------------
// Maps through the library

fn grid(nx: usize, ny: usize) -> Grid {
    Grid {
        origin_mm: [0.0, 0.0],
        spacing_mm: 0.24,
        nx,
        ny,
    }
}

/// Left half -100 um, right half +100 um, a NaN square in the upper right (nodes
/// 150..170 x 70..90).
fn halves(nx: usize, ny: usize) -> Map2 {
    let mut m = Map2::filled(nx, ny, 0.0);
    for j in 0..ny {
        for i in 0..nx {
            let v = if i < nx / 2 { -0.100 } else { 0.100 };
            let nan = (150..170).contains(&i) && (70..90).contains(&j);
            m.set(i, j, if nan { f32::NAN } else { v });
        }
    }
    m
}

/// The image pixel at the centre of node `(i, j)` (y up).
fn node_px(img: &maps::MapImage, nx: usize, ny: usize, i: usize, j: usize) -> [u8; 3] {
    let p = img.plot;
    let x = p.x0 + (i as f32 + 0.5) / nx as f32 * p.width();
    let y = p.y1 - (j as f32 + 0.5) / ny as f32 * p.height();
    let px = img.pixel(x as u32, y as u32);
    [px[0], px[1], px[2]]
}

fn blueish(c: [u8; 3]) -> bool {
    c[2] as i32 > c[0] as i32 + 60
}

fn reddish(c: [u8; 3]) -> bool {
    c[0] as i32 > c[2] as i32 + 60
}

#[test]
fn map_colours_halves_and_no_data() {
    let (nx, ny) = (200, 100);
    let img = maps::render_map(&halves(nx, ny), &grid(nx, ny), &MapOptions::default());
    for j in [5, 50, 95] {
        for i in [5, 60, 95] {
            let c = node_px(&img, nx, ny, i, j);
            assert!(blueish(c), "({i}, {j}) {c:?}");
        }
        for i in [105, 140, 195] {
            let c = node_px(&img, nx, ny, i, j);
            assert!(reddish(c), "({i}, {j}) {c:?}");
            assert!(!maps::is_no_data(c));
        }
    }
    // The NaN square is upper right (y up): no-data there, red at its mirror image below.
    for (i, j) in [(152, 72), (160, 80), (168, 88)] {
        let c = node_px(&img, nx, ny, i, j);
        assert!(maps::is_no_data(c), "({i}, {j}) {c:?}");
        let mirrored = node_px(&img, nx, ny, i, ny - 1 - j);
        assert!(reddish(mirrored), "({i}, {}) {mirrored:?}", ny - 1 - j);
    }
    // The no-data colours are in no colormap.
    for cm in Colormap::ALL {
        for k in 0..=255 {
            let c = cm
                .sample(k as f32 / 255.0)
                .map(|v| (v * 255.0).round() as u8);
            assert!(!maps::is_no_data(c), "{cm} {k}");
        }
    }
    // Outside the plot and the colour bar the figure is white paper.
    let corner = img.pixel(img.width - 3, img.height - 3);
    assert_eq!(corner, [255, 255, 255, 255]);
}

#[test]
fn map_true_aspect_and_whole_pixel_cells() {
    for (nx, ny, w) in [
        (200usize, 100usize, 1200u32),
        (425, 316, 1200),
        (100, 200, 900),
    ] {
        let m = Map2::filled(nx, ny, 0.0);
        let img = maps::render_map(
            &m,
            &grid(nx, ny),
            &MapOptions {
                width: w,
                ..MapOptions::default()
            },
        );
        let (pw, ph) = (img.plot.width(), img.plot.height());
        let want = nx as f32 / ny as f32;
        assert!(
            (pw - want * ph).abs() <= 2.0,
            "{nx} x {ny}: plot {pw} x {ph}"
        );
        assert!(img.width <= w.max(320) && img.plot.x1 < img.width as f32);
        assert_eq!(img.rgba.len(), (img.width * img.height * 4) as usize);
    }
    let img = maps::render_map(
        &Map2::filled(200, 100, 0.0),
        &grid(200, 100),
        &MapOptions::default(),
    );
    assert_eq!(img.plot.width(), 2.0 * img.plot.height());
    // The colour bar spans the plot's height, high end on top.
    assert_eq!(img.colorbar.y0, img.plot.y0);
    assert_eq!(img.colorbar.y1, img.plot.y1);
    let mid = (0.5 * (img.colorbar.x0 + img.colorbar.x1)) as u32;
    let top = img.pixel(mid, img.colorbar.y0 as u32 + 1);
    let bottom = img.pixel(mid, img.colorbar.y1 as u32 - 2);
    assert!(reddish([top[0], top[1], top[2]]) && blueish([bottom[0], bottom[1], bottom[2]]));
}

#[test]
fn map_options_follow_the_channel_and_manifest() {
    let m = manifest("y", "-");
    let o = MapOptions::for_channel(Channel::Thickness, 2, Some(&m));
    assert_eq!(o.range_um, Some([-80.0, 200.0]));
    assert!(o.title.contains("metrology test") && o.title.contains("layer 2"));
    // Layer 2 flips the spread of layer 1 ("-" on y): +Y.
    assert_eq!(o.spread, Some(([0.0, 1.0], "+Y".to_string())));
    let u = MapOptions::for_channel(Channel::Unfused, 1, None);
    assert_eq!(u.range_um, Some([-150.0, 150.0]));
    assert_eq!(u.colormap, Colormap::CoolWarm);
    assert_eq!(
        MapOptions::for_channel(Channel::Densification, 1, None).range_um,
        Some([0.0, 200.0])
    );
    // The spread arrow is drawn (outside the plot), and drawing is deterministic.
    let (nx, ny) = (60, 40);
    let map = halves(nx, ny);
    let with = maps::render_map(&map, &grid(nx, ny), &o);
    let without = maps::render_map(
        &map,
        &grid(nx, ny),
        &MapOptions {
            spread: None,
            ..o.clone()
        },
    );
    assert_eq!(with, maps::render_map(&map, &grid(nx, ny), &o));
    assert_eq!((with.width, with.height), (without.width, without.height));
    let differ = with
        .rgba
        .chunks(4)
        .zip(without.rgba.chunks(4))
        .filter(|(a, b)| a != b)
        .count();
    assert!(differ > 100, "{differ}");
    // A range override recolours: with [-100, 100] viridis the right half is yellow.
    let v = maps::render_map(
        &map,
        &grid(nx, ny),
        &MapOptions {
            range_um: Some([-100.0, 100.0]),
            colormap: Colormap::Viridis,
            ..o
        },
    );
    let c = node_px(&v, nx, ny, 50, 10);
    assert!(c[0] > 200 && c[1] > 200 && c[2] < 80, "{c:?}");
}

// ---------------------------------------------------------------------------------------------
// A small store, written through the library

fn manifest_text(axis: &str, first: &str) -> String {
    format!(
        r#"name = "metrology test"
material = "316L"
layer_thickness_um = 60.0
platform_drop_um = 60.0
grid_spacing_um = 240.0
first_layer = 1
last_layer = 3

[region]
x_mm = [0.0, 14.4]
y_mm = [0.0, 9.6]

[calibration]
baseline_mm = 676.0
focal_length_px = 11328.0
working_distance_mm = 600.0
reprojection_error_px = 0.064

[spread]
axis = "{axis}"
first_direction = "{first}"
rule = "alternate"

[files]
unfused = "u{{layer}}.tif"
fused = "f{{layer}}.tif"
"#
    )
}

fn manifest(axis: &str, first: &str) -> Manifest {
    Manifest::parse(&manifest_text(axis, first), Path::new("build.toml")).unwrap()
}

/// A store with layers 1 and 2 of a 60 x 40 grid (layer 3 never arrives).
fn small_store(dir: &Path) -> PathBuf {
    let m = manifest("y", "-");
    let grid = m.grid();
    assert_eq!((grid.nx, grid.ny), (60, 40));
    let mut calibration = serde_json::to_value(&m.calibration).unwrap();
    let z = m.calibration.z_error_um();
    calibration["z_error_um"] = json!(z);
    calibration["metric_error_um"] = json!(2.0 * z);
    let header = StoreHeader {
        grid,
        layer_spacing_mm: 0.06,
        first_layer: 1,
        manifest: serde_json::to_value(&m).unwrap(),
        calibration,
    };
    let path = dir.join("small.zarr");
    let mut store = Store::create(&path, header, false).unwrap();
    let (nx, ny) = (grid.nx, grid.ny);
    for layer in 1..=2u32 {
        let f = |k: f32| {
            let mut mm = Map2::filled(nx, ny, 0.0);
            for j in 0..ny {
                for i in 0..nx {
                    let v = k * ((i as f32 - 30.0) / 30.0) + 0.01 * (j as f32 / 40.0);
                    mm.set(i, j, if i < 3 && j < 3 { f32::NAN } else { v });
                }
            }
            mm
        };
        let data = LayerData {
            layer,
            unfused: f(0.1),
            fused: f(-0.08),
            thickness: f(0.05).zip_with(&Map2::filled(nx, ny, 0.06), |a, b| a + b),
            densification: f(0.04).zip_with(&Map2::filled(nx, ny, 0.1), |a, b| a + b),
            fused_thickness: f(0.02),
            height: f(0.03 * layer as f32),
            geometry: Mask2 {
                nx,
                ny,
                data: vec![0; nx * ny],
            },
        };
        store.write_layer(&data, Value::Null).unwrap();
    }
    path
}

// ---------------------------------------------------------------------------------------------
// `stereoct uncertainty`

fn json_out(args: &[&str]) -> Value {
    let (code, out, err) = run(args);
    assert_eq!(code, 0, "{args:?}: {err}");
    serde_json::from_str(&out).unwrap()
}

#[test]
fn cli_uncertainty_tables() {
    let v = json_out(&[
        "uncertainty",
        "--distance-mm",
        "600",
        "--baseline-mm",
        "687",
        "--focal-px",
        "51521",
        "--reprojection-px",
        "0.073",
        "--json",
    ]);
    let z = v["z_error_um"].as_f64().unwrap();
    assert_eq!(r1(z), 1.4);
    assert_eq!(z, StereoSetup::TABLE_2_1_115MM.z_error_um());
    assert_eq!(v["inputs"]["interpolation_error_px"], json!(0.063));
    assert_eq!(v["metric_error_with_platform_um"], Value::Null);

    let v = json_out(&[
        "uncertainty",
        "--distance-mm",
        "600",
        "--baseline-mm",
        "676",
        "--focal-px",
        "11328",
        "--reprojection-px",
        "0.064",
        "--interp-px",
        "0.063",
        "--json",
    ]);
    assert_eq!(r1(v["z_error_um"].as_f64().unwrap()), 6.0);

    // Table 3.1 in sensor units, the metric and the platform term.
    let v = json_out(&[
        "uncertainty",
        "--distance-mm",
        "600",
        "--baseline-mm",
        "676",
        "--focal-mm",
        "35",
        "--pixel-um",
        "3.1",
        "--reprojection-px",
        "0.064",
        "--platform-drop-um",
        "60",
        "--json",
    ]);
    let z = v["z_error_um"].as_f64().unwrap();
    let metric = v["metric_error_um"].as_f64().unwrap();
    let with = v["metric_error_with_platform_um"].as_f64().unwrap();
    assert_eq!(r1(z), 6.0);
    assert_eq!(r1(metric), 12.0);
    assert!((with - metric - 0.12).abs() < 1e-9, "{with} {metric}");
    assert!((v["inputs"]["focal_length_px"].as_f64().unwrap() - 11290.32).abs() < 0.01);
    assert_eq!(v["inputs"]["focal_length_mm"], json!(35.0));
    assert_eq!(v["inputs"]["platform_drop_um"], json!(60.0));

    // The text form says the same.
    let (code, out, err) = run(&[
        "uncertainty",
        "--distance-mm",
        "600",
        "--baseline-mm",
        "676",
        "--focal-mm",
        "35",
        "--pixel-um",
        "3.1",
        "--reprojection-px",
        "0.064",
        "--platform-drop-um",
        "60",
    ]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("5.99 um"), "{out}");
    assert!(out.contains("11.98 um"), "{out}");
    assert!(out.contains("12.10 um"), "{out}");
}

#[test]
fn cli_uncertainty_from_a_store() {
    let dir = tempfile::tempdir().unwrap();
    let store = small_store(dir.path());
    let s = store.to_str().unwrap();
    let v = json_out(&["uncertainty", "--store", s, "--json"]);
    let header = Store::open(&store).unwrap().header().calibration.clone();
    assert_eq!(v["z_error_um"], header["z_error_um"]);
    assert_eq!(v["metric_error_um"], header["metric_error_um"]);
    // The manifest's 60 um drop gives the platform term.
    let with = v["metric_error_with_platform_um"].as_f64().unwrap();
    assert!((with - v["metric_error_um"].as_f64().unwrap() - 0.12).abs() < 1e-9);
    assert_eq!(v["sources"]["baseline_mm"], json!("store"));
    // Flags override the store.
    let v2 = json_out(&[
        "uncertainty",
        "--store",
        s,
        "--distance-mm",
        "650",
        "--json",
    ]);
    assert_eq!(v2["sources"]["working_distance_mm"], json!("flag"));
    let shift = v2["z_error_um"].as_f64().unwrap() - v["z_error_um"].as_f64().unwrap();
    assert!((shift - 1.04).abs() < 0.01, "{shift}");
    // A store that is not there is a runtime error naming it.
    let missing = dir.path().join("nope.zarr");
    let (code, _, err) = run(&["uncertainty", "--store", missing.to_str().unwrap()]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("nope.zarr"), "{err}");
}

#[test]
fn cli_uncertainty_bad_inputs() {
    let base = [
        ("--distance-mm", "600"),
        ("--baseline-mm", "676"),
        ("--focal-px", "11328"),
        ("--reprojection-px", "0.064"),
        ("--interp-px", "0.063"),
    ];
    for (flag, _) in base {
        for bad in ["-5", "0"] {
            let mut args = vec!["uncertainty"];
            for (f, v) in base {
                args.push(f);
                args.push(if f == flag { bad } else { v });
            }
            let (code, _, err) = run(&args);
            assert_eq!(code, 2, "{flag} {bad}: {err}");
            assert!(err.contains(flag), "{flag} {bad}: {err}");
        }
    }
    // Lens focal length and pixel size.
    for (args, needle) in [
        (vec!["--focal-mm", "0", "--pixel-um", "3.1"], "--focal-mm"),
        (vec!["--focal-mm", "35", "--pixel-um", "-3.1"], "--pixel-um"),
        (vec!["--focal-mm", "35"], "--pixel-um"),
        (
            vec![
                "--focal-mm",
                "35",
                "--pixel-um",
                "3.1",
                "--platform-drop-um",
                "-60",
            ],
            "--platform-drop-um",
        ),
        (vec!["--focal-px", "abc"], "--focal-px"),
    ] {
        let mut a = vec![
            "uncertainty",
            "--distance-mm",
            "600",
            "--baseline-mm",
            "676",
            "--reprojection-px",
            "0.064",
        ];
        a.extend(args.iter().copied());
        let (code, _, err) = run(&a);
        assert_eq!(code, 2, "{a:?}: {err}");
        assert!(err.contains(needle), "{a:?}: {err}");
    }
    // Both focal forms at once.
    let (code, _, err) = run(&[
        "uncertainty",
        "--distance-mm",
        "600",
        "--baseline-mm",
        "676",
        "--reprojection-px",
        "0.064",
        "--focal-px",
        "11328",
        "--focal-mm",
        "35",
    ]);
    assert_eq!(code, 2, "{err}");
    // Missing inputs are listed.
    let (code, _, err) = run(&["uncertainty", "--baseline-mm", "676"]);
    assert_eq!(code, 2, "{err}");
    for flag in ["--distance-mm", "--focal-px", "--reprojection-px"] {
        assert!(err.contains(flag), "{flag}: {err}");
    }
    assert!(!err.contains("--baseline-mm"), "{err}");
}

// ---------------------------------------------------------------------------------------------
// `stereoct maps`

#[test]
fn cli_maps_writes_the_four_default_channels() {
    let dir = tempfile::tempdir().unwrap();
    let store = small_store(dir.path());
    let out = dir.path().join("maps");
    let (code, stdout, err) = run(&[
        "maps",
        store.to_str().unwrap(),
        "--layer",
        "2",
        "--out",
        out.to_str().unwrap(),
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&stdout).unwrap();
    assert_eq!(v["files"].as_array().unwrap().len(), 4);
    for ch in ["unfused", "fused", "thickness", "densification"] {
        let p = out.join(format!("layer-0002-{ch}.png"));
        let img = image::open(&p).unwrap().to_rgba8();
        assert!(img.width() >= 600 && img.height() >= 300, "{ch}");
    }
    // Only PNGs are left behind (no temporary files).
    let names: Vec<String> = std::fs::read_dir(&out)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert!(names.iter().all(|n| n.ends_with(".png")), "{names:?}");

    // Chosen channels, range and colormap; the same bytes as the library draws.
    let (code, _, err) = run(&[
        "maps",
        store.to_str().unwrap(),
        "--layer",
        "1",
        "--channel",
        "height",
        "--channel",
        "fused_thickness,unfused",
        "--range-um",
        "-100,100",
        "--colormap",
        "viridis",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    for ch in ["height", "fused_thickness", "unfused"] {
        assert!(out.join(format!("layer-0001-{ch}.png")).is_file(), "{ch}");
    }
    let s = Store::open(&store).unwrap();
    let m: Manifest = serde_json::from_value(s.header().manifest.clone()).unwrap();
    let mut o = MapOptions::for_channel(Channel::Unfused, 1, Some(&m));
    o.range_um = Some([-100.0, 100.0]);
    o.colormap = Colormap::Viridis;
    let lib = maps::render_map(
        &s.read_map(Channel::Unfused, 1).unwrap(),
        &s.header().grid,
        &o,
    );
    let cli = image::open(out.join("layer-0001-unfused.png"))
        .unwrap()
        .to_rgba8();
    assert_eq!((cli.width(), cli.height()), (lib.width, lib.height));
    assert_eq!(cli.as_raw(), &lib.rgba);
}

#[test]
fn cli_maps_bad_requests() {
    let dir = tempfile::tempdir().unwrap();
    let store = small_store(dir.path());
    let s = store.to_str().unwrap();
    let out = dir.path().join("maps");
    let o = out.to_str().unwrap();
    // Layer 3 is in the manifest but was never written; 7 is not in the build at all.
    for layer in ["3", "7"] {
        let (code, _, err) = run(&["maps", s, "--layer", layer, "--out", o]);
        assert_eq!(code, 2, "{err}");
        assert!(err.contains(&format!("layer {layer}")), "{err}");
        assert!(err.contains("1..2"), "{err}");
    }
    for (args, needle) in [
        (vec!["--channel", "bogus"], "bogus"),
        (vec!["--channel", "geometry"], "geometry"),
        (vec!["--colormap", "rainbow"], "rainbow"),
        (vec!["--range-um", "100,-100"], "--range-um"),
    ] {
        let mut a = vec!["maps", s, "--layer", "1", "--out", o];
        a.extend(args.iter().copied());
        let (code, _, err) = run(&a);
        assert_eq!(code, 2, "{a:?}: {err}");
        assert!(err.contains(needle), "{a:?}: {err}");
    }
    assert!(!out.exists(), "nothing is written for a bad request");
    // A store that is not there: exit 1, naming it.
    let missing = dir.path().join("missing.zarr");
    let (code, _, err) = run(&[
        "maps",
        missing.to_str().unwrap(),
        "--layer",
        "1",
        "--out",
        o,
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("missing.zarr"), "{err}");
    // An output directory that cannot be made: exit 1, naming the file.
    let blocker = dir.path().join("file");
    std::fs::write(&blocker, b"x").unwrap();
    let (code, _, err) = run(&[
        "maps",
        s,
        "--layer",
        "1",
        "--out",
        blocker.join("sub").to_str().unwrap(),
    ]);
    assert_eq!(code, 1, "{err}");
    assert!(err.contains("layer-0001-unfused.png"), "{err}");
}
