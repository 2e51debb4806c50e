//! Per-layer statistics of the build variance metrics (chapter 3), read from a store one
//! layer at a time.
//!
//! For every layer: mean, standard deviation and 1st / 99th percentile of the powder layer
//! thickness T, the densification D and the fused layer thickness F, inside parts (geometry
//! != 0) and in powder; the build height H inside parts against the nominal build height
//! `N x layer thickness` (figure 3.11) and its drift; and the fraction of the layer whose T
//! deviates from the nominal layer thickness by more than the metric uncertainty
//! (`calibration.metric_error_um`, twice the pointwise Z error). Besides the table, a map of
//! the largest |T - nominal| each grid node saw over the build.
//!
//! All values are micrometres. Memory stays at a few layers whatever the build's length.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use stereoct_ingest::store::{Channel, Store, StoreError};
use stereoct_ingest::{Grid, Manifest, Map2};

use crate::figures::colormap::Colormap;
use crate::figures::plot::{self, Chart, MapFigure, PlotError, Series, Whiskers};

/// Mean, standard deviation and 1st / 99th percentile of one set of values (um). `None`
/// where the set is empty (JSON has no NaN).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Summary {
    pub count: usize,
    pub mean: Option<f64>,
    pub std: Option<f64>,
    pub p1: Option<f64>,
    pub p99: Option<f64>,
}

impl Summary {
    /// The summary of `values` (reordered in place); NaN values must already be left out.
    pub fn of(values: &mut [f32]) -> Summary {
        let n = values.len();
        if n == 0 {
            return Summary::default();
        }
        let mean = values.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
        let var = values
            .iter()
            .map(|&v| (v as f64 - mean).powi(2))
            .sum::<f64>()
            / n as f64;
        values.sort_unstable_by(f32::total_cmp);
        Summary {
            count: n,
            mean: Some(mean),
            std: Some(var.sqrt()),
            p1: Some(percentile_sorted(values, 1.0)),
            p99: Some(percentile_sorted(values, 99.0)),
        }
    }
}

/// Percentile `q` (0..100) of sorted values, linear between order statistics (numpy's
/// default). `values` must not be empty.
pub fn percentile_sorted(values: &[f32], q: f64) -> f64 {
    let n = values.len();
    if n == 1 {
        return values[0] as f64;
    }
    let pos = (q / 100.0).clamp(0.0, 1.0) * (n - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    let f = pos - lo as f64;
    values[lo] as f64 + (values[hi] as f64 - values[lo] as f64) * f
}

/// One metric split by the layer's geometry.
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct Split {
    pub part: Summary,
    pub powder: Summary,
}

/// The statistics of one layer.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LayerSummary {
    pub layer: u32,
    /// Layers built up to and including this one, counted from the store's first layer
    /// (the N of H_N).
    pub n: u32,
    /// Fraction of grid nodes that are part.
    pub part_fraction: f64,
    pub thickness: Split,
    pub densification: Split,
    pub fused_thickness: Split,
    /// Build height H inside parts.
    pub height_part: Summary,
    /// `N x nominal layer thickness`.
    pub nominal_height_um: f64,
    /// Mean H in parts minus the nominal height.
    pub height_drift_um: Option<f64>,
    /// Fraction of the nodes with a thickness whose |T - nominal| exceeds the tolerance.
    pub thickness_outside: f64,
    pub thickness_outside_part: f64,
    pub thickness_outside_powder: f64,
}

/// The statistics of a whole store.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BuildStats {
    pub store: PathBuf,
    pub name: String,
    pub grid: Grid,
    pub first_layer: u32,
    /// Nominal layer thickness (um): the manifest's, else the store's layer spacing.
    pub nominal_layer_um: f64,
    /// Half width of the band around the nominal thickness that counts as "on nominal".
    pub tolerance_um: f64,
    /// Where the tolerance came from.
    pub tolerance_source: String,
    pub layers: Vec<LayerSummary>,
    /// Per grid node, the largest |T - nominal| over the layers (um; NaN where no layer
    /// measured it). Not serialised.
    #[serde(skip)]
    pub max_deviation: Option<Map2>,
}

/// Nominal layer thickness (um) of a store.
pub fn nominal_layer_um(store: &Store) -> f64 {
    let h = store.header();
    h.manifest
        .get("layer_thickness_um")
        .and_then(|v| v.as_f64())
        .filter(|v| v.is_finite() && *v > 0.0)
        .unwrap_or(h.layer_spacing_mm * 1000.0)
}

/// The metric uncertainty (um) and where it came from: the calibration's
/// `metric_error_um`, else twice its `z_error_um`, else twice the Z error computed from the
/// manifest's calibration, else 12 um (Table 3.1's +-12.0 um).
pub fn tolerance_um(store: &Store) -> (f64, String) {
    let cal = &store.header().calibration;
    let num = |k: &str| {
        cal.get(k)
            .and_then(|v| v.as_f64())
            .filter(|v| v.is_finite() && *v > 0.0)
    };
    if let Some(v) = num("metric_error_um") {
        return (v, "calibration metric_error_um".into());
    }
    if let Some(v) = num("z_error_um") {
        return (2.0 * v, "2 x calibration z_error_um".into());
    }
    if let Some(m) = manifest(store) {
        let z = m.calibration.z_error_um();
        if z.is_finite() && z > 0.0 {
            return (2.0 * z, "2 x Z error of the manifest's calibration".into());
        }
    }
    (12.0, "default (+-12 um, Table 3.1)".into())
}

/// The build manifest the store keeps, when it parses.
pub fn manifest(store: &Store) -> Option<Manifest> {
    serde_json::from_value(store.header().manifest.clone()).ok()
}

/// Build name from the manifest (empty when unknown).
pub fn build_name(store: &Store) -> String {
    store
        .header()
        .manifest
        .get("name")
        .and_then(|v| v.as_str())
        .unwrap_or_default()
        .to_string()
}

struct Counter {
    outside: usize,
    total: usize,
}

impl Counter {
    fn fraction(&self) -> f64 {
        if self.total == 0 {
            0.0
        } else {
            self.outside as f64 / self.total as f64
        }
    }
}

/// Computes the statistics of every layer of `store`, reading one layer at a time.
/// `tick` is called after each layer with its number.
pub fn compute(store: &Store, tick: &dyn Fn(u32)) -> Result<BuildStats, StoreError> {
    let mut st = BuildStats::new(store);
    for &layer in store.layers() {
        st.push(store, layer)?;
        tick(layer);
    }
    Ok(st)
}

impl BuildStats {
    /// The statistics of no layer yet; [`BuildStats::push`] adds them in build order.
    pub fn new(store: &Store) -> BuildStats {
        let header = store.header();
        let (tol, tol_source) = tolerance_um(store);
        BuildStats {
            store: store.path().to_path_buf(),
            name: build_name(store),
            grid: header.grid,
            first_layer: header.first_layer,
            nominal_layer_um: nominal_layer_um(store),
            tolerance_um: tol,
            tolerance_source: tol_source,
            layers: Vec::with_capacity(store.layers().len()),
            max_deviation: Some(Map2::nan(&header.grid)),
        }
    }

    /// Adds a stored layer above those already in (what `watch` does per layer, so a
    /// layer's cost does not grow with the build): its summary, and the deviation map
    /// raised where it deviates more. Returns the new summary.
    pub fn push(&mut self, store: &Store, layer: u32) -> Result<&LayerSummary, StoreError> {
        let max_dev = self
            .max_deviation
            .get_or_insert_with(|| Map2::nan(&self.grid));
        let s = summarise_layer(
            store,
            layer,
            self.nominal_layer_um,
            self.tolerance_um,
            max_dev,
        )?;
        self.layers.push(s);
        Ok(&self.layers[self.layers.len() - 1])
    }
}

/// One layer's statistics against `nominal` um and tolerance `tol` um; raises `max_dev`
/// (per node, the largest |T - nominal| so far) where the layer's deviation is larger.
fn summarise_layer(
    store: &Store,
    layer: u32,
    nominal: f64,
    tol: f64,
    max_dev: &mut Map2,
) -> Result<LayerSummary, StoreError> {
    let header = store.header();
    let grid = header.grid;
    let um = |v: f32| v * 1000.0;
    let geometry = store.read_geometry(layer)?;
    let n = layer.saturating_sub(header.first_layer) + 1;
    let split = |channel: Channel| -> Result<(Split, Map2), StoreError> {
        let map = store.read_map(channel, layer)?;
        let (mut part, mut powder) = (Vec::new(), Vec::new());
        for (&v, &g) in map.data.iter().zip(&geometry.data) {
            if v.is_finite() {
                if g != 0 {
                    part.push(um(v));
                } else {
                    powder.push(um(v));
                }
            }
        }
        Ok((
            Split {
                part: Summary::of(&mut part),
                powder: Summary::of(&mut powder),
            },
            map,
        ))
    };
    let (thickness, t_map) = split(Channel::Thickness)?;
    let (densification, _) = split(Channel::Densification)?;
    let (fused_thickness, _) = split(Channel::FusedThickness)?;
    let (height, _) = split(Channel::Height)?;
    let mut part = Counter {
        outside: 0,
        total: 0,
    };
    let mut powder = Counter {
        outside: 0,
        total: 0,
    };
    for (k, (&t, &g)) in t_map.data.iter().zip(&geometry.data).enumerate() {
        if !t.is_finite() {
            continue;
        }
        let dev = (um(t) as f64 - nominal).abs();
        let c = if g != 0 { &mut part } else { &mut powder };
        c.total += 1;
        if dev > tol {
            c.outside += 1;
        }
        let m = &mut max_dev.data[k];
        if m.is_nan() || dev as f32 > *m {
            *m = dev as f32;
        }
    }
    let all = Counter {
        outside: part.outside + powder.outside,
        total: part.total + powder.total,
    };
    let parts = geometry.data.iter().filter(|&&g| g != 0).count();
    let nominal_height_um = n as f64 * nominal;
    Ok(LayerSummary {
        layer,
        n,
        part_fraction: parts as f64 / grid.len().max(1) as f64,
        thickness,
        densification,
        fused_thickness,
        height_part: height.part,
        nominal_height_um,
        height_drift_um: height.part.mean.map(|m| m - nominal_height_um),
        thickness_outside: all.fraction(),
        thickness_outside_part: part.fraction(),
        thickness_outside_powder: powder.fraction(),
    })
}

fn f1(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{v:.1}"))
}

fn f0(v: Option<f64>) -> String {
    v.map_or_else(|| "-".into(), |v| format!("{v:.0}"))
}

fn csv_num(v: Option<f64>) -> String {
    v.map_or_else(String::new, |v| format!("{v:.4}"))
}

impl BuildStats {
    /// The human-readable table `stereoct stats` prints.
    pub fn to_table(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "{}: nominal layer {:.1} um, tolerance +-{:.1} um ({})",
            if self.name.is_empty() {
                "build"
            } else {
                &self.name
            },
            self.nominal_layer_um,
            self.tolerance_um,
            self.tolerance_source
        );
        let _ = writeln!(
            s,
            "all values um; T/D/F as mean [p1, p99]; H = mean build height in parts\n"
        );
        let _ = writeln!(
            s,
            "{:>5} {:>8} {:>8} {:>6} {:>7}  {:>18} {:>18} {:>6} {:>6} {:>6} {:>8}",
            "layer",
            "H nom",
            "H parts",
            "std",
            "drift",
            "T parts",
            "T powder",
            "D part",
            "D pow",
            "F part",
            "T out %"
        );
        let bracket = |m: &Summary| format!("{} [{}, {}]", f1(m.mean), f0(m.p1), f0(m.p99));
        for l in &self.layers {
            let _ = writeln!(
                s,
                "{:>5} {:>8.1} {:>8} {:>6} {:>7}  {:>18} {:>18} {:>6} {:>6} {:>6} {:>8.1}",
                l.layer,
                l.nominal_height_um,
                f1(l.height_part.mean),
                f1(l.height_part.std),
                f1(l.height_drift_um),
                bracket(&l.thickness.part),
                bracket(&l.thickness.powder),
                f1(l.densification.part.mean),
                f1(l.densification.powder.mean),
                f1(l.fused_thickness.part.mean),
                100.0 * l.thickness_outside,
            );
        }
        s
    }

    /// One row per layer, every figure in its own column (um; fractions 0..1; empty where
    /// there is no value).
    pub fn to_csv(&self) -> String {
        let mut head = vec![
            "layer".to_string(),
            "n".into(),
            "part_fraction".into(),
            "nominal_height_um".into(),
        ];
        for stat in ["mean", "std", "p1", "p99"] {
            head.push(format!("height_part_{stat}_um"));
        }
        head.push("height_drift_um".into());
        for metric in ["thickness", "densification", "fused_thickness"] {
            for region in ["part", "powder"] {
                for stat in ["mean", "std", "p1", "p99"] {
                    head.push(format!("{metric}_{region}_{stat}_um"));
                }
            }
        }
        head.extend([
            "thickness_outside_fraction".into(),
            "thickness_outside_part_fraction".into(),
            "thickness_outside_powder_fraction".into(),
        ]);
        let mut s = head.join(",");
        s.push('\n');
        let stats = |m: &Summary| [m.mean, m.std, m.p1, m.p99].map(csv_num);
        for l in &self.layers {
            let mut row = vec![
                l.layer.to_string(),
                l.n.to_string(),
                format!("{:.6}", l.part_fraction),
                format!("{:.4}", l.nominal_height_um),
            ];
            row.extend(stats(&l.height_part));
            row.push(csv_num(l.height_drift_um));
            for split in [&l.thickness, &l.densification, &l.fused_thickness] {
                row.extend(stats(&split.part));
                row.extend(stats(&split.powder));
            }
            row.extend([
                format!("{:.6}", l.thickness_outside),
                format!("{:.6}", l.thickness_outside_part),
                format!("{:.6}", l.thickness_outside_powder),
            ]);
            s.push_str(&row.join(","));
            s.push('\n');
        }
        s
    }
}

// ---------------------------------------------------------------------------------------------
// Plots

/// The files [`write_plots`] writes, in `dir`.
pub const PLOT_FILES: [&str; 5] = [
    "build_height.png",
    "thickness.png",
    "densification.png",
    "fused_thickness.png",
    "thickness_deviation_map.png",
];

const BLUE: [u8; 4] = [31, 119, 180, 255];
const ORANGE: [u8; 4] = [230, 120, 20, 255];
const GREY: [u8; 4] = [90, 90, 90, 255];

fn xs(stats: &BuildStats) -> Vec<f64> {
    stats.layers.iter().map(|l| l.layer as f64).collect()
}

/// Figure 3.11: the mean build height in parts (band: +-1 std) against the nominal build
/// height, and below it the drift with the metric uncertainty band.
pub fn build_height_chart(stats: &BuildStats) -> Vec<Chart> {
    let x = xs(stats);
    let mean: Vec<(f64, f64)> = stats
        .layers
        .iter()
        .zip(&x)
        .map(|(l, &x)| (x, l.height_part.mean.unwrap_or(f64::NAN)))
        .collect();
    let band: Vec<(f64, f64, f64)> = stats
        .layers
        .iter()
        .zip(&x)
        .map(|(l, &x)| match (l.height_part.mean, l.height_part.std) {
            (Some(m), Some(s)) => (x, m - s, m + s),
            _ => (x, f64::NAN, f64::NAN),
        })
        .collect();
    let nominal: Vec<(f64, f64)> = stats
        .layers
        .iter()
        .zip(&x)
        .map(|(l, &x)| (x, l.nominal_height_um))
        .collect();
    let drift: Vec<(f64, f64)> = stats
        .layers
        .iter()
        .zip(&x)
        .map(|(l, &x)| (x, l.height_drift_um.unwrap_or(f64::NAN)))
        .collect();
    let top = Chart {
        title: "Incremental build height in parts vs nominal".into(),
        subtitle: format!(
            "mean H over part nodes, band \u{b1}1 std; nominal N \u{d7} {:.0} µm",
            stats.nominal_layer_um
        ),
        x_label: "layer".into(),
        y_label: "build height H (µm)".into(),
        integer_x: true,
        bands: vec![plot::Band {
            label: "\u{b1}1 std".into(),
            color: [31, 119, 180, 60],
            points: band,
        }],
        series: vec![
            Series::line("nominal N \u{d7} layer", GREY, nominal).dashed(),
            Series::line("measured mean H", BLUE, mean).with_markers(),
        ],
        ..Chart::default()
    };
    let tol = stats.tolerance_um;
    let bottom = Chart {
        title: "Build height drift".into(),
        subtitle: format!("mean H \u{2212} nominal; shaded: \u{b1}{tol:.1} µm metric uncertainty"),
        x_label: "layer".into(),
        y_label: "drift (µm)".into(),
        integer_x: true,
        bands: vec![plot::Band {
            label: format!("\u{b1}{tol:.1} µm"),
            color: [120, 120, 120, 45],
            points: x.iter().map(|&x| (x, -tol, tol)).collect(),
        }],
        series: vec![Series::line("drift", ORANGE, drift).with_markers()],
        hlines: vec![(0.0, GREY)],
        ..Chart::default()
    };
    vec![top, bottom]
}

/// A metric's per-layer mean with 1-99 % whiskers, parts and powder side by side.
pub fn metric_chart(
    stats: &BuildStats,
    title: &str,
    y_label: &str,
    pick: impl Fn(&LayerSummary) -> Split,
    nominal: Option<f64>,
) -> Chart {
    let mut part = Vec::new();
    let mut powder = Vec::new();
    for l in &stats.layers {
        let s = pick(l);
        let x = l.layer as f64;
        let w = |m: &Summary| match (m.mean, m.p1, m.p99) {
            (Some(a), Some(lo), Some(hi)) => (x, a, lo, hi),
            _ => (x, f64::NAN, f64::NAN, f64::NAN),
        };
        part.push(w(&s.part));
        powder.push(w(&s.powder));
    }
    let tol = stats.tolerance_um;
    let mut chart = Chart {
        title: title.into(),
        subtitle: "per layer: mean, whiskers 1st-99th percentile".into(),
        x_label: "layer".into(),
        y_label: y_label.into(),
        integer_x: true,
        whiskers: vec![
            Whiskers {
                label: "parts".into(),
                color: BLUE,
                points: part,
                offset: -0.17,
            },
            Whiskers {
                label: "powder".into(),
                color: ORANGE,
                points: powder,
                offset: 0.17,
            },
        ],
        ..Chart::default()
    };
    if let Some(n) = nominal {
        let (x0, x1) = match (stats.layers.first(), stats.layers.last()) {
            (Some(a), Some(b)) => (a.layer as f64 - 0.5, b.layer as f64 + 0.5),
            _ => (0.0, 1.0),
        };
        chart.bands.push(plot::Band {
            label: format!("nominal {n:.0} \u{b1} {tol:.1} µm"),
            color: [120, 120, 120, 45],
            points: vec![(x0, n - tol, n + tol), (x1, n - tol, n + tol)],
        });
        chart.hlines.push((n, GREY));
    }
    chart
}

/// The map of the largest |T - nominal| per node over the build.
pub fn deviation_map_figure(stats: &BuildStats) -> Option<MapFigure<'_>> {
    let map = stats.max_deviation.as_ref()?;
    let mut vals: Vec<f32> = map.data.iter().copied().filter(|v| v.is_finite()).collect();
    if vals.is_empty() {
        return None;
    }
    vals.sort_unstable_by(f32::total_cmp);
    let hi = percentile_sorted(&vals, 99.5).max(2.0 * stats.tolerance_um);
    let (a, b) = match (stats.layers.first(), stats.layers.last()) {
        (Some(a), Some(b)) => (a.layer, b.layer),
        _ => (0, 0),
    };
    Some(MapFigure {
        title: "Largest powder-thickness deviation per node".into(),
        subtitle: format!(
            "max over layers {a}\u{2013}{b} of |T \u{2212} {:.0} µm|; the tolerance is \u{b1}{:.1} µm",
            stats.nominal_layer_um, stats.tolerance_um
        ),
        map,
        grid: stats.grid,
        colormap: Colormap::Viridis,
        range: [0.0, hi],
        colorbar_label: "max |T \u{2212} nominal| (µm)".into(),
        markers: Vec::new(),
        neutral_below: None,
    })
}

/// Writes the plots of [`PLOT_FILES`] into `dir` (created); returns the paths written.
pub fn write_plots(stats: &BuildStats, dir: &Path) -> Result<Vec<PathBuf>, PlotError> {
    std::fs::create_dir_all(dir).map_err(|e| PlotError::io(dir, e))?;
    let mut out = Vec::new();
    let mut save = |name: &str, img: plot::Image| -> Result<(), PlotError> {
        let path = dir.join(name);
        img.save_png(&path)?;
        out.push(path);
        Ok(())
    };
    save(
        PLOT_FILES[0],
        plot::charts_image(&build_height_chart(stats), 1000, 760),
    )?;
    let nom = stats.nominal_layer_um;
    save(
        PLOT_FILES[1],
        plot::charts_image(
            &[metric_chart(
                stats,
                "Powder layer thickness T",
                "T (µm)",
                |l| l.thickness,
                Some(nom),
            )],
            1000,
            440,
        ),
    )?;
    save(
        PLOT_FILES[2],
        plot::charts_image(
            &[metric_chart(
                stats,
                "Material densification D",
                "D (µm)",
                |l| l.densification,
                None,
            )],
            1000,
            440,
        ),
    )?;
    save(
        PLOT_FILES[3],
        plot::charts_image(
            &[metric_chart(
                stats,
                "Fused layer thickness F",
                "F (µm)",
                |l| l.fused_thickness,
                Some(nom),
            )],
            1000,
            440,
        ),
    )?;
    if let Some(fig) = deviation_map_figure(stats) {
        save(PLOT_FILES[4], plot::map_image(&fig, 1000))?;
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn summary_matches_numpy() {
        let mut v: Vec<f32> = (0..=100).map(|k| k as f32).collect();
        let s = Summary::of(&mut v);
        assert_eq!(s.count, 101);
        assert_eq!(s.mean, Some(50.0));
        assert_eq!(s.p1, Some(1.0));
        assert_eq!(s.p99, Some(99.0));
        let mut w = [1.0f32, 2.0, 3.0, 4.0];
        let s = Summary::of(&mut w);
        // numpy.percentile([1, 2, 3, 4], 99) = 3.97
        assert!((s.p99.unwrap_or(0.0) - 3.97).abs() < 1e-6);
        assert!((s.std.unwrap_or(0.0) - 1.118_034).abs() < 1e-5);
        assert_eq!(Summary::of(&mut []), Summary::default());
    }

    #[test]
    fn summary_sorts_unsorted_values() {
        // Sorted: 1, 2, 3, 4, 10; p99 at 3.96 between 4 and 10, p1 at 0.04 between 1 and 2.
        let mut v = [10.0f32, 3.0, 1.0, 4.0, 2.0];
        let s = Summary::of(&mut v);
        assert_eq!(s.count, 5);
        assert!((s.mean.unwrap() - 4.0).abs() < 1e-12);
        // Population variance: (36 + 1 + 9 + 0 + 4) / 5 = 10.
        assert!((s.std.unwrap() - 10f64.sqrt()).abs() < 1e-12);
        assert!((s.p99.unwrap() - (4.0 + 0.96 * 6.0)).abs() < 1e-9, "{s:?}");
        assert!((s.p1.unwrap() - 1.04).abs() < 1e-9, "{s:?}");
        let one = Summary::of(&mut [7.0]);
        assert_eq!(
            (one.mean, one.std, one.p1, one.p99),
            (Some(7.0), Some(0.0), Some(7.0), Some(7.0))
        );
    }

    #[test]
    fn percentiles_at_the_ends_and_between_order_statistics() {
        let v = [1.0f32, 2.0, 4.0, 8.0, 16.0];
        assert_eq!(percentile_sorted(&v, 0.0), 1.0);
        assert_eq!(percentile_sorted(&v, 100.0), 16.0);
        assert_eq!(percentile_sorted(&v, 50.0), 4.0);
        // Position 0.75 x 4 = 3: exactly the fourth value.
        assert_eq!(percentile_sorted(&v, 75.0), 8.0);
        // Position 0.6 x 4 = 2.4: 4 + 0.4 x 4.
        assert!((percentile_sorted(&v, 60.0) - 5.6).abs() < 1e-9);
        assert!((percentile_sorted(&[1.0, 3.0], 75.0) - 2.5).abs() < 1e-12);
        assert_eq!(percentile_sorted(&[5.0], 99.0), 5.0);
        // Out of range is clamped to the ends.
        assert_eq!(percentile_sorted(&v, 150.0), 16.0);
        assert_eq!(percentile_sorted(&v, -5.0), 1.0);
    }

    use serde_json::{Value, json};
    use stereoct_ingest::Mask2;
    use stereoct_ingest::store::{LayerData, StoreHeader};

    const NX: usize = 4;
    const NY: usize = 3;
    const NAN: f32 = f32::NAN;
    /// Nodes 0-4 are part, 5-11 powder.
    const PART: [bool; 12] = [
        true, true, true, true, true, false, false, false, false, false, false, false,
    ];

    /// T, D and H (um) of the two layers of [`two_layers`], per node.
    fn thickness_um(layer: u32) -> [f32; 12] {
        match layer {
            5 => [
                62.5, 31.25, 46.875, NAN, 78.125, 50.0, 55.0, 62.5, NAN, 25.0, 45.0, 70.0,
            ],
            _ => [
                20.0, 55.0, 55.0, 60.0, NAN, 55.0, 55.0, 55.0, NAN, 55.0, 55.0, 55.0,
            ],
        }
    }

    fn densification_um(layer: u32) -> [f32; 12] {
        match layer {
            5 => [
                100.0, 120.0, 80.0, 100.0, NAN, 10.0, 10.0, 10.0, 10.0, 10.0, 10.0, 40.0,
            ],
            _ => [90.0; 12],
        }
    }

    fn height_um(layer: u32) -> [f32; 12] {
        match layer {
            5 => [
                40.0, 45.0, 50.0, 45.0, NAN, 500.0, 500.0, 500.0, 500.0, 500.0, 500.0, 500.0,
            ],
            _ => [
                104.0, 100.0, 108.0, 104.0, 104.0, NAN, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            ],
        }
    }

    /// A store of layers 5 and 6 on a 4 x 3 grid with the maps above (F = T - D).
    fn two_layers(dir: &Path, manifest: Value, calibration: Value) -> Store {
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.24,
            nx: NX,
            ny: NY,
        };
        let header = StoreHeader {
            grid,
            layer_spacing_mm: 0.06,
            first_layer: 5,
            manifest,
            calibration,
        };
        let mut store = Store::create(&dir.join("s.zarr"), header, false).unwrap();
        for layer in [5, 6] {
            let map = |um: [f32; 12]| Map2 {
                nx: NX,
                ny: NY,
                data: um.iter().map(|v| v / 1000.0).collect(),
            };
            let (t, d) = (thickness_um(layer), densification_um(layer));
            let mut f = [0.0f32; 12];
            for k in 0..12 {
                f[k] = t[k] - d[k];
            }
            let data = LayerData {
                layer,
                unfused: map([0.0; 12]),
                fused: map([0.0; 12]),
                thickness: map(t),
                densification: map(d),
                fused_thickness: map(f),
                height: map(height_um(layer)),
                geometry: Mask2 {
                    nx: NX,
                    ny: NY,
                    data: PART.iter().map(|&p| if p { 255 } else { 0 }).collect(),
                },
            };
            store.write_layer(&data, json!(null)).unwrap();
        }
        store
    }

    fn close(a: Option<f64>, b: f64) -> bool {
        a.is_some_and(|a| (a - b).abs() < 1e-3)
    }

    #[test]
    fn layer_statistics_split_by_geometry_against_the_tolerance() {
        let dir = tempfile::tempdir().unwrap();
        let store = two_layers(
            dir.path(),
            json!({"layer_thickness_um": 50.0}),
            json!({"metric_error_um": 12.5}),
        );
        let st = compute(&store, &|_| {}).unwrap();
        assert_eq!((st.nominal_layer_um, st.tolerance_um), (50.0, 12.5));
        assert_eq!(st.first_layer, 5);
        let (a, b) = (&st.layers[0], &st.layers[1]);
        assert_eq!((a.layer, a.n, b.layer, b.n), (5, 1, 6, 2));
        assert!((a.part_fraction - 5.0 / 12.0).abs() < 1e-12);
        // Layer 5, T in parts: 62.5 (12.5 off, on the tolerance: inside), 31.25 and 78.125
        // (outside), 46.875; in powder 25 and 70 of six outside.
        let t = a.thickness;
        assert_eq!((t.part.count, t.powder.count), (4, 6));
        assert!(close(t.part.mean, (62.5 + 31.25 + 46.875 + 78.125) / 4.0));
        assert!(close(t.powder.mean, 307.5 / 6.0));
        assert!(close(t.part.p1, 31.25 + 0.03 * 15.625), "{t:?}");
        assert!((a.thickness_outside_part - 0.5).abs() < 1e-12);
        assert!((a.thickness_outside_powder - 2.0 / 6.0).abs() < 1e-12);
        assert!((a.thickness_outside - 0.4).abs() < 1e-12);
        // D in parts 100, 120, 80, 100: mean 100, population std sqrt(200).
        let d = a.densification;
        assert!(
            close(d.part.mean, 100.0) && close(d.part.std, 200f64.sqrt()),
            "{d:?}"
        );
        assert!(close(d.powder.mean, 100.0 / 7.0));
        // F = T - D where both are known: parts 62.5 - 100, 31.25 - 120, 46.875 - 80.
        let f = a.fused_thickness;
        assert_eq!(f.part.count, 3);
        assert!(close(f.part.mean, (-37.5 - 88.75 - 33.125) / 3.0), "{f:?}");
        // H in parts only (the powder's 500 um left out), against N x 50 um.
        assert!(close(a.height_part.mean, 45.0));
        assert_eq!(a.height_part.count, 4);
        assert_eq!(a.nominal_height_um, 50.0);
        assert!(close(a.height_drift_um, -5.0));
        assert_eq!(b.nominal_height_um, 100.0);
        assert!(close(b.height_part.mean, 104.0));
        assert!(close(b.height_drift_um, 4.0));
        // Layer 6: only node 0 (30 um off) is outside.
        assert!((b.thickness_outside_part - 0.25).abs() < 1e-12);
        assert_eq!(b.thickness_outside_powder, 0.0);
        // The largest deviation per node over both layers; NaN where neither measured.
        let m = st.max_deviation.as_ref().unwrap();
        for k in 0..12 {
            let devs: Vec<f32> = [thickness_um(5)[k], thickness_um(6)[k]]
                .iter()
                .filter(|v| v.is_finite())
                .map(|v| (v - 50.0).abs())
                .collect();
            match devs.iter().copied().reduce(f32::max) {
                None => assert!(m.data[k].is_nan(), "node {k}"),
                Some(want) => assert!((m.data[k] - want).abs() < 1e-3, "node {k}: {}", m.data[k]),
            }
        }
        // The CSV carries the same figures.
        let csv = st.to_csv();
        let rows: Vec<&str> = csv.lines().collect();
        assert_eq!(rows.len(), 3);
        assert!(
            rows[1].starts_with("5,1,0.416667,50.0000,45.0000,"),
            "{}",
            rows[1]
        );
        assert!(
            rows[1].ends_with(",0.400000,0.500000,0.333333"),
            "{}",
            rows[1]
        );
        assert_eq!(rows[0].split(',').count(), rows[1].split(',').count());
    }

    #[test]
    fn tolerance_and_nominal_come_from_the_store_or_defaults() {
        let case = |manifest: Value, calibration: Value| {
            let dir = tempfile::tempdir().unwrap();
            let store = two_layers(dir.path(), manifest, calibration);
            (nominal_layer_um(&store), tolerance_um(&store).0)
        };
        assert_eq!(
            case(json!({}), json!({"metric_error_um": 9.0})),
            (60.0, 9.0)
        );
        assert_eq!(case(json!({}), json!({"z_error_um": 3.0})), (60.0, 6.0));
        assert_eq!(
            case(
                json!({"layer_thickness_um": 0.0}),
                json!({"metric_error_um": 0.0, "z_error_um": 3.5})
            ),
            (60.0, 7.0)
        );
        assert_eq!(
            case(json!({"layer_thickness_um": 30.0}), json!({})),
            (30.0, 12.0)
        );
        assert_eq!(
            case(
                json!({"layer_thickness_um": -5.0}),
                json!({"z_error_um": -1.0})
            ),
            (60.0, 12.0)
        );
    }
}
