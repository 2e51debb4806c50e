//! The build report: one self-contained HTML page (inline CSS, no network) with its images
//! as PNG files beside it, referenced by relative paths.
//!
//! ```text
//! DIR/index.html            the page
//! DIR/renders/<preset>.png  the volume renders (raw, enhanced, geometry, overlay, thickness)
//! DIR/plots/*.png           build height vs nominal, T / D / F per layer, deviation map
//! DIR/maps/*.png            layer maps of the flagged layers, flags outlined; the overview
//! DIR/stats.json, stats.csv per-layer statistics
//! DIR/anomalies.json        flags and anomalies
//! ```
//!
//! The page marks itself when every image has loaded (`data-images-ok="yes"` on `<body>`),
//! so a headless browser can check it.
//!
//! The report is written into a temporary sibling directory (`.DIR.partial-PID`) and renamed
//! into place when complete, so `DIR` is never a mix of two reports: an existing `DIR` is
//! refused unless `force`, which moves the old one aside, renames the new one in and then
//! deletes the old one. Temporary directories that interrupted runs left are removed.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use stereoct_ingest::Manifest;
use stereoct_ingest::matching::LayerMatching;
use stereoct_ingest::store::{Channel, Store, StoreError};
use stereoct_ingest::uncertainty::DEFAULT_INTERPOLATION_ERROR_PX;

use crate::analysis::detect::{self, DetectParams, Detection, Kind};
use crate::analysis::stats::{self, BuildStats, Summary};
use crate::export::stage;
use crate::figures::annotate::Canvas;
use crate::figures::maps::{self, MapOptions};
use crate::figures::plot::{self, Marker, MmToPx, PlotError};
use crate::render::volume::VolumeCache;
use crate::render::{self, FrameInfo, Marcher, Preset, RenderError, RenderSpec};

/// Why the report could not be written. Every message names the file or store.
#[derive(Debug, thiserror::Error)]
pub enum ReportError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Plot(#[from] PlotError),
    #[error("rendering the {preset} preset: {source}")]
    Render {
        preset: String,
        #[source]
        source: RenderError,
    },
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {msg}", path.display())]
    Json { path: PathBuf, msg: String },
    /// The options cannot give a report (a bad render size, ...).
    #[error("{0}")]
    Usage(String),
    /// The output exists and replacing it was not asked for.
    #[error("{} already exists (pass --force to replace it)", path.display())]
    Exists { path: PathBuf },
}

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> ReportError + '_ {
    move |source| ReportError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// What goes into the report.
#[derive(Debug, Clone)]
pub struct ReportOptions {
    /// Output directory (created).
    pub out: PathBuf,
    /// Size of each volume render.
    pub render_size: [u32; 2],
    /// Presets rendered, in order.
    pub presets: Vec<Preset>,
    /// At most this many flagged layers get maps.
    pub max_layer_maps: usize,
    /// Width of the layer maps (pixels).
    pub map_width: u32,
    pub detect: DetectParams,
    /// Replace an existing output directory.
    pub force: bool,
}

impl ReportOptions {
    pub fn new(out: impl Into<PathBuf>) -> ReportOptions {
        ReportOptions {
            out: out.into(),
            render_size: [960, 720],
            presets: Preset::ALL.to_vec(),
            max_layer_maps: 8,
            map_width: 900,
            detect: DetectParams::default(),
            force: false,
        }
    }

    /// The render spec of `preset` in this report.
    fn render_spec(&self, preset: Preset) -> RenderSpec {
        RenderSpec {
            size: self.render_size,
            ..preset.spec()
        }
    }

    /// Refuses options that cannot give a report (bad sizes), before anything is read,
    /// computed or written.
    pub fn validate(&self) -> Result<(), ReportError> {
        if self.out.file_name().is_none() {
            return Err(ReportError::Usage(format!(
                "the output must name a directory, got \"{}\"",
                self.out.display()
            )));
        }
        if !(320..=8192).contains(&self.map_width) {
            return Err(ReportError::Usage(format!(
                "map width {} must be 320-8192 pixels",
                self.map_width
            )));
        }
        for &p in &self.presets {
            self.render_spec(p)
                .validate()
                .map_err(|e| ReportError::Usage(e.to_string()))?;
        }
        Ok(())
    }
}

/// What [`write_report`] wrote.
#[derive(Debug, Clone)]
pub struct ReportSummary {
    pub index: PathBuf,
    /// Every image the page shows.
    pub images: Vec<PathBuf>,
    /// Other files written (JSON, CSV).
    pub data_files: Vec<PathBuf>,
    /// The renderer used, or `None` when renders were skipped.
    pub backend: Option<String>,
    pub stats: BuildStats,
    pub detection: Detection,
    /// Temporary directories of interrupted reports of the same name, removed first.
    pub stale_removed: Vec<PathBuf>,
}

/// Colour of each kind in maps and badges.
pub fn kind_color(kind: Kind) -> [u8; 4] {
    match kind {
        Kind::Streak => [176, 110, 0, 255],
        Kind::Gouge => [118, 54, 186, 255],
        Kind::Lifting => [200, 30, 45, 255],
        Kind::Pocket => [20, 100, 200, 255],
    }
}

fn hex(c: [u8; 4]) -> String {
    format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2])
}

/// HTML-escapes text.
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

fn frame_info(manifest: Option<&Manifest>, last_layer: u32) -> FrameInfo {
    FrameInfo {
        build_name: manifest.map(|m| m.name.clone()).unwrap_or_default(),
        spread: manifest.map(|m| {
            let d = m.spread_dir(last_layer);
            (d.vector(), d.label().to_string())
        }),
    }
}

fn rel(out: &Path, p: &Path) -> String {
    p.strip_prefix(out)
        .unwrap_or(p)
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect::<Vec<_>>()
        .join("/")
}

/// The layers whose maps the report shows: where a gouge, lifting or pocket first shows
/// (and where lifting is strongest), else the last layer; at most `max`.
pub fn layers_to_map(det: &Detection, max: usize) -> Vec<u32> {
    let mut v: Vec<(f64, u32)> = Vec::new();
    for a in &det.anomalies {
        if a.kind == Kind::Streak {
            continue;
        }
        v.push((a.score, a.first_layer));
    }
    v.sort_by(|a, b| b.0.total_cmp(&a.0));
    let mut layers: Vec<u32> = Vec::new();
    for (_, l) in v {
        if !layers.contains(&l) {
            layers.push(l);
        }
        if layers.len() >= max {
            break;
        }
    }
    if layers.is_empty()
        && let Some(&l) = det.layers.last()
    {
        layers.push(l);
    }
    layers.sort_unstable();
    layers
}

fn flag_label(kind: Kind, amp: f64) -> String {
    format!("{} {:+.0} \u{b5}m", kind.name(), amp)
}

/// Draws one layer's flags onto a map drawn by [`maps::render_map`]: boxes for gouges,
/// lifting and pockets, ticks at both edges for streaks.
fn draw_layer_flags(img: &mut maps::MapImage, store: &Store, det: &Detection, layer: u32) {
    let grid = store.header().grid;
    let plot_rect = img.plot;
    let s = grid.spacing_mm;
    let px_per_mm = plot_rect.width() / (grid.nx as f32 * s as f32);
    let at = MmToPx {
        origin_px: [plot_rect.x0, plot_rect.y1],
        corner_mm: [grid.origin_mm[0] - 0.5 * s, grid.origin_mm[1] - 0.5 * s],
        px_per_mm,
        clip: [plot_rect.x0, plot_rect.y0, plot_rect.x1, plot_rect.y1],
    };
    let mut c = Canvas {
        width: img.width,
        height: img.height,
        rgba: &mut img.rgba,
    };
    let mut markers = Vec::new();
    for f in det.flags.iter().filter(|f| f.layer == layer) {
        let color = kind_color(f.kind);
        if f.kind == Kind::Streak || f.kind == Kind::Gouge {
            // Ticks at the map's edges across from the line.
            let horizontal = det.spread_axis == "x";
            let len = 14.0;
            let w = if f.kind == Kind::Gouge { 3.0 } else { 2.0 };
            if horizontal {
                let y = at.py(f.y_mm);
                for (a, b) in [
                    ([plot_rect.x0, y], [plot_rect.x0 + len, y]),
                    ([plot_rect.x1 - len, y], [plot_rect.x1, y]),
                ] {
                    crate::figures::annotate::line(&mut c, a, b, w + 2.0, [255, 255, 255, 220]);
                    crate::figures::annotate::line(&mut c, a, b, w, color);
                }
            } else {
                let x = at.px(f.x_mm);
                for (a, b) in [
                    ([x, plot_rect.y0], [x, plot_rect.y0 + len]),
                    ([x, plot_rect.y1 - len], [x, plot_rect.y1]),
                ] {
                    crate::figures::annotate::line(&mut c, a, b, w + 2.0, [255, 255, 255, 220]);
                    crate::figures::annotate::line(&mut c, a, b, w, color);
                }
            }
            if f.kind == Kind::Streak {
                continue;
            }
        }
        markers.push(Marker {
            x_mm: f.x_mm,
            y_mm: f.y_mm,
            bbox_mm: Some(f.bbox_mm),
            label: flag_label(f.kind, f.amplitude_um),
            color,
        });
    }
    plot::draw_markers(&mut c, &at, &markers);
}

fn write_text(path: &Path, text: &str) -> Result<(), ReportError> {
    std::fs::write(path, text).map_err(io_err(path))
}

/// Writes the report for `store` into `opts.out` (see the module documentation on how it
/// is put in place). With `marcher` `None` the volume renders are left out. `progress` is
/// told what is being done.
pub fn write_report(
    store: &Store,
    opts: &ReportOptions,
    marcher: Option<&Marcher>,
    progress: &dyn Fn(&str),
) -> Result<ReportSummary, ReportError> {
    opts.validate()?;
    progress("statistics");
    let st = stats::compute(store, &|_| {})?;
    progress("detection");
    let det = detect::detect(store, &opts.detect, &|_| {})?;
    let mut cache = VolumeCache::new(VolumeCache::DEFAULT_BUDGET);
    write_report_from(store, &st, &det, opts, marcher, &mut cache, progress)
}

/// [`write_report`] from statistics and detection already computed for every layer of
/// `store` with `opts.detect`, and the volumes `cache` keeps (what `watch` carries from
/// layer to layer).
pub fn write_report_from(
    store: &Store,
    st: &BuildStats,
    det: &Detection,
    opts: &ReportOptions,
    marcher: Option<&Marcher>,
    cache: &mut VolumeCache,
    progress: &dyn Fn(&str),
) -> Result<ReportSummary, ReportError> {
    opts.validate()?;
    let out = &opts.out;
    let exists = std::fs::symlink_metadata(out).is_ok();
    if exists && !opts.force {
        return Err(ReportError::Exists { path: out.clone() });
    }
    let aside = aside_path(out);
    let stale_removed = stage::remove_stale([out.as_path(), aside.as_path()]);
    if let Some(parent) = out.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(io_err(parent))?;
    }
    let staging = stage::temp_path(out);
    let renderer = marcher.map(|m| (m, cache));
    let written = write_into(store, st, det, opts, &staging, renderer, progress)
        .and_then(|summary| put_in_place(&staging, out, exists, &aside).map(|()| summary));
    let mut summary = match written {
        Ok(s) => s,
        Err(e) => {
            let _ = std::fs::remove_dir_all(&staging);
            return Err(e);
        }
    };
    let moved = |p: &mut PathBuf| {
        if let Ok(r) = p.strip_prefix(&staging) {
            *p = out.join(r);
        }
    };
    moved(&mut summary.index);
    summary.images.iter_mut().for_each(moved);
    summary.data_files.iter_mut().for_each(moved);
    summary.stale_removed = stale_removed;
    Ok(summary)
}

/// Where an existing report waits while the new one is renamed in: `.DIR.old.partial-PID`.
fn aside_path(out: &Path) -> PathBuf {
    let mut name = out.file_name().unwrap_or_default().to_os_string();
    name.push(".old");
    stage::temp_path(&out.with_file_name(name))
}

/// Renames the finished `staging` to `out`; an existing `out` (`replace`) is moved to
/// `aside` first and deleted after, or moved back if the rename fails.
fn put_in_place(
    staging: &Path,
    out: &Path,
    replace: bool,
    aside: &Path,
) -> Result<(), ReportError> {
    if !replace {
        return std::fs::rename(staging, out).map_err(io_err(out));
    }
    std::fs::rename(out, aside).map_err(io_err(out))?;
    if let Err(e) = std::fs::rename(staging, out) {
        let _ = std::fs::rename(aside, out);
        return Err(io_err(out)(e));
    }
    let old = std::fs::symlink_metadata(aside);
    let removed = match old {
        Ok(m) if m.is_dir() => std::fs::remove_dir_all(aside),
        _ => std::fs::remove_file(aside),
    };
    removed.map_err(io_err(aside))
}

/// Writes every file of the report into the directory `out`.
fn write_into(
    store: &Store,
    st: &BuildStats,
    det: &Detection,
    opts: &ReportOptions,
    out: &Path,
    renderer: Option<(&Marcher, &mut VolumeCache)>,
    progress: &dyn Fn(&str),
) -> Result<ReportSummary, ReportError> {
    let backend = renderer.as_ref().map(|(m, _)| m.describe());
    for d in ["renders", "plots", "maps"] {
        let p = out.join(d);
        std::fs::create_dir_all(&p).map_err(io_err(&p))?;
    }
    let manifest = stats::manifest(store);
    let last = store.layers().last().copied().unwrap_or(0);

    let mut images: Vec<PathBuf> = Vec::new();
    let mut data_files = Vec::new();
    let json_path = out.join("stats.json");
    write_text(
        &json_path,
        &serde_json::to_string_pretty(&st).map_err(|e| ReportError::Json {
            path: json_path.clone(),
            msg: e.to_string(),
        })?,
    )?;
    data_files.push(json_path);
    let csv_path = out.join("stats.csv");
    write_text(&csv_path, &st.to_csv())?;
    data_files.push(csv_path);
    let anom_path = out.join("anomalies.json");
    write_text(
        &anom_path,
        &serde_json::to_string_pretty(&det).map_err(|e| ReportError::Json {
            path: anom_path.clone(),
            msg: e.to_string(),
        })?,
    )?;
    data_files.push(anom_path);

    // Renders.
    let mut renders: Vec<(Preset, PathBuf)> = Vec::new();
    if let Some((m, cache)) = renderer
        && !store.layers().is_empty()
    {
        let info = frame_info(manifest.as_ref(), last);
        for &p in &opts.presets {
            progress(&format!("render {}", p.name()));
            let spec = opts.render_spec(p);
            let err = |source| ReportError::Render {
                preset: p.name().into(),
                source,
            };
            let frame =
                render::render_store_cached(store, &spec, m, &info, Some(cache)).map_err(err)?;
            let path = out.join("renders").join(format!("{}.png", p.name()));
            render::save_png(&frame, &path).map_err(err)?;
            images.push(path.clone());
            renders.push((p, path));
        }
    }

    // Plots.
    progress("plots");
    let plot_paths = stats::write_plots(st, &out.join("plots"))?;
    images.extend(plot_paths.iter().cloned());

    // The overview: the deviation map with every anomaly outlined.
    let mut overview = None;
    if let Some(mut fig) = stats::deviation_map_figure(st) {
        fig.title = "Anomalies over the build".into();
        fig.subtitle =
            "gouges, lifting and pockets outlined on the largest |T \u{2212} nominal| per node"
                .into();
        fig.markers = det
            .anomalies
            .iter()
            .filter(|a| a.kind != Kind::Streak)
            .map(|a| Marker {
                x_mm: a.x_mm,
                y_mm: a.y_mm,
                bbox_mm: Some(a.bbox_mm),
                label: format!("{} {}", a.kind.name(), a.layer_text()),
                color: kind_color(a.kind),
            })
            .collect();
        let path = out.join("maps").join("overview.png");
        plot::map_image(&fig, opts.map_width.max(600)).save_png(&path)?;
        images.push(path.clone());
        overview = Some(path);
    }

    // Layer maps of the flagged layers.
    let mut layer_maps: Vec<(u32, Vec<(Channel, PathBuf)>)> = Vec::new();
    for layer in layers_to_map(det, opts.max_layer_maps) {
        progress(&format!("maps of layer {layer}"));
        let mut files = Vec::new();
        for channel in [Channel::Unfused, Channel::Thickness] {
            let map = store.read_map(channel, layer)?;
            let mut mo = MapOptions::for_channel(channel, layer, manifest.as_ref());
            mo.width = opts.map_width.clamp(320, 8192);
            let kinds: Vec<&str> = Kind::ALL
                .iter()
                .filter(|k| det.flags.iter().any(|f| f.layer == layer && f.kind == **k))
                .map(|k| k.name())
                .collect();
            mo.subtitle = if kinds.is_empty() {
                "no flags".into()
            } else {
                format!("flags: {}", kinds.join(", "))
            };
            let mut img = maps::render_map(&map, &store.header().grid, &mo);
            draw_layer_flags(&mut img, store, det, layer);
            let path = out
                .join("maps")
                .join(format!("layer-{layer:04}-{}.png", channel.name()));
            img.save_png(&path)?;
            images.push(path.clone());
            files.push((channel, path));
        }
        layer_maps.push((layer, files));
    }

    progress("page");
    let html = page(&PageInput {
        store,
        manifest: manifest.as_ref(),
        st,
        det,
        out,
        renders: &renders,
        plots: &plot_paths,
        overview: overview.as_deref(),
        layer_maps: &layer_maps,
        backend: backend.clone(),
    });
    let index = out.join("index.html");
    write_text(&index, &html)?;
    Ok(ReportSummary {
        index,
        images,
        data_files,
        backend,
        stats: st.clone(),
        detection: det.clone(),
        stale_removed: Vec::new(),
    })
}

const CSS: &str = r#"
:root{--ink:#1f2328;--muted:#5b6570;--line:#d8dee4;--soft:#f6f8fa;--accent:#1f6feb;--head:#14213d}
*{box-sizing:border-box}
body{margin:0;font:15px/1.5 -apple-system,"Segoe UI",Roboto,"Helvetica Neue",Arial,"DejaVu Sans",sans-serif;color:var(--ink);background:#eef1f4}
header{background:linear-gradient(120deg,#14213d,#1d3557);color:#fff;padding:28px 0 24px}
.wrap{max-width:1240px;margin:0 auto;padding:0 28px}
header h1{margin:0 0 4px;font-size:26px;font-weight:600;letter-spacing:.2px}
header .sub{color:#c9d6ea;font-size:14px}
nav{background:#fff;border-bottom:1px solid var(--line);position:sticky;top:0;z-index:2}
nav a{display:inline-block;padding:10px 12px;color:var(--muted);text-decoration:none;font-size:13.5px}
nav a:hover{color:var(--accent)}
main{padding:22px 0 40px}
section{background:#fff;border:1px solid var(--line);border-radius:10px;padding:20px 24px;margin:0 0 20px;box-shadow:0 1px 2px rgba(20,33,61,.04)}
h2{font-size:19px;margin:0 0 12px;font-weight:600;color:var(--head)}
h3{font-size:15px;margin:18px 0 8px;color:var(--head)}
p.note{color:var(--muted);font-size:13.5px;margin:6px 0 12px}
.cards{display:grid;grid-template-columns:repeat(auto-fit,minmax(170px,1fr));gap:12px;margin:0 0 20px}
.card{background:#fff;border:1px solid var(--line);border-radius:10px;padding:12px 16px}
.card .k{color:var(--muted);font-size:12.5px;letter-spacing:.2px}
.card .v{font-size:22px;font-weight:600;margin-top:2px}
.card .v small{font-size:12.5px;color:var(--muted);font-weight:400}
.card .d{font-size:12.5px;color:var(--muted);margin-top:2px}
.cols{display:grid;grid-template-columns:1fr 1fr;gap:20px}
table{border-collapse:collapse;width:100%;font-size:13.5px}
th,td{padding:6px 10px;border-bottom:1px solid var(--line);text-align:left;vertical-align:top}
th{background:var(--soft);font-weight:600;color:#3b4450;font-size:12.5px}
td.n,th.n{text-align:right;font-variant-numeric:tabular-nums}
table.kv th{width:42%;background:none;font-weight:500;color:var(--muted);font-size:13.5px}
tbody tr:nth-child(even) td{background:#fbfcfd}
.scroll{overflow-x:auto;max-height:560px;overflow-y:auto;border:1px solid var(--line);border-radius:8px}
.scroll table th{position:sticky;top:0}
.badge{display:inline-block;padding:1px 9px;border-radius:11px;color:#fff;font-size:12px;font-weight:600}
.grid2{display:grid;grid-template-columns:1fr 1fr;gap:16px}
figure{margin:0;background:var(--soft);border:1px solid var(--line);border-radius:8px;padding:8px}
figure img{display:block;width:100%;height:auto;border-radius:4px;background:#fff}
figcaption{font-size:13px;color:var(--muted);padding:6px 4px 2px}
.wide{margin-top:14px}
.muted{color:var(--muted)}
footer{color:var(--muted);font-size:12.5px;padding:0 0 30px}
code{background:var(--soft);padding:1px 5px;border-radius:4px;font-size:12.5px}
@media (max-width:900px){.cols,.grid2{grid-template-columns:1fr}}
"#;

const SCRIPT: &str = r#"
window.addEventListener('load', function () {
  var imgs = Array.prototype.slice.call(document.images);
  var bad = imgs.filter(function (i) { return !(i.complete && i.naturalWidth > 0); });
  document.body.setAttribute('data-images', String(imgs.length));
  document.body.setAttribute('data-images-broken', bad.map(function (i) { return i.getAttribute('src'); }).join(' '));
  document.body.setAttribute('data-images-ok', bad.length === 0 ? 'yes' : 'no');
});
"#;

/// A number for the page, as the figures print it; a dash when there is none.
fn num(v: Option<f64>, d: usize) -> String {
    match v {
        Some(v) if v.is_finite() => crate::figures::annotate::fixed(v, d),
        _ => "\u{2013}".into(),
    }
}

fn bracket(s: &Summary) -> String {
    format!(
        "{} <span class=\"muted\">[{}, {}]</span>",
        num(s.mean, 1),
        num(s.p1, 0),
        num(s.p99, 0)
    )
}

fn img(out: &Path, path: &Path, alt: &str) -> String {
    format!(
        "<img src=\"{}\" alt=\"{}\" loading=\"eager\">",
        esc(&rel(out, path)),
        esc(alt)
    )
}

fn kv(rows: &[(&str, String)]) -> String {
    let mut s = String::from("<table class=\"kv\"><tbody>");
    for (k, v) in rows {
        let _ = write!(s, "<tr><th>{}</th><td>{v}</td></tr>", esc(k));
    }
    s.push_str("</tbody></table>");
    s
}

fn preset_caption(p: Preset) -> &'static str {
    match p {
        Preset::Raw => {
            "Raw z-height volume (figure 4.7): grayscale, every value shown, -200..200 \u{b5}m."
        }
        Preset::Enhanced => {
            "Enhanced volume (figure 4.8): values within \u{b1}30 \u{b5}m hidden; low blue, high red."
        }
        Preset::Geometry => {
            "As-built geometry (figure 4.9): the registered part mask, powder removed."
        }
        Preset::Overlay => "Enhanced volume over the as-built geometry (figure 4.10).",
        Preset::Thickness => {
            "Powder layer thickness volume (figure 4.12): 60 \u{b1} 30 \u{b5}m hidden."
        }
    }
}

#[allow(clippy::too_many_arguments)]
/// What the page is made of: the store and its analysis, and the files already written.
struct PageInput<'a> {
    store: &'a Store,
    manifest: Option<&'a Manifest>,
    st: &'a BuildStats,
    det: &'a Detection,
    out: &'a Path,
    renders: &'a [(Preset, PathBuf)],
    plots: &'a [PathBuf],
    overview: Option<&'a Path>,
    layer_maps: &'a [(u32, Vec<(Channel, PathBuf)>)],
    backend: Option<String>,
}

/// The build's name, material and layer span, as every part of the page shows them.
struct Names {
    name: String,
    material: String,
    first: u32,
    last: u32,
}

/// The whole HTML page: head and banner, summary cards, build and calibration, anomalies,
/// renders, flagged layer maps, plots, the per-layer table and the detection footer.
fn page(p: &PageInput<'_>) -> String {
    let layers = p.store.layers();
    let names = Names {
        name: if p.st.name.is_empty() {
            "unnamed build".to_string()
        } else {
            p.st.name.clone()
        },
        material: p
            .manifest
            .map(|m| m.material.clone())
            .filter(|m| !m.is_empty())
            .unwrap_or_else(|| "\u{2013}".into()),
        first: layers.first().copied().unwrap_or(0),
        last: layers.last().copied().unwrap_or(0),
    };
    let mut s = String::new();
    page_head(&mut s, p, &names);
    summary_cards(&mut s, p, &names);
    build_section(&mut s, p, &names);
    stereo_section(&mut s, p);
    anomalies_section(&mut s, p);
    renders_section(&mut s, p);
    layer_maps_section(&mut s, p);
    plots_section(&mut s, p);
    table_section(&mut s, p.st);
    footer(&mut s, p.det);
    s.push_str("</div></main>\n</body>\n</html>\n");
    s
}

/// `<head>`, the banner and the navigation bar.
fn page_head(s: &mut String, p: &PageInput<'_>, n: &Names) {
    let Names {
        name,
        material,
        first,
        last,
    } = n;
    let store = p.store;
    let _ = writeln!(
        s,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>Stereo-CT report \u{b7} {}</title>\n<style>{CSS}</style>\n<script>{SCRIPT}</script>\n</head>\n<body data-images-ok=\"pending\">",
        esc(name)
    );
    let _ = writeln!(
        s,
        "<header><div class=\"wrap\"><h1>Stereo-CT build report</h1><div class=\"sub\">{} \u{b7} {} \u{b7} layers {first}\u{2013}{last} \u{b7} store <code style=\"background:rgba(255,255,255,.12);color:#fff\">{}</code></div></div></header>",
        esc(name),
        esc(material),
        esc(&store.path().display().to_string())
    );
    let stereo = if stereo_layers(store).is_empty() {
        ""
    } else {
        "<a href=\"#stereo\">Stereo matching</a>"
    };
    let _ = write!(
        s,
        "<nav><div class=\"wrap\"><a href=\"#build\">Build</a>{stereo}<a href=\"#anomalies\">Anomalies</a><a href=\"#renders\">Volume renders</a><a href=\"#maps\">Flagged layers</a><a href=\"#plots\">Statistics plots</a><a href=\"#table\">Per-layer table</a></div></nav>\n<main><div class=\"wrap\">\n"
    );
}

/// The five numbers at the top: layers, grid, height drift, thickness outside the
/// tolerance, anomalies.
fn summary_cards(s: &mut String, p: &PageInput<'_>, n: &Names) {
    let (st, det, grid) = (p.st, p.det, p.store.header().grid);
    let (first, last) = (n.first, n.last);
    let layers = p.store.layers();
    let drift_last = st.layers.last().and_then(|l| l.height_drift_um);
    let count = |k: Kind| det.anomalies_of(k).count();
    let mean_of = |f: &dyn Fn(&stats::LayerSummary) -> f64| {
        (!st.layers.is_empty())
            .then(|| 100.0 * st.layers.iter().map(f).sum::<f64>() / st.layers.len() as f64)
    };
    let t_out_powder = mean_of(&|l| l.thickness_outside_powder);
    let t_out_all = mean_of(&|l| l.thickness_outside);
    let drift_rate = match (st.layers.first(), st.layers.last()) {
        (Some(a), Some(b)) if b.n > a.n => match (a.height_drift_um, b.height_drift_um) {
            (Some(x), Some(y)) => Some((y - x) / (b.n - a.n) as f64),
            _ => None,
        },
        _ => None,
    };
    let _ = writeln!(
        s,
        "<div class=\"cards\">\
<div class=\"card\"><div class=\"k\">Layers</div><div class=\"v\">{}</div><div class=\"d\">layers {first}\u{2013}{last}, {:.0} \u{b5}m nominal</div></div>\
<div class=\"card\"><div class=\"k\">Grid</div><div class=\"v\">{} \u{d7} {}</div><div class=\"d\">nodes at {:.0} \u{b5}m</div></div>\
<div class=\"card\"><div class=\"k\">Build height drift</div><div class=\"v\">{} <small>\u{b5}m</small></div><div class=\"d\">at layer {last}; {} \u{b5}m a layer since layer {first}</div></div>\
<div class=\"card\"><div class=\"k\">Powder T outside \u{b1}{:.1} \u{b5}m</div><div class=\"v\">{} <small>%</small></div><div class=\"d\">of powder nodes, mean over layers ({} % with parts)</div></div>\
<div class=\"card\"><div class=\"k\">Anomalies</div><div class=\"v\">{}</div><div class=\"d\">{} streak \u{b7} {} gouge \u{b7} {} lifting \u{b7} {} pocket</div></div>\
</div>",
        layers.len(),
        st.nominal_layer_um,
        grid.nx,
        grid.ny,
        grid.spacing_mm * 1000.0,
        num(drift_last, 0),
        num(drift_rate, 1),
        st.tolerance_um,
        num(t_out_powder, 1),
        num(t_out_all, 1),
        det.anomalies.len(),
        count(Kind::Streak),
        count(Kind::Gouge),
        count(Kind::Lifting),
        count(Kind::Pocket),
    );
}

/// The build's facts and the calibration's uncertainty budget, side by side.
fn build_section(s: &mut String, p: &PageInput<'_>, n: &Names) {
    let (st, manifest) = (p.st, p.manifest);
    let h = p.store.header();
    let grid = h.grid;
    let cal = &h.calibration;
    let cal_num = |k: &str| cal.get(k).and_then(|v| v.as_f64());
    let (name, material, first, last) = (&n.name, &n.material, n.first, n.last);
    let layers = p.store.layers();
    let b = grid.node_bounds_mm();
    let spread = manifest.map_or_else(
        || "\u{2013}".into(),
        |m| {
            format!(
                "along {}, first layer {}, {}",
                match m.spread.axis {
                    stereoct_ingest::manifest::Axis::X => "X",
                    stereoct_ingest::manifest::Axis::Y => "Y",
                },
                m.spread_dir(m.first_layer).label(),
                match m.spread.rule {
                    stereoct_ingest::manifest::SpreadRule::Alternate => "alternating every layer",
                    stereoct_ingest::manifest::SpreadRule::Constant => "constant",
                }
            )
        },
    );
    let build_rows = vec![
        ("Name", esc(name)),
        ("Material", esc(material)),
        (
            "Layers",
            format!("{} complete ({first}\u{2013}{last})", layers.len()),
        ),
        (
            "Nominal layer thickness",
            format!("{:.1} \u{b5}m", st.nominal_layer_um),
        ),
        (
            "Platform drop",
            manifest.map_or_else(
                || "\u{2013}".into(),
                |m| format!("{:.1} \u{b5}m per layer", m.platform_drop_um),
            ),
        ),
        (
            "Grid",
            format!(
                "{} \u{d7} {} nodes at {:.0} \u{b5}m; X {:.2}\u{2013}{:.2} mm, Y {:.2}\u{2013}{:.2} mm",
                grid.nx,
                grid.ny,
                grid.spacing_mm * 1000.0,
                b[0],
                b[1],
                b[2],
                b[3]
            ),
        ),
        (
            "Voxel size",
            format!(
                "{:.0} \u{d7} {:.0} \u{d7} {:.0} \u{b5}m (x, y, z)",
                grid.spacing_mm * 1000.0,
                grid.spacing_mm * 1000.0,
                h.layer_spacing_mm * 1000.0
            ),
        ),
        ("Spread", esc(&spread)),
    ];
    let mm = |k: &str, unit: &str, d: usize| {
        cal_num(k).map_or_else(
            || "\u{2013}".into(),
            |v| format!("{} {unit}", num(Some(v), d)),
        )
    };
    let cal_rows = vec![
        ("Baseline B", mm("baseline_mm", "mm", 1)),
        ("Focal length f", mm("focal_length_px", "px", 0)),
        ("Working distance Z", mm("working_distance_mm", "mm", 1)),
        (
            "Reprojection error \u{3b5}",
            mm("reprojection_error_px", "px", 3),
        ),
        (
            "Sub-pixel interpolation error",
            mm("interpolation_error_px", "px", 3),
        ),
        (
            "Pointwise Z error",
            cal_num("z_error_um")
                .map_or_else(|| "\u{2013}".into(), |v| format!("\u{b1}{v:.1} \u{b5}m")),
        ),
        (
            "Metric uncertainty (two maps)",
            cal_num("metric_error_um")
                .map_or_else(|| "\u{2013}".into(), |v| format!("\u{b1}{v:.1} \u{b5}m")),
        ),
        (
            "With platform drop (\u{b1}0.2 %)",
            cal_num("metric_error_with_platform_um")
                .map_or_else(|| "\u{2013}".into(), |v| format!("\u{b1}{v:.1} \u{b5}m")),
        ),
        (
            "Tolerance used for T",
            format!(
                "\u{b1}{:.1} \u{b5}m ({})",
                st.tolerance_um,
                esc(&st.tolerance_source)
            ),
        ),
    ];
    let _ = writeln!(
        s,
        "<section id=\"build\"><div class=\"cols\"><div><h2>Build</h2>{}</div><div><h2>Calibration and uncertainty</h2>{}<p class=\"note\">Z error = Z\u{b2} (\u{394}D + \u{3b5}) / (B f); a metric built from two maps carries twice that (chapters 2 and 3).</p></div></div></section>",
        kv(&build_rows),
        kv(&cal_rows)
    );
}

/// The layers correlated from camera images, with what their records say about it.
fn stereo_layers(store: &Store) -> Vec<(u32, LayerMatching)> {
    store
        .layers()
        .iter()
        .filter_map(|&l| {
            Some((
                l,
                LayerMatching::from_provenance(&store.record(l)?.provenance)?,
            ))
        })
        .collect()
}

/// For a build ingested from camera images: the calibration it was correlated with and,
/// per layer and state, how the pair matched. Nothing for a build of point clouds.
fn stereo_section(s: &mut String, p: &PageInput<'_>) {
    let layers = stereo_layers(p.store);
    let Some(cal) = layers
        .iter()
        .rev()
        .find_map(|(_, m)| m.calibration.as_ref())
    else {
        return;
    };
    let files: std::collections::BTreeSet<&str> = layers
        .iter()
        .filter_map(|(_, m)| m.calibration.as_ref().map(|c| c.sha256.as_str()))
        .collect();
    let h = &p.store.header().calibration;
    let stated = |k: &str| h.get(k).and_then(|v| v.as_f64());
    let dash = || "\u{2013}".to_string();
    let mut rows = vec![(
        "Calibration file",
        format!(
            "<code>{}</code> (sha256 {}\u{2026}){}",
            esc(&cal.file),
            esc(cal.sha256.get(..12).unwrap_or(&cal.sha256)),
            if files.len() > 1 {
                format!(
                    "; {} different files over the layers, the last shown",
                    files.len()
                )
            } else {
                String::new()
            }
        ),
    )];
    if let Some(g) = &cal.cameras {
        let reproj = stated("reprojection_error_px");
        let setup = g.setup(
            reproj.unwrap_or(0.0),
            stated("interpolation_error_px").unwrap_or(DEFAULT_INTERPOLATION_ERROR_PX),
        );
        let eps = match (g.reprojection_error_px, reproj) {
            (Some(_), _) => "the calibration's",
            (None, Some(_)) => "the manifest's (the file gives none)",
            (None, None) => "none known",
        };
        rows.extend([
            ("Baseline B", format!("{:.2} mm", g.baseline_mm)),
            (
                "Angle between the cameras",
                format!("{:.2}\u{b0}", g.camera_angle_deg),
            ),
            (
                "Focal length f (left / right)",
                format!(
                    "{:.1} / {:.1} px",
                    g.focal_length_px[0], g.focal_length_px[1]
                ),
            ),
            (
                "Working distance Z (to the region's middle)",
                format!("{:.1} mm", g.working_distance_mm),
            ),
            (
                "Reprojection error \u{3b5}",
                g.reprojection_error_px.map_or_else(
                    || format!("{} (not in the file)", dash()),
                    |e| format!("{e:.4} px"),
                ),
            ),
            (
                "Predicted pointwise Z uncertainty",
                format!("\u{b1}{:.2} \u{b5}m (\u{3b5} {eps})", setup.z_error_um()),
            ),
        ]);
    }
    let _ = write!(
        s,
        "<section id=\"stereo\"><h2>Stereo calibration and matching</h2><div class=\"cols\"><div>{}</div><div><p class=\"note\">This build was correlated from its camera images by stereoct: control points every step px of the left image, subsets matched into the right image (ZNSSD, IC-GN), triangulated with this calibration. Failed points (sigma -1) are those that could not be matched: low texture, no convergence, poor correlation, or outside the right image. Sigma: the matching confidence in px. The Z uncertainty is the model of chapter 2 with this calibration's geometry.</p></div></div>",
        kv(&rows)
    );
    s.push_str("<div class=\"scroll\"><table id=\"stereo-table\"><thead><tr><th class=\"n\">Layer</th><th>Surface</th><th class=\"n\">Subset / step px</th><th class=\"n\">Matched</th><th class=\"n\">Failed</th><th class=\"n\">Failed %</th><th class=\"n\">Median \u{3c3} px</th></tr></thead><tbody>");
    for (layer, m) in &layers {
        for (state, pm) in &m.pairs {
            let total = pm.matched + pm.failed;
            let _ = write!(
                s,
                "<tr><td class=\"n\">{layer}</td><td>{}</td><td class=\"n\">{} / {}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{:.1}</td><td class=\"n\">{}</td></tr>",
                state.name(),
                pm.subset_px,
                pm.step_px,
                pm.matched,
                pm.failed,
                100.0 * pm.failed as f64 / total.max(1) as f64,
                num(pm.median_sigma_px, 4)
            );
        }
    }
    s.push_str("</tbody></table></div></section>\n");
}

/// The anomaly table and the overview map.
fn anomalies_section(s: &mut String, p: &PageInput<'_>) {
    let (st, det, out, layer_maps) = (p.st, p.det, p.out, p.layer_maps);
    s.push_str("<section id=\"anomalies\"><h2>Anomalies</h2>");
    let _ = write!(
        s,
        "<p class=\"note\">Flags found layer by layer with robust statistics (running and windowed medians, MAD noise). Spread along {}: streaks and gouges are lines along it, located by their position across. Height: signed, \u{b5}m against the reference (negative = below); score: |height| over the layer's robust noise.</p>",
        det.spread_axis.to_uppercase()
    );
    if det.anomalies.is_empty() {
        s.push_str("<p>No anomalies flagged.</p>");
    } else {
        s.push_str("<div class=\"scroll\"><table id=\"anomaly-table\"><thead><tr><th>Type</th><th>Layers</th><th class=\"n\">x (mm)</th><th class=\"n\">y (mm)</th><th>Extent (mm)</th><th class=\"n\">Height (\u{b5}m)</th><th class=\"n\">Score</th><th>What it is</th></tr></thead><tbody>");
        for a in &det.anomalies {
            let bb = a.bbox_mm;
            let _ = write!(
                s,
                "<tr data-kind=\"{}\" data-first=\"{}\" data-last=\"{}\"><td><span class=\"badge\" style=\"background:{}\">{}</span></td><td>{}</td><td class=\"n\">{:.2}</td><td class=\"n\">{:.2}</td><td>X {:.1}\u{2013}{:.1}, Y {:.1}\u{2013}{:.1}</td><td class=\"n\">{}</td><td class=\"n\">{:.1}</td><td class=\"muted\">{}</td></tr>",
                a.kind.name(),
                a.first_layer,
                a.last_layer,
                hex(kind_color(a.kind)),
                a.kind.name(),
                if layer_maps.iter().any(|(l, _)| *l == a.first_layer) {
                    format!(
                        "<a href=\"#layer-{}\">{}</a>",
                        a.first_layer,
                        esc(&a.layer_text())
                    )
                } else {
                    esc(&a.layer_text())
                },
                a.x_mm,
                a.y_mm,
                bb[0],
                bb[1],
                bb[2],
                bb[3],
                num(Some(a.amplitude_um), 1),
                a.score,
                esc(a.kind.describe())
            );
        }
        s.push_str("</tbody></table></div>");
    }
    if let Some(overview) = p.overview {
        let _ = write!(
            s,
            "<figure class=\"wide\">{}<figcaption>Gouges, lifting and pockets outlined over the map of the largest powder-thickness deviation per node over the build (|T \u{2212} {:.0} \u{b5}m|; the metric uncertainty is \u{b1}{:.1} \u{b5}m). Streaks are marked on the layer maps below.</figcaption></figure>",
            img(out, overview, "anomaly overview"),
            st.nominal_layer_um,
            st.tolerance_um
        );
    }
    s.push_str("</section>\n");
}

/// The preset renders, two a row.
fn renders_section(s: &mut String, p: &PageInput<'_>) {
    let (out, renders) = (p.out, p.renders);
    s.push_str("<section id=\"renders\"><h2>Volume renders</h2>");
    if renders.is_empty() {
        s.push_str("<p class=\"note\">Renders were not made for this report.</p>");
    } else {
        let (rw, rh) = png_size(renders);
        let _ = write!(
            s,
            "<p class=\"note\">The presets of chapter 4 at {} \u{d7} {} px ({}).</p><div class=\"grid2\">",
            rw,
            rh,
            esc(p.backend.as_deref().unwrap_or_default())
        );
        for (p, path) in renders {
            let _ = write!(
                s,
                "<figure>{}<figcaption><b>{}</b> \u{2014} {}</figcaption></figure>",
                img(out, path, p.name()),
                p.name(),
                preset_caption(*p)
            );
        }
        s.push_str("</div>");
    }
    s.push_str("</section>\n");
}

/// The maps of the layers with a gouge, lifting or pocket.
fn layer_maps_section(s: &mut String, p: &PageInput<'_>) {
    let (det, out) = (p.det, p.out);
    s.push_str("<section id=\"maps\"><h2>Flagged layers</h2><p class=\"note\">Unfused surface Z and powder layer thickness T of the layers where a gouge, lifting or a pocket appears. Boxes: flagged regions; ticks at the edges: streak rows (thin) and gouge rows (thick).</p>");
    for (layer, files) in p.layer_maps {
        let kinds: Vec<String> = det
            .flags
            .iter()
            .filter(|f| f.layer == *layer && f.kind != Kind::Streak)
            .map(|f| {
                format!(
                    "{} at ({:.1}, {:.1}) mm, {} \u{b5}m",
                    f.kind.name(),
                    f.x_mm,
                    f.y_mm,
                    num(Some(f.amplitude_um), 0)
                )
            })
            .collect();
        let _ = write!(
            s,
            "<h3 id=\"layer-{layer}\">Layer {layer}</h3><p class=\"note\">{}</p><div class=\"grid2\">",
            esc(&kinds.join("; "))
        );
        for (ch, path) in files {
            let _ = write!(
                s,
                "<figure>{}<figcaption>{}, layer {layer}</figcaption></figure>",
                img(out, path, &format!("layer {layer} {}", ch.name())),
                maps::channel_label(*ch)
            );
        }
        s.push_str("</div>");
    }
    s.push_str("</section>\n");
}

/// The statistics plots with their captions.
fn plots_section(s: &mut String, p: &PageInput<'_>) {
    let out = p.out;
    s.push_str("<section id=\"plots\"><h2>Statistics plots</h2>");
    let caption = |name: &str| match name {
        "build_height.png" => {
            "Incremental build height in parts against the nominal N \u{d7} layer thickness (figure 3.11), and its drift."
        }
        "thickness.png" => {
            "Powder layer thickness per layer: parts and powder, mean with 1st\u{2013}99th percentile whiskers."
        }
        "densification.png" => "Material densification per layer, parts and powder.",
        "fused_thickness.png" => "Fused layer thickness per layer, parts and powder.",
        "thickness_deviation_map.png" => {
            "Where the powder thickness deviates most: the largest |T \u{2212} nominal| per node over the build."
        }
        _ => "",
    };
    for path in p.plots {
        let file = path
            .file_name()
            .map(|f| f.to_string_lossy().into_owned())
            .unwrap_or_default();
        let _ = write!(
            s,
            "<figure class=\"wide\">{}<figcaption>{}</figcaption></figure>",
            img(out, path, &file),
            caption(&file)
        );
    }
    s.push_str("</section>\n");
}

/// The per-layer statistics table.
fn table_section(s: &mut String, st: &BuildStats) {
    let _ = write!(
        s,
        "<section id=\"table\"><h2>Per-layer statistics</h2><p class=\"note\">\u{b5}m; T, D and F as mean [1st, 99th percentile]; H in parts; \u{201c}T out\u{201d}: share of nodes whose T is more than \u{b1}{:.1} \u{b5}m off the nominal {:.0} \u{b5}m. Also as <a href=\"stats.csv\">stats.csv</a> and <a href=\"stats.json\">stats.json</a>; flags in <a href=\"anomalies.json\">anomalies.json</a>.</p>",
        st.tolerance_um, st.nominal_layer_um
    );
    s.push_str("<div class=\"scroll\"><table id=\"stats-table\"><thead><tr><th class=\"n\">Layer</th><th class=\"n\">H nominal</th><th class=\"n\">H parts</th><th class=\"n\">\u{b1} std</th><th class=\"n\">Drift</th><th>T parts</th><th>T powder</th><th>D parts</th><th class=\"n\">F parts</th><th class=\"n\">Parts %</th><th class=\"n\">T out %</th></tr></thead><tbody>");
    for l in &st.layers {
        let _ = write!(
            s,
            "<tr><td class=\"n\">{}</td><td class=\"n\">{:.0}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{:.1}</td><td class=\"n\">{:.1}</td></tr>",
            l.layer,
            l.nominal_height_um,
            num(l.height_part.mean, 1),
            num(l.height_part.std, 1),
            num(l.height_drift_um, 1),
            bracket(&l.thickness.part),
            bracket(&l.thickness.powder),
            bracket(&l.densification.part),
            num(l.fused_thickness.part.mean, 1),
            100.0 * l.part_fraction,
            100.0 * l.thickness_outside
        );
    }
    s.push_str("</tbody></table></div></section>\n");
}

/// The detection thresholds in force, and the version.
fn footer(s: &mut String, det: &Detection) {
    let p = &det.params;
    let _ = writeln!(
        s,
        "<footer>Detection thresholds: streak \u{2265} max({:.0} \u{b5}m, {:.0}\u{3c3}); gouge \u{2265} max({:.0} \u{b5}m, {:.0}\u{3c3}) below the line\u{2019}s running upper quartile over layers, {}\u{2013}{} layers; pocket \u{2264} \u{2212}{:.0} \u{b5}m over \u{2265} {:.1} mm\u{b2}; lifting: the part (or powder) surface rises \u{2265} {:.0} \u{b5}m against its own history and stays \u{2265} {:.0} \u{b5}m up for \u{2265} {} consecutive layers (thresholds grow with the layer\u{2019}s noise). stereoct {}.</footer>",
        p.streak_min_um,
        p.streak_sigmas,
        p.gouge_min_um,
        p.gouge_sigmas,
        p.gouge_min_layers,
        p.gouge_max_layers,
        p.pocket_depth_um,
        p.pocket_min_area_mm2,
        p.lift_onset_um,
        p.lift_keep_um,
        p.lift_min_layers,
        env!("CARGO_PKG_VERSION")
    );
}

fn png_size(renders: &[(Preset, PathBuf)]) -> (usize, usize) {
    renders
        .first()
        .and_then(|(_, p)| image::image_dimensions(p).ok())
        .map_or((0, 0), |(w, h)| (w as usize, h as usize))
}
