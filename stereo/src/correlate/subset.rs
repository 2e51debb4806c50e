//! One control point's subset: the reference on the left image and its IC-GN match in the
//! right image.
//!
//! Nothing per pixel is stored per subset: the grey levels and gradients are read from the
//! image rows in place, and the steepest-descent terms are formed where they are summed.
//! Every sum runs row by row in f32 lanes (a row is one offset `dy`, so the `dy` factors
//! apply once per row) and rows add up in f64.

use nalgebra::{Matrix3, SMatrix, SVector};
use rayon::prelude::*;
use wide::f32x4;

use super::CorrelateParams;
use super::spline::Spline;
use crate::image::GrayImage;

pub(super) type Vec6 = SVector<f64, 6>;
pub(super) type Mat6 = SMatrix<f64, 6, 6>;

/// An image with its spline gradient at every pixel, as the reference side of a match
/// reads it. Computed once: neighbouring subsets overlap by all but `step` px.
pub(super) struct Texture<'a> {
    img: &'a GrayImage,
    pub(super) gx: Vec<f32>,
    pub(super) gy: Vec<f32>,
}

impl<'a> Texture<'a> {
    pub(super) fn new(img: &'a GrayImage, spline: &Spline) -> Texture<'a> {
        let w = img.width;
        let mut gx = vec![0f32; w * img.height];
        let mut gy = vec![0f32; w * img.height];
        gx.par_chunks_mut(w)
            .zip(gy.par_chunks_mut(w))
            .enumerate()
            .for_each(|(y, (rx, ry))| {
                for (x, (ox, oy)) in rx.iter_mut().zip(ry.iter_mut()).enumerate() {
                    let (dx, dy) = spline.grad_at_pixel(x, y);
                    (*ox, *oy) = (dx as f32, dy as f32);
                }
            });
        Texture { img, gx, gy }
    }

    /// The image the gradients are of.
    pub(super) fn img(&self) -> &'a GrayImage {
        self.img
    }

    /// Row `dy` of the subset of half side `half` at (x, y): grey levels, x and y gradient.
    #[inline]
    fn row(&self, x: usize, y: usize, half: usize, dy: isize) -> (&[f32], &[f32], &[f32]) {
        let start = (y as isize + dy) as usize * self.img.width + x - half;
        let range = start..start + 2 * half + 1;
        (
            &self.img.data[range.clone()],
            &self.gx[range.clone()],
            &self.gy[range],
        )
    }
}

/// Lanes `i..i + 4` of `s`, zero past its end.
#[inline]
fn lanes(s: &[f32], i: usize) -> f32x4 {
    match s.get(i..i + 4) {
        Some(&[a, b, c, d]) => f32x4::new([a, b, c, d]),
        _ => {
            let mut a = [0f32; 4];
            for (o, v) in a.iter_mut().zip(&s[i..]) {
                *o = *v;
            }
            f32x4::new(a)
        }
    }
}

/// 1 in the lanes of `i..i + 4` below `len`, 0 past it.
#[inline]
fn inside(len: usize, i: usize) -> f32x4 {
    let m = |k: usize| if i + k < len { 1.0 } else { 0.0 };
    f32x4::new([m(0), m(1), m(2), m(3)])
}

/// Weights of lanes `i..i + 4` of row `row` of a `side` px subset: the mask's, or 1 up to
/// the row's end.
#[inline]
fn weight(mask: Option<&[f32]>, side: usize, row: usize, i: usize) -> f32x4 {
    match mask {
        Some(m) => lanes(&m[row * side..(row + 1) * side], i),
        None => inside(side, i),
    }
}

/// `x` offsets of lanes `0..4` of a row of half side `half`.
#[inline]
fn first_dx(half: usize) -> f32x4 {
    f32x4::new([0.0, 1.0, 2.0, 3.0]) - f32x4::splat(half as f32)
}

#[inline]
fn sum(v: f32x4) -> f64 {
    v.reduce_add() as f64
}

/// The Gauss-Newton Hessian of the subset from its moment sums: `m[p][k]` is the sum of
/// gradient product `p` (gx gx, gx gy, gy gy) times monomial `k` (1, dx, dy, dx^2, dx dy,
/// dy^2). Row `a` of the steepest-descent image is gradient `a / 3` (x, y) times monomial
/// `a % 3` (1, dx, dy).
fn hessian(m: &[[f64; 6]; 3]) -> Mat6 {
    const PRODUCT: [[usize; 3]; 3] = [[0, 1, 2], [1, 3, 4], [2, 4, 5]];
    Mat6::from_fn(|a, b| m[a / 3 + b / 3][PRODUCT[a % 3][b % 3]])
}

/// The left subset of one control point, ready for IC-GN.
pub(super) struct Reference<'t> {
    tex: &'t Texture<'t>,
    xi: usize,
    yi: usize,
    pub(super) x0: f64,
    pub(super) y0: f64,
    /// Half the subset side, px.
    pub(super) half: usize,
    /// Mean grey level.
    mean_f: f32,
    /// The centre pixel's grey level: sums run over grey levels less this, so that a
    /// bright, flat subset loses no precision to cancellation in f32.
    shift_f: f32,
    /// `mean_f - shift_f`, exactly.
    mean_shifted: f64,
    /// Norm of the zero-mean grey levels.
    norm_f: f64,
    pub(super) hessian_inv: Mat6,
    /// Sum of the steepest-descent images over the subset.
    sd_sum: [f64; 6],
    /// Which pixels of the square take part (row-major, 1 or 0), for a subset clipped to
    /// one side of a boundary; `None`: all of them.
    mask: Option<Vec<f32>>,
    /// Pixels taking part.
    pub(super) pixels: f64,
}

/// Adds the four row sums `[x, x dx, y, y dx]` of a gradient-weighted quantity to its
/// subset sums over the steepest-descent images `(gx, gx dx, gx dy, gy, gy dx, gy dy)`.
#[inline]
fn add_row(out: &mut [f64; 6], row: [f32x4; 4], dy: f64) {
    let [x0, x1, y0, y1] = row.map(sum);
    out[0] += x0;
    out[1] += x1;
    out[2] += x0 * dy;
    out[3] += y0;
    out[4] += y1;
    out[5] += y0 * dy;
}

impl<'t> Reference<'t> {
    /// One pass over the subset: its grey-level moments, Hessian and steepest-descent sums.
    pub(super) fn new(
        tex: &'t Texture<'t>,
        x0: usize,
        y0: usize,
        half: usize,
        min_std: f64,
        mask: Option<Vec<f32>>,
    ) -> Option<Reference<'t>> {
        let side = 2 * half + 1;
        let h = half as isize;
        if mask.as_ref().is_some_and(|m| m.len() != side * side) {
            return None;
        }
        let n = match &mask {
            Some(m) => m.iter().map(|&v| v as f64).sum(),
            None => (side * side) as f64,
        };
        if n < 7.0 {
            return None;
        }
        let shift_f = tex.row(x0, y0, half, 0).0[half];
        let shift = f32x4::splat(shift_f);
        let (mut total, mut ff_shifted) = (0.0, 0.0);
        let mut m = [[0f64; 6]; 3];
        let mut sd_sum = [0f64; 6];
        for (row, dy) in (-h..=h).enumerate() {
            let (f, gx, gy) = tex.row(x0, y0, half, dy);
            let (mut ft, mut ff) = (f32x4::ZERO, f32x4::ZERO);
            // Per gradient product: its sums times 1, dx, dx^2 along the row.
            let mut r = [[f32x4::ZERO; 3]; 3];
            let mut sd = [f32x4::ZERO; 4];
            let mut dx = first_dx(half);
            for i in (0..side).step_by(4) {
                let w = weight(mask.as_deref(), side, row, i);
                let fz = (lanes(f, i) - shift) * w;
                ft += fz;
                ff = fz.mul_add(fz, ff);
                let (a, b) = (lanes(gx, i) * w, lanes(gy, i) * w);
                sd[0] += a;
                sd[1] = a.mul_add(dx, sd[1]);
                sd[2] += b;
                sd[3] = b.mul_add(dx, sd[3]);
                // The weight is 0 or 1, so it needs to appear once per product.
                for (rp, p) in r.iter_mut().zip([a * a, a * b, b * b]) {
                    let t = p * dx;
                    rp[0] += p;
                    rp[1] += t;
                    rp[2] = t.mul_add(dx, rp[2]);
                }
                dx += f32x4::splat(4.0);
            }
            total += sum(ft);
            ff_shifted += sum(ff);
            let dy = dy as f64;
            add_row(&mut sd_sum, sd, dy);
            for (mp, rp) in m.iter_mut().zip(&r) {
                let [r0, r1, r2] = rp.map(sum);
                mp[0] += r0;
                mp[1] += r1;
                mp[2] += r0 * dy;
                mp[3] += r2;
                mp[4] += r1 * dy;
                mp[5] += r0 * dy * dy;
            }
        }
        let mean = total / n;
        let norm_f = (ff_shifted - n * mean * mean).max(0.0).sqrt();
        if norm_f / n.sqrt() < min_std {
            return None;
        }
        let hessian_inv = hessian(&m).try_inverse()?;
        Some(Reference {
            tex,
            xi: x0,
            yi: y0,
            x0: x0 as f64,
            y0: y0 as f64,
            half,
            mean_f: (shift_f as f64 + mean) as f32,
            shift_f,
            mean_shifted: mean,
            norm_f,
            hessian_inv,
            sd_sum,
            mask,
            pixels: n,
        })
    }

    fn side(&self) -> usize {
        2 * self.half + 1
    }

    /// The weights of lanes `i..i + 4` of subset row `row`.
    #[inline]
    fn weight(&self, row: usize, i: usize) -> f32x4 {
        weight(self.mask.as_deref(), self.side(), row, i)
    }

    /// Mean and zero-mean norm of the sampled subset `g` (every `row_step`-th row) over the
    /// pixels taking part.
    fn moments(&self, g: &[f32], row_step: usize) -> (f64, f64) {
        let side = self.side();
        let rows = || (0..side).step_by(row_step).zip(g.chunks_exact(side));
        let (mut total, mut n) = (0.0, 0.0);
        for (row, grow) in rows() {
            let (mut acc, mut count) = (f32x4::ZERO, f32x4::ZERO);
            for i in (0..side).step_by(4) {
                let m = self.weight(row, i);
                acc = lanes(grow, i).mul_add(m, acc);
                count += m;
            }
            total += sum(acc);
            n += sum(count);
        }
        let mean = total / n.max(1.0);
        let mv = f32x4::splat(mean as f32);
        let mut ss = 0.0;
        for (row, grow) in rows() {
            let mut acc = f32x4::ZERO;
            for i in (0..side).step_by(4) {
                let d = (lanes(grow, i) - mv) * self.weight(row, i);
                acc = d.mul_add(d, acc);
            }
            ss += sum(acc);
        }
        (mean, ss.sqrt())
    }

    /// For the warped subset `g` (row-major): the steepest-descent sum of the ZNSSD
    /// residual, `sum sd * (f - s g)` with `f`, `g` zero-mean and `s = |f| / |g|`, and the
    /// residual's sum of squares; `None` when `g` is flat. One pass: the means enter
    /// afterwards through the sums of `sd`, `sd f` and `sd g`, all of grey levels less a
    /// shift (the centre pixel's) so that nothing cancels in f32.
    fn descent(&self, g: &[f32]) -> Option<(Vec6, f64)> {
        let side = self.side();
        let h = self.half as isize;
        let shift_g = g[g.len() / 2];
        let (sf, sg) = (f32x4::splat(self.shift_f), f32x4::splat(shift_g));
        let (mut sum_g, mut sum_gg, mut sum_fg) = (0.0, 0.0, 0.0);
        let (mut sdf, mut sdg) = ([0f64; 6], [0f64; 6]);
        for (row, (dy, grow)) in (-h..=h).zip(g.chunks_exact(side)).enumerate() {
            let (f, gx, gy) = self.tex.row(self.xi, self.yi, self.half, dy);
            let (mut ag, mut agg, mut afg) = (f32x4::ZERO, f32x4::ZERO, f32x4::ZERO);
            let (mut rf, mut rg) = ([f32x4::ZERO; 4], [f32x4::ZERO; 4]);
            let mut dx = first_dx(self.half);
            for i in (0..side).step_by(4) {
                let w = self.weight(row, i);
                let (ft, gt) = (lanes(f, i) - sf, (lanes(grow, i) - sg) * w);
                ag += gt;
                agg = gt.mul_add(gt, agg);
                afg = ft.mul_add(gt, afg);
                let (a, b) = (lanes(gx, i) * w, lanes(gy, i) * w);
                for (acc, v) in [(&mut rf, ft), (&mut rg, gt)] {
                    let (tx, ty) = (a * v, b * v);
                    acc[0] += tx;
                    acc[1] = tx.mul_add(dx, acc[1]);
                    acc[2] += ty;
                    acc[3] = ty.mul_add(dx, acc[3]);
                }
                dx += f32x4::splat(4.0);
            }
            sum_g += sum(ag);
            sum_gg += sum(agg);
            sum_fg += sum(afg);
            add_row(&mut sdf, rf, dy as f64);
            add_row(&mut sdg, rg, dy as f64);
        }
        let n = self.pixels;
        let (mf, mg) = (self.mean_shifted, sum_g / n);
        let ng = (sum_gg - n * mg * mg).sqrt();
        if ng.is_nan() || ng <= 0.0 {
            return None;
        }
        let scale = self.norm_f / ng;
        // sum sd (f - mf) - s sum sd (g - mg): the zero-mean sums from the shifted ones.
        let b = Vec6::from_fn(|k, _| {
            (sdf[k] - mf * self.sd_sum[k]) - scale * (sdg[k] - mg * self.sd_sum[k])
        });
        // |f - s g|^2 = 2 |f|^2 - 2 s sum (f - mf)(g - mg), and sum (f - mf) = 0.
        let fg = sum_fg - mf * sum_g;
        let sse = 2.0 * (self.norm_f * self.norm_f - scale * fg);
        Some((b, sse.max(0.0)))
    }
}

/// Shape parameters `(u, ux, uy, v, vx, vy)` as an affine matrix on subset offsets.
pub(super) fn warp(p: &Vec6) -> Matrix3<f64> {
    Matrix3::new(
        1.0 + p[1],
        p[2],
        p[0],
        p[4],
        1.0 + p[5],
        p[3],
        0.0,
        0.0,
        1.0,
    )
}

fn params(w: &Matrix3<f64>) -> Vec6 {
    Vec6::from([
        w[(0, 2)],
        w[(0, 0)] - 1.0,
        w[(0, 1)],
        w[(1, 2)],
        w[(1, 0)],
        w[(1, 1)] - 1.0,
    ])
}

/// Samples every `row_step`-th row of the subset warped by `w` in the right image into `g`,
/// one row after the other; `None` when a sample falls outside the image.
fn sample(
    r: &Reference,
    right: &Spline,
    w: &Matrix3<f64>,
    row_step: usize,
    g: &mut Vec<f32>,
) -> Option<()> {
    let side = r.side();
    let h = r.half as f64;
    let at = |dx: f64, dy: f64| {
        (
            r.x0 + w[(0, 0)] * dx + w[(0, 1)] * dy + w[(0, 2)],
            r.y0 + w[(1, 0)] * dx + w[(1, 1)] * dy + w[(1, 2)],
        )
    };
    let corners = [at(-h, -h), at(h, -h), at(-h, h), at(h, h)];
    let inside = right.block_inside(corners[0].0, corners[0].1, corners[3].0, corners[3].1)
        && right.block_inside(corners[1].0, corners[1].1, corners[2].0, corners[2].1);
    g.resize(side * side.div_ceil(row_step), 0.0);
    for (j, row) in (0..side).step_by(row_step).zip(g.chunks_exact_mut(side)) {
        let dy = j as f64 - h;
        if inside {
            // The warp is affine, so a subset row is a straight line of samples.
            let (x, y) = at(-h, dy);
            right.line_inside(x, y, w[(0, 0)], w[(1, 0)], row);
        } else {
            for (i, o) in row.iter_mut().enumerate() {
                let (x, y) = at(i as f64 - h, dy);
                *o = right.value(x, y)? as f32;
            }
        }
    }
    Some(())
}

/// ZNCC of the subset warped by `p`, on every `row_step`-th row of it: the coarse score
/// of the seed search.
pub(super) fn zncc(
    r: &Reference,
    right: &Spline,
    p: &Vec6,
    row_step: usize,
    g: &mut Vec<f32>,
) -> Option<f64> {
    let side = r.side();
    sample(r, right, &warp(p), row_step, g)?;
    let (mean_g, _) = r.moments(g, row_step);
    let h = r.half as isize;
    let (mf, mg) = (f32x4::splat(r.mean_f), f32x4::splat(mean_g as f32));
    let (mut num, mut nf, mut ng) = (0.0, 0.0, 0.0);
    for (j, grow) in (0..side).step_by(row_step).zip(g.chunks_exact(side)) {
        let (f, _, _) = r.tex.row(r.xi, r.yi, r.half, j as isize - h);
        let (mut fg, mut ff, mut gg) = (f32x4::ZERO, f32x4::ZERO, f32x4::ZERO);
        for i in (0..side).step_by(4) {
            let m = r.weight(j, i);
            let (fz, gz) = ((lanes(f, i) - mf) * m, (lanes(grow, i) - mg) * m);
            fg = fz.mul_add(gz, fg);
            ff = fz.mul_add(fz, ff);
            gg = gz.mul_add(gz, gg);
        }
        num += sum(fg);
        nf += sum(ff);
        ng += sum(gg);
    }
    (ng > 0.0 && nf > 0.0).then(|| num / (nf * ng).sqrt())
}

/// Result of one IC-GN solve.
#[derive(Debug, Clone, Copy)]
pub(super) struct Solved {
    pub(super) p: Vec6,
    pub(super) zncc: f64,
    pub(super) sigma: f64,
    /// Half the subset's side, and whether it was clipped to its region.
    pub(super) half: usize,
    pub(super) clipped: bool,
}

pub(super) fn icgn(
    r: &Reference,
    right: &Spline,
    p0: Vec6,
    prm: &CorrelateParams,
) -> Option<Solved> {
    let mut w = warp(&p0);
    let side = r.side();
    let mut g = Vec::with_capacity(side * side);
    let half = (r.half as f64).max(1.0);
    // The residual after the final update, as the Gauss-Newton model predicts it from the
    // last sample: `sse + b . dp`. So no pass samples the subset only to score it.
    let mut last = None;
    for _ in 0..prm.max_iterations {
        sample(r, right, &w, 1, &mut g)?;
        let (b, sse) = r.descent(&g)?;
        let dp = -(r.hessian_inv * b);
        let dw = warp(&dp).try_inverse()?;
        w *= dw;
        // How far the update moves the subset's corners.
        let moved = (dp[0].powi(2)
            + dp[3].powi(2)
            + ((dp[1].abs() + dp[2].abs()) * half).powi(2)
            + ((dp[4].abs() + dp[5].abs()) * half).powi(2))
        .sqrt();
        if !moved.is_finite() {
            return None;
        }
        if moved < prm.convergence_px {
            last = Some((sse + b.dot(&dp)).max(0.0));
            break;
        }
    }
    let sse = last?;
    let p = params(&w);
    // For zero-mean subsets scaled to the same norm, sse = 2 |f|^2 (1 - ZNCC).
    let zncc = 1.0 - sse / (2.0 * r.norm_f * r.norm_f);
    // Position covariance: residual variance times the inverse Hessian (u and v block).
    let dof = (r.pixels - 6.0).max(1.0);
    let var = sse / dof;
    let (a, bb, d) = (
        r.hessian_inv[(0, 0)] * var,
        r.hessian_inv[(0, 3)] * var,
        r.hessian_inv[(3, 3)] * var,
    );
    let lmax = (a + d) / 2.0 + (((a - d) / 2.0).powi(2) + bb * bb).sqrt();
    Some(Solved {
        p,
        zncc,
        sigma: lmax.max(0.0).sqrt(),
        half: r.half,
        clipped: r.mask.is_some(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A rough random image (a fixed LCG), so no structure hides an index mistake.
    fn random_image(w: usize, h: usize) -> GrayImage {
        let mut state = 12345u64;
        let mut img = GrayImage::filled(w, h, 0.0);
        for v in img.data.iter_mut() {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            *v = (state >> 40) as f32 / (1u64 << 24) as f32 * 255.0;
        }
        img
    }

    /// The steepest-descent rows and zero-mean grey levels of a subset, pixel by pixel in
    /// f64: the textbook form the row sums must equal.
    fn direct(tex: &Texture, x0: usize, y0: usize, half: usize) -> (Vec<[f64; 6]>, Vec<f64>) {
        let h = half as isize;
        let (mut sd, mut f) = (Vec::new(), Vec::new());
        for dy in -h..=h {
            for dx in -h..=h {
                let k = (y0 as isize + dy) as usize * tex.img.width + (x0 as isize + dx) as usize;
                let (gx, gy) = (tex.gx[k] as f64, tex.gy[k] as f64);
                let (a, b) = (dx as f64, dy as f64);
                sd.push([gx, gx * a, gx * b, gy, gy * a, gy * b]);
                f.push(tex.img.data[k] as f64);
            }
        }
        let mean = f.iter().sum::<f64>() / f.len() as f64;
        (sd, f.iter().map(|v| v - mean).collect())
    }

    #[test]
    fn row_sums_equal_the_per_pixel_sums_at_the_border_and_inside() {
        // Full-range texture, and a bright 12-bit bed with a few grey levels of texture,
        // where sums of raw grey levels in f32 would cancel to nothing.
        let full = random_image(90, 70);
        let mut bright = full.clone();
        for v in bright.data.iter_mut() {
            *v = 4000.0 + *v / 25.0;
        }
        for (img, x0, y0, half) in [&full, &bright].into_iter().flat_map(|img| {
            // Corner subsets touching the image edge, an interior one, sides 5 to 31 (lane
            // tails of 1, 3 and 0 past the last full four).
            [
                (2usize, 2usize, 2usize),
                (87, 67, 2),
                (15, 15, 15),
                (45, 35, 13),
                (40, 30, 4),
            ]
            .map(|(x, y, h)| (img, x, y, h))
        }) {
            let sp = Spline::new(img);
            let tex = Texture::new(img, &sp);
            let r = Reference::new(&tex, x0, y0, half, 0.0, None).expect("textured");
            let (sd, f) = direct(&tex, x0, y0, half);
            let mut hess = Mat6::zeros();
            for s in &sd {
                for a in 0..6 {
                    for b in 0..6 {
                        hess[(a, b)] += s[a] * s[b];
                    }
                }
            }
            let want = hess.try_inverse().expect("invertible");
            let rel = (r.hessian_inv - want).norm() / want.norm();
            assert!(
                rel < 1e-4,
                "({x0}, {y0}) half {half}: inverse Hessian off by {rel:e}"
            );
            let norm_f = f.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!(
                (r.norm_f - norm_f).abs() < 1e-5 * norm_f,
                "{} vs {norm_f}",
                r.norm_f
            );

            // The descent sum and residual for a "right subset" g that is f scaled and
            // offset plus a ramp and a ripple, so the residual is far from zero (ZNCC about
            // 0.997, as a good real match).
            let side = 2 * half + 1;
            let g: Vec<f32> = f
                .iter()
                .enumerate()
                .map(|(k, v)| {
                    (1.3 * v + 40.0 + 0.5 * (k % side) as f64 + 8.0 * (k as f64).sin()) as f32
                })
                .collect();
            let (mean_g, ng) = r.moments(&g, 1);
            let gz: Vec<f64> = g.iter().map(|&v| v as f64 - mean_g).collect();
            let want_ng = gz.iter().map(|v| v * v).sum::<f64>().sqrt();
            assert!((ng - want_ng).abs() < 1e-5 * want_ng, "{ng} vs {want_ng}");
            let scale = norm_f / want_ng;
            let mut b = [0f64; 6];
            let (mut num, mut sse) = (0.0, 0.0);
            for ((s, fv), gv) in sd.iter().zip(&f).zip(&gz) {
                let e = fv - scale * gv;
                for (bk, sk) in b.iter_mut().zip(s) {
                    *bk += sk * e;
                }
                num += fv * gv;
                sse += e * e;
            }
            let (got, got_sse) = r.descent(&g).expect("textured");
            let bnorm = b.iter().map(|v| v * v).sum::<f64>().sqrt();
            for k in 0..6 {
                assert!(
                    (got[k] - b[k]).abs() < 1e-4 * bnorm,
                    "({x0}, {y0}) half {half}: b[{k}] {} vs {}",
                    got[k],
                    b[k]
                );
            }
            assert!((got_sse - sse).abs() < 1e-4 * sse, "{got_sse} vs {sse}");
            // The ZNCC that IC-GN reports from the sum of squares is the direct one.
            let zncc = num / (norm_f * want_ng);
            let from_sse = 1.0 - sse / (2.0 * norm_f * norm_f);
            assert!((zncc - from_sse).abs() < 1e-9, "{zncc} vs {from_sse}");
        }
    }
}
