//! Annotations drawn into a rendered RGBA image: title, colour bar, scale bar, axis triad and
//! spread-direction arrow, plus the small drawing primitives they are made of.
//!
//! Everything is plain data in, pixels out, single threaded and deterministic: the same
//! inputs give the same bytes. Lines, dashes, polygons, circles and text halos are paths
//! rasterised by `tiny-skia`; text uses DejaVu Sans (bundled in `engine/assets/`, Bitstream
//! Vera / DejaVu license in `engine/assets/LICENSE-DejaVu.txt`), shaped and rasterised with
//! `ab_glyph`.
//!
//! Coordinates are pixels, x right, y down, with pixel `(i, j)` covering `[i, i+1) x [j, j+1)`;
//! so an integer-aligned rectangle covers whole pixels exactly. Colours are straight
//! (non-premultiplied) RGBA8 and are alpha-blended "over" what is there.

use std::collections::HashMap;
use std::sync::{Arc, LazyLock, Mutex};

use ab_glyph::{Font, FontRef, GlyphId, OutlineCurve, PxScale, ScaleFont, point};
use tiny_skia::{
    FillRule, LineCap, LineJoin, Mask, Path, PathBuilder, Stroke, StrokeDash, Transform,
};

/// DejaVu Sans 2.37.
static FONT_BYTES: &[u8] = include_bytes!("../../assets/DejaVuSans.ttf");

/// Capital height of DejaVu Sans as a fraction of the em (1493 / 2048 font units).
const CAP_HEIGHT_EM: f32 = 1493.0 / 2048.0;

fn font() -> Option<FontRef<'static>> {
    FontRef::try_from_slice(FONT_BYTES).ok()
}

/// An image to draw into: straight RGBA8, row-major, `width * height * 4` bytes.
/// Drawing never reads or writes outside the image (nor past the end of a short buffer).
#[derive(Debug)]
pub struct Canvas<'a> {
    pub width: u32,
    pub height: u32,
    pub rgba: &'a mut [u8],
}

impl Canvas<'_> {
    /// Blends `rgba` with extra coverage `cov` (0..1) over pixel `(x, y)`.
    fn blend(&mut self, x: i64, y: i64, rgba: [u8; 4], cov: f32) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let sa = rgba[3] as f32 / 255.0 * cov.clamp(0.0, 1.0);
        if sa <= 0.0 {
            return;
        }
        let i = (y as usize * self.width as usize + x as usize) * 4;
        let Some(px) = self.rgba.get_mut(i..i + 4) else {
            return;
        };
        let da = px[3] as f32 / 255.0;
        let oa = sa + da * (1.0 - sa);
        if oa <= 0.0 {
            return;
        }
        for ch in 0..3 {
            let v = (rgba[ch] as f32 * sa + px[ch] as f32 * da * (1.0 - sa)) / oa;
            px[ch] = v.round().clamp(0.0, 255.0) as u8;
        }
        px[3] = (oa * 255.0).round().clamp(0.0, 255.0) as u8;
    }
}

impl Canvas<'_> {
    /// Blends `rgba` over the union of `paths`, with tiny-skia's anti-aliased coverage.
    fn fill_paths<'p>(&mut self, paths: impl IntoIterator<Item = &'p Path>, rgba: [u8; 4]) {
        if let Some(cov) = path_coverage(paths, self.width, self.height) {
            blit(self, &cov, rgba);
        }
    }
}

/// The coverage of the union of `paths` on a `width x height` canvas. It goes through a
/// mask over the paths' bounds, not a tiny-skia pixmap, because canvases hold straight (not
/// premultiplied) RGBA and blend by [`Canvas::blend`].
fn path_coverage<'p>(
    paths: impl IntoIterator<Item = &'p Path>,
    width: u32,
    height: u32,
) -> Option<Coverage> {
    let paths: Vec<&Path> = paths.into_iter().collect();
    let (mut l, mut t, mut r, mut b) = (f32::MAX, f32::MAX, f32::MIN, f32::MIN);
    for p in &paths {
        let bb = p.bounds();
        (l, t, r, b) = (
            l.min(bb.left()),
            t.min(bb.top()),
            r.max(bb.right()),
            b.max(bb.bottom()),
        );
    }
    if !(l.is_finite() && t.is_finite() && r.is_finite() && b.is_finite()) {
        return None;
    }
    let x0 = (l.floor() as i64 - 1).clamp(0, width as i64);
    let y0 = (t.floor() as i64 - 1).clamp(0, height as i64);
    let x1 = (r.ceil() as i64 + 1).clamp(0, width as i64);
    let y1 = (b.ceil() as i64 + 1).clamp(0, height as i64);
    let mut mask = Mask::new((x1 - x0) as u32, (y1 - y0) as u32)?;
    let shift = Transform::from_translate(-x0 as f32, -y0 as f32);
    for p in &paths {
        mask.fill_path(p, FillRule::Winding, true, shift);
    }
    Some(Coverage {
        x0,
        y0,
        w: mask.width() as usize,
        h: mask.height() as usize,
        a: mask.data().iter().map(|&a| a as f32 / 255.0).collect(),
    })
}

// ---------------------------------------------------------------------------------------------
// Text

/// Font metrics for size `px` (the `ab_glyph` pixel scale: ascent minus descent, so a line
/// of text is about `px` tall).
#[derive(Debug, Clone, Copy)]
struct Metrics {
    ascent: f32,
    descent: f32,
    cap: f32,
}

fn metrics(px: f32) -> Metrics {
    let Some(f) = font() else {
        return Metrics {
            ascent: 0.8 * px,
            descent: -0.2 * px,
            cap: 0.63 * px,
        };
    };
    let s = f.as_scaled(PxScale::from(px));
    let em = f.units_per_em().unwrap_or(2048.0) * s.v_scale_factor();
    Metrics {
        ascent: s.ascent(),
        descent: s.descent(),
        cap: CAP_HEIGHT_EM * em,
    }
}

/// Glyph ids and pen positions (x offsets from the start) of a single line, and its advance.
fn shape<F: Font>(f: &F, px: f32, s: &str) -> (Vec<(GlyphId, f32)>, f32) {
    let sf = f.as_scaled(PxScale::from(px));
    let mut caret = 0.0f32;
    let mut prev: Option<GlyphId> = None;
    let mut out = Vec::with_capacity(s.len());
    for ch in s.chars().filter(|c| !c.is_control()) {
        let id = f.glyph_id(ch);
        if let Some(p) = prev {
            caret += sf.kern(p, id);
        }
        out.push((id, caret));
        caret += sf.h_advance(id);
        prev = Some(id);
    }
    (out, caret)
}

/// Advance width in pixels of `s` at size `px` (what [`text`] moves the pen by).
pub fn text_width(px: f32, s: &str) -> f32 {
    if !(px.is_finite() && px > 0.0) {
        return 0.0;
    }
    match font() {
        Some(f) => shape(&f, px, s).1,
        None => 0.0,
    }
}

/// A glyph-coverage raster: `w x h` values in 0..1 whose top-left pixel is `(x0, y0)`.
struct Coverage {
    x0: i64,
    y0: i64,
    w: usize,
    h: usize,
    a: Vec<f32>,
}

fn rasterize(x: f32, y: f32, px: f32, s: &str) -> Option<Coverage> {
    if !(px.is_finite() && px > 0.0 && x.is_finite() && y.is_finite()) {
        return None;
    }
    let f = font()?;
    let (glyphs, _) = shape(&f, px, s);
    let outlined: Vec<_> = glyphs
        .into_iter()
        .filter_map(|(id, dx)| f.outline_glyph(id.with_scale_and_position(px, point(x + dx, y))))
        .collect();
    let first = outlined.first()?.px_bounds();
    let (mut x0, mut y0, mut x1, mut y1) = (first.min.x, first.min.y, first.max.x, first.max.y);
    for g in &outlined {
        let b = g.px_bounds();
        x0 = x0.min(b.min.x);
        y0 = y0.min(b.min.y);
        x1 = x1.max(b.max.x);
        y1 = y1.max(b.max.y);
    }
    let (bx0, by0) = (x0.floor() as i64, y0.floor() as i64);
    let w = (x1.ceil() as i64 - bx0).max(0) as usize;
    let h = (y1.ceil() as i64 - by0).max(0) as usize;
    if w == 0 || h == 0 || w.saturating_mul(h) > 1 << 26 {
        return None;
    }
    let mut a = vec![0.0f32; w * h];
    for g in &outlined {
        let b = g.px_bounds();
        let (gx0, gy0) = (b.min.x as i64 - bx0, b.min.y as i64 - by0);
        g.draw(|gx, gy, c| {
            let (cx, cy) = (gx0 + gx as i64, gy0 + gy as i64);
            if cx >= 0 && cy >= 0 && (cx as usize) < w && (cy as usize) < h {
                let v = &mut a[cy as usize * w + cx as usize];
                *v = (*v + c).min(1.0);
            }
        });
    }
    Some(Coverage {
        x0: bx0,
        y0: by0,
        w,
        h,
        a,
    })
}

fn blit(c: &mut Canvas<'_>, cov: &Coverage, rgba: [u8; 4]) {
    for j in 0..cov.h {
        for i in 0..cov.w {
            let v = cov.a[j * cov.w + i];
            if v > 0.0 {
                c.blend(cov.x0 + i as i64, cov.y0 + j as i64, rgba, v);
            }
        }
    }
}

/// Draws one line of text with its baseline starting at `(x, y)`, size `px` (see
/// [`text_width`]), anti-aliased and alpha-blended. Control characters are skipped.
pub fn text(c: &mut Canvas<'_>, x: f32, y: f32, px: f32, rgba: [u8; 4], s: &str) {
    if let Some(cov) = rasterize(x, y, px, s) {
        blit(c, &cov, rgba);
    }
}

/// A line of text's halo and glyph coverage, by all they depend on: the string, where and
/// how large (x, y, size and halo radius as bits) and the canvas size.
type TextKey = (String, [u32; 4], [u32; 2]);

/// Lines of text already rasterised: a turntable's frames draw the same title, colour-bar
/// labels and scale label, and rasterising them was most of a frame's annotation time
/// (6.8 ms of it, 4.4 ms the title's two lines).
static TEXT_DRAWN: LazyLock<Mutex<HashMap<TextKey, Arc<Drawn>>>> =
    LazyLock::new(|| Mutex::new(HashMap::new()));

/// A line's halo coverage (None without a halo) and its glyphs' coverage.
type Drawn = [Option<Coverage>; 2];

/// Lines [`TEXT_DRAWN`] keeps before it starts again.
const TEXT_DRAWN_MAX: usize = 256;

/// Text with a soft contrasting halo underneath, so it stays legible over rendered content.
/// The halo is the glyph outlines filled and stroked `2 * radius` wide (round joins), which
/// is the glyphs grown by a disc of `radius`.
fn text_halo(c: &mut Canvas<'_>, x: f32, y: f32, px: f32, rgba: [u8; 4], halo: Halo, s: &str) {
    let radius = if halo.rgba[3] > 0 && halo.radius > 0.0 {
        halo.radius
    } else {
        0.0
    };
    let key = (
        s.to_string(),
        [x, y, px, radius].map(f32::to_bits),
        [c.width, c.height],
    );
    let hit = TEXT_DRAWN
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .get(&key)
        .cloned();
    let drawn = hit.unwrap_or_else(|| {
        let halo_cov = (radius > 0.0)
            .then(|| glyph_path(x, y, px, s))
            .flatten()
            .and_then(|outline| {
                let stroke = Stroke {
                    width: 2.0 * radius,
                    line_join: LineJoin::Round,
                    ..Stroke::default()
                };
                let grown = outline.stroke(&stroke, 1.0);
                path_coverage(
                    std::iter::once(&outline).chain(grown.as_ref()),
                    c.width,
                    c.height,
                )
            });
        let drawn = Arc::new([halo_cov, rasterize(x, y, px, s)]);
        let mut cache = TEXT_DRAWN.lock().unwrap_or_else(|e| e.into_inner());
        if cache.len() >= TEXT_DRAWN_MAX {
            cache.clear();
        }
        cache.insert(key, Arc::clone(&drawn));
        drawn
    });
    if let Some(h) = &drawn[0] {
        blit(c, h, halo.rgba);
    }
    if let Some(g) = &drawn[1] {
        blit(c, g, rgba);
    }
}

/// The outlines of one line of text (baseline at `(x, y)`) as a tiny-skia path.
fn glyph_path(x: f32, y: f32, px: f32, s: &str) -> Option<Path> {
    if !(px.is_finite() && px > 0.0 && x.is_finite() && y.is_finite()) {
        return None;
    }
    let f = font()?;
    let sf = f.as_scaled(PxScale::from(px)).scale_factor();
    let (glyphs, _) = shape(&f, px, s);
    let mut pb = PathBuilder::new();
    for (id, dx) in glyphs {
        let Some(outline) = f.outline(id) else {
            continue;
        };
        // Font units, y up, to pixels, y down.
        let at = |p: ab_glyph::Point| (x + dx + p.x * sf.horizontal, y - p.y * sf.vertical);
        let mut end: Option<ab_glyph::Point> = None;
        for curve in &outline.curves {
            let (from, to) = match *curve {
                OutlineCurve::Line(a, b) => (a, b),
                OutlineCurve::Quad(a, _, b) => (a, b),
                OutlineCurve::Cubic(a, _, _, b) => (a, b),
            };
            if end != Some(from) {
                if end.is_some() {
                    pb.close();
                }
                let (fx, fy) = at(from);
                pb.move_to(fx, fy);
            }
            match *curve {
                OutlineCurve::Line(_, b) => {
                    let (bx, by) = at(b);
                    pb.line_to(bx, by);
                }
                OutlineCurve::Quad(_, c1, b) => {
                    let ((cx, cy), (bx, by)) = (at(c1), at(b));
                    pb.quad_to(cx, cy, bx, by);
                }
                OutlineCurve::Cubic(_, c1, c2, b) => {
                    let ((c1x, c1y), (c2x, c2y), (bx, by)) = (at(c1), at(c2), at(b));
                    pb.cubic_to(c1x, c1y, c2x, c2y, bx, by);
                }
            }
            end = Some(to);
        }
        if end.is_some() {
            pb.close();
        }
    }
    pb.finish()
}

#[derive(Debug, Clone, Copy)]
struct Halo {
    rgba: [u8; 4],
    radius: f32,
}

// ---------------------------------------------------------------------------------------------
// Shapes

/// Fills the rectangle `[x0, x1) x [y0, y1)` (corners in either order), with fractional
/// edges anti-aliased; integer-aligned rectangles cover whole pixels exactly.
pub fn fill_rect(c: &mut Canvas<'_>, x0: f32, y0: f32, x1: f32, y1: f32, rgba: [u8; 4]) {
    if !(x0.is_finite() && y0.is_finite() && x1.is_finite() && y1.is_finite()) {
        return;
    }
    // Clipped first, so a huge rectangle never makes a huge path.
    let (x0, x1) = (x0.min(x1).max(-1.0), x0.max(x1).min(c.width as f32 + 1.0));
    let (y0, y1) = (y0.min(y1).max(-1.0), y0.max(y1).min(c.height as f32 + 1.0));
    if let Some(r) = tiny_skia::Rect::from_ltrb(x0, y0, x1, y1) {
        c.fill_paths([&PathBuilder::from_rect(r)], rgba);
    }
}

fn finite2(p: [f32; 2]) -> bool {
    p[0].is_finite() && p[1].is_finite()
}

/// A stroke `width` pixels wide with round caps and joins (so end points are covered),
/// dashed `on` / `off` pixels when `dash` is given.
fn stroke(c: &mut Canvas<'_>, path: &Path, width: f32, dash: Option<[f32; 2]>, rgba: [u8; 4]) {
    if !(width.is_finite() && width > 0.0) {
        return;
    }
    let st = Stroke {
        width,
        line_cap: LineCap::Round,
        line_join: LineJoin::Round,
        dash: dash.and_then(|[on, off]| StrokeDash::new(vec![on, off], 0.0)),
        ..Stroke::default()
    };
    let dashed;
    let path = match &st.dash {
        Some(d) => match path.dash(d, 1.0) {
            Some(p) => {
                dashed = p;
                &dashed
            }
            None => return,
        },
        None => path,
    };
    if let Some(outline) = path.stroke(&st, 1.0) {
        c.fill_paths([&outline], rgba);
    }
}

/// An anti-aliased line of `width` pixels from `a` to `b`, with round caps (so both end
/// points are covered); `a == b` draws a dot of that diameter.
pub fn line(c: &mut Canvas<'_>, a: [f32; 2], b: [f32; 2], width: f32, rgba: [u8; 4]) {
    segment(c, a, b, width, None, rgba);
}

/// [`line`], dashed `on` / `off` pixels.
pub(crate) fn dashed_line(c: &mut Canvas<'_>, a: [f32; 2], b: [f32; 2], width: f32, rgba: [u8; 4]) {
    segment(c, a, b, width, Some([7.0, 5.0]), rgba);
}

fn segment(
    c: &mut Canvas<'_>,
    a: [f32; 2],
    b: [f32; 2],
    width: f32,
    dash: Option<[f32; 2]>,
    rgba: [u8; 4],
) {
    if !(finite2(a) && finite2(b) && width.is_finite() && width > 0.0) {
        return;
    }
    if (b[0] - a[0]).hypot(b[1] - a[1]) < 1e-3 {
        if dash.is_none() {
            fill_circle(c, a, 0.5 * width, rgba);
        }
        return;
    }
    let mut pb = PathBuilder::new();
    pb.move_to(a[0], a[1]);
    pb.line_to(b[0], b[1]);
    if let Some(path) = pb.finish() {
        stroke(c, &path, width, dash, rgba);
    }
}

/// Fills a polygon (vertices in either winding; convex ones are what the figures use).
pub(crate) fn fill_polygon(c: &mut Canvas<'_>, pts: &[[f32; 2]], rgba: [u8; 4]) {
    if pts.len() < 3 || !pts.iter().all(|p| finite2(*p)) {
        return;
    }
    let mut pb = PathBuilder::new();
    pb.move_to(pts[0][0], pts[0][1]);
    for p in &pts[1..] {
        pb.line_to(p[0], p[1]);
    }
    pb.close();
    if let Some(path) = pb.finish() {
        c.fill_paths([&path], rgba);
    }
}

pub(crate) fn fill_circle(c: &mut Canvas<'_>, centre: [f32; 2], radius: f32, rgba: [u8; 4]) {
    if !(finite2(centre) && radius.is_finite() && radius > 0.0) {
        return;
    }
    if let Some(path) = PathBuilder::from_circle(centre[0], centre[1], radius) {
        c.fill_paths([&path], rgba);
    }
}

/// An arrow from `from` to `to`: a shaft of `width` pixels and a filled triangular head whose
/// tip is exactly at `to` (head length `max(4.5 * width, 7)`, at most 60 % of the arrow).
pub fn arrow(c: &mut Canvas<'_>, from: [f32; 2], to: [f32; 2], width: f32, rgba: [u8; 4]) {
    if !(finite2(from) && finite2(to) && width.is_finite() && width > 0.0) {
        return;
    }
    let (dx, dy) = (to[0] - from[0], to[1] - from[1]);
    let len = (dx * dx + dy * dy).sqrt();
    if len < 1e-3 {
        return;
    }
    let (ux, uy) = (dx / len, dy / len);
    let head = (4.5 * width).max(7.0).min(0.6 * len);
    let half = 0.5 * head;
    let base = [to[0] - ux * head, to[1] - uy * head];
    // The shaft stops inside the head so its round cap does not poke out of the tip.
    let shaft_end = [to[0] - ux * head * 0.6, to[1] - uy * head * 0.6];
    line(c, from, shaft_end, width, rgba);
    let tri = [
        to,
        [base[0] - uy * half, base[1] + ux * half],
        [base[0] + uy * half, base[1] - ux * half],
    ];
    fill_polygon(c, &tri, rgba);
}

// ---------------------------------------------------------------------------------------------
// Nice numbers

/// `m * 10^k`, computed so that decimal steps come out as the nearest double
/// (`2 * 10^-1` is `0.2`, not `0.20000000000000004`).
fn scaled(m: f64, k: i32) -> f64 {
    if k >= 0 {
        m * 10f64.powi(k)
    } else {
        m / 10f64.powi(-k)
    }
}

/// Tick values in `[lo, hi]` at the smallest step of the form 1, 2 or 5 x 10^k that gives at
/// most `max_ticks` ticks. Ticks are whole multiples of the step (zero included when in
/// range). Empty when the range is not finite, `max_ticks` is 0, or `hi < lo`; `[lo]` when
/// `lo == hi` or `max_ticks` is 1.
///
/// `nice_ticks(-200.0, 200.0, 7) == [-200.0, -100.0, 0.0, 100.0, 200.0]`.
pub fn nice_ticks(lo: f64, hi: f64, max_ticks: usize) -> Vec<f64> {
    nice_ticks_with_step(lo, hi, max_ticks)
        .map(|(t, _)| t)
        .unwrap_or_default()
}

/// [`nice_ticks`] plus the decimal exponent of the step (for formatting).
fn nice_ticks_with_step(lo: f64, hi: f64, max_ticks: usize) -> Option<(Vec<f64>, i32)> {
    if !(lo.is_finite() && hi.is_finite()) || max_ticks == 0 || hi < lo {
        return None;
    }
    let span = hi - lo;
    if span == 0.0 || max_ticks == 1 {
        return Some((vec![lo], 0));
    }
    let mut k = (span / max_ticks as f64).log10().floor() as i32 - 1;
    loop {
        for m in [1.0, 2.0, 5.0] {
            let step = scaled(m, k);
            let first = (lo / step - 1e-9).ceil() as i64;
            let last = (hi / step + 1e-9).floor() as i64;
            let count = (last - first + 1).max(0) as usize;
            if count <= max_ticks {
                let ticks = (first..=last)
                    .map(|i| {
                        let v = scaled(i as f64 * m, k);
                        if v == 0.0 { 0.0 } else { v }
                    })
                    .collect();
                return Some((ticks, k));
            }
        }
        k += 1;
        if k > 308 {
            return None;
        }
    }
}

/// The number of the form 1, 2 or 5 x 10^k nearest to `target` on a log scale (so each
/// choice lies within a factor of 1.6 of the target); 0 for a target that is not a positive
/// finite number. `nice_length(17.3) == 20.0`, `nice_length(14.0) == 10.0`.
pub fn nice_length(target: f64) -> f64 {
    if !(target.is_finite() && target > 0.0) {
        return 0.0;
    }
    let lt = target.log10();
    let k = lt.floor() as i32;
    let mut best = (f64::MAX, 0.0);
    for kk in [k - 1, k, k + 1] {
        for m in [1.0, 2.0, 5.0] {
            let v = scaled(m, kk);
            let d = (v.log10() - lt).abs();
            if d < best.0 - 1e-12 {
                best = (d, v);
            }
        }
    }
    best.1
}

/// `v` with `decimals` decimals and a real minus sign; a value that rounds to zero has no
/// sign. Every label of the figures goes through this.
pub(crate) fn fixed(v: f64, decimals: usize) -> String {
    let s = format!("{v:.decimals$}");
    match s.strip_prefix('-') {
        Some(rest) if rest.chars().any(|c| c.is_ascii_digit() && c != '0') => {
            format!("\u{2212}{rest}")
        }
        Some(rest) => rest.to_string(),
        None => s,
    }
}

/// Decimals a tick step needs: none from 1 up, one for 0.5 or 0.1, two for 0.05, ...
pub(crate) fn step_decimals(step: f64) -> usize {
    if step > 0.0 && step.is_finite() {
        // 1e-9: log10 of a decimal step is not always exact.
        (-(step.log10() + 1e-9).floor()).clamp(0.0, 6.0) as usize
    } else {
        0
    }
}

/// A tick label: as many decimals as the step needs, a real minus sign.
fn format_tick(v: f64, step_exp: i32) -> String {
    fixed(v, (-step_exp).clamp(0, 9) as usize)
}

/// A scale-bar length in mm as a label: "10 mm", "2 mm", or "500 µm" below 1 mm.
fn format_length_mm(mm: f64) -> String {
    if mm >= 1.0 {
        format!("{} mm", trim_number(mm))
    } else if mm * 1000.0 >= 1.0 {
        format!("{} \u{b5}m", trim_number(mm * 1000.0))
    } else {
        format!("{} nm", trim_number(mm * 1.0e6))
    }
}

fn trim_number(v: f64) -> String {
    let s = format!("{v:.6}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    s.to_string()
}

// ---------------------------------------------------------------------------------------------
// Annotation

/// A vertical colour bar: the colours of the transfer function, low to high.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ColorBar {
    /// Bottom (low) to top (high), straight RGBA in 0..1. Alpha is shown over a checker, so
    /// hidden bands read as hidden.
    pub colors: Vec<[f32; 4]>,
    /// Data value at the bottom and the top of the bar, in um.
    pub lo_um: f64,
    pub hi_um: f64,
    /// Drawn above the bar, e.g. "thickness (um)".
    pub label: String,
}

/// What to draw over a rendered image; `None` / empty strings leave an element out.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Annotation {
    pub title: String,
    /// e.g. "layers 1-20 · z x1 · 240 x 240 x 60 um voxels"
    pub subtitle: String,
    pub colorbar: Option<ColorBar>,
    /// mm per pixel at the focal plane (orthographic), for the scale bar.
    pub scale_bar_mm_per_px: Option<f64>,
    /// Screen-space directions (y down) of world X, Y, Z for the axis triad. Unit vectors draw
    /// full-length axes; shorter ones (a projection's foreshortening, length <= 1) draw
    /// proportionally shorter axes, and one near zero (pointing at the viewer) draws a dot.
    pub triad: Option<[[f32; 2]; 3]>,
    /// Screen direction of the spread (2-D, normalised here) and its label ("spread +X").
    pub spread: Option<([f32; 2], String)>,
    /// White text on a dark background, near-black text on a light one.
    pub dark_background: bool,
}

/// An axis-aligned box in pixels, `[x0, x1) x [y0, y1)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rect {
    pub x0: f32,
    pub y0: f32,
    pub x1: f32,
    pub y1: f32,
}

impl Rect {
    pub fn width(&self) -> f32 {
        self.x1 - self.x0
    }
    pub fn height(&self) -> f32 {
        self.y1 - self.y0
    }
    /// Whether the interiors of the two boxes intersect.
    pub fn overlaps(&self, o: &Rect) -> bool {
        self.x0 < o.x1 && o.x0 < self.x1 && self.y0 < o.y1 && o.y0 < self.y1
    }
    fn union(&self, o: &Rect) -> Rect {
        Rect {
            x0: self.x0.min(o.x0),
            y0: self.y0.min(o.y0),
            x1: self.x1.max(o.x1),
            y1: self.y1.max(o.y1),
        }
    }
}

/// Where [`annotate`] puts each element on a `width x height` image (the extents of what it
/// draws), so callers can keep content clear of them.
#[derive(Debug, Clone, PartialEq)]
pub struct Layout {
    /// Title and subtitle together.
    pub title: Option<Rect>,
    /// The colour bar with its label, ticks and tick labels.
    pub colorbar: Option<Rect>,
    /// The colour strip itself (whole pixels): its top row shows `colors.last()`, its bottom
    /// row `colors[0]`.
    pub colorbar_strip: Option<Rect>,
    pub scale_bar: Option<Rect>,
    pub triad: Option<Rect>,
    pub spread: Option<Rect>,
}

impl Layout {
    /// The boxes that are present.
    pub fn boxes(&self) -> Vec<(&'static str, Rect)> {
        [
            ("title", self.title),
            ("colorbar", self.colorbar),
            ("scale_bar", self.scale_bar),
            ("triad", self.triad),
            ("spread", self.spread),
        ]
        .into_iter()
        .filter_map(|(n, r)| r.map(|r| (n, r)))
        .collect()
    }
}

/// Sizes and colours for an image size.
#[derive(Debug, Clone, Copy)]
struct Style {
    margin: f32,
    title_px: f32,
    sub_px: f32,
    small_px: f32,
    stroke: f32,
    fg: [u8; 4],
    fg_soft: [u8; 4],
    halo: Halo,
}

fn style(w: u32, h: u32, dark: bool) -> Style {
    // 1 at 1024 x 768; text follows the image height unless the image is narrow.
    let k = (h as f32 / 768.0).min(w as f32 / 1024.0).max(0.1);
    let (fg, halo_rgb) = if dark {
        ([255, 255, 255], [0, 0, 0])
    } else {
        ([20, 20, 24], [255, 255, 255])
    };
    Style {
        margin: (18.0 * k).max(10.0),
        title_px: (21.0 * k).max(15.0),
        sub_px: (14.5 * k).max(11.5),
        small_px: (13.5 * k).max(11.0),
        stroke: (2.0 * k).max(1.5),
        fg: [fg[0], fg[1], fg[2], 255],
        fg_soft: [fg[0], fg[1], fg[2], 215],
        halo: Halo {
            rgba: [
                halo_rgb[0],
                halo_rgb[1],
                halo_rgb[2],
                if dark { 150 } else { 170 },
            ],
            radius: (1.6 * k).max(1.2),
        },
    }
}

/// A line of text placed at a baseline.
#[derive(Debug, Clone)]
struct Label {
    x: f32,
    y: f32,
    px: f32,
    s: String,
}

impl Label {
    fn rect(&self) -> Rect {
        let m = metrics(self.px);
        Rect {
            x0: self.x,
            y0: self.y - m.ascent,
            x1: self.x + text_width(self.px, &self.s),
            y1: self.y - m.descent,
        }
    }
}

/// Centres `s` horizontally on `cx` and vertically (by capital height) on `cy`.
fn centred(cx: f32, cy: f32, px: f32, s: &str) -> Label {
    Label {
        x: cx - 0.5 * text_width(px, s),
        y: cy + 0.5 * metrics(px).cap,
        px,
        s: s.to_string(),
    }
}

struct BarPlan {
    strip: [i64; 4],
    colors: Vec<[f32; 4]>,
    label: Option<Label>,
    ticks: Vec<(f32, Label)>,
    tick_len: f32,
    outer: Rect,
}

struct ScalePlan {
    bar: Rect,
    label: Label,
    outer: Rect,
}

struct TriadPlan {
    centre: [f32; 2],
    radius: f32,
    axes: [[f32; 2]; 3],
    labels: [Option<Label>; 3],
    outer: Rect,
}

struct SpreadPlan {
    from: [f32; 2],
    to: [f32; 2],
    label: Label,
    outer: Rect,
}

struct Plan {
    st: Style,
    title: Vec<(Label, [u8; 4])>,
    title_rect: Option<Rect>,
    bar: Option<BarPlan>,
    scale: Option<ScalePlan>,
    triad: Option<TriadPlan>,
    spread: Option<SpreadPlan>,
}

fn plan(w: u32, h: u32, a: &Annotation) -> Plan {
    let st = style(w, h, a.dark_background);
    let title = plan_title(&st, a);
    let title_rect = title
        .iter()
        .map(|(l, _)| l.rect())
        .reduce(|p, q| p.union(&q));
    let k = corner(&st, w, h);
    Plan {
        title,
        title_rect,
        bar: plan_colorbar(&st, w, h, a),
        scale: plan_scale(&st, w, h, a),
        triad: plan_triad(&st, &k, a.triad),
        spread: plan_spread(&st, w, &k, a),
        st,
    }
}

/// Title and subtitle, top left, one baseline under the other.
fn plan_title(st: &Style, a: &Annotation) -> Vec<(Label, [u8; 4])> {
    let m = st.margin;
    let mut title = Vec::new();
    let mut y = m;
    if !a.title.trim().is_empty() {
        y += metrics(st.title_px).ascent;
        title.push((
            Label {
                x: m,
                y,
                px: st.title_px,
                s: a.title.clone(),
            },
            st.fg,
        ));
        y += -metrics(st.title_px).descent + 0.3 * st.sub_px;
    }
    if !a.subtitle.trim().is_empty() {
        y += metrics(st.sub_px).ascent;
        title.push((
            Label {
                x: m,
                y,
                px: st.sub_px,
                s: a.subtitle.clone(),
            },
            st.fg_soft,
        ));
    }

    title
}

/// Where the axis triad and its labels go in the bottom-right corner.
#[derive(Debug, Clone, Copy)]
struct Corner {
    centre: [f32; 2],
    radius: f32,
    /// Room for the axis labels around the triad.
    lab: f32,
    outer: Rect,
}

fn corner(st: &Style, w: u32, h: u32) -> Corner {
    let (wf, hf, m) = (w as f32, h as f32, st.margin);
    let radius = (44.0 * st.stroke / 2.0).max(28.0);
    let lab = 1.25 * st.small_px;
    let tc = [wf - m - radius - lab, hf - m - radius - lab];
    let outer = Rect {
        x0: tc[0] - radius - lab,
        y0: tc[1] - radius - lab,
        x1: tc[0] + radius + lab,
        y1: tc[1] + radius + lab,
    };
    Corner {
        centre: tc,
        radius,
        lab,
        outer,
    }
}

/// The axis triad: each world axis foreshortened as the view shows it, labelled past its tip.
fn plan_triad(st: &Style, k: &Corner, dirs: Option<[[f32; 2]; 3]>) -> Option<TriadPlan> {
    let (tc, radius) = (k.centre, k.radius);
    dirs.map(|dirs| {
        let mut axes = [[0.0f32; 2]; 3];
        let mut labels: [Option<Label>; 3] = [None, None, None];
        for (i, d) in dirs.iter().enumerate() {
            if !finite2(*d) {
                continue;
            }
            let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
            let scale = if len > 1.0 { 1.0 / len } else { 1.0 };
            axes[i] = [d[0] * scale * radius, d[1] * scale * radius];
            let name = ["X", "Y", "Z"][i];
            let (lx, ly) = if len > 0.08 {
                let reach = len.min(1.0) * radius + 0.75 * st.small_px;
                (tc[0] + d[0] / len * reach, tc[1] + d[1] / len * reach)
            } else {
                (tc[0] + 0.9 * st.small_px, tc[1] - 0.9 * st.small_px)
            };
            labels[i] = Some(centred(lx, ly, st.small_px, name));
        }
        TriadPlan {
            centre: tc,
            radius,
            axes,
            labels,
            outer: k.outer,
        }
    })
}

/// The spread arrow left of the triad (or in the corner without one), its label under it.
fn plan_spread(st: &Style, w: u32, k: &Corner, a: &Annotation) -> Option<SpreadPlan> {
    let (wf, m) = (w as f32, st.margin);
    let (tc, radius, lab) = (k.centre, k.radius, k.lab);
    a.spread.as_ref().and_then(|(d, name)| {
        let len = (d[0] * d[0] + d[1] * d[1]).sqrt();
        if !(len.is_finite() && len > 1e-6) {
            return None;
        }
        let u = [d[0] / len, d[1] / len];
        let tw = text_width(st.small_px, name);
        let box_w = (1.8 * radius).max(tw);
        let x1 = if a.triad.is_some() {
            k.outer.x0 - 0.6 * st.small_px
        } else {
            wf - m
        };
        let cx = x1 - 0.5 * box_w;
        let cy = tc[1] - 0.35 * lab;
        let half = 0.8 * radius;
        // The label sits just under the arrow, whichever way it points.
        let head_half = 0.5 * (4.5 * st.stroke).max(7.0).min(1.2 * half);
        let extent = half * u[1].abs() + head_half * u[0].abs();
        let label = Label {
            x: cx - 0.5 * tw,
            y: cy + extent + 0.45 * st.small_px + metrics(st.small_px).ascent,
            px: st.small_px,
            s: name.clone(),
        };
        let arrow_r = Rect {
            x0: cx - half,
            y0: cy - half,
            x1: cx + half,
            y1: cy + half,
        };
        Some(SpreadPlan {
            from: [cx - u[0] * half, cy - u[1] * half],
            to: [cx + u[0] * half, cy + u[1] * half],
            outer: arrow_r.union(&label.rect()),
            label,
        })
    })
}

/// The scale bar, bottom left: a round length near 20 % of the width, labelled above.
fn plan_scale(st: &Style, w: u32, h: u32, a: &Annotation) -> Option<ScalePlan> {
    let (wf, hf, m) = (w as f32, h as f32, st.margin);
    a.scale_bar_mm_per_px.and_then(|mmpp| {
        if !(mmpp.is_finite() && mmpp > 0.0) {
            return None;
        }
        let mm = nice_length(0.2 * wf as f64 * mmpp);
        let len = (mm / mmpp) as f32;
        if !(len.is_finite() && len >= 1.0) {
            return None;
        }
        let thick = (1.5 * st.stroke).max(3.0).round();
        let bar = Rect {
            x0: m.round(),
            y0: (hf - m).round() - thick,
            x1: (m + len).round(),
            y1: (hf - m).round(),
        };
        let s = format_length_mm(mm);
        let tw = text_width(st.small_px, &s);
        let label = Label {
            x: (0.5 * (bar.x0 + bar.x1) - 0.5 * tw).max(m),
            y: bar.y0 - 0.45 * st.small_px,
            px: st.small_px,
            s,
        };
        Some(ScalePlan {
            outer: bar.union(&label.rect()),
            bar,
            label,
        })
    })
}

/// The colour bar on the right edge: the strip, tick marks and labels to its right, its
/// label above.
fn plan_colorbar(st: &Style, w: u32, h: u32, a: &Annotation) -> Option<BarPlan> {
    let (wf, hf, m) = (w as f32, h as f32, st.margin);
    a.colorbar.as_ref().and_then(|cb| {
        if cb.colors.is_empty() {
            return None;
        }
        let ticks_k = nice_ticks_with_step(cb.lo_um, cb.hi_um, 7).filter(|_| cb.hi_um > cb.lo_um);
        let tick_labels: Vec<(f64, String)> = match &ticks_k {
            Some((t, k)) => t.iter().map(|v| (*v, format_tick(*v, *k))).collect(),
            None => Vec::new(),
        };
        let max_tw = tick_labels
            .iter()
            .map(|(_, s)| text_width(st.small_px, s))
            .fold(0.0f32, f32::max);
        let tick_len = (0.45 * st.small_px).round();
        let gap = 0.3 * st.small_px;
        let bw = (0.03 * wf).max(10.0).round();
        let sx1 = (wf - m - max_tw - gap - tick_len).round();
        let sx0 = sx1 - bw;
        let sy0 = (0.15 * hf).round();
        let sy1 = (sy0 + 0.6 * hf).round();
        let strip = [sx0 as i64, sy0 as i64, sx1 as i64, sy1 as i64];
        let strip_r = Rect {
            x0: sx0 - 1.0,
            y0: sy0 - 1.0,
            x1: sx1 + 1.0,
            y1: sy1 + 1.0,
        };
        let mut outer = strip_r;
        let span_um = cb.hi_um - cb.lo_um;
        let ticks: Vec<(f32, Label)> = tick_labels
            .into_iter()
            .map(|(v, s)| {
                let ty = sy1 - ((v - cb.lo_um) / span_um) as f32 * (sy1 - sy0);
                let l = centred(
                    sx1 + tick_len + gap + 0.5 * text_width(st.small_px, &s),
                    ty,
                    st.small_px,
                    &s,
                );
                let l = Label {
                    x: sx1 + tick_len + gap,
                    ..l
                };
                (ty, l)
            })
            .collect();
        for (_, l) in &ticks {
            outer = outer.union(&l.rect());
        }
        let label = (!cb.label.trim().is_empty()).then(|| {
            let tw = text_width(st.small_px, &cb.label);
            let x = (0.5 * (sx0 + sx1) - 0.5 * tw).min(wf - m - tw).max(m);
            Label {
                x,
                y: sy0 - 0.8 * st.small_px,
                px: st.small_px,
                s: cb.label.clone(),
            }
        });
        if let Some(l) = &label {
            outer = outer.union(&l.rect());
        }
        Some(BarPlan {
            strip,
            colors: cb.colors.clone(),
            label,
            ticks,
            tick_len,
            outer,
        })
    })
}

/// Where [`annotate`] would draw each element of `a` on a `width x height` image.
pub fn layout(width: u32, height: u32, a: &Annotation) -> Layout {
    let p = plan(width, height, a);
    Layout {
        title: p.title_rect,
        colorbar: p.bar.as_ref().map(|b| b.outer),
        colorbar_strip: p.bar.as_ref().map(|b| Rect {
            x0: b.strip[0] as f32,
            y0: b.strip[1] as f32,
            x1: b.strip[2] as f32,
            y1: b.strip[3] as f32,
        }),
        scale_bar: p.scale.as_ref().map(|s| s.outer),
        triad: p.triad.as_ref().map(|t| t.outer),
        spread: p.spread.as_ref().map(|s| s.outer),
    }
}

fn to_u8(v: f32) -> u8 {
    (v.clamp(0.0, 1.0) * 255.0).round() as u8
}

/// Draws the annotation into the image. Layout (see [`layout`]): title and subtitle top left;
/// colour bar on the right edge (about 3 % of the width, 60 % of the height) with 4-7 ticks at
/// 1/2/5 x 10^k um and its label above; scale bar bottom left at a round length near 20 % of
/// the width; axis triad bottom right (X red, Y green, Z blue); spread arrow left of the triad.
pub fn annotate(c: &mut Canvas<'_>, a: &Annotation) {
    let p = plan(c.width, c.height, a);
    let st = p.st;

    for (l, col) in &p.title {
        text_halo(c, l.x, l.y, l.px, *col, st.halo, &l.s);
    }

    if let Some(b) = &p.bar {
        let [x0, y0, x1, y1] = b.strip;
        // Frame, then a checker under the colours so transparent bands read as hidden.
        let frame = [st.fg[0], st.fg[1], st.fg[2], 170];
        let (fx0, fy0, fx1, fy1) = (x0 as f32, y0 as f32, x1 as f32, y1 as f32);
        fill_rect(c, fx0 - 1.0, fy0 - 1.0, fx1 + 1.0, fy0, frame);
        fill_rect(c, fx0 - 1.0, fy1, fx1 + 1.0, fy1 + 1.0, frame);
        fill_rect(c, fx0 - 1.0, fy0, fx0, fy1, frame);
        fill_rect(c, fx1, fy0, fx1 + 1.0, fy1, frame);
        let cell = ((x1 - x0) / 3).max(3);
        let n = b.colors.len();
        let height = (y1 - y0).max(1) as f32;
        for y in y0..y1 {
            let t = (y1 as f32 - (y as f32 + 0.5)) / height;
            let idx = ((t * n as f32).floor() as usize).min(n - 1);
            let col = b.colors[idx];
            let rgba = [to_u8(col[0]), to_u8(col[1]), to_u8(col[2]), to_u8(col[3])];
            for x in x0..x1 {
                let dark = (((x - x0) / cell) + ((y - y0) / cell)) % 2 == 0;
                let g = if dark { 110 } else { 170 };
                c.blend(x, y, [g, g, g, 255], 1.0);
                c.blend(x, y, rgba, 1.0);
            }
        }
        for (ty, l) in &b.ticks {
            let ty = ty.round();
            fill_rect(
                c,
                fx1,
                ty - 0.5 * st.stroke,
                fx1 + b.tick_len,
                ty + 0.5 * st.stroke,
                st.fg,
            );
            text_halo(c, l.x, l.y, l.px, st.fg, st.halo, &l.s);
        }
        if let Some(l) = &b.label {
            text_halo(c, l.x, l.y, l.px, st.fg, st.halo, &l.s);
        }
    }

    if let Some(s) = &p.scale {
        let hb = st.halo.rgba;
        fill_rect(
            c,
            s.bar.x0 - 1.0,
            s.bar.y0 - 1.0,
            s.bar.x1 + 1.0,
            s.bar.y1 + 1.0,
            hb,
        );
        fill_rect(c, s.bar.x0, s.bar.y0, s.bar.x1, s.bar.y1, st.fg);
        text_halo(
            c, s.label.x, s.label.y, s.label.px, st.fg, st.halo, &s.label.s,
        );
    }

    if let Some(sp) = &p.spread {
        arrow(c, sp.from, sp.to, st.stroke, st.fg);
        text_halo(
            c,
            sp.label.x,
            sp.label.y,
            sp.label.px,
            st.fg_soft,
            st.halo,
            &sp.label.s,
        );
    }

    if let Some(t) = &p.triad {
        let colours: [[u8; 4]; 3] = [[232, 62, 52, 255], [70, 190, 80, 255], [70, 130, 255, 255]];
        // Draw the shortest (most foreshortened) axis first so the in-plane ones stay on top.
        let mut order = [0usize, 1, 2];
        let len = |i: usize| (t.axes[i][0].powi(2) + t.axes[i][1].powi(2)).sqrt();
        order.sort_by(|&i, &j| len(i).total_cmp(&len(j)));
        for &i in &order {
            let tip = [t.centre[0] + t.axes[i][0], t.centre[1] + t.axes[i][1]];
            if len(i) > 0.08 * t.radius {
                arrow(c, t.centre, tip, st.stroke, colours[i]);
            } else if t.labels[i].is_some() {
                fill_circle(c, t.centre, 1.8 * st.stroke, colours[i]);
            }
            if let Some(l) = &t.labels[i] {
                text_halo(c, l.x, l.y, l.px, colours[i], st.halo, &l.s);
            }
        }
        fill_circle(c, t.centre, 0.9 * st.stroke, st.fg);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn canvas_bytes(w: u32, h: u32, v: u8) -> Vec<u8> {
        let mut b = vec![v; (w * h * 4) as usize];
        for px in b.chunks_mut(4) {
            px[3] = 255;
        }
        b
    }

    /// Bounding box (x0, y0, x1, y1 exclusive) of pixels that differ between two images.
    fn changed_bbox(w: u32, a: &[u8], b: &[u8]) -> Option<(u32, u32, u32, u32)> {
        let mut bb: Option<(u32, u32, u32, u32)> = None;
        for (i, (pa, pb)) in a.chunks(4).zip(b.chunks(4)).enumerate() {
            if pa != pb {
                let (x, y) = (i as u32 % w, i as u32 / w);
                bb = Some(match bb {
                    None => (x, y, x + 1, y + 1),
                    Some((x0, y0, x1, y1)) => (x0.min(x), y0.min(y), x1.max(x + 1), y1.max(y + 1)),
                });
            }
        }
        bb
    }

    fn count_changed_in(w: u32, a: &[u8], b: &[u8], r: Rect) -> usize {
        let mut n = 0;
        for y in r.y0.max(0.0) as u32..r.y1.ceil() as u32 {
            for x in r.x0.max(0.0) as u32..r.x1.ceil() as u32 {
                let i = ((y * w + x) * 4) as usize;
                if a[i..i + 4] != b[i..i + 4] {
                    n += 1;
                }
            }
        }
        n
    }

    fn pixel(buf: &[u8], w: u32, x: u32, y: u32) -> [u8; 4] {
        let i = ((y * w + x) * 4) as usize;
        [buf[i], buf[i + 1], buf[i + 2], buf[i + 3]]
    }

    fn sample_annotation() -> Annotation {
        let colors = (0..64)
            .map(|i| {
                let t = i as f32 / 63.0;
                let c = crate::figures::colormap::Colormap::CoolWarm.sample(t);
                [c[0], c[1], c[2], 1.0]
            })
            .collect();
        Annotation {
            title: "Powder layer thickness, 316L build".into(),
            subtitle: "layers 1-20 \u{b7} z x1 \u{b7} 240 x 240 x 60 um voxels".into(),
            colorbar: Some(ColorBar {
                colors,
                lo_um: -200.0,
                hi_um: 200.0,
                label: "thickness (um)".into(),
            }),
            scale_bar_mm_per_px: Some(0.1),
            triad: Some([[0.87, 0.5], [-0.87, 0.5], [0.0, -1.0]]),
            spread: Some(([1.0, 0.0], "spread +X".into())),
            dark_background: true,
        }
    }

    /// A line drawn from the text cache is the line drawn afresh, and a canvas of another
    /// size gets its own.
    #[test]
    fn annotate_draws_the_same_bytes_from_its_text_cache() {
        let a = sample_annotation();
        let draw = |w: u32, h: u32| {
            let mut b = canvas_bytes(w, h, 30);
            annotate(
                &mut Canvas {
                    width: w,
                    height: h,
                    rgba: &mut b,
                },
                &a,
            );
            b
        };
        let clear = || TEXT_DRAWN.lock().unwrap_or_else(|e| e.into_inner()).clear();
        clear();
        let first = draw(640, 480);
        let kept = TEXT_DRAWN.lock().unwrap_or_else(|e| e.into_inner()).len();
        assert!(kept >= 4, "{kept} lines kept");
        assert!(
            draw(640, 480) == first,
            "drawn from the cache, the bytes differ"
        );
        let other = draw(800, 600);
        assert!(other != first);
        clear();
        assert!(draw(800, 600) == other, "drawn afresh, the bytes differ");
    }

    #[test]
    fn annotate_font_is_bundled_and_parses() {
        assert!(font().is_some());
        assert!(text_width(20.0, "10 mm") > 30.0);
        assert_eq!(text_width(20.0, ""), 0.0);
        assert!(text_width(40.0, "abc") > 1.9 * text_width(20.0, "abc"));
    }

    #[test]
    fn annotate_nice_ticks_exact() {
        assert_eq!(
            nice_ticks(-200.0, 200.0, 7),
            vec![-200.0, -100.0, 0.0, 100.0, 200.0]
        );
        assert_eq!(
            nice_ticks(-30.0, 30.0, 7),
            vec![-30.0, -20.0, -10.0, 0.0, 10.0, 20.0, 30.0]
        );
        assert_eq!(
            nice_ticks(30.0, 90.0, 7),
            vec![30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0]
        );
        assert_eq!(
            nice_ticks(0.0, 200.0, 7),
            vec![0.0, 50.0, 100.0, 150.0, 200.0]
        );
        assert_eq!(
            nice_ticks(0.0, 1000.0, 7),
            vec![0.0, 200.0, 400.0, 600.0, 800.0, 1000.0]
        );
        assert_eq!(
            nice_ticks(-12.0, 47.0, 7),
            vec![-10.0, 0.0, 10.0, 20.0, 30.0, 40.0]
        );
        assert_eq!(
            nice_ticks(0.0, 120.01, 7),
            vec![0.0, 20.0, 40.0, 60.0, 80.0, 100.0, 120.0]
        );
        assert_eq!(nice_ticks(0.0, 1.0, 6), vec![0.0, 0.2, 0.4, 0.6, 0.8, 1.0]);
        assert_eq!(
            nice_ticks(0.1, 0.35, 6),
            vec![0.1, 0.15, 0.2, 0.25, 0.3, 0.35]
        );
        assert_eq!(nice_ticks(5.0, 5.0, 7), vec![5.0]);
        assert!(nice_ticks(1.0, 0.0, 7).is_empty());
        assert!(nice_ticks(f64::NAN, 1.0, 7).is_empty());
        assert!(nice_ticks(0.0, 1.0, 0).is_empty());
        // Never more than asked, whatever the range.
        for (lo, hi) in [(-1e6, 3.3e6), (0.0013, 0.0187), (-7.0, 7.0), (59.0, 61.0)] {
            for n in 2..10 {
                let t = nice_ticks(lo, hi, n);
                assert!(!t.is_empty() && t.len() <= n, "{lo} {hi} {n}: {t:?}");
                assert!(t.iter().all(|v| *v >= lo - 1e-9 && *v <= hi + 1e-9));
            }
        }
    }

    #[test]
    fn annotate_nice_length_exact() {
        assert_eq!(nice_length(17.3), 20.0);
        assert_eq!(nice_length(14.0), 10.0);
        assert_eq!(nice_length(35.0), 50.0);
        assert_eq!(nice_length(3.0), 2.0);
        assert_eq!(nice_length(0.3), 0.2);
        assert_eq!(nice_length(0.04), 0.05);
        assert_eq!(nice_length(7.0), 5.0);
        assert_eq!(nice_length(7.5), 10.0);
        assert_eq!(nice_length(8.0), 10.0);
        assert_eq!(nice_length(1.0), 1.0);
        assert_eq!(nice_length(0.0), 0.0);
        assert_eq!(nice_length(-3.0), 0.0);
        assert_eq!(nice_length(f64::INFINITY), 0.0);
    }

    #[test]
    fn annotate_labels_format() {
        assert_eq!(format_tick(-200.0, 2), "\u{2212}200");
        assert_eq!(format_tick(0.0, 1), "0");
        assert_eq!(format_tick(0.25, -2), "0.25");
        assert_eq!(format_tick(-0.0, -1), "0.0");
        assert_eq!(format_length_mm(20.0), "20 mm");
        assert_eq!(format_length_mm(0.5), "500 \u{b5}m");
        assert_eq!(format_length_mm(1.0), "1 mm");
    }

    #[test]
    fn annotate_text_lands_where_asked() {
        let (w, h) = (300u32, 120u32);
        let before = canvas_bytes(w, h, 128);
        let mut buf = before.clone();
        let (x, y, px) = (40.0f32, 70.0f32, 24.0f32);
        text(
            &mut Canvas {
                width: w,
                height: h,
                rgba: &mut buf,
            },
            x,
            y,
            px,
            [255, 255, 255, 255],
            "10 mm",
        );
        let (x0, y0, x1, y1) = changed_bbox(w, &before, &buf).expect("text drew nothing");
        let tw = text_width(px, "10 mm");
        // Ink starts at the pen (within a side bearing) and spans the advance width.
        assert!((x0 as f32 - x).abs() <= 4.0, "left {x0}");
        assert!(
            ((x1 - x0) as f32 - tw).abs() <= 4.0,
            "width {} vs {tw}",
            x1 - x0
        );
        // Digits sit on the baseline and rise about a cap height above it.
        assert!((y1 as f32 - y).abs() <= 1.5, "bottom {y1}");
        let cap = metrics(px).cap;
        assert!(((y - y0 as f32) - cap).abs() <= 2.0, "top {y0}, cap {cap}");
    }

    #[test]
    fn annotate_fill_rect_exact_coverage() {
        let (w, h) = (20u32, 10u32);
        let mut buf = canvas_bytes(w, h, 0);
        let col = [10, 200, 30, 255];
        fill_rect(
            &mut Canvas {
                width: w,
                height: h,
                rgba: &mut buf,
            },
            3.0,
            2.0,
            7.0,
            5.0,
            col,
        );
        for y in 0..h {
            for x in 0..w {
                let inside = (3..7).contains(&x) && (2..5).contains(&y);
                let want = if inside { col } else { [0, 0, 0, 255] };
                assert_eq!(pixel(&buf, w, x, y), want, "({x}, {y})");
            }
        }
        // Corners in the other order, and clipping at the edges, change nothing else.
        let mut buf2 = canvas_bytes(w, h, 0);
        let mut cv = Canvas {
            width: w,
            height: h,
            rgba: &mut buf2,
        };
        fill_rect(&mut cv, 7.0, 5.0, 3.0, 2.0, col);
        fill_rect(&mut cv, -5.0, -5.0, 0.0, 100.0, col);
        assert_eq!(buf, buf2);
        // Half a pixel of coverage blends half-way.
        let mut buf3 = canvas_bytes(w, h, 0);
        fill_rect(
            &mut Canvas {
                width: w,
                height: h,
                rgba: &mut buf3,
            },
            1.0,
            1.0,
            2.5,
            2.0,
            [200, 200, 200, 255],
        );
        assert_eq!(pixel(&buf3, w, 1, 1), [200, 200, 200, 255]);
        assert_eq!(pixel(&buf3, w, 2, 1), [100, 100, 100, 255]);
    }

    #[test]
    fn annotate_line_covers_endpoints() {
        let (w, h) = (64u32, 64u32);
        let before = canvas_bytes(w, h, 0);
        let mut buf = before.clone();
        let (a, b) = ([10.3f32, 50.2f32], [55.7f32, 8.9f32]);
        line(
            &mut Canvas {
                width: w,
                height: h,
                rgba: &mut buf,
            },
            a,
            b,
            2.0,
            [255, 255, 255, 255],
        );
        for p in [a, b, [0.5 * (a[0] + b[0]), 0.5 * (a[1] + b[1])]] {
            let v = pixel(&buf, w, p[0] as u32, p[1] as u32);
            assert!(v[0] > 150, "{p:?}: {v:?}");
        }
        let (x0, y0, x1, y1) = changed_bbox(w, &before, &buf).unwrap();
        assert!(
            x0 >= 8 && y0 >= 7 && x1 <= 58 && y1 <= 53,
            "{x0} {y0} {x1} {y1}"
        );
        // Far from the line nothing changes.
        assert_eq!(pixel(&buf, w, 10, 10), [0, 0, 0, 255]);
        assert_eq!(pixel(&buf, w, 55, 50), [0, 0, 0, 255]);
    }

    #[test]
    fn annotate_arrow_tip_and_tail() {
        let (w, h) = (80u32, 40u32);
        let mut buf = canvas_bytes(w, h, 0);
        arrow(
            &mut Canvas {
                width: w,
                height: h,
                rgba: &mut buf,
            },
            [10.0, 20.0],
            [70.0, 20.0],
            2.0,
            [255, 255, 255, 255],
        );
        assert!(pixel(&buf, w, 10, 19)[0] > 100 || pixel(&buf, w, 10, 20)[0] > 100);
        assert!(pixel(&buf, w, 68, 19)[0] > 100 || pixel(&buf, w, 68, 20)[0] > 100);
        // The head is wider than the shaft; nothing past the tip.
        assert!(pixel(&buf, w, 62, 17)[0] > 100);
        assert_eq!(pixel(&buf, w, 30, 16), [0, 0, 0, 255]);
        assert_eq!(pixel(&buf, w, 72, 20), [0, 0, 0, 255]);
    }

    #[test]
    fn annotate_draws_every_element() {
        let (w, h) = (1024u32, 768u32);
        let a = sample_annotation();
        let before = canvas_bytes(w, h, 128);
        let mut buf = before.clone();
        annotate(
            &mut Canvas {
                width: w,
                height: h,
                rgba: &mut buf,
            },
            &a,
        );
        let lay = layout(w, h, &a);
        let title = lay.title.unwrap();
        assert!(title.x0 < 40.0 && title.y0 < 40.0, "{title:?}");
        assert!(count_changed_in(w, &before, &buf, title) > 300);
        let cb = lay.colorbar.unwrap();
        assert!(cb.x1 > 0.9 * w as f32, "{cb:?}");
        assert!(count_changed_in(w, &before, &buf, cb) > 2000);
        let sb = lay.scale_bar.unwrap();
        assert!(sb.x0 < 40.0 && sb.y1 > 0.9 * h as f32, "{sb:?}");
        assert!(count_changed_in(w, &before, &buf, sb) > 300);
        assert!(count_changed_in(w, &before, &buf, lay.triad.unwrap()) > 200);
        assert!(count_changed_in(w, &before, &buf, lay.spread.unwrap()) > 100);

        // Strip size and its end colours.
        let strip = lay.colorbar_strip.unwrap();
        assert!((strip.width() - 0.03 * w as f32).abs() <= 1.0);
        assert!((strip.height() - 0.6 * h as f32).abs() <= 1.0);
        let colors = &a.colorbar.as_ref().unwrap().colors;
        let (last, first) = (colors[colors.len() - 1], colors[0]);
        let mid_x = (0.5 * (strip.x0 + strip.x1)) as u32;
        let top = pixel(&buf, w, mid_x, strip.y0 as u32);
        let bottom = pixel(&buf, w, mid_x, strip.y1 as u32 - 1);
        for ch in 0..3 {
            assert!(
                (top[ch] as f32 - last[ch] * 255.0).abs() <= 1.0,
                "top {top:?}"
            );
            assert!(
                (bottom[ch] as f32 - first[ch] * 255.0).abs() <= 1.0,
                "bottom {bottom:?}"
            );
        }

        // Nothing is drawn in the middle of the image, where the volume goes.
        let centre = Rect {
            x0: 0.3 * w as f32,
            y0: 0.3 * h as f32,
            x1: 0.7 * w as f32,
            y1: 0.7 * h as f32,
        };
        assert_eq!(count_changed_in(w, &before, &buf, centre), 0);
    }

    #[test]
    fn annotate_scale_bar_is_round_and_sized() {
        for (w, h, mmpp) in [
            (1024u32, 768u32, 0.1f64),
            (640, 480, 0.16),
            (1920, 1080, 0.0531),
        ] {
            let a = Annotation {
                scale_bar_mm_per_px: Some(mmpp),
                ..Default::default()
            };
            let p = plan(w, h, &a);
            let s = p.scale.unwrap();
            let mm = s.bar.width() as f64 * mmpp;
            let frac = s.bar.width() / w as f32;
            assert!((0.12..=0.32).contains(&frac), "{w}: {frac}");
            assert_eq!(nice_length(mm), nice_length(0.2 * w as f64 * mmpp));
            assert!(s.label.s.ends_with("mm"), "{}", s.label.s);
        }
        let p = plan(1024, 768, &sample_annotation());
        assert_eq!(p.scale.unwrap().label.s, "20 mm");
    }

    #[test]
    fn annotate_layout_does_not_overlap() {
        let a = sample_annotation();
        for (w, h) in [(1024u32, 768u32), (640, 480), (1920, 1080), (800, 800)] {
            let lay = layout(w, h, &a);
            let boxes = lay.boxes();
            assert_eq!(boxes.len(), 5);
            for (i, (na, ra)) in boxes.iter().enumerate() {
                assert!(
                    ra.x0 >= 0.0 && ra.y0 >= 0.0 && ra.x1 <= w as f32 && ra.y1 <= h as f32,
                    "{w}x{h}: {na} {ra:?} leaves the image"
                );
                for (nb, rb) in &boxes[i + 1..] {
                    assert!(
                        !ra.overlaps(rb),
                        "{w}x{h}: {na} {ra:?} overlaps {nb} {rb:?}"
                    );
                }
            }
        }
    }

    #[test]
    fn annotate_text_scales_with_image() {
        let small = style(640, 480, true);
        let base = style(1024, 768, true);
        let big = style(1920, 1080, true);
        assert!((base.title_px - 21.0).abs() < 1e-3);
        assert!(small.small_px >= 11.0 && small.title_px >= 15.0);
        assert!(big.title_px > base.title_px && base.title_px > small.title_px);
    }

    #[test]
    fn annotate_is_deterministic() {
        let a = sample_annotation();
        let run = || {
            let mut buf = canvas_bytes(640, 480, 90);
            annotate(
                &mut Canvas {
                    width: 640,
                    height: 480,
                    rgba: &mut buf,
                },
                &a,
            );
            buf
        };
        assert_eq!(run(), run());
    }

    #[test]
    fn annotate_tolerates_odd_input() {
        let mut buf = vec![0u8; 16]; // shorter than 10 x 10 x 4
        let mut c = Canvas {
            width: 10,
            height: 10,
            rgba: &mut buf,
        };
        let mut a = sample_annotation();
        annotate(&mut c, &a);
        a.colorbar = Some(ColorBar {
            colors: vec![],
            lo_um: f64::NAN,
            hi_um: 1.0,
            label: String::new(),
        });
        a.scale_bar_mm_per_px = Some(-1.0);
        a.triad = Some([[f32::NAN, 0.0], [0.0, 0.0], [1.0, 0.0]]);
        a.spread = Some(([0.0, 0.0], "spread".into()));
        let mut buf2 = canvas_bytes(64, 48, 0);
        annotate(
            &mut Canvas {
                width: 64,
                height: 48,
                rgba: &mut buf2,
            },
            &a,
        );
        line(&mut c, [f32::NAN, 0.0], [1.0, 1.0], 1.0, [255; 4]);
        arrow(&mut c, [1.0, 1.0], [1.0, 1.0], 1.0, [255; 4]);
        text(&mut c, 0.0, 5.0, f32::INFINITY, [255; 4], "x");
    }

    /// What an annotated image must show: the title in the foreground colour; the colour bar's
    /// rows running through `a`'s colours in order from bottom to top, hidden ones (alpha 0)
    /// as the grey checker; a scale bar `mm` long in the bottom left.
    fn assert_annotated(buf: &[u8], w: u32, h: u32, a: &Annotation, mm: f64) {
        let name = format!("{w}x{h}");
        let fg = style(w, h, a.dark_background).fg;
        let lay = layout(w, h, a);
        let title = lay.title.unwrap();
        let ink = (title.y0.max(0.0) as u32..title.y1.ceil() as u32)
            .flat_map(|y| (title.x0.max(0.0) as u32..title.x1.ceil() as u32).map(move |x| (x, y)))
            .filter(|&(x, y)| {
                let p = pixel(buf, w, x, y);
                (0..3).all(|c| p[c].abs_diff(fg[c]) <= 40)
            })
            .count();
        assert!(ink > 150, "{name}: {ink} title pixels in the text colour");

        // Colour bar, one column, bottom to top: a run per colour, the hidden ones as grey.
        let strip = lay.colorbar_strip.unwrap();
        let to_rgba = |c: [f32; 4]| [to_u8(c[0]), to_u8(c[1]), to_u8(c[2]), 255];
        let mut seen: Vec<Option<[u8; 4]>> = Vec::new();
        for y in (strip.y0 as u32..strip.y1 as u32).rev() {
            let p = pixel(buf, w, strip.x0 as u32 + 1, y);
            let token = (p != [110, 110, 110, 255] && p != [170, 170, 170, 255]).then_some(p);
            if seen.last() != Some(&token) {
                seen.push(token);
            }
        }
        let mut want: Vec<Option<[u8; 4]>> = Vec::new();
        for c in &a.colorbar.as_ref().unwrap().colors {
            let token = (c[3] > 0.0).then(|| to_rgba(*c));
            if want.last() != Some(&token) {
                want.push(token);
            }
        }
        assert_eq!(seen, want, "{name}: colour bar rows, bottom to top");
        // The scale bar: the longest run of foreground pixels in a row of the bottom left.
        let run = (h * 4 / 5..h)
            .map(|y| {
                let (mut best, mut cur) = (0u32, 0u32);
                for x in 0..w / 2 {
                    cur = if pixel(buf, w, x, y) == fg {
                        cur + 1
                    } else {
                        0
                    };
                    best = best.max(cur);
                }
                best
            })
            .max()
            .unwrap();
        let px = mm / a.scale_bar_mm_per_px.unwrap();
        assert!(
            (run as f64 - px).abs() <= 1.0,
            "{name}: scale bar {run} px, {mm} mm is {px} px"
        );
        assert_eq!(plan(w, h, a).scale.unwrap().label.s, format_length_mm(mm));
    }

    #[test]
    fn annotate_example_png() {
        let (w, h) = (1024u32, 768u32);
        let mut buf = vec![0u8; (w * h * 4) as usize];
        // A dark backdrop with a soft disc standing in for a rendered volume.
        for y in 0..h {
            for x in 0..w {
                let i = ((y * w + x) * 4) as usize;
                let (dx, dy) = (x as f32 - 512.0, y as f32 - 400.0);
                let r = (dx * dx + dy * dy).sqrt() / 300.0;
                let t = (1.0 - r).clamp(0.0, 1.0);
                let c = crate::figures::colormap::Colormap::CoolWarm
                    .sample(0.5 + 0.5 * (dx / 300.0).clamp(-1.0, 1.0));
                let bg = 18.0 + 10.0 * (y as f32 / h as f32);
                for ch in 0..3 {
                    buf[i + ch] = (bg * (1.0 - t) + c[ch] * 255.0 * t).round() as u8;
                }
                buf[i + 3] = 255;
            }
        }
        let mut a = sample_annotation();
        // Hide the +-30 um band, as the enhanced volumes do (entries 27-36 of 64).
        if let Some(cb) = a.colorbar.as_mut() {
            let n = cb.colors.len();
            for (i, c) in cb.colors.iter_mut().enumerate() {
                let v = -200.0 + 400.0 * (i as f64 + 0.5) / n as f64;
                if v.abs() < 30.0 {
                    c[3] = 0.0;
                }
            }
            let hidden: Vec<usize> = (0..n).filter(|&i| cb.colors[i][3] == 0.0).collect();
            assert_eq!(hidden, (27..=36).collect::<Vec<_>>());
        }
        let draw = |w: u32, h: u32, buf: &mut Vec<u8>, a: &Annotation, file: &str, mm: f64| {
            annotate(
                &mut Canvas {
                    width: w,
                    height: h,
                    rgba: buf,
                },
                a,
            );
            let path = std::env::temp_dir().join(file);
            image::save_buffer(&path, buf, w, h, image::ExtendedColorType::Rgba8).unwrap();
            assert_annotated(buf, w, h, a, mm);
        };
        // 0.1 mm per pixel: 20 mm is 200 px.
        draw(w, h, &mut buf, &a, "annotate_example.png", 20.0);
        // Also a light-background, small variant: 10 mm, 100 px.
        let (w2, h2) = (640u32, 480u32);
        let mut buf2 = canvas_bytes(w2, h2, 236);
        a.dark_background = false;
        draw(
            w2,
            h2,
            &mut buf2,
            &a,
            "annotate_example_640_light.png",
            10.0,
        );
        // Full HD, oblique view: foreshortened triad, diagonal spread, thickness band hidden.
        let (w3, h3) = (1920u32, 1080u32);
        let mut buf3 = canvas_bytes(w3, h3, 12);
        a.dark_background = true;
        a.triad = Some([[0.94, 0.21], [-0.34, 0.36], [0.0, -0.93]]);
        a.spread = Some(([0.71, -0.71], "spread \u{2212}Y".into()));
        a.scale_bar_mm_per_px = Some(0.0531);
        if let Some(cb) = a.colorbar.as_mut() {
            cb.lo_um = 0.0;
            cb.hi_um = 150.0;
            cb.label = "powder layer thickness (\u{b5}m)".into();
        }
        // 20 mm at 0.0531 mm per pixel: 376.6 px.
        draw(w3, h3, &mut buf3, &a, "annotate_example_1920.png", 20.0);
    }
}
