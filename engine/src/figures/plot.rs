//! Small deterministic charts and 2-D map figures drawn with the annotation primitives
//! ([`crate::figures::annotate`]): line series, shaded bands, whisker plots, and colour-mapped grid
//! maps with markers. Enough for the statistics plots and the report, without a plotting
//! dependency.
//!
//! Pixel coordinates are x right, y down; data coordinates are whatever the chart holds
//! (layer numbers and micrometres for the statistics, millimetres for maps, y up).

use std::path::{Path, PathBuf};

use stereoct_ingest::{Grid, Map2};

use crate::figures::annotate::{self, Canvas};
use crate::figures::colormap::Colormap;

/// Why a figure (a plot or a map) could not be written. Every message names the file.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    #[error("{}: {source}", path.display())]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{}: {msg}", path.display())]
    Encode { path: PathBuf, msg: String },
}

impl PlotError {
    pub fn io(path: &Path, source: std::io::Error) -> PlotError {
        PlotError::Io {
            path: path.to_path_buf(),
            source,
        }
    }

    /// Writes straight RGBA8 as a PNG (see [`crate::figures::png::write_rgba`]).
    pub(crate) fn write_png(path: &Path, width: u32, height: u32, rgba: &[u8]) -> Result<(), Self> {
        crate::figures::png::write_rgba(path, width, height, rgba).map_err(|msg| {
            PlotError::Encode {
                path: path.to_path_buf(),
                msg,
            }
        })
    }
}

pub const TEXT: [u8; 4] = [33, 37, 41, 255];
pub const MUTED: [u8; 4] = [96, 103, 112, 255];
const GRID_LINE: [u8; 4] = [225, 228, 232, 255];
const AXIS: [u8; 4] = [150, 155, 162, 255];
const NO_DATA: [u8; 4] = [205, 208, 212, 255];

/// An RGBA8 picture.
#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub rgba: Vec<u8>,
}

impl Image {
    /// An image filled with `bg`.
    pub fn new(width: u32, height: u32, bg: [u8; 4]) -> Image {
        let n = width as usize * height as usize;
        let mut rgba = Vec::with_capacity(n * 4);
        for _ in 0..n {
            rgba.extend_from_slice(&bg);
        }
        Image {
            width,
            height,
            rgba,
        }
    }

    pub fn canvas(&mut self) -> Canvas<'_> {
        Canvas {
            width: self.width,
            height: self.height,
            rgba: &mut self.rgba,
        }
    }

    /// Writes the image as PNG through a temporary name (no partial file on failure).
    pub fn save_png(&self, path: &Path) -> Result<(), PlotError> {
        PlotError::write_png(path, self.width, self.height, &self.rgba)
    }
}

/// A line through points (NaN y breaks the line).
#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub label: String,
    pub color: [u8; 4],
    pub points: Vec<(f64, f64)>,
    pub width: f32,
    pub dashed: bool,
    pub markers: bool,
}

impl Series {
    pub fn line(label: impl Into<String>, color: [u8; 4], points: Vec<(f64, f64)>) -> Series {
        Series {
            label: label.into(),
            color,
            points,
            width: 2.0,
            dashed: false,
            markers: false,
        }
    }

    pub fn dashed(mut self) -> Series {
        self.dashed = true;
        self
    }

    pub fn with_markers(mut self) -> Series {
        self.markers = true;
        self
    }
}

/// A shaded band between `lo` and `hi`: points `(x, lo, hi)`.
#[derive(Debug, Clone, PartialEq)]
pub struct Band {
    pub label: String,
    pub color: [u8; 4],
    pub points: Vec<(f64, f64, f64)>,
}

/// Means with whiskers: points `(x, mean, lo, hi)`, drawn `offset` x units to the side.
#[derive(Debug, Clone, PartialEq)]
pub struct Whiskers {
    pub label: String,
    pub color: [u8; 4],
    pub points: Vec<(f64, f64, f64, f64)>,
    pub offset: f64,
}

/// One panel: title, axes, and what is drawn in it.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Chart {
    pub title: String,
    pub subtitle: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    pub bands: Vec<Band>,
    pub whiskers: Vec<Whiskers>,
    /// Thin dashed horizontal reference lines.
    pub hlines: Vec<(f64, [u8; 4])>,
    /// Ticks on whole numbers only (layer axes).
    pub integer_x: bool,
}

/// A tick label with as many decimals as the step needs and a real minus sign.
pub fn tick_label(v: f64, step: f64) -> String {
    annotate::fixed(v, annotate::step_decimals(step))
}

fn extend(r: &mut [f64; 2], v: f64) {
    if v.is_finite() {
        r[0] = r[0].min(v);
        r[1] = r[1].max(v);
    }
}

fn ranges(chart: &Chart) -> ([f64; 2], [f64; 2]) {
    let mut x = [f64::INFINITY, f64::NEG_INFINITY];
    let mut y = [f64::INFINITY, f64::NEG_INFINITY];
    for s in &chart.series {
        for &(a, b) in &s.points {
            if b.is_finite() {
                extend(&mut x, a);
                extend(&mut y, b);
            }
        }
    }
    for b in &chart.bands {
        for &(a, lo, hi) in &b.points {
            if lo.is_finite() && hi.is_finite() {
                extend(&mut x, a);
                extend(&mut y, lo);
                extend(&mut y, hi);
            }
        }
    }
    for w in &chart.whiskers {
        for &(a, m, lo, hi) in &w.points {
            if m.is_finite() {
                extend(&mut x, a + w.offset);
                extend(&mut y, m);
                extend(&mut y, lo);
                extend(&mut y, hi);
            }
        }
    }
    for &(v, _) in &chart.hlines {
        extend(&mut y, v);
    }
    if !x[0].is_finite() {
        x = [0.0, 1.0];
    }
    if !y[0].is_finite() {
        y = [0.0, 1.0];
    }
    if chart.integer_x {
        x = [x[0].round() - 0.6, x[1].round() + 0.6];
    } else if x[1] - x[0] < 1e-9 {
        x = [x[0] - 0.5, x[1] + 0.5];
    }
    let span = (y[1] - y[0]).max(1e-6 * y[0].abs().max(1.0));
    let span = if span < 1e-9 { 1.0 } else { span };
    y = [y[0] - 0.06 * span, y[1] + 0.06 * span];
    (x, y)
}

fn step_of(ticks: &[f64]) -> f64 {
    if ticks.len() >= 2 {
        ticks[1] - ticks[0]
    } else {
        1.0
    }
}

/// Draws one chart into the pixel rectangle `[x0, y0, x1, y1]`.
pub fn draw_chart(c: &mut Canvas<'_>, rect: [f32; 4], chart: &Chart) {
    let [rx0, ry0, rx1, ry1] = rect;
    annotate::text(c, rx0 + 16.0, ry0 + 26.0, 19.0, TEXT, &chart.title);
    annotate::text(c, rx0 + 16.0, ry0 + 46.0, 13.0, MUTED, &chart.subtitle);
    // Plot area.
    let (px0, py0, px1, py1) = (rx0 + 78.0, ry0 + 82.0, rx1 - 24.0, ry1 - 52.0);
    if px1 - px0 < 20.0 || py1 - py0 < 20.0 {
        return;
    }
    annotate::text(c, rx0 + 16.0, py0 - 12.0, 13.0, MUTED, &chart.y_label);
    let (xr, yr) = ranges(chart);
    let sx = |x: f64| px0 + ((x - xr[0]) / (xr[1] - xr[0])) as f32 * (px1 - px0);
    let sy = |y: f64| py1 - ((y - yr[0]) / (yr[1] - yr[0])) as f32 * (py1 - py0);

    // Grid and ticks.
    let max_y_ticks = (((py1 - py0) / 42.0) as usize).clamp(2, 10);
    let yt = annotate::nice_ticks(yr[0], yr[1], max_y_ticks);
    let ystep = step_of(&yt);
    for &t in &yt {
        let y = sy(t).round() + 0.5;
        annotate::line(c, [px0, y], [px1, y], 1.0, GRID_LINE);
        let s = tick_label(t, ystep);
        let w = annotate::text_width(12.0, &s);
        annotate::text(c, px0 - 8.0 - w, y + 4.0, 12.0, MUTED, &s);
    }
    let max_x_ticks = (((px1 - px0) / 64.0) as usize).clamp(2, 16);
    let mut xt = annotate::nice_ticks(xr[0], xr[1], max_x_ticks);
    if chart.integer_x {
        xt.retain(|t| (t - t.round()).abs() < 1e-9);
    }
    let xstep = step_of(&xt).max(if chart.integer_x { 1.0 } else { 0.0 });
    for &t in &xt {
        let x = sx(t).round() + 0.5;
        annotate::line(c, [x, py1], [x, py1 + 5.0], 1.0, AXIS);
        let s = tick_label(t, xstep);
        let w = annotate::text_width(12.0, &s);
        annotate::text(c, x - 0.5 * w, py1 + 20.0, 12.0, MUTED, &s);
    }
    let w = annotate::text_width(13.0, &chart.x_label);
    annotate::text(
        c,
        0.5 * (px0 + px1) - 0.5 * w,
        py1 + 40.0,
        13.0,
        MUTED,
        &chart.x_label,
    );

    // Bands, column by column so adjacent segments never blend twice.
    for b in &chart.bands {
        for pair in b.points.windows(2) {
            let ((xa, la, ha), (xb, lb, hb)) = (pair[0], pair[1]);
            if !(la.is_finite() && ha.is_finite() && lb.is_finite() && hb.is_finite()) {
                continue;
            }
            let (ca, cb) = (sx(xa).round() as i64, sx(xb).round() as i64);
            for col in ca..cb {
                let f = if cb > ca {
                    (col - ca) as f64 / (cb - ca) as f64
                } else {
                    0.0
                };
                let lo = la + (lb - la) * f;
                let hi = ha + (hb - ha) * f;
                annotate::fill_rect(c, col as f32, sy(hi), col as f32 + 1.0, sy(lo), b.color);
            }
        }
    }
    for &(v, color) in &chart.hlines {
        let y = sy(v).round() + 0.5;
        annotate::dashed_line(c, [px0, y], [px1, y], 1.2, color);
    }
    // Axes frame (left and bottom).
    annotate::line(c, [px0 + 0.5, py0], [px0 + 0.5, py1 + 0.5], 1.0, AXIS);
    annotate::line(c, [px0, py1 + 0.5], [px1, py1 + 0.5], 1.0, AXIS);

    for w in &chart.whiskers {
        for &(x, m, lo, hi) in &w.points {
            if !(m.is_finite() && lo.is_finite() && hi.is_finite()) {
                continue;
            }
            let xp = sx(x + w.offset);
            let cap = 4.0;
            annotate::line(c, [xp, sy(lo)], [xp, sy(hi)], 1.6, w.color);
            annotate::line(c, [xp - cap, sy(lo)], [xp + cap, sy(lo)], 1.6, w.color);
            annotate::line(c, [xp - cap, sy(hi)], [xp + cap, sy(hi)], 1.6, w.color);
            annotate::line(c, [xp, sy(m)], [xp, sy(m)], 7.5, [255, 255, 255, 255]);
            annotate::line(c, [xp, sy(m)], [xp, sy(m)], 6.0, w.color);
        }
    }
    for s in &chart.series {
        for pair in s.points.windows(2) {
            let ((xa, ya), (xb, yb)) = (pair[0], pair[1]);
            if !(ya.is_finite() && yb.is_finite()) {
                continue;
            }
            let (a, b) = ([sx(xa), sy(ya)], [sx(xb), sy(yb)]);
            if s.dashed {
                annotate::dashed_line(c, a, b, s.width, s.color);
            } else {
                annotate::line(c, a, b, s.width, s.color);
            }
        }
        if s.markers {
            for &(x, y) in &s.points {
                if y.is_finite() {
                    let p = [sx(x), sy(y)];
                    annotate::line(c, p, p, 7.5, [255, 255, 255, 255]);
                    annotate::line(c, p, p, 6.0, s.color);
                }
            }
        }
    }

    // Legend: right-aligned on the line above the plot area.
    let mut entries: Vec<(&str, [u8; 4], u8)> = Vec::new();
    for b in &chart.bands {
        entries.push((&b.label, b.color, 0));
    }
    for s in &chart.series {
        entries.push((&s.label, s.color, if s.dashed { 2 } else { 1 }));
    }
    for w in &chart.whiskers {
        entries.push((&w.label, w.color, 3));
    }
    let mut x = px1;
    let y = py0 - 16.0;
    for &(label, color, kind) in entries.iter().rev() {
        let tw = annotate::text_width(12.0, label);
        x -= tw;
        annotate::text(c, x, y + 4.0, 12.0, TEXT, label);
        x -= 26.0;
        match kind {
            0 => {
                let solid = [
                    color[0],
                    color[1],
                    color[2],
                    color[3].saturating_mul(2).max(70),
                ];
                annotate::fill_rect(c, x, y - 6.0, x + 20.0, y + 5.0, solid);
            }
            1 => annotate::line(c, [x, y], [x + 20.0, y], 2.0, color),
            2 => annotate::dashed_line(c, [x, y], [x + 20.0, y], 2.0, color),
            _ => {
                annotate::line(c, [x + 10.0, y - 6.0], [x + 10.0, y + 6.0], 1.6, color);
                annotate::line(c, [x + 10.0, y], [x + 10.0, y], 6.0, color);
            }
        }
        x -= 18.0;
    }
}

/// Charts stacked vertically in one white image.
pub fn charts_image(charts: &[Chart], width: u32, height: u32) -> Image {
    let mut img = Image::new(width, height, [255, 255, 255, 255]);
    let n = charts.len().max(1) as f32;
    let h = height as f32 / n;
    let mut c = img.canvas();
    for (k, chart) in charts.iter().enumerate() {
        let y0 = k as f32 * h;
        draw_chart(&mut c, [0.0, y0, width as f32, y0 + h], chart);
    }
    img
}

// ---------------------------------------------------------------------------------------------
// Maps

/// A place marked on a map: a box (or a point when `bbox_mm` is `None`) and a label.
#[derive(Debug, Clone, PartialEq)]
pub struct Marker {
    pub x_mm: f64,
    pub y_mm: f64,
    /// `[x0, x1, y0, y1]` in mm.
    pub bbox_mm: Option<[f64; 4]>,
    pub label: String,
    pub color: [u8; 4],
}

/// A colour-mapped grid map with axes in mm, a colour bar, and markers.
#[derive(Debug, Clone)]
pub struct MapFigure<'a> {
    pub title: String,
    pub subtitle: String,
    /// Values in the units of `range` (NaN = no data).
    pub map: &'a Map2,
    pub grid: Grid,
    pub colormap: Colormap,
    /// Values at the ends of the colour map.
    pub range: [f64; 2],
    pub colorbar_label: String,
    pub markers: Vec<Marker>,
    /// Values below this are drawn in a neutral light grey (e.g. "always within tolerance").
    pub neutral_below: Option<f64>,
}

fn rgba_of(c: [f32; 3]) -> [u8; 4] {
    [
        (c[0] * 255.0).round().clamp(0.0, 255.0) as u8,
        (c[1] * 255.0).round().clamp(0.0, 255.0) as u8,
        (c[2] * 255.0).round().clamp(0.0, 255.0) as u8,
        255,
    ]
}

/// Where the map's node area lands in the picture.
#[derive(Debug, Clone, Copy)]
struct MapFrame {
    x0: f32,
    y0: f32,
    /// Pixels per grid node.
    s: f32,
    ny: usize,
    grid: Grid,
}

impl MapFrame {
    fn px(&self, x_mm: f64) -> f32 {
        self.x0 + ((x_mm - self.grid.origin_mm[0]) / self.grid.spacing_mm + 0.5) as f32 * self.s
    }

    fn py(&self, y_mm: f64) -> f32 {
        let j = (y_mm - self.grid.origin_mm[1]) / self.grid.spacing_mm;
        self.y0 + (self.ny as f64 - 0.5 - j) as f32 * self.s
    }
}

/// How millimetres map to pixels on a drawn map (y up in mm, down in pixels).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MmToPx {
    /// The pixel of `corner_mm` (the lower-left corner of the map's cells).
    pub origin_px: [f32; 2],
    pub corner_mm: [f64; 2],
    pub px_per_mm: f32,
    /// Markers stay inside `[x0, y0, x1, y1]`.
    pub clip: [f32; 4],
}

impl MmToPx {
    pub fn px(&self, x_mm: f64) -> f32 {
        self.origin_px[0] + (x_mm - self.corner_mm[0]) as f32 * self.px_per_mm
    }

    pub fn py(&self, y_mm: f64) -> f32 {
        self.origin_px[1] - (y_mm - self.corner_mm[1]) as f32 * self.px_per_mm
    }
}

/// Draws markers: a haloed box around each (or a small square at a point) and its label on
/// a white tab beside it.
pub fn draw_markers(c: &mut Canvas<'_>, at: &MmToPx, markers: &[Marker]) {
    let [mx0, my0, mx1, my1] = at.clip;
    let mut boxes = Vec::new();
    for m in markers {
        let (x, y) = (at.px(m.x_mm), at.py(m.y_mm));
        let (bx0, by0, bx1, by1) = match m.bbox_mm {
            Some([a, b, c0, d]) => {
                let pad = 3.0;
                (
                    at.px(a) - pad,
                    at.py(d) - pad,
                    at.px(b) + pad,
                    at.py(c0) + pad,
                )
            }
            None => (x - 7.0, y - 7.0, x + 7.0, y + 7.0),
        };
        let (bx0, bx1) = (bx0.max(mx0 + 1.0), bx1.min(mx1 - 1.0));
        let (by0, by1) = (by0.max(my0 + 1.0), by1.min(my1 - 1.0));
        boxes.push((bx1 > bx0 && by1 > by0).then_some([bx0, by0, bx1, by1]));
    }
    for (m, b) in markers.iter().zip(&boxes) {
        let Some([bx0, by0, bx1, by1]) = *b else {
            continue;
        };
        for (a, b) in [
            ([bx0, by0], [bx1, by0]),
            ([bx1, by0], [bx1, by1]),
            ([bx1, by1], [bx0, by1]),
            ([bx0, by1], [bx0, by0]),
        ] {
            annotate::line(c, a, b, 4.0, [255, 255, 255, 210]);
            annotate::line(c, a, b, 2.0, m.color);
        }
    }
    // Labels on white tabs beside their boxes, placed where they cover no other label and,
    // where possible, no other small box.
    let small: Vec<[f32; 4]> = boxes
        .iter()
        .flatten()
        .filter(|b| (b[2] - b[0]) < 0.5 * (mx1 - mx0))
        .copied()
        .collect();
    let mut placed: Vec<[f32; 4]> = Vec::new();
    let hits =
        |r: &[f32; 4], o: &[f32; 4]| r[0] < o[2] && o[0] < r[2] && r[1] < o[3] && o[1] < r[3];
    for (m, b) in markers.iter().zip(&boxes) {
        let Some([bx0, by0, bx1, by1]) = *b else {
            continue;
        };
        if m.label.is_empty() {
            continue;
        }
        let tw = annotate::text_width(12.0, &m.label);
        let (w, h) = (tw + 8.0, 17.0);
        let inside = |r: [f32; 4]| {
            r[0] >= mx0 + 2.0 && r[2] <= mx1 - 2.0 && r[1] >= my0 + 2.0 && r[3] <= my1 - 2.0
        };
        let candidates = [
            [bx1 + 4.0, by0, bx1 + 4.0 + w, by0 + h],
            [bx0 - 4.0 - w, by0, bx0 - 4.0, by0 + h],
            [bx0, by0 - 4.0 - h, bx0 + w, by0 - 4.0],
            [bx0, by1 + 4.0, bx0 + w, by1 + 4.0 + h],
            [bx1 + 4.0, by1 - h, bx1 + 4.0 + w, by1],
            [bx0 - 4.0 - w, by1 - h, bx0 - 4.0, by1],
        ];
        let free = |r: &[f32; 4], strict: bool| {
            inside(*r)
                && !placed.iter().any(|p| hits(r, p))
                && (!strict || !small.iter().any(|s| hits(r, s)))
        };
        let r = candidates
            .iter()
            .find(|r| free(r, true))
            .or_else(|| candidates.iter().find(|r| free(r, false)))
            .copied()
            .unwrap_or_else(|| {
                let x = (bx1 + 4.0).min(mx1 - 2.0 - w).max(mx0 + 2.0);
                let y = by0.clamp(my0 + 2.0, my1 - 2.0 - h);
                [x, y, x + w, y + h]
            });
        annotate::fill_rect(c, r[0], r[1], r[2], r[3], [255, 255, 255, 230]);
        annotate::text(c, r[0] + 4.0, r[3] - 4.5, 12.0, m.color, &m.label);
        placed.push(r);
    }
}

/// Draws a map figure `width` pixels wide (the height follows the grid's aspect).
pub fn map_image(fig: &MapFigure<'_>, width: u32) -> Image {
    let (nx, ny) = (fig.map.nx.max(1), fig.map.ny.max(1));
    let (left, right, top, bottom) = (70.0f32, 150.0f32, 84.0f32, 56.0f32);
    let s = ((width as f32 - left - right) / nx as f32).max(0.25);
    let map_h = s * ny as f32;
    let height = (top + map_h + bottom).ceil() as u32;
    let mut img = Image::new(width, height, [255, 255, 255, 255]);
    let frame = MapFrame {
        x0: left,
        y0: top,
        s,
        ny,
        grid: fig.grid,
    };
    let [lo, hi] = fig.range;
    let span = if hi > lo { hi - lo } else { 1.0 };
    let table = fig.colormap.table();
    // Pixels of the map area, nearest node.
    let (ix0, iy0) = (left as u32, top as u32);
    let (ix1, iy1) = ((left + s * nx as f32) as u32, (top + map_h) as u32);
    for py in iy0..iy1.min(height) {
        let j_from_top = (((py as f32 + 0.5) - top) / s) as usize;
        let j = ny - 1 - j_from_top.min(ny - 1);
        for px in ix0..ix1.min(width) {
            let i = ((((px as f32 + 0.5) - left) / s) as usize).min(nx - 1);
            let v = fig
                .map
                .data
                .get(j * fig.map.nx + i)
                .copied()
                .unwrap_or(f32::NAN) as f64;
            let rgba = if !v.is_finite() {
                NO_DATA
            } else if fig.neutral_below.is_some_and(|t| v <= t) {
                [238, 240, 243, 255]
            } else {
                let t = ((v - lo) / span).clamp(0.0, 1.0);
                rgba_of(table[(t * 255.0).round() as usize])
            };
            let k = (py as usize * width as usize + px as usize) * 4;
            if let Some(p) = img.rgba.get_mut(k..k + 4) {
                p.copy_from_slice(&rgba);
            }
        }
    }
    let mut c = img.canvas();
    annotate::text(&mut c, 16.0, 26.0, 19.0, TEXT, &fig.title);
    annotate::text(&mut c, 16.0, 47.0, 13.0, MUTED, &fig.subtitle);
    let (mx0, my0, mx1, my1) = (left, top, left + s * nx as f32, top + map_h);
    // Frame and axes in mm.
    for (a, b) in [
        ([mx0, my0], [mx1, my0]),
        ([mx1, my0], [mx1, my1]),
        ([mx1, my1], [mx0, my1]),
        ([mx0, my1], [mx0, my0]),
    ] {
        annotate::line(&mut c, a, b, 1.0, AXIS);
    }
    let b = fig.grid.node_bounds_mm();
    let xt = annotate::nice_ticks(b[0], b[1], (((mx1 - mx0) / 70.0) as usize).clamp(2, 14));
    for &t in &xt {
        let x = frame.px(t);
        annotate::line(&mut c, [x, my1], [x, my1 + 5.0], 1.0, AXIS);
        let l = tick_label(t, step_of(&xt));
        let w = annotate::text_width(12.0, &l);
        annotate::text(&mut c, x - 0.5 * w, my1 + 19.0, 12.0, MUTED, &l);
    }
    let yt = annotate::nice_ticks(b[2], b[3], (((my1 - my0) / 50.0) as usize).clamp(2, 12));
    for &t in &yt {
        let y = frame.py(t);
        annotate::line(&mut c, [mx0 - 5.0, y], [mx0, y], 1.0, AXIS);
        let l = tick_label(t, step_of(&yt));
        let w = annotate::text_width(12.0, &l);
        annotate::text(&mut c, mx0 - 9.0 - w, y + 4.0, 12.0, MUTED, &l);
    }
    let xl = "X (mm)";
    let w = annotate::text_width(13.0, xl);
    annotate::text(
        &mut c,
        0.5 * (mx0 + mx1) - 0.5 * w,
        my1 + 40.0,
        13.0,
        MUTED,
        xl,
    );
    annotate::text(&mut c, 16.0, my0 - 6.0, 13.0, MUTED, "Y (mm)");

    // Colour bar.
    let (cx0, cx1) = (mx1 + 22.0, mx1 + 40.0);
    let (cy0, cy1) = (my0 + 18.0, my1);
    if cy1 - cy0 > 20.0 {
        let n = (cy1 - cy0).round() as i64;
        for k in 0..n {
            let t = 1.0 - (k as f64 + 0.5) / n as f64;
            let v = lo + t * span;
            let rgba = if fig.neutral_below.is_some_and(|th| v <= th) {
                [238, 240, 243, 255]
            } else {
                rgba_of(table[(t * 255.0).round().clamp(0.0, 255.0) as usize])
            };
            annotate::fill_rect(&mut c, cx0, cy0 + k as f32, cx1, cy0 + k as f32 + 1.0, rgba);
        }
        annotate::line(&mut c, [cx0, cy0], [cx1, cy0], 1.0, AXIS);
        annotate::line(&mut c, [cx0, cy1], [cx1, cy1], 1.0, AXIS);
        let ct = annotate::nice_ticks(lo, lo + span, (((cy1 - cy0) / 40.0) as usize).clamp(2, 10));
        for &t in &ct {
            let y = cy1 - ((t - lo) / span) as f32 * (cy1 - cy0);
            annotate::line(&mut c, [cx1, y], [cx1 + 4.0, y], 1.0, AXIS);
            annotate::text(
                &mut c,
                cx1 + 7.0,
                y + 4.0,
                12.0,
                MUTED,
                &tick_label(t, step_of(&ct)),
            );
        }
        let lw = annotate::text_width(12.0, &fig.colorbar_label);
        let lx = (width as f32 - lw - 10.0).min(cx0).max(mx1 + 4.0);
        annotate::text(&mut c, lx, cy0 - 8.0, 12.0, TEXT, &fig.colorbar_label);
    }

    let place = MmToPx {
        origin_px: [frame.x0, frame.y0 + map_h],
        corner_mm: [
            fig.grid.origin_mm[0] - 0.5 * fig.grid.spacing_mm,
            fig.grid.origin_mm[1] - 0.5 * fig.grid.spacing_mm,
        ],
        px_per_mm: s / fig.grid.spacing_mm as f32,
        clip: [mx0, my0, mx1, my1],
    };
    draw_markers(&mut c, &place, &fig.markers);
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tick_labels() {
        assert_eq!(tick_label(-20.0, 10.0), "\u{2212}20");
        assert_eq!(tick_label(0.5, 0.5), "0.5");
        assert_eq!(tick_label(-0.0, 1.0), "0");
    }

    #[test]
    fn chart_draws_deterministically() {
        let chart = Chart {
            title: "t".into(),
            series: vec![Series::line(
                "a",
                [0, 0, 255, 255],
                vec![(1.0, 1.0), (2.0, 3.0), (3.0, f64::NAN)],
            )],
            integer_x: true,
            ..Chart::default()
        };
        let a = charts_image(std::slice::from_ref(&chart), 300, 200);
        let b = charts_image(&[chart], 300, 200);
        assert_eq!(a, b);
        assert!(a.rgba.chunks(4).any(|p| p[2] > 200 && p[0] < 60));
    }

    #[test]
    fn map_has_grid_aspect() {
        let grid = Grid {
            origin_mm: [0.0, 0.0],
            spacing_mm: 0.24,
            nx: 100,
            ny: 50,
        };
        let map = Map2::filled(100, 50, 1.0);
        let fig = MapFigure {
            title: "m".into(),
            subtitle: String::new(),
            map: &map,
            grid,
            colormap: Colormap::Viridis,
            range: [0.0, 2.0],
            colorbar_label: "v".into(),
            markers: vec![],
            neutral_below: None,
        };
        let img = map_image(&fig, 600);
        assert_eq!(img.width, 600);
        // 380 px across 100 nodes -> 3.8 px a node, 190 px for 50 rows, plus margins.
        assert_eq!(img.height, 84 + 190 + 56);
    }
}
