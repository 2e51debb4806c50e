//! 2-D maps of one layer as figures, like the dissertation's figures 3.6, 3.9 and 3.10:
//! one channel over the grid in true aspect (x right, y up), axes in mm, a colour bar in
//! um, the spread direction, and "no data" in its own colour with a legend entry.
//!
//! [`render_map`] is plain data in, pixels out, deterministic; the `stereoct maps` command
//! and the report generator both draw with it.
//!
//! Each grid node is drawn as one cell of the grid spacing centred on the node, so the plot
//! spans `[x0 - s/2, x_last + s/2]` and is exactly `nx : ny` in aspect. When the figure has
//! room for at least one pixel a node, a node gets a whole number of pixels (crisp cells);
//! a larger grid is sampled at the nearest node.

use std::path::Path;

use stereoct_ingest::store::Channel;
use stereoct_ingest::{Grid, Manifest, Map2};

use crate::figures::annotate::{self, Canvas, Rect};
use crate::figures::colormap::Colormap;
use crate::figures::plot::PlotError;

/// The two colours of the "no data" checker: a dark and a muted magenta-grey, neither of
/// which occurs in any of the colormaps.
pub const NO_DATA_RGB: [[u8; 3]; 2] = [[92, 84, 96], [158, 112, 158]];

/// Checker cell of the no-data pattern, in pixels.
const NO_DATA_CELL_PX: u32 = 4;

/// Whether `rgb` is one of the no-data colours.
pub fn is_no_data(rgb: [u8; 3]) -> bool {
    NO_DATA_RGB.contains(&rgb)
}

const BACKGROUND: [u8; 4] = [255, 255, 255, 255];
const INK: [u8; 4] = [28, 28, 32, 255];
const INK_SOFT: [u8; 4] = [80, 80, 88, 255];
const FRAME: [u8; 4] = [40, 40, 44, 255];

/// What the channel is called in titles.
pub fn channel_label(channel: Channel) -> &'static str {
    match channel {
        Channel::Unfused => "unfused surface Z",
        Channel::Fused => "fused surface Z",
        Channel::Thickness => "powder layer thickness T",
        Channel::Densification => "densification D",
        Channel::FusedThickness => "fused layer thickness F",
        Channel::Height => "build height H",
        Channel::Geometry => "geometry",
    }
}

/// The colour bar's label for the channel.
pub fn channel_unit_label(channel: Channel) -> &'static str {
    match channel {
        Channel::Unfused | Channel::Fused => "Z (\u{b5}m)",
        Channel::Thickness => "T (\u{b5}m)",
        Channel::Densification => "D (\u{b5}m)",
        Channel::FusedThickness => "F (\u{b5}m)",
        Channel::Height => "H (\u{b5}m)",
        Channel::Geometry => "mask",
    }
}

/// Default colour range in um: heights +-150; thickness (T and F) centred on the nominal
/// layer, `nominal -+ 140` (-80..200 at 60 um, as the thickness render preset); densification
/// 0..200; build height from the data (`None`).
pub fn default_range_um(channel: Channel, nominal_layer_um: f64) -> Option<[f64; 2]> {
    match channel {
        Channel::Unfused | Channel::Fused => Some([-150.0, 150.0]),
        Channel::Thickness | Channel::FusedThickness => {
            Some([nominal_layer_um - 140.0, nominal_layer_um + 140.0])
        }
        Channel::Densification => Some([0.0, 200.0]),
        Channel::Height | Channel::Geometry => None,
    }
}

/// Default colormap: cool-warm (diverging) for heights and thickness, viridis for
/// densification and build height.
pub fn default_colormap(channel: Channel) -> Colormap {
    match channel {
        Channel::Densification | Channel::Height => Colormap::Viridis,
        Channel::Geometry => Colormap::Grayscale,
        _ => Colormap::CoolWarm,
    }
}

/// How to draw one map.
#[derive(Debug, Clone, PartialEq)]
pub struct MapOptions {
    pub title: String,
    /// Second line under the title; a summary of the data is appended when `stats`.
    pub subtitle: String,
    /// Colour-bar label, e.g. "Z (um)".
    pub label: String,
    /// Data values (um) at the ends of the colormap; `None`: the data's range, rounded out.
    pub range_um: Option<[f64; 2]>,
    pub colormap: Colormap,
    /// Spread direction in world XY (unit vector) and its label ("+X").
    pub spread: Option<([f64; 2], String)>,
    /// Figure width in pixels (the figure shrinks to fit whole-pixel cells); 320-8192.
    pub width: u32,
    /// Append mean, range and no-data share to the subtitle.
    pub stats: bool,
}

impl Default for MapOptions {
    fn default() -> Self {
        MapOptions {
            title: String::new(),
            subtitle: String::new(),
            label: "\u{b5}m".into(),
            range_um: Some([-150.0, 150.0]),
            colormap: Colormap::CoolWarm,
            spread: None,
            width: 1200,
            stats: true,
        }
    }
}

impl MapOptions {
    /// The defaults for one channel of one layer: title "build · channel · layer N", the
    /// channel's range and colormap, the layer's spread direction, all from the manifest
    /// when there is one.
    pub fn for_channel(channel: Channel, layer: u32, manifest: Option<&Manifest>) -> MapOptions {
        let nominal = manifest.map_or(60.0, |m| m.layer_thickness_um);
        let name = manifest.map(|m| m.name.trim()).unwrap_or("");
        let title = if name.is_empty() {
            format!("{} \u{b7} layer {layer}", channel_label(channel))
        } else {
            format!(
                "{name} \u{b7} {} \u{b7} layer {layer}",
                channel_label(channel)
            )
        };
        MapOptions {
            title,
            subtitle: String::new(),
            label: channel_unit_label(channel).into(),
            range_um: default_range_um(channel, nominal),
            colormap: default_colormap(channel),
            spread: manifest.map(|m| {
                let d = m.spread_dir(layer);
                (d.vector(), d.label().to_string())
            }),
            ..MapOptions::default()
        }
    }
}

/// A drawn map: straight RGBA8, row-major, top row first.
#[derive(Debug, Clone, PartialEq)]
pub struct MapImage {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
    /// Where the map itself is (whole pixels): the plot area inside the axes frame.
    pub plot: Rect,
    /// The colour strip (whole pixels); its top row is the high end.
    pub colorbar: Rect,
    /// The colour range used, um.
    pub range_um: [f64; 2],
}

impl MapImage {
    /// The pixel at `(x, y)`; transparent black outside the image.
    pub fn pixel(&self, x: u32, y: u32) -> [u8; 4] {
        if x >= self.width || y >= self.height {
            return [0; 4];
        }
        let i = (y as usize * self.width as usize + x as usize) * 4;
        match self.rgba.get(i..i + 4) {
            Some(p) => [p[0], p[1], p[2], p[3]],
            None => [0; 4],
        }
    }

    pub fn to_image(&self) -> Option<image::RgbaImage> {
        image::RgbaImage::from_raw(self.width, self.height, self.rgba.clone())
    }

    /// Writes a PNG via a temporary name beside `path`, renamed into place, so a failed
    /// write leaves no partial file. The directory is created if needed.
    pub fn save_png(&self, path: &Path) -> Result<(), PlotError> {
        PlotError::write_png(path, self.width, self.height, &self.rgba)
    }
}

// ---------------------------------------------------------------------------------------------
// Numbers and text

/// Approximate DejaVu Sans metrics as fractions of the `ab_glyph` pixel size.
fn ascent(px: f32) -> f32 {
    0.80 * px
}
fn cap(px: f32) -> f32 {
    0.63 * px
}

/// A tick label with as many decimals as `step` needs and a real minus sign.
fn format_tick(v: f64, step: f64) -> String {
    annotate::fixed(v, annotate::step_decimals(step))
}

/// A summary value in um: whole numbers from 100 up, one decimal below.
fn fmt_um(v: f64) -> String {
    annotate::fixed(v, if v.abs() >= 100.0 { 0 } else { 1 })
}

fn ticks_with_labels(lo: f64, hi: f64, max: usize) -> Vec<(f64, String)> {
    let t = annotate::nice_ticks(lo, hi, max.max(2));
    let step = if t.len() >= 2 { t[1] - t[0] } else { 1.0 };
    t.into_iter().map(|v| (v, format_tick(v, step))).collect()
}

/// Finite min, max, mean of a map in um, and its share of NaN.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Summary {
    min: f64,
    max: f64,
    mean: f64,
    nan_fraction: f64,
}

fn summarise(map: &Map2) -> Option<Summary> {
    let (mut lo, mut hi, mut sum, mut n) = (f64::MAX, f64::MIN, 0.0, 0usize);
    for &v in &map.data {
        if v.is_finite() {
            let u = v as f64 * 1000.0;
            lo = lo.min(u);
            hi = hi.max(u);
            sum += u;
            n += 1;
        }
    }
    let total = map.data.len().max(1);
    let nan_fraction = (map.data.len() - n) as f64 / total as f64;
    (n > 0).then(|| Summary {
        min: lo,
        max: hi,
        mean: sum / n as f64,
        nan_fraction,
    })
}

/// The data range rounded out to tick steps (for maps without a fixed range).
fn auto_range(s: Option<Summary>) -> [f64; 2] {
    let Some(s) = s else {
        return [-150.0, 150.0];
    };
    let (lo, hi) = if s.max - s.min < 1e-6 {
        (s.min - 10.0, s.max + 10.0)
    } else {
        (s.min, s.max)
    };
    let t = annotate::nice_ticks(lo, hi, 6);
    let step = if t.len() >= 2 { t[1] - t[0] } else { 10.0 };
    [(lo / step).floor() * step, (hi / step).ceil() * step]
}

// ---------------------------------------------------------------------------------------------
// Pixels

fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

fn put(rgba: &mut [u8], w: u32, x: u32, y: u32, c: [u8; 3]) {
    let i = (y as usize * w as usize + x as usize) * 4;
    if let Some(p) = rgba.get_mut(i..i + 4) {
        p[0] = c[0];
        p[1] = c[1];
        p[2] = c[2];
        p[3] = 255;
    }
}

fn no_data_at(x: u32, y: u32) -> [u8; 3] {
    NO_DATA_RGB[(((x / NO_DATA_CELL_PX) + (y / NO_DATA_CELL_PX)) % 2) as usize]
}

/// A 1-px frame just outside `[x0, x1) x [y0, y1)`.
fn frame(c: &mut Canvas<'_>, r: Rect, rgba: [u8; 4]) {
    annotate::fill_rect(c, r.x0 - 1.0, r.y0 - 1.0, r.x1 + 1.0, r.y0, rgba);
    annotate::fill_rect(c, r.x0 - 1.0, r.y1, r.x1 + 1.0, r.y1 + 1.0, rgba);
    annotate::fill_rect(c, r.x0 - 1.0, r.y0, r.x0, r.y1, rgba);
    annotate::fill_rect(c, r.x1, r.y0, r.x1 + 1.0, r.y1, rgba);
}

// ---------------------------------------------------------------------------------------------
// The figure

/// Sizes for a figure `width` wide (1 at 1200 px).
#[derive(Debug, Clone, Copy)]
struct Sizes {
    margin: f32,
    title_px: f32,
    sub_px: f32,
    tick_px: f32,
    label_px: f32,
    tick_len: f32,
    gap: f32,
    bar_w: f32,
    bar_gap: f32,
    stroke: f32,
}

fn sizes(width: u32) -> Sizes {
    let k = (width as f32 / 1200.0).clamp(0.4, 4.0);
    Sizes {
        margin: (22.0 * k).round(),
        title_px: (26.0 * k).max(14.0),
        sub_px: (16.5 * k).max(11.0),
        tick_px: (16.0 * k).max(10.5),
        label_px: (17.0 * k).max(11.0),
        tick_len: (7.0 * k).round().max(3.0),
        gap: (5.0 * k).round().max(2.0),
        bar_w: (24.0 * k).round().max(10.0),
        bar_gap: (28.0 * k).round().max(10.0),
        stroke: (2.0 * k).max(1.2),
    }
}

/// Draws `map` (values in mm, NaN = no data) over `grid` as a figure. The map's own
/// `nx x ny` decide the cells; `grid` gives their world position and spacing.
pub fn render_map(map: &Map2, grid: &Grid, opts: &MapOptions) -> MapImage {
    let lay = map_layout(map, grid, opts);
    let scale = ColorScale {
        lo_um: lay.range_um[0],
        span_um: lay.range_um[1] - lay.range_um[0],
        table: opts.colormap.table(),
    };
    let mut rgba = vec![0u8; lay.width as usize * lay.height as usize * 4];
    for p in rgba.chunks_exact_mut(4) {
        p.copy_from_slice(&BACKGROUND);
    }
    paint_cells(&mut rgba, &lay, map, &scale);
    let mut c = Canvas {
        width: lay.width,
        height: lay.height,
        rgba: &mut rgba,
    };
    draw_colorbar(&mut c, &lay, &scale, &opts.label);
    draw_axes(&mut c, &lay);
    draw_header(&mut c, &lay, opts);
    MapImage {
        width: lay.width,
        height: lay.height,
        rgba,
        plot: lay.plot,
        colorbar: lay.colorbar,
        range_um: lay.range_um,
    }
}

/// Where everything of a map figure goes, and the text that decided it.
struct MapLayout {
    sz: Sizes,
    nx: usize,
    ny: usize,
    summary: Option<Summary>,
    range_um: [f64; 2],
    /// World extent of the cells, mm: x_lo, x_hi, y_lo, y_hi.
    world: [f64; 4],
    bar_ticks: Vec<(f64, String)>,
    y_label_w: f32,
    /// The legend's text; empty when every node has data.
    no_data_text: String,
    subtitle: String,
    title_base: Option<f32>,
    sub_base: Option<f32>,
    /// Screen direction and label of the spread arrow.
    spread: Option<([f32; 2], String)>,
    spread_top: f32,
    arrow_len: f32,
    /// Height of the out-of-range triangles at the ends of the colour bar.
    tri_h: f32,
    /// Baseline of the labels above the plot ("Y (mm)", the colour bar's unit).
    label_base: f32,
    width: u32,
    height: u32,
    plot: Rect,
    colorbar: Rect,
}

/// A colormap over a range of um.
struct ColorScale {
    lo_um: f64,
    span_um: f64,
    table: [[f32; 3]; 256],
}

impl ColorScale {
    fn color_of(&self, v_um: f64) -> [u8; 3] {
        let t = ((v_um - self.lo_um) / self.span_um).clamp(0.0, 1.0) as f32;
        let x = t * 255.0;
        let i = (x.floor() as usize).min(254);
        let f = x - i as f32;
        let (a, b) = (self.table[i], self.table[i + 1]);
        [
            to_u8(a[0] + (b[0] - a[0]) * f),
            to_u8(a[1] + (b[1] - a[1]) * f),
            to_u8(a[2] + (b[2] - a[2]) * f),
        ]
    }
}

/// Margins from the widest labels, whole pixels per node when they fit, the header's lines
/// and where the spread arrow fits.
fn map_layout(map: &Map2, grid: &Grid, opts: &MapOptions) -> MapLayout {
    let req_w = opts.width.clamp(320, 8192);
    let sz = sizes(req_w);
    let (nx, ny) = (map.nx.max(1), map.ny.max(1));
    let summary = summarise(map);
    let [lo_um, hi_um] = match opts.range_um {
        Some([a, b]) if a.is_finite() && b.is_finite() && b > a => [a, b],
        _ => auto_range(summary),
    };

    // World extent of the cells.
    let s = if grid.spacing_mm.is_finite() && grid.spacing_mm > 0.0 {
        grid.spacing_mm
    } else {
        1.0
    };
    let x_lo = grid.origin_mm[0] - 0.5 * s;
    let y_lo = grid.origin_mm[1] - 0.5 * s;
    let (x_hi, y_hi) = (x_lo + nx as f64 * s, y_lo + ny as f64 * s);

    // Text that decides the margins.
    let y_ticks_probe = ticks_with_labels(y_lo, y_hi, 8);
    let y_label_w = y_ticks_probe
        .iter()
        .map(|(_, l)| annotate::text_width(sz.tick_px, l))
        .fold(0.0f32, f32::max);
    let bar_ticks = ticks_with_labels(lo_um, hi_um, 7);
    let bar_label_w = bar_ticks
        .iter()
        .map(|(_, l)| annotate::text_width(sz.tick_px, l))
        .fold(0.0f32, f32::max);
    let no_data_text = summary.map_or_else(
        || "no data (100 %)".to_string(),
        |s| {
            if s.nan_fraction > 0.0 {
                format!("no data ({:.1} %)", 100.0 * s.nan_fraction)
            } else {
                String::new()
            }
        },
    );
    let legend_w = if no_data_text.is_empty() {
        0.0
    } else {
        sz.bar_w + sz.gap + annotate::text_width(sz.tick_px, &no_data_text)
    };
    let unit_w = annotate::text_width(sz.label_px, &opts.label);

    let left = (sz.margin + y_label_w + sz.gap + sz.tick_len).ceil();
    let right_col = (sz.bar_w + sz.tick_len + sz.gap + bar_label_w)
        .max(legend_w)
        .max(unit_w);
    let right = (sz.bar_gap + right_col + sz.margin).ceil();

    // Plot size: whole pixels per node when they fit, true aspect either way.
    let avail_w = (req_w as f32 - left - right).max(40.0);
    let max_plot_h = 1.25 * req_w as f32;
    let fit = (avail_w / nx as f32).min(max_plot_h / ny as f32);
    let ppn = if fit >= 1.0 { fit.floor() } else { fit };
    let plot_w = ((nx as f32 * ppn).round() as u32).max(1);
    let plot_h = ((ny as f32 * ppn).round() as u32).max(1);
    let plot_fig_w = (left + plot_w as f32 + right).ceil();

    // Header: title, subtitle; the spread arrow at its right.
    let mut subtitle = opts.subtitle.trim().to_string();
    if opts.stats {
        let stats = match summary {
            Some(sm) => format!(
                "{nx} \u{d7} {ny} nodes at {:.0} \u{b5}m \u{b7} mean {} \u{b5}m \u{b7} min {} \u{b7} max {} \u{b5}m",
                s * 1000.0,
                fmt_um(sm.mean),
                fmt_um(sm.min),
                fmt_um(sm.max)
            ),
            None => format!(
                "{nx} \u{d7} {ny} nodes at {:.0} \u{b5}m \u{b7} no data",
                s * 1000.0
            ),
        };
        subtitle = if subtitle.is_empty() {
            stats
        } else {
            format!("{subtitle} \u{b7} {stats}")
        };
    }
    let mut y = sz.margin;
    let title_base = if opts.title.trim().is_empty() {
        None
    } else {
        y += ascent(sz.title_px);
        let b = y;
        y += 0.25 * sz.title_px;
        Some(b)
    };
    let sub_base = if subtitle.is_empty() {
        None
    } else {
        y += ascent(sz.sub_px);
        let b = y;
        y += 0.2 * sz.sub_px;
        Some(b)
    };
    // The spread indicator: "spread +X" and an arrow in a square box, top right; under the
    // title block when the title would run into it.
    let arrow_len = 2.6 * sz.label_px;
    let spread = opts.spread.as_ref().and_then(|(d, name)| {
        let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
        (len.is_finite() && len > 1e-9).then(|| {
            let u = [(d[0] / len) as f32, -(d[1] / len) as f32]; // y up in the world
            (u, format!("spread {}", name.replace('-', "\u{2212}")))
        })
    });
    let spread_w = spread.as_ref().map_or(0.0, |(_, t)| {
        annotate::text_width(sz.label_px, t) + 2.0 * sz.gap + arrow_len
    });
    let title_w = if opts.title.trim().is_empty() {
        0.0
    } else {
        annotate::text_width(sz.title_px, opts.title.trim())
    };
    let sub_w = annotate::text_width(sz.sub_px, &subtitle);
    // Wide enough for the title and subtitle too.
    let fig_w = plot_fig_w
        .max((2.0 * sz.margin + title_w.max(sub_w)).ceil())
        .min(16384.0);
    let mut header_h = y - sz.margin;
    let mut spread_top = sz.margin;
    if spread.is_some() {
        if sz.margin + title_w + 2.0 * sz.gap + spread_w > fig_w - sz.margin {
            spread_top = y + sz.gap;
            header_h += sz.gap + arrow_len;
        } else {
            header_h = header_h.max(arrow_len);
        }
    }
    // Room for the out-of-range triangles at the ends of the colour bar.
    let tri_h = (0.75 * sz.bar_w).round();
    // Above the plot: "Y (mm)" at the left, the colour-bar label at the right.
    let top =
        (sz.margin + header_h + 0.6 * sz.label_px + ascent(sz.label_px) + tri_h + sz.gap * 3.0)
            .ceil();
    let axis_h =
        sz.tick_len + sz.gap + ascent(sz.tick_px) + 0.6 * sz.label_px + ascent(sz.label_px);
    let legend_h = if no_data_text.is_empty() {
        0.0
    } else {
        2.0 + tri_h + 2.0 * sz.gap + (0.65 * sz.bar_w).round() + 0.3 * sz.tick_px
    };
    let bottom = (axis_h.max(legend_h) + sz.margin).ceil();
    let width = fig_w as u32;
    let height = (top + plot_h as f32 + bottom).ceil() as u32;
    let (px0, py0) = (left as u32, top as u32);
    let plot = Rect {
        x0: px0 as f32,
        y0: py0 as f32,
        x1: (px0 + plot_w) as f32,
        y1: (py0 + plot_h) as f32,
    };
    let bx0 = (plot.x1 + sz.bar_gap).round();
    let colorbar = Rect {
        x0: bx0,
        y0: plot.y0,
        x1: bx0 + sz.bar_w.trunc(),
        y1: plot.y1,
    };
    MapLayout {
        sz,
        nx,
        ny,
        summary,
        range_um: [lo_um, hi_um],
        world: [x_lo, x_hi, y_lo, y_hi],
        bar_ticks,
        y_label_w,
        no_data_text,
        subtitle,
        title_base,
        sub_base,
        spread,
        spread_top,
        arrow_len,
        tri_h,
        label_base: plot.y0 - 2.0 - tri_h - 2.0 * sz.gap,
        width,
        height,
        plot,
        colorbar,
    }
}

/// The map itself: the nearest node to each pixel centre, y up; no data as the checker.
fn paint_cells(rgba: &mut [u8], lay: &MapLayout, map: &Map2, scale: &ColorScale) {
    let (nx, ny, width) = (lay.nx, lay.ny, lay.width);
    let (px0, py0) = (lay.plot.x0 as u32, lay.plot.y0 as u32);
    let (plot_w, plot_h) = (lay.plot.width() as u32, lay.plot.height() as u32);
    let (sx, sy) = (nx as f32 / plot_w as f32, ny as f32 / plot_h as f32);
    for py in 0..plot_h {
        let j_from_top = (((py as f32 + 0.5) * sy) as usize).min(ny - 1);
        let j = ny - 1 - j_from_top;
        for px in 0..plot_w {
            let i = (((px as f32 + 0.5) * sx) as usize).min(nx - 1);
            let v = map.data.get(j * map.nx + i).copied().unwrap_or(f32::NAN);
            let c = if v.is_finite() {
                scale.color_of(v as f64 * 1000.0)
            } else {
                no_data_at(px, py)
            };
            put(rgba, width, px0 + px, py0 + py, c);
        }
    }
}

/// The colour strip beside the plot, its frame, out-of-range triangles, ticks and label, and
/// the no-data legend under it.
fn draw_colorbar(c: &mut Canvas<'_>, lay: &MapLayout, scale: &ColorScale, label: &str) {
    let (sz, plot, colorbar, tri_h) = (&lay.sz, lay.plot, lay.colorbar, lay.tri_h);
    let [lo_um, hi_um] = lay.range_um;
    let span_um = hi_um - lo_um;
    let (bx0, bx1) = (colorbar.x0 as u32, colorbar.x1 as u32);
    let (py0, plot_h) = (plot.y0 as u32, plot.height() as u32);
    let width = c.width;
    for py in 0..plot_h {
        let t = (plot_h as f32 - (py as f32 + 0.5)) / plot_h as f32;
        let col = scale.color_of(lo_um + t as f64 * span_um);
        for x in bx0..bx1 {
            put(c.rgba, width, x, py0 + py, col);
        }
    }
    frame(c, plot, FRAME);
    frame(c, colorbar, FRAME);

    // Values beyond the range: a triangle at that end of the bar in the end colour.
    if let Some(sm) = lay.summary {
        let (cx, hw) = (0.5 * (colorbar.x0 + colorbar.x1), 0.5 * sz.bar_w);
        if sm.max > hi_um {
            let col = scale.color_of(hi_um);
            let base = colorbar.y0 - 2.0;
            let pts = [[cx - hw, base], [cx + hw, base], [cx, base - tri_h]];
            annotate::fill_polygon(c, &pts, [col[0], col[1], col[2], 255]);
        }
        if sm.min < lo_um {
            let col = scale.color_of(lo_um);
            let base = colorbar.y1 + 2.0;
            let pts = [[cx - hw, base], [cx + hw, base], [cx, base + tri_h]];
            annotate::fill_polygon(c, &pts, [col[0], col[1], col[2], 255]);
        }
    }

    // Colour-bar ticks and labels.
    for (v, l) in &lay.bar_ticks {
        let ty = (plot.y1 - ((v - lo_um) / span_um) as f32 * plot_h as f32).round();
        annotate::fill_rect(
            c,
            colorbar.x1,
            ty - 0.5 * sz.stroke,
            colorbar.x1 + sz.tick_len,
            ty + 0.5 * sz.stroke,
            FRAME,
        );
        annotate::text(
            c,
            colorbar.x1 + sz.tick_len + sz.gap,
            ty + 0.5 * cap(sz.tick_px),
            sz.tick_px,
            INK,
            l,
        );
    }
    annotate::text(c, colorbar.x0, lay.label_base, sz.label_px, INK, label);

    // No-data legend under the colour bar.
    if !lay.no_data_text.is_empty() {
        let ly0 = (plot.y1 + 2.0 + tri_h + 2.0 * sz.gap).round();
        let ly1 = ly0 + (0.65 * sz.bar_w).round();
        for y in ly0 as u32..ly1 as u32 {
            for x in bx0..bx1 {
                let i = (y as usize * width as usize + x as usize) * 4;
                if let Some(p) = c.rgba.get_mut(i..i + 4) {
                    let col = no_data_at(x - bx0, y - ly0 as u32);
                    p[..3].copy_from_slice(&col);
                    p[3] = 255;
                }
            }
        }
        frame(
            c,
            Rect {
                x0: bx0 as f32,
                y0: ly0,
                x1: bx1 as f32,
                y1: ly1,
            },
            FRAME,
        );
        annotate::text(
            c,
            bx1 as f32 + sz.gap,
            0.5 * (ly0 + ly1) + 0.5 * cap(sz.tick_px),
            sz.tick_px,
            INK,
            &lay.no_data_text,
        );
    }
}

/// Axis ticks outside the frame, labels in mm, and the axis names.
fn draw_axes(c: &mut Canvas<'_>, lay: &MapLayout) {
    let (sz, plot) = (&lay.sz, lay.plot);
    let [x_lo, x_hi, y_lo, y_hi] = lay.world;
    let (plot_w, plot_h) = (plot.width() as u32, plot.height() as u32);
    let max_x_ticks = ((plot_w as f32 / (5.5 * sz.tick_px)).floor() as usize).clamp(2, 12);
    let max_y_ticks = ((plot_h as f32 / (2.8 * sz.tick_px)).floor() as usize).clamp(2, 12);
    let x_of = |xm: f64| plot.x0 + ((xm - x_lo) / (x_hi - x_lo)) as f32 * plot_w as f32;
    let y_of = |ym: f64| plot.y1 - ((ym - y_lo) / (y_hi - y_lo)) as f32 * plot_h as f32;
    let label_y = plot.y1 + 1.0 + sz.tick_len + sz.gap + ascent(sz.tick_px);
    for (v, l) in ticks_with_labels(x_lo, x_hi, max_x_ticks) {
        let tx = x_of(v).round();
        annotate::fill_rect(
            c,
            tx - 0.5 * sz.stroke,
            plot.y1 + 1.0,
            tx + 0.5 * sz.stroke,
            plot.y1 + 1.0 + sz.tick_len,
            FRAME,
        );
        let tw = annotate::text_width(sz.tick_px, &l);
        annotate::text(c, tx - 0.5 * tw, label_y, sz.tick_px, INK, &l);
    }
    for (v, l) in ticks_with_labels(y_lo, y_hi, max_y_ticks) {
        let ty = y_of(v).round();
        annotate::fill_rect(
            c,
            plot.x0 - 1.0 - sz.tick_len,
            ty - 0.5 * sz.stroke,
            plot.x0 - 1.0,
            ty + 0.5 * sz.stroke,
            FRAME,
        );
        let tw = annotate::text_width(sz.tick_px, &l);
        annotate::text(
            c,
            plot.x0 - 1.0 - sz.tick_len - sz.gap - tw,
            ty + 0.5 * cap(sz.tick_px),
            sz.tick_px,
            INK,
            &l,
        );
    }
    let xl = "X (mm)";
    let xw = annotate::text_width(sz.label_px, xl);
    annotate::text(
        c,
        plot.x0 + 0.5 * plot_w as f32 - 0.5 * xw,
        label_y + 0.6 * sz.label_px + ascent(sz.label_px),
        sz.label_px,
        INK,
        xl,
    );
    annotate::text(
        c,
        (plot.x0 - 1.0 - sz.tick_len - sz.gap - lay.y_label_w).max(sz.margin),
        lay.label_base,
        sz.label_px,
        INK,
        "Y (mm)",
    );
}

/// Title and subtitle top left; the spread label and arrow top right.
fn draw_header(c: &mut Canvas<'_>, lay: &MapLayout, opts: &MapOptions) {
    let (sz, arrow_len, width) = (&lay.sz, lay.arrow_len, lay.width);
    // Title block.
    if let Some(b) = lay.title_base {
        annotate::text(c, sz.margin, b, sz.title_px, INK, opts.title.trim());
    }
    if let Some(b) = lay.sub_base {
        annotate::text(c, sz.margin, b, sz.sub_px, INK_SOFT, &lay.subtitle);
    }

    // Spread direction, top right: the label, then the arrow in a square box.
    if let Some((u, text)) = &lay.spread {
        let box_r = width as f32 - sz.margin;
        let cx = box_r - 0.5 * arrow_len;
        let cy = lay.spread_top + 0.5 * arrow_len;
        let half = 0.5 * arrow_len;
        annotate::arrow(
            c,
            [cx - u[0] * half, cy - u[1] * half],
            [cx + u[0] * half, cy + u[1] * half],
            sz.stroke * 1.2,
            INK,
        );
        let tw = annotate::text_width(sz.label_px, text);
        annotate::text(
            c,
            box_r - arrow_len - sz.gap * 2.0 - tw,
            cy + 0.5 * cap(sz.label_px),
            sz.label_px,
            INK,
            text,
        );
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(nx: usize, ny: usize) -> Grid {
        Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.24,
            nx,
            ny,
        }
    }

    #[test]
    fn ticks_format_with_minus_sign() {
        assert_eq!(format_tick(-100.0, 50.0), "\u{2212}100");
        assert_eq!(format_tick(0.0, 50.0), "0");
        assert_eq!(format_tick(2.5, 0.5), "2.5");
        assert_eq!(fmt_um(-0.04), "0.0");
    }

    #[test]
    fn auto_range_rounds_out() {
        let r = auto_range(Some(Summary {
            min: 3.0,
            max: 187.0,
            mean: 90.0,
            nan_fraction: 0.0,
        }));
        assert!(
            r[0] <= 3.0 && r[1] >= 187.0 && r[1] - r[0] <= 250.0,
            "{r:?}"
        );
    }

    #[test]
    fn all_nan_map_draws() {
        let g = grid(10, 5);
        let m = Map2::nan(&g);
        let img = render_map(&m, &g, &MapOptions::default());
        let p = img.pixel(img.plot.x0 as u32 + 2, img.plot.y0 as u32 + 2);
        assert!(is_no_data([p[0], p[1], p[2]]));
    }

    #[test]
    fn small_width_is_clamped() {
        let g = grid(3, 3);
        let m = Map2::filled(3, 3, 0.0);
        let img = render_map(
            &m,
            &g,
            &MapOptions {
                width: 1,
                ..MapOptions::default()
            },
        );
        assert!(img.width >= 100 && img.rgba.len() == (img.width * img.height * 4) as usize);
    }
}
