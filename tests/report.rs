//! Statistics, anomaly detection and the HTML report: every planted anomaly of synthetic
//! builds found at its layers and place, nothing raised where nothing was planted, per-layer
//! statistics against hand-made stores, and a report whose images all exist, decode and (in
//! headless Chromium, when installed) load.

#![allow(clippy::unwrap_used)]

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use serde_json::Value;
use stereoct_engine::analysis::detect::{self, DetectParams, Detection, Flag, Kind};
use stereoct_engine::analysis::stats;
use stereoct_engine::render::Marcher;
use stereoct_engine::report::{self, ReportOptions};
use stereoct_ingest::pipeline::{IngestOptions, ingest};
use stereoct_ingest::store::{LayerData, Store, StoreHeader};
use stereoct_ingest::surface::metrics::{self, Below};
use stereoct_ingest::synth::{self, Preset, SurfaceFormat, SynthParams};
use stereoct_ingest::{Grid, Map2, Mask2};

mod common;
use common::run;

/// A synthetic build (gridded TIFF surfaces: fast) and its store, made once per process.
struct Built {
    build: PathBuf,
    store: PathBuf,
}

fn make(name: &str, layers: u32, seed: u64, preset: Preset, surfaces: SurfaceFormat) -> Built {
    // Under the target directory, replaced on every run: disk use stays bounded.
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR")).join(format!("report-{name}"));
    let _ = std::fs::remove_dir_all(&dir);
    let params = SynthParams {
        layers,
        seed,
        preset,
        surfaces,
        ..SynthParams::default()
    };
    let build = dir.join("build");
    synth::synth(&build, &params, &|| {}).unwrap();
    let store = dir.join("s.zarr");
    ingest(&build, &IngestOptions::new(&store), &|| {}).unwrap();
    Built { build, store }
}

/// 12 layers, seed 3: gouge 6-9, lifting from layer 3, pockets in layers 3, 5 and 12.
fn extrusion12() -> &'static Built {
    static B: OnceLock<Built> = OnceLock::new();
    B.get_or_init(|| make("e12", 12, 3, Preset::Extrusion, SurfaceFormat::Tiff))
}

/// 20 layers, seed 7: gouge 10-13, lifting from layer 6, four pockets.
fn extrusion20() -> &'static Built {
    static B: OnceLock<Built> = OnceLock::new();
    B.get_or_init(|| make("e20", 20, 7, Preset::Extrusion, SurfaceFormat::Tiff))
}

/// The turbine: blades that turn every layer (geometry that moves is no lifting).
fn turbine12() -> &'static Built {
    static B: OnceLock<Built> = OnceLock::new();
    B.get_or_init(|| make("t12", 12, 5, Preset::Turbine, SurfaceFormat::Tiff))
}

fn truth(b: &Built) -> Value {
    serde_json::from_slice(&std::fs::read(b.build.join("truth/anomalies.json")).unwrap()).unwrap()
}

fn f(v: &Value) -> f64 {
    v.as_f64().unwrap()
}

fn detection(b: &Built) -> Detection {
    let store = Store::open(&b.store).unwrap();
    detect::detect(&store, &DetectParams::default(), &|_| {}).unwrap()
}

/// Within 1.5 mm across the lines (lines run along X in these builds).
fn on_line(fl: &Flag, y: f64) -> bool {
    (fl.y_mm - y).abs() <= 1.5
}

fn near(fl: &Flag, x: f64, y: f64) -> bool {
    (fl.x_mm - x).hypot(fl.y_mm - y) <= 1.5
}

fn layers_of<'a>(d: &'a Detection, kind: Kind, pick: impl Fn(&Flag) -> bool + 'a) -> Vec<u32> {
    let mut v: Vec<u32> = d
        .flags_of(kind)
        .filter(|f| pick(f))
        .map(|f| f.layer)
        .collect();
    v.sort_unstable();
    v.dedup();
    v
}

/// Every planted anomaly found at its layers and place; nothing of a kind raised anywhere
/// else.
fn check_planted(b: &Built) {
    let t = truth(b);
    let d = detection(b);
    let all: Vec<u32> = d.layers.clone();
    let ctx = b.store.display().to_string();

    // Gouge: exactly its layers, and no gouge anywhere else.
    let g = &t["gouge"];
    let gy = f(&g["y_mm"]);
    let want: Vec<u32> = (g["first_layer"].as_u64().unwrap() as u32
        ..=g["last_layer"].as_u64().unwrap() as u32)
        .collect();
    assert_eq!(
        layers_of(&d, Kind::Gouge, |fl| on_line(fl, gy)),
        want,
        "{ctx}: gouge layers"
    );
    for fl in d.flags_of(Kind::Gouge) {
        assert!(
            on_line(fl, gy),
            "{ctx}: gouge flagged away from the planted one: {fl:?}"
        );
        assert!(
            fl.amplitude_um < -20.0,
            "{ctx}: a gouge is a depression: {fl:?}"
        );
    }
    let gouges: Vec<_> = d.anomalies_of(Kind::Gouge).collect();
    assert_eq!(gouges.len(), 1, "{ctx}: one gouge anomaly: {gouges:?}");
    assert_eq!(gouges[0].layers, want);

    // Streaks: each in most layers and the last, and no streak away from them (the gouge is
    // no streak).
    let streaks: Vec<f64> = t["streaks"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| f(&s["y_mm"]))
        .collect();
    for &y in &streaks {
        let found = layers_of(&d, Kind::Streak, |fl| on_line(fl, y));
        assert!(
            found.len() * 10 >= all.len() * 8 && found.last() == all.last(),
            "{ctx}: streak at y {y:.2} only in layers {found:?}"
        );
    }
    for fl in d.flags_of(Kind::Streak) {
        assert!(
            streaks.iter().any(|&y| on_line(fl, y)),
            "{ctx}: streak flagged where none was planted: {fl:?}"
        );
        assert!(
            !on_line(fl, gy) || streaks.iter().any(|&y| on_line(fl, y)),
            "{ctx}: gouge taken for a streak: {fl:?}"
        );
    }

    // Lifting: from its first layer +-1, at its corner, through the last layer; nowhere else.
    let l = &t["lifting"];
    let (cx, cy) = (f(&l["corner_mm"][0]), f(&l["corner_mm"][1]));
    let first = l["first_layer"].as_u64().unwrap() as u32;
    let lifted = layers_of(&d, Kind::Lifting, |fl| near(fl, cx, cy));
    assert!(
        !lifted.is_empty(),
        "{ctx}: lifting at ({cx}, {cy}) not found"
    );
    assert!(
        lifted[0].abs_diff(first) <= 1,
        "{ctx}: lifting from layer {} (planted {first})",
        lifted[0]
    );
    assert_eq!(
        lifted.last(),
        all.last(),
        "{ctx}: lifting persists to the top: {lifted:?}"
    );
    assert!(lifted.len() >= 3);
    for fl in d.flags_of(Kind::Lifting) {
        assert!(
            near(fl, cx, cy),
            "{ctx}: lifting flagged away from the lifted corner: {fl:?}"
        );
        assert!(fl.amplitude_um > 0.0);
    }

    // Pockets: each in its layer at its place; none in any other layer or place.
    let pockets = t["pockets"].as_array().unwrap();
    for p in pockets {
        let layer = p["layer"].as_u64().unwrap() as u32;
        let (x, y) = (f(&p["center_mm"][0]), f(&p["center_mm"][1]));
        assert!(
            d.flags_of(Kind::Pocket)
                .any(|fl| fl.layer == layer && near(fl, x, y)),
            "{ctx}: pocket of layer {layer} at ({x:.1}, {y:.1}) not found"
        );
    }
    for fl in d.flags_of(Kind::Pocket) {
        assert!(
            pockets
                .iter()
                .any(|p| p["layer"].as_u64().unwrap() as u32 == fl.layer
                    && near(fl, f(&p["center_mm"][0]), f(&p["center_mm"][1]))),
            "{ctx}: pocket flagged where none was planted: {fl:?}"
        );
        assert!(fl.amplitude_um < -40.0 && fl.area_mm2 >= 1.0, "{fl:?}");
    }
    assert_eq!(d.anomalies_of(Kind::Pocket).count(), pockets.len());
}

#[test]
fn planted_anomalies_of_a_12_layer_build() {
    check_planted(extrusion12());
}

#[test]
fn planted_anomalies_of_a_20_layer_build() {
    check_planted(extrusion20());
}

#[test]
fn turning_blades_raise_no_lifting_and_the_rest_is_found() {
    // The turbine's lifted "corner" lies in powder (its preset has no part there): the
    // powder surface rises and stays up; the turning blades must raise nothing.
    check_planted(turbine12());
}

// ---------------------------------------------------------------------------------------------
// A hand-made store: flat powder with noise and texture, one rectangular part, nothing planted.

fn hash(a: u64, b: u64) -> f64 {
    let mut z = a.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ b.wrapping_add(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^= z >> 31;
    (z >> 11) as f64 / (1u64 << 53) as f64
}

/// Approximately normal noise from four uniforms.
fn noise(a: u64, b: u64) -> f64 {
    (0..4).map(|k| hash(a * 4 + k, b)).sum::<f64>() - 2.0
}

/// `layers` layers on a 200 x 150 grid: powder texture +-10 um on 1 mm cells, 2.5 um
/// measurement noise on every surface, a 20 x 12 mm part densifying by 90 um; the part
/// grows by `f_um` a layer, the platform drops 60 um.
fn clean_store(path: &Path, layers: u32, f_um: f64) -> Grid {
    let manifest = serde_json::json!({"name": "clean", "layer_thickness_um": 60.0});
    store_with(path, layers, f_um, manifest, &|_, _, _| 0.0)
}

/// [`clean_store`] with `extra(layer, i, j)` um added to both surfaces and this manifest.
fn store_with(
    path: &Path,
    layers: u32,
    f_um: f64,
    manifest: Value,
    extra: &dyn Fn(u32, usize, usize) -> f64,
) -> Grid {
    let grid = Grid {
        origin_mm: [0.0, 0.0],
        spacing_mm: 0.24,
        nx: 200,
        ny: 150,
    };
    let header = StoreHeader {
        grid,
        layer_spacing_mm: 0.06,
        first_layer: 1,
        manifest,
        calibration: serde_json::json!({"z_error_um": 6.0, "metric_error_um": 12.0}),
    };
    let mut store = Store::create(path, header, true).unwrap();
    let part = |i: usize, j: usize| (60..143).contains(&i) && (50..100).contains(&j);
    let mut below = Below {
        fused: Map2::filled(grid.nx, grid.ny, 0.0),
        height: Map2::filled(grid.nx, grid.ny, 0.0),
    };
    for layer in 1..=layers {
        let mut zu = Map2::filled(grid.nx, grid.ny, 0.0);
        let mut zf = Map2::filled(grid.nx, grid.ny, 0.0);
        let mut mask = Mask2 {
            nx: grid.nx,
            ny: grid.ny,
            data: vec![0; grid.len()],
        };
        // The part's top sits (60 - f) um lower each layer relative to the nominal stack.
        let part_top_um = -90.0 - (60.0 - f_um) * (layer as f64 - 1.0);
        for j in 0..grid.ny {
            for i in 0..grid.nx {
                let k = (j * grid.nx + i) as u64;
                let cell = ((i / 4) as u64) * 1000 + (j / 4) as u64;
                let texture = 10.0 * (2.0 * hash(layer as u64 * 7 + 1, cell) - 1.0);
                let u = texture + 2.5 * noise(layer as u64 * 11 + 2, k) + extra(layer, i, j);
                zu.set(i, j, (u / 1000.0) as f32);
                let fz = if part(i, j) {
                    mask.data[j * grid.nx + i] = 255;
                    part_top_um + 2.5 * noise(layer as u64 * 13 + 3, k) + extra(layer, i, j)
                } else {
                    u
                };
                zf.set(i, j, (fz / 1000.0) as f32);
            }
        }
        let m = metrics::compute(&zu, &zf, &below, 0.060, None);
        let data = LayerData {
            layer,
            unfused: zu,
            fused: zf.clone(),
            thickness: m.thickness,
            densification: m.densification,
            fused_thickness: m.fused_thickness,
            height: m.height.clone(),
            geometry: mask,
        };
        store.write_layer(&data, serde_json::json!(null)).unwrap();
        below = Below {
            fused: zf,
            height: m.height,
        };
    }
    grid
}

#[test]
fn nothing_planted_nothing_flagged() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("clean.zarr");
    clean_store(&path, 10, 60.0);
    let store = Store::open(&path).unwrap();
    let d = detect::detect(&store, &DetectParams::default(), &|_| {}).unwrap();
    assert!(
        d.flags.is_empty(),
        "flags on a clean build: {:#?}",
        &d.flags[..d.flags.len().min(5)]
    );
    assert!(d.anomalies.is_empty());
    assert_eq!(d.noise.len(), 10);
    assert!(
        d.noise
            .iter()
            .all(|n| n.line_um < 2.0 && n.pocket_um < 12.0),
        "{:?}",
        d.noise
    );
}

#[test]
fn streaks_run_along_the_spread_axis_of_the_manifest() {
    // Spread along Y: a blade scratch is a column of constant X. A 12 um ridge at x = 120
    // nodes (28.8 mm), growing, and a 50 um groove at x = 40 (9.6 mm) in layers 4-6 only.
    let params = SynthParams::default();
    let mut manifest = serde_json::to_value(synth::manifest_for(&params)).unwrap();
    manifest["spread"]["axis"] = serde_json::json!("y");
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("y.zarr");
    let extra = |layer: u32, i: usize, _j: usize| {
        let ridge = (8.0 + layer as f64) * (-((i as f64 - 120.0) / 1.5).powi(2)).exp();
        let gouge = if (4..=6).contains(&layer) {
            -50.0 * (-((i as f64 - 40.0) / 1.4).powi(2)).exp()
        } else {
            0.0
        };
        ridge + gouge
    };
    store_with(&path, 10, 60.0, manifest, &extra);
    let store = Store::open(&path).unwrap();
    let d = detect::detect(&store, &DetectParams::default(), &|_| {}).unwrap();
    assert_eq!(d.spread_axis, "y");
    let near_x = |fl: &Flag, x: f64| (fl.x_mm - x).abs() <= 0.5;
    assert_eq!(
        layers_of(&d, Kind::Streak, |fl| near_x(fl, 28.8)),
        (1..=10).collect::<Vec<_>>()
    );
    assert_eq!(
        layers_of(&d, Kind::Gouge, |fl| near_x(fl, 9.6)),
        vec![4, 5, 6]
    );
    for fl in &d.flags {
        assert!(
            (fl.kind == Kind::Streak && near_x(fl, 28.8))
                || (fl.kind == Kind::Gouge && near_x(fl, 9.6)),
            "unexpected flag {fl:?}"
        );
        // Lines along Y span the grid's Y extent.
        assert!(fl.bbox_mm[2] <= 0.01 && fl.bbox_mm[3] >= 35.0, "{fl:?}");
    }
}

#[test]
fn an_empty_store_gives_an_empty_report() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("empty.zarr");
    clean_store(&path, 0, 60.0);
    let store = Store::open(&path).unwrap();
    let opts = ReportOptions::new(dir.path().join("report"));
    let s = report::write_report(&store, &opts, Some(&Marcher::Cpu), &|_| {}).unwrap();
    assert!(s.detection.anomalies.is_empty() && s.stats.layers.is_empty());
    let html = std::fs::read_to_string(&s.index).unwrap();
    assert!(html.contains("No anomalies flagged"));
    for src in img_sources(&html) {
        image::open(dir.path().join("report").join(&src)).unwrap();
    }
}

#[test]
fn statistics_of_a_hand_made_store() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("clean.zarr");
    // The part adds 50 um a layer against 60 nominal: 10 um short each layer.
    clean_store(&path, 6, 50.0);
    let store = Store::open(&path).unwrap();
    let st = stats::compute(&store, &|_| {}).unwrap();
    assert_eq!(st.nominal_layer_um, 60.0);
    assert_eq!(st.tolerance_um, 12.0);
    assert_eq!(st.layers.len(), 6);
    for (k, l) in st.layers.iter().enumerate() {
        let n = k as f64 + 1.0;
        assert_eq!(l.n, k as u32 + 1);
        assert!((l.nominal_height_um - 60.0 * n).abs() < 1e-9);
        assert!(
            (l.part_fraction - 83.0 * 50.0 / 30000.0).abs() < 1e-9,
            "{}",
            l.part_fraction
        );
        // D in parts: powder level (~0) minus the part top.
        let d = l.densification.part.mean.unwrap();
        let top = 90.0 + 10.0 * (n - 1.0);
        assert!((d - top).abs() < 2.0, "layer {}: D {d} vs {top}", l.layer);
        assert!(l.densification.powder.mean.unwrap().abs() < 0.5);
        // Powder: T = 60 + two surfaces of texture and noise; within +-12 um mostly.
        let tp = &l.thickness.powder;
        assert!((tp.mean.unwrap() - 60.0).abs() < 1.0, "{tp:?}");
        assert!(tp.p1.unwrap() < tp.mean.unwrap() && tp.mean.unwrap() < tp.p99.unwrap());
        assert!(tp.std.unwrap() > 3.0 && tp.std.unwrap() < 12.0, "{tp:?}");
        // H in parts: 50 um a layer after the first (which starts 90 um low).
        let h = l.height_part.mean.unwrap();
        let want = -90.0 + 60.0 + 50.0 * (n - 1.0);
        assert!((h - want).abs() < 2.0, "layer {}: H {h} vs {want}", l.layer);
        let drift = l.height_drift_um.unwrap();
        assert!((drift - (h - 60.0 * n)).abs() < 1e-9);
        // T in parts is far above nominal: every part node is outside the tolerance.
        if k > 0 {
            assert!(
                l.thickness_outside_part > 0.99,
                "{}",
                l.thickness_outside_part
            );
        }
        assert!(
            l.thickness_outside_powder < 0.3,
            "{}",
            l.thickness_outside_powder
        );
    }
    // Drift grows by -10 um a layer.
    let d: Vec<f64> = st
        .layers
        .iter()
        .map(|l| l.height_drift_um.unwrap())
        .collect();
    for w in d.windows(2) {
        assert!((w[1] - w[0] + 10.0).abs() < 1.5, "{d:?}");
    }
    // The deviation map: parts far off nominal, powder near it.
    let m = st.max_deviation.as_ref().unwrap();
    assert!(m.get(100, 75) > 50.0 && m.get(10, 10) < 40.0);

    // CSV: one row a layer, as many fields as the header.
    let csv = st.to_csv();
    let rows: Vec<&str> = csv.lines().collect();
    assert_eq!(rows.len(), 7);
    let cols = rows[0].split(',').count();
    assert!(rows[0].starts_with("layer,n,part_fraction,nominal_height_um,height_part_mean_um"));
    assert!(rows.iter().all(|r| r.split(',').count() == cols));
    // JSON round trip (the map is not serialised).
    let back: stats::BuildStats =
        serde_json::from_str(&serde_json::to_string(&st).unwrap()).unwrap();
    assert_eq!(back.layers, st.layers);
    assert!(st.to_table().lines().count() >= 9);

    // Plots: every file written and decodable.
    let plots = stats::write_plots(&st, &dir.path().join("plots")).unwrap();
    assert_eq!(plots.len(), stats::PLOT_FILES.len());
    for p in plots {
        let img = image::open(&p).unwrap();
        assert!(img.width() >= 600, "{}", p.display());
    }
}

// ---------------------------------------------------------------------------------------------
// The report

/// `<img src="...">` values of a page.
fn img_sources(html: &str) -> Vec<String> {
    let mut out = Vec::new();
    let mut rest = html;
    while let Some(i) = rest.find("<img ") {
        rest = &rest[i + 5..];
        let end = rest.find('>').unwrap();
        let tag = &rest[..end];
        let s = tag.find("src=\"").unwrap() + 5;
        let e = tag[s..].find('"').unwrap();
        out.push(tag[s..s + e].to_string());
    }
    out
}

/// The report of the 12-layer build, written once (CPU renders, small).
fn report_dir() -> &'static Path {
    static D: OnceLock<PathBuf> = OnceLock::new();
    D.get_or_init(|| {
        let b = extrusion12();
        let out = b.store.with_file_name("report");
        let _ = std::fs::remove_dir_all(&out);
        let store = Store::open(&b.store).unwrap();
        let opts = ReportOptions {
            render_size: [320, 240],
            map_width: 640,
            ..ReportOptions::new(&out)
        };
        let s = report::write_report(&store, &opts, Some(&Marcher::Cpu), &|_| {}).unwrap();
        assert_eq!(s.index, out.join("index.html"));
        out
    })
}

#[test]
fn report_images_exist_decode_and_the_gouge_is_listed() {
    let dir = report_dir();
    let html = std::fs::read_to_string(dir.join("index.html")).unwrap();
    assert!(html.starts_with("<!DOCTYPE html>"));
    // Self-contained: nothing fetched from the network.
    assert!(!html.contains("http://") && !html.contains("https://") && !html.contains("//cdn"));
    let srcs = img_sources(&html);
    // 5 renders + 5 plots + overview + 2 maps for each mapped layer.
    assert!(srcs.len() >= 13, "{srcs:?}");
    for p in ["raw", "enhanced", "geometry", "overlay", "thickness"] {
        assert!(
            srcs.contains(&format!("renders/{p}.png")),
            "{p} render missing: {srcs:?}"
        );
    }
    for name in stats::PLOT_FILES {
        assert!(srcs.contains(&format!("plots/{name}")), "{name} missing");
    }
    for s in &srcs {
        assert!(
            !s.starts_with('/') && !s.contains(".."),
            "not relative: {s}"
        );
        let img = image::open(dir.join(s)).unwrap_or_else(|e| panic!("{s}: {e}"));
        assert!(img.width() > 100 && img.height() > 100, "{s}");
    }
    // The renders are the asked size.
    assert_eq!(
        image::image_dimensions(dir.join("renders/raw.png")).unwrap(),
        (320, 240)
    );
    // The planted gouge is in the anomaly table with its layers.
    let t = truth(extrusion12());
    let (g0, g1) = (
        t["gouge"]["first_layer"].as_u64().unwrap(),
        t["gouge"]["last_layer"].as_u64().unwrap(),
    );
    assert!(
        html.contains(&format!(
            "data-kind=\"gouge\" data-first=\"{g0}\" data-last=\"{g1}\""
        )),
        "gouge {g0}-{g1} not in the anomaly table"
    );
    assert!(html.contains("data-kind=\"lifting\"") && html.contains("data-kind=\"pocket\""));
    // Flagged layers have maps, the gouge's first layer among them.
    assert!(
        srcs.contains(&format!("maps/layer-{g0:04}-unfused.png")),
        "{srcs:?}"
    );
    // Build summary and uncertainty.
    for want in [
        "316L stainless steel",
        "240 \u{d7} 240 \u{d7} 60 \u{b5}m",
        "\u{b1}11.9 \u{b5}m",
        "425 \u{d7} 316",
    ] {
        assert!(html.contains(want), "{want:?} missing from the page");
    }
    // Data beside the page.
    let det: Value =
        serde_json::from_slice(&std::fs::read(dir.join("anomalies.json")).unwrap()).unwrap();
    assert!(
        det["anomalies"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a["kind"] == "gouge")
    );
    assert_eq!(
        std::fs::read_to_string(dir.join("stats.csv"))
            .unwrap()
            .lines()
            .count(),
        13
    );
}

fn chromium() -> Option<PathBuf> {
    for name in [
        "chromium",
        "chromium-browser",
        "google-chrome",
        "google-chrome-stable",
    ] {
        for dir in std::env::split_paths(&std::env::var_os("PATH").unwrap_or_default()) {
            let p = dir.join(name);
            if p.is_file() {
                return Some(p);
            }
        }
    }
    None
}

/// Runs only when asked for (`STEREOCT_REQUIRE_CHROMIUM=1 bash tests/run.sh`, i.e. `cargo
/// test -- --ignored chromium`), and then fails without a browser.
#[test]
#[ignore = "needs chromium: STEREOCT_REQUIRE_CHROMIUM=1 bash tests/run.sh runs it"]
fn report_loads_every_image_in_headless_chromium() {
    let browser = chromium()
        .expect("no chromium on PATH (apt-get install -y chromium): this test needs a browser");
    let dir = report_dir();
    let index = dir.join("index.html").canonicalize().unwrap();
    let url = format!("file://{}", index.display());
    let profile = tempfile::tempdir().unwrap();
    let base = |cmd: &mut Command| {
        cmd.args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--disable-background-networking",
            "--disable-component-update",
            "--disable-sync",
            "--no-first-run",
            "--hide-scrollbars",
            "--virtual-time-budget=15000",
            "--window-size=1280,2400",
        ])
        .arg(format!("--user-data-dir={}", profile.path().display()));
    };
    let mut dump = Command::new(&browser);
    base(&mut dump);
    let out = dump.arg("--dump-dom").arg(&url).output().unwrap();
    let dom = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "chromium failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let srcs = img_sources(&std::fs::read_to_string(&index).unwrap());
    assert!(
        dom.contains("data-images-ok=\"yes\""),
        "not every image loaded; body: {}",
        dom.lines()
            .find(|l| l.contains("<body"))
            .unwrap_or("(no body)")
    );
    assert!(
        dom.contains(&format!("data-images=\"{}\"", srcs.len())),
        "image count differs"
    );

    let shot = dir.join("screenshot.png");
    let mut cmd = Command::new(&browser);
    base(&mut cmd);
    let out = cmd
        .arg(format!("--screenshot={}", shot.display()))
        .arg(&url)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let img = image::open(&shot).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), (1280, 2400));
    // Not blank: the header band is dark, the page body light.
    let dark = img.get_pixel(20, 20);
    assert!(dark.0.iter().all(|&c| c < 90), "{dark:?}");
    if let Ok(keep) = std::env::var("STEREOCT_REPORT_SCREENSHOT") {
        std::fs::copy(&shot, keep).unwrap();
    }
}

// ---------------------------------------------------------------------------------------------
// The commands

#[test]
fn stats_command_prints_table_json_and_csv_and_writes_plots() {
    let b = extrusion12();
    let store = b.store.to_str().unwrap();
    let (code, out, err) = run(&["stats", store]);
    assert_eq!(code, 0, "{err}");
    assert!(out.contains("layer") && out.lines().count() >= 15, "{out}");
    let (code, out, err) = run(&["stats", store, "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&out).unwrap();
    assert_eq!(v["layers"].as_array().unwrap().len(), 12);
    assert!(v["tolerance_um"].as_f64().unwrap() > 11.0);
    let (code, out, _) = run(&["stats", store, "--csv"]);
    assert_eq!(code, 0);
    assert_eq!(out.lines().count(), 13);
    let plots = b.store.with_file_name("plots-cli");
    let (code, out, err) = run(&["stats", store, "--csv", "--plots", plots.to_str().unwrap()]);
    assert_eq!(code, 0, "{err}");
    assert_eq!(out.lines().count(), 13, "stdout stays CSV");
    for name in stats::PLOT_FILES {
        image::open(plots.join(name)).unwrap();
    }
    // --json and --csv together is a usage error; a missing store names the path.
    let (code, _, _) = run(&["stats", store, "--json", "--csv"]);
    assert_eq!(code, 2);
    let (code, _, err) = run(&["stats", "/nonexistent/store.zarr"]);
    assert_eq!(code, 1);
    assert!(err.contains("/nonexistent/store.zarr"), "{err}");
}

#[test]
fn report_command_writes_the_page() {
    let b = extrusion12();
    let out = b.store.with_file_name("report-cli");
    let (code, stdout, err) = run(&[
        "report",
        b.store.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--no-renders",
        "--json",
    ]);
    assert_eq!(code, 0, "{err}");
    let v: Value = serde_json::from_str(&stdout).unwrap();
    assert!(
        v["anomalies"]
            .as_array()
            .unwrap()
            .iter()
            .any(|a| a["kind"] == "gouge")
    );
    let html = std::fs::read_to_string(out.join("index.html")).unwrap();
    for s in img_sources(&html) {
        image::open(out.join(&s)).unwrap_or_else(|e| panic!("{s}: {e}"));
    }
    let (code, _, _) = run(&["report", b.store.to_str().unwrap()]);
    assert_eq!(code, 2, "--out is required");
    let (code, _, err) = run(&[
        "report",
        "/nonexistent/x.zarr",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("/nonexistent/x.zarr"), "{err}");
}

// ---------------------------------------------------------------------------------------------
// The report, info and uncertainty commands

/// Names in `dir` that start with `prefix`, sorted.
fn names_starting(dir: &Path, prefix: &str) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with(prefix))
        .collect();
    v.sort();
    v
}

#[test]
fn report_replaces_a_directory_only_with_force_and_whole() {
    let dir = tempfile::tempdir().unwrap();
    let store = dir.path().join("s.zarr");
    clean_store(&store, 3, 60.0);
    let out = dir.path().join("rep");
    let (s, o) = (store.to_str().unwrap(), out.to_str().unwrap());
    let report = |extra: &[&str]| {
        let mut args = vec![
            "report",
            s,
            "--out",
            o,
            "--no-renders",
            "--max-layer-maps",
            "0",
        ];
        args.extend(extra);
        run(&args)
    };
    // An existing directory is refused, untouched.
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("keep.txt"), b"mine").unwrap();
    let (c, _, e) = report(&[]);
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("rep") && e.contains("--force"), "{e}");
    assert_eq!(names_starting(&out, ""), ["keep.txt"]);
    // A stale temporary directory of an interrupted run is removed, with a note.
    let stale = dir.path().join(".rep.partial-4000000000");
    std::fs::create_dir_all(stale.join("plots")).unwrap();
    // --force replaces the whole directory: nothing of the old one stays.
    let (c, _, e) = report(&["--force"]);
    assert_eq!(c, 0, "{e}");
    assert!(out.join("index.html").is_file() && !out.join("keep.txt").exists());
    assert!(e.contains(&format!("removed {}", stale.display())), "{e}");
    assert_eq!(names_starting(dir.path(), ".rep"), Vec::<String>::new());
    let before = common::all_bytes(&out);
    // A run that fails midway leaves the previous report as it was, and no temporary files.
    let chunk = store.join("thickness/0/c/1/0/0");
    assert!(chunk.is_file(), "{}", chunk.display());
    std::fs::write(&chunk, b"not gzip").unwrap();
    let (c, _, e) = report(&["--force"]);
    assert_eq!(c, 1, "{e}");
    assert!(e.contains("s.zarr"), "{e}");
    assert!(common::all_bytes(&out) == before, "the old report changed");
    assert_eq!(names_starting(dir.path(), ".rep"), Vec::<String>::new());
}

#[test]
fn report_refuses_bad_sizes_before_any_work() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("rep");
    // The store does not even exist: the size is checked first, and nothing is written.
    let missing = dir.path().join("missing.zarr");
    for size in ["0x0", "8193x100", "15x15"] {
        let (c, _, e) = run(&[
            "report",
            missing.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--size",
            size,
        ]);
        assert_eq!(c, 2, "{size}: {e}");
        assert!(e.contains("16-8192"), "{size}: {e}");
        assert!(!out.exists());
    }
    let (c, _, e) = run(&[
        "report",
        missing.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--size",
        "16x16",
    ]);
    assert_eq!(
        c, 1,
        "16x16 is a valid size; the missing store is the error: {e}"
    );
    assert!(e.contains("missing.zarr"), "{e}");
}

#[test]
fn info_columns_line_up_past_layer_nine() {
    let b = extrusion12();
    let (c, text, e) = run(&["info", b.store.to_str().unwrap()]);
    assert_eq!(c, 0, "{e}");
    let lines: Vec<&str> = text.lines().collect();
    let head = lines.iter().position(|l| l.contains("T powder")).unwrap();
    let rows: Vec<&str> = lines[head + 1..]
        .iter()
        .take_while(|l| !l.trim().is_empty())
        .copied()
        .collect();
    assert_eq!(rows.len(), 12, "{text}");
    assert!(rows[0].trim_start().starts_with("1 ") && rows[11].trim_start().starts_with("12 "));
    // Every column ends where its heading ends: the numbers are right-aligned under it.
    let ends = |l: &str| -> Vec<usize> {
        let b = l.as_bytes();
        (0..b.len())
            .filter(|&k| b[k] != b' ' && (k + 1 == b.len() || b[k + 1] == b' '))
            .map(|k| k + 1)
            .collect()
    };
    let header = lines[head].split("   (").next().unwrap();
    // Headings of two words ("T part") end once; take each heading's last word.
    let want: Vec<usize> = ends(header)
        .into_iter()
        .filter(|&k| !matches!(&header[..k], h if h.ends_with(" T") || h.ends_with(" D")))
        .collect();
    assert_eq!(want.len(), 6, "{header}");
    for r in &rows {
        assert_eq!(ends(r), want, "row {r:?} under {header:?}");
    }
}

#[test]
fn uncertainty_json_gives_the_source_of_every_input() {
    let b = extrusion12();
    let (c, text, e) = run(&[
        "uncertainty",
        "--store",
        b.store.to_str().unwrap(),
        "--focal-mm",
        "35",
        "--json",
    ]);
    assert_eq!(c, 0, "{e}");
    let v: Value = serde_json::from_str(&text).unwrap();
    let inputs = v["inputs"].as_object().unwrap();
    let sources = v["sources"].as_object().unwrap();
    for (k, value) in inputs {
        if !value.is_null() {
            assert!(sources.contains_key(k), "{k} has no source: {text}");
        }
    }
    assert!(inputs.contains_key("pixel_size_um"), "{text}");
    assert_eq!(sources["pixel_size_um"], "store");
    assert_eq!(sources["focal_length_mm"], "flag");
    assert_eq!(sources["focal_length_px"], "derived");
    assert_eq!(sources["baseline_mm"], "store");
}
