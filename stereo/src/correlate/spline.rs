//! Cubic B-spline interpolation of an image from prefiltered coefficients: values anywhere,
//! gradients, and rows of samples along a line for the subset sampler.

use rayon::prelude::*;
use wide::{f32x4, i32x4};

use crate::image::GrayImage;

/// Cubic B-spline coefficients of an image (Unser's recursive prefilter, mirror boundary),
/// so interpolation reproduces the pixels exactly and is smooth between them.
#[derive(Debug, Clone)]
pub struct Spline {
    pub(super) width: usize,
    pub(super) height: usize,
    c: Vec<f32>,
}

/// Lines filtered together: a strip of columns (or a band of rows) in f64 fits in L2.
const STRIP: usize = 16;

/// The prefilter of `lanes` interleaved lines at once: element `k` of line `i` is
/// `s[k * lanes + i]`, so each step of the recursion is one multiply-add across all lines
/// (vectorised, and not waiting on the step before). Each line sees the
/// same operations in the same order whatever `lanes` is, so the result does not depend on it.
fn prefilter_lanes(s: &mut [f64], lanes: usize) {
    let n = s.len() / lanes;
    if n < 2 {
        return;
    }
    let z = 3f64.sqrt() - 2.0;
    for v in s.iter_mut() {
        *v *= 6.0;
    }
    // Initial causal coefficient, truncated where z^k is below 1e-12.
    let horizon = (((1e-12f64).ln() / z.abs().ln()).ceil() as usize).min(n);
    let (first, rest) = s.split_at_mut(lanes);
    let mut zn = z;
    for k in 1..horizon {
        let row = &rest[(k - 1) * lanes..k * lanes];
        for (a, v) in first.iter_mut().zip(row) {
            *a += zn * v;
        }
        zn *= z;
    }
    for k in 1..n {
        let (prev, cur) = s[(k - 1) * lanes..(k + 1) * lanes].split_at_mut(lanes);
        for (c, p) in cur.iter_mut().zip(prev.iter()) {
            *c += z * p;
        }
    }
    let (prev, last) = s[(n - 2) * lanes..].split_at_mut(lanes);
    for (l, p) in last.iter_mut().zip(prev.iter()) {
        *l = (z / (z * z - 1.0)) * (z * p + *l);
    }
    for k in (0..n - 1).rev() {
        let (cur, next) = s[k * lanes..(k + 2) * lanes].split_at_mut(lanes);
        for (c, nx) in cur.iter_mut().zip(next.iter()) {
            *c = z * (nx - *c);
        }
    }
}

#[inline]
fn weights(t: f64) -> [f64; 4] {
    let t2 = t * t;
    let t3 = t2 * t;
    let u = 1.0 - t;
    [
        u * u * u / 6.0,
        (3.0 * t3 - 6.0 * t2 + 4.0) / 6.0,
        (-3.0 * t3 + 3.0 * t2 + 3.0 * t + 1.0) / 6.0,
        t3 / 6.0,
    ]
}

/// `c[at..at + 4]` in lanes (zeros past the end, which callers never reach: their blocks
/// are inside by [`Spline::block_inside`]).
#[inline(always)]
fn load4(c: &[f32], at: usize) -> f32x4 {
    match c.get(at..at + 4) {
        Some(&[a, b, cc, d]) => f32x4::new([a, b, cc, d]),
        _ => f32x4::ZERO,
    }
}

/// [`weights`] of four values of `t` at once, one per lane: weight `i` of each.
#[inline]
fn cubic_weights(t: f32x4) -> [f32x4; 4] {
    let c = |a: f32, b: f32, c: f32, d: f32| {
        f32x4::splat(a)
            .mul_add(t, f32x4::splat(b))
            .mul_add(t, f32x4::splat(c))
            .mul_add(t, f32x4::splat(d))
    };
    [
        c(-1.0 / 6.0, 0.5, -0.5, 1.0 / 6.0),
        c(0.5, -1.0, 0.0, 4.0 / 6.0),
        c(-0.5, 0.5, 0.5, 1.0 / 6.0),
        c(1.0 / 6.0, 0.0, 0.0, 0.0),
    ]
}

#[inline]
fn dweights(t: f64) -> [f64; 4] {
    let u = 1.0 - t;
    [
        -u * u / 2.0,
        (3.0 * t * t - 4.0 * t) / 2.0,
        (-3.0 * t * t + 2.0 * t + 1.0) / 2.0,
        t * t / 2.0,
    ]
}

impl Spline {
    pub fn new(img: &GrayImage) -> Spline {
        let (w, h) = (img.width, img.height);
        let mut c: Vec<f32> = vec![0.0; w * h];
        // Rows, a band of STRIP at a time, interleaved so that the recursion steps along
        // all of them together: one row alone waits on each step's multiply-add.
        c.par_chunks_mut(w * STRIP)
            .zip(img.data.par_chunks(w * STRIP))
            .for_each(|(out, rows)| {
                let lanes = rows.len() / w;
                let mut buf = vec![0f64; rows.len()];
                for (i, row) in rows.chunks_exact(w).enumerate() {
                    for (x, &v) in row.iter().enumerate() {
                        buf[x * lanes + i] = v as f64;
                    }
                }
                prefilter_lanes(&mut buf, lanes);
                for (i, row) in out.chunks_exact_mut(w).enumerate() {
                    for (x, o) in row.iter_mut().enumerate() {
                        *o = buf[x * lanes + i] as f32;
                    }
                }
            });
        // Columns, a strip at a time: reading a column alone would touch a cache line
        // per pixel, and transposing the image costs two such passes.
        // Strip k is `strips[k * STRIP * h..]`, row-major, STRIP wide (the last one less).
        let mut strips = vec![0f32; w * h];
        strips
            .par_chunks_mut((h * STRIP).max(1))
            .enumerate()
            .for_each(|(k, out)| {
                let (x0, x1) = (k * STRIP, ((k + 1) * STRIP).min(w));
                let mut buf: Vec<f64> = (0..h)
                    .flat_map(|y| c[y * w + x0..y * w + x1].iter().map(|&v| v as f64))
                    .collect();
                prefilter_lanes(&mut buf, x1 - x0);
                for (o, v) in out.iter_mut().zip(buf) {
                    *o = v as f32;
                }
            });
        c.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
            for (k, strip) in strips.chunks((h * STRIP).max(1)).enumerate() {
                let sw = strip.len() / h;
                out[k * STRIP..k * STRIP + sw].copy_from_slice(&strip[y * sw..(y + 1) * sw]);
            }
        });
        Spline {
            width: w,
            height: h,
            c,
        }
    }

    /// The coefficients, row-major `width x height`.
    pub fn coefficients(&self) -> &[f32] {
        &self.c
    }

    #[inline]
    fn coef(&self, x: isize, y: isize) -> f64 {
        // Mirrored at the border, as the prefilter assumes.
        let mirror = |v: isize, n: usize| {
            let n = n as isize;
            let v = if v < 0 {
                -v
            } else if v >= n {
                2 * (n - 1) - v
            } else {
                v
            };
            v.clamp(0, n - 1) as usize
        };
        let xi = mirror(x, self.width);
        let yi = mirror(y, self.height);
        self.c[yi * self.width + xi] as f64
    }

    /// Interpolated value at (x, y); `None` outside the image.
    #[inline]
    pub fn value(&self, x: f64, y: f64) -> Option<f64> {
        if !(x >= 0.0 && y >= 0.0 && x <= (self.width - 1) as f64 && y <= (self.height - 1) as f64)
        {
            return None;
        }
        // x, y >= 0 here, so truncation is floor (and, unlike f64::floor without SSE4.1,
        // no call into libm on this hot path).
        let (xi, yi) = (x as usize, y as usize);
        let (wx, wy) = (weights(x - xi as f64), weights(y - yi as f64));
        let (ix, iy) = (xi as isize - 1, yi as isize - 1);
        if ix >= 0 && iy >= 0 && ix + 3 < self.width as isize && iy + 3 < self.height as isize {
            // Fast path: no clamping inside the image.
            let (ix, iy) = (ix as usize, iy as usize);
            let mut acc = 0.0;
            for (j, wyj) in wy.iter().enumerate() {
                let row = &self.c[(iy + j) * self.width + ix..(iy + j) * self.width + ix + 4];
                acc += wyj
                    * (wx[0] * row[0] as f64
                        + wx[1] * row[1] as f64
                        + wx[2] * row[2] as f64
                        + wx[3] * row[3] as f64);
            }
            return Some(acc);
        }
        let mut acc = 0.0;
        for (j, wyj) in wy.iter().enumerate() {
            for (i, wxi) in wx.iter().enumerate() {
                acc += wyj * wxi * self.coef(ix + i as isize, iy + j as isize);
            }
        }
        Some(acc)
    }

    /// Whether every point of the segment from (x0, y0) to (x1, y1) has its 4 x 4
    /// coefficient block inside the image (no mirroring needed).
    #[inline]
    pub(super) fn block_inside(&self, x0: f64, y0: f64, x1: f64, y1: f64) -> bool {
        let (w, h) = ((self.width - 3) as f64, (self.height - 3) as f64);
        x0.min(x1) >= 1.0 && y0.min(y1) >= 1.0 && x0.max(x1) < w && y0.max(y1) < h
    }

    /// Values at `out.len()` points from (x, y) in steps of (sx, sy), every one of them
    /// inside by [`Spline::block_inside`]. Four samples at a time, one per f32 lane: the
    /// weights are four polynomial evaluations for all of them. Where the four fall in
    /// consecutive cells of one row of cells (a subset row under a near-identity warp:
    /// almost always), column `i` of their blocks' row `j` is one contiguous load; else the
    /// blocks are gathered and transposed into lanes row by row. Both sum in the same order,
    /// so they give the same bits. Positions step in 32.32 fixed point, so the k-th sample
    /// is where `x + k sx` is to 1e-7 px with no rounding drift.
    pub(super) fn line_inside(&self, x: f64, y: f64, sx: f64, sy: f64, out: &mut [f32]) {
        self.line_inside_with(x, y, sx, sy, out, true);
    }

    /// [`Spline::line_inside`], with the contiguous loads or (`contiguous` false) always
    /// the gather, so tests can hold one against the other.
    #[inline(always)]
    fn line_inside_with(
        &self,
        x: f64,
        y: f64,
        sx: f64,
        sy: f64,
        out: &mut [f32],
        contiguous: bool,
    ) {
        const ONE: f64 = (1u64 << 32) as f64;
        const FRACTION: f32 = 1.0 / (1u32 << 24) as f32;
        let Some(last) = out.len().checked_sub(1) else {
            return;
        };
        let w = self.width;
        let fixed = |v: f64| (v * ONE).round() as i64;
        let (x, y, sx, sy) = (fixed(x), fixed(y), fixed(sx), fixed(sy));
        // Cells advance by exactly one per sample across x and stay in one row when the
        // first and fourth sample of a chunk say so, provided a step moves at most one cell
        // (x: steps of 0 or 1 cells, or 1 or 2, never both; y: all of one sign).
        let contiguous = contiguous && sx > 0 && sx < 2 << 32 && sy.abs() < 1 << 32;
        let int = |p: i64| (p as u64 >> 32) as usize;
        // The fraction's top 24 bits (exact in an f32) from the position's low 32 bits,
        // which step by wrapping u32 adds: all four lanes at once.
        let lanes_of =
            |p: i64, s: i64| i32x4::new([0i64, 1, 2, 3].map(|k| (p + k * s) as u32 as i32));
        let frac = |v: i32x4| {
            let top: i32x4 = (v >> 8) & i32x4::splat(0x00ff_ffff);
            top.round_float() * f32x4::splat(FRACTION)
        };
        let (mut px0, mut py0) = (x, y);
        let (mut fxv, mut fyv) = (lanes_of(x, sx), lanes_of(y, sy));
        let (sx4, sy4) = (4 * sx, 4 * sy);
        let (fsx4, fsy4) = (
            i32x4::splat(sx4 as u32 as i32),
            i32x4::splat(sy4 as u32 as i32),
        );
        for (c, chunk) in out.chunks_mut(4).enumerate() {
            let full = 4 * c + 3 <= last;
            let (wx, wy) = if full {
                (cubic_weights(frac(fxv)), cubic_weights(frac(fyv)))
            } else {
                // Lanes past the end repeat the last sample, which is inside.
                let at = |p: i64, s: i64| {
                    [0, 1, 2, 3].map(|l| (p + (4 * c + l).min(last) as i64 * s) as u32 as i32)
                };
                (
                    cubic_weights(frac(i32x4::new(at(x, sx)))),
                    cubic_weights(frac(i32x4::new(at(y, sy)))),
                )
            };
            let in_a_row = contiguous
                && full
                && int(px0 + 3 * sx) == int(px0) + 3
                && int(py0 + 3 * sy) == int(py0);
            let mut acc = f32x4::ZERO;
            if in_a_row {
                let corner = (int(py0) - 1) * w + int(px0) - 1;
                for (j, wyj) in wy.iter().enumerate() {
                    let at = corner + j * w;
                    let mut v = wx[0] * load4(&self.c, at);
                    for (i, wxi) in wx.iter().enumerate().skip(1) {
                        v = wxi.mul_add(load4(&self.c, at + i), v);
                    }
                    acc = wyj.mul_add(v, acc);
                }
            } else {
                let mut base = [0usize; 4];
                for (l, b) in base.iter_mut().enumerate() {
                    let k = if full {
                        l
                    } else {
                        (4 * c + l).min(last) - 4 * c
                    } as i64;
                    *b = (int(py0 + k * sy) - 1) * w + int(px0 + k * sx) - 1;
                }
                for (j, wyj) in wy.iter().enumerate() {
                    let off = j * w;
                    // Column i of the four blocks' row j, one sample per lane (explicit
                    // loads: an array `map` here is not inlined).
                    let cols = f32x4::transpose([
                        load4(&self.c, base[0] + off),
                        load4(&self.c, base[1] + off),
                        load4(&self.c, base[2] + off),
                        load4(&self.c, base[3] + off),
                    ]);
                    let mut v = wx[0] * cols[0];
                    for i in 1..4 {
                        v = wx[i].mul_add(cols[i], v);
                    }
                    acc = wyj.mul_add(v, acc);
                }
            }
            (px0, py0) = (px0 + sx4, py0 + sy4);
            (fxv, fyv) = (fxv + fsx4, fyv + fsy4);
            if full {
                chunk.copy_from_slice(&acc.to_array());
            } else {
                for (o, v) in chunk.iter_mut().zip(acc.to_array()) {
                    *o = v;
                }
            }
        }
    }

    /// The gradient at pixel (x, y): [`Spline::value_grad`] at a whole position, where the
    /// cubic B-spline weights are (1, 4, 1) / 6 and its derivative's (-1, 0, 1) / 2, so
    /// each component is a 3 x 2 stencil of coefficients.
    pub(super) fn grad_at_pixel(&self, x: usize, y: usize) -> (f64, f64) {
        let w = self.width;
        if x == 0 || y == 0 || x + 1 >= w || y + 1 >= self.height {
            let (_, gx, gy) = self.value_grad(x as f64, y as f64);
            return (gx, gy);
        }
        let c = |dx: usize, dy: usize| self.c[(y + dy - 1) * w + x + dx - 1] as f64;
        let gx = (c(2, 0) - c(0, 0) + 4.0 * (c(2, 1) - c(0, 1)) + c(2, 2) - c(0, 2)) / 12.0;
        let gy = (c(0, 2) - c(0, 0) + 4.0 * (c(1, 2) - c(1, 0)) + c(2, 2) - c(2, 0)) / 12.0;
        (gx, gy)
    }

    /// Value and gradient at (x, y), clamped to the image.
    pub fn value_grad(&self, x: f64, y: f64) -> (f64, f64, f64) {
        let (fx, fy) = (x.floor(), y.floor());
        let (wx, wy) = (weights(x - fx), weights(y - fy));
        let (dx, dy) = (dweights(x - fx), dweights(y - fy));
        let (ix, iy) = (fx as isize - 1, fy as isize - 1);
        let (mut v, mut gx, mut gy) = (0.0, 0.0, 0.0);
        for j in 0..4 {
            for i in 0..4 {
                let c = self.coef(ix + i as isize, iy + j as isize);
                v += wy[j] * wx[i] * c;
                gx += wy[j] * dx[i] * c;
                gy += dy[j] * wx[i] * c;
            }
        }
        (v, gx, gy)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::correlate::tests::test_image;

    /// The 1-D prefilter of one line, written out plainly: the oracle of the strip pass.
    fn prefilter_one(line: &mut [f64]) {
        let n = line.len();
        if n < 2 {
            return;
        }
        let z = 3f64.sqrt() - 2.0;
        line.iter_mut().for_each(|v| *v *= 6.0);
        let horizon = (((1e-12f64).ln() / z.abs().ln()).ceil() as usize).min(n);
        let mut zn = z;
        let mut sum = line[0];
        for v in line.iter().take(horizon).skip(1) {
            sum += zn * v;
            zn *= z;
        }
        line[0] = sum;
        for k in 1..n {
            line[k] += z * line[k - 1];
        }
        line[n - 1] = (z / (z * z - 1.0)) * (z * line[n - 2] + line[n - 1]);
        for k in (0..n - 1).rev() {
            line[k] = z * (line[k + 1] - line[k]);
        }
    }

    #[test]
    fn the_banded_prefilter_gives_each_lines_own_filter_bit_for_bit() {
        // Widths below, at and across the strip width, a last strip of one column, and
        // heights of one and two rows (no filter, the shortest filter).
        for &(w, h) in &[
            (37usize, 23usize),
            (16, 30),
            (17, 5),
            (5, 2),
            (9, 1),
            (1, 12),
        ] {
            let img = test_image(w, h);
            let sp = Spline::new(&img);
            let mut rows: Vec<f64> = img.data.iter().map(|&v| v as f64).collect();
            for r in rows.chunks_mut(w) {
                prefilter_one(r);
                r.iter_mut().for_each(|v| *v = *v as f32 as f64);
            }
            for x in 0..w {
                let mut col: Vec<f64> = (0..h).map(|y| rows[y * w + x]).collect();
                prefilter_one(&mut col);
                for (y, v) in col.iter().enumerate() {
                    assert_eq!(
                        sp.coefficients()[y * w + x].to_bits(),
                        (*v as f32).to_bits(),
                        "{w} x {h} at ({x}, {y})"
                    );
                }
            }
        }
    }

    #[test]
    fn the_pixel_stencil_gradient_is_the_spline_gradient_everywhere() {
        let img = test_image(23, 17);
        let sp = Spline::new(&img);
        for y in 0..17 {
            for x in 0..23 {
                let (_, ex, ey) = sp.value_grad(x as f64, y as f64);
                let (gx, gy) = sp.grad_at_pixel(x, y);
                assert!(
                    (gx - ex).abs() < 1e-9 && (gy - ey).abs() < 1e-9,
                    "({x},{y}): {gx},{gy} vs {ex},{ey}"
                );
            }
        }
    }

    #[test]
    fn spline_reproduces_pixels_and_is_smooth() {
        let img = test_image(40, 30);
        let sp = Spline::new(&img);
        for &(x, y) in &[(0usize, 0usize), (5, 7), (20, 15), (39, 29)] {
            let v = sp.value(x as f64, y as f64).expect("inside");
            assert!(
                (v - img.at(x, y) as f64).abs() < 1e-3,
                "({x},{y}): {v} vs {}",
                img.at(x, y)
            );
        }
        // Between pixels of a smooth image the spline is close to the function itself.
        let f = |x: f64, y: f64| {
            100.0 + 50.0 * (0.37 * x).sin() * (0.23 * y).cos() + 20.0 * (0.11 * (x + 2.0 * y)).sin()
        };
        let v = sp.value(10.5, 12.25).expect("inside");
        assert!(
            (v - f(10.5, 12.25)).abs() < 0.05,
            "{v} vs {}",
            f(10.5, 12.25)
        );
        let (_, gx, gy) = sp.value_grad(10.5, 12.25);
        let (ex, ey) = (
            (f(10.501, 12.25) - f(10.499, 12.25)) / 0.002,
            (f(10.5, 12.251) - f(10.5, 12.249)) / 0.002,
        );
        assert!(
            (gx - ex).abs() < 0.1 && (gy - ey).abs() < 0.1,
            "{gx},{gy} vs {ex},{ey}"
        );
        assert!(sp.value(-0.1, 3.0).is_none() && sp.value(3.0, 29.5).is_none());
    }

    #[test]
    fn the_line_kernel_matches_the_reference_interpolation_up_to_the_border() {
        let img = test_image(40, 30);
        let sp = Spline::new(&img);
        // Slanted lines with fractional steps, the last one ending at the inside limit.
        for &(x, y, sx, sy, n) in &[
            (1.0, 1.0, 1.0, 0.0, 30),
            (2.3, 4.7, 0.93, 0.041, 25),
            (5.5, 26.9, 1.07, -0.013, 30),
            (3.0, 10.25, 1.0, 0.0, 33),
        ] {
            let end = (x + sx * (n - 1) as f64, y + sy * (n - 1) as f64);
            assert!(sp.block_inside(x, y, end.0, end.1), "({x}, {y}) .. {end:?}");
            let mut out = vec![0f32; n];
            sp.line_inside(x, y, sx, sy, &mut out);
            for (k, v) in out.iter().enumerate() {
                let (px, py) = (x + sx * k as f64, y + sy * k as f64);
                let want = sp.value(px, py).expect("inside");
                assert!(
                    (*v as f64 - want).abs() < 1e-3,
                    "({px}, {py}): {v} vs {want}"
                );
            }
        }
        // The contiguous loads give the gather's bits, on lines that stay in one row of
        // cells, that cross rows (sy), that skip or repeat a cell (sx off 1), and at
        // positions just below and above a cell edge.
        for &(x, y, sx, sy, n) in &[
            (1.0, 1.0, 1.0, 0.0, 30),
            (2.3, 4.7, 1.0, 0.0, 29),
            (2.3, 4.7, 0.93, 0.041, 25),
            (5.5, 26.9, 1.07, -0.013, 30),
            (3.0 - 1e-9, 10.999_999, 1.0, 1e-7, 33),
            (7.9, 3.5, 1.25, 0.5, 20),
        ] {
            let (mut fast, mut gather) = (vec![0f32; n], vec![0f32; n]);
            sp.line_inside_with(x, y, sx, sy, &mut fast, true);
            sp.line_inside_with(x, y, sx, sy, &mut gather, false);
            assert_eq!(
                fast.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                gather.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                "({x}, {y}) step ({sx}, {sy})"
            );
        }
        // One pixel short of the border on each side is outside the fast path.
        assert!(!sp.block_inside(0.99, 5.0, 10.0, 5.0));
        assert!(!sp.block_inside(5.0, 5.0, 37.0, 5.0));
        assert!(!sp.block_inside(5.0, 5.0, 5.0, 27.0));
        assert!(sp.block_inside(5.0, 5.0, 36.99, 26.99));
    }
}
