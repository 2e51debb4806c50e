//! Finding a calibration target in an image, to sub-pixel accuracy.
//!
//! - **Dot grid**: blobs from a locally adaptive threshold (uneven light), the three larger
//!   (or hollow) marker dots fix the origin and orientation, the grid is grown outward from them with a
//!   homography refitted as it grows (so partly visible targets work). Each dot's centre is
//!   then refined in the *target plane*: the image is resampled through the local
//!   homography of the dot's neighbours, the light is normalised between planes fitted to
//!   the dot's core and to the ring around it, and the centroid taken there is mapped back.
//!   A circle's projection is an ellipse whose centroid is not the projected centre; in the
//!   plane the dot is a circle again, so that perspective bias goes.
//! - **Checkerboard**: saddle points of the smoothed image (negative Hessian determinant),
//!   refined by fitting a quadric on a window resampled around the estimate until the
//!   saddle sits at its centre (a saddle is point-symmetric, so the fit is unbiased there),
//!   then labelled by growing the lattice from a seed; the whole board must be visible and
//!   the dark corner square fixes the orientation.

use nalgebra::{Matrix2, Matrix3, Matrix6, Point2, Vector2, Vector6};

use crate::homography;
use crate::image::GrayImage;
use crate::target::{DotColour, MarkerStyle, TargetKind, TargetSpec};

/// One target feature found in an image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Feature {
    pub row: u32,
    pub col: u32,
    /// Target-frame position, mm.
    pub xy_mm: Vector2<f64>,
    /// Image position, px.
    pub px: Point2<f64>,
}

/// Finds the target's features; `Err` says why the target was not found.
pub fn detect(img: &GrayImage, spec: &TargetSpec) -> Result<Vec<Feature>, String> {
    img.check_usable()?;
    let feats = match spec.kind {
        TargetKind::DotGrid => dot_grid(img, spec)?,
        TargetKind::Checkerboard => checkerboard(img, spec)?,
    };
    if feats.len() < 8 {
        return Err(format!("only {} target points found", feats.len()));
    }
    Ok(feats)
}

/// Bilinear sample; `None` outside the image.
fn sample(img: &GrayImage, x: f64, y: f64) -> Option<f64> {
    if !(x >= 0.0 && y >= 0.0 && x <= (img.width - 1) as f64 && y <= (img.height - 1) as f64) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(img.width - 1), (y0 + 1).min(img.height - 1));
    let (tx, ty) = (x - x0 as f64, y - y0 as f64);
    let v = |x, y| img.at(x, y) as f64;
    Some(
        (v(x0, y0) * (1.0 - tx) + v(x1, y0) * tx) * (1.0 - ty)
            + (v(x0, y1) * (1.0 - tx) + v(x1, y1) * tx) * ty,
    )
}

/// The 1st and 99th percentiles of the grey levels.
fn percentiles(img: &GrayImage) -> (f64, f64) {
    let step = (img.data.len() / 20_000).max(1);
    let mut v: Vec<f32> = img.data.iter().step_by(step).copied().collect();
    v.sort_by(f32::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize] as f64;
    (at(0.01), at(0.99))
}

/// A connected bright region.
#[derive(Debug, Clone, Copy)]
struct Blob {
    area: f64,
    centre: Vector2<f64>,
    /// A ring: its centroid lies in a hole.
    hollow: bool,
}

/// Bright blobs (8-connected) over a local-mean threshold, that look like filled ellipses
/// (or, with `rings`, like elliptical rings) and do not touch the border.
fn blobs(img: &GrayImage, bright_dots: bool, rings: bool) -> Result<Vec<Blob>, String> {
    let (w, h) = (img.width, img.height);
    let (lo, hi) = percentiles(img);
    let contrast = hi - lo;
    if contrast <= 0.0 {
        return Err("no contrast".into());
    }
    let v: Vec<f64> = img
        .data
        .iter()
        .map(|&p| {
            if bright_dots {
                p as f64
            } else {
                hi + lo - p as f64
            }
        })
        .collect();
    // Integral image for the local mean.
    let mut integral = vec![0.0; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            row += v[y * w + x];
            integral[(y + 1) * (w + 1) + x + 1] = integral[y * (w + 1) + x + 1] + row;
        }
    }
    let hw = (w.max(h) / 16).max(8);
    let mut fg = vec![false; w * h];
    for y in 0..h {
        let (y0, y1) = (y.saturating_sub(hw), (y + hw + 1).min(h));
        for x in 0..w {
            let (x0, x1) = (x.saturating_sub(hw), (x + hw + 1).min(w));
            let s = integral[y1 * (w + 1) + x1]
                - integral[y0 * (w + 1) + x1]
                - integral[y1 * (w + 1) + x0]
                + integral[y0 * (w + 1) + x0];
            let mean = s / ((x1 - x0) * (y1 - y0)) as f64;
            fg[y * w + x] = v[y * w + x] > mean + 0.15 * contrast;
        }
    }
    let mut seen = vec![false; w * h];
    let mut out = Vec::new();
    let mut stack = Vec::new();
    for start in 0..w * h {
        if !fg[start] || seen[start] {
            continue;
        }
        seen[start] = true;
        stack.push(start);
        let (mut n, mut sx, mut sy, mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        let mut border = false;
        while let Some(i) = stack.pop() {
            let (x, y) = (i % w, i / w);
            let (fx, fy) = (x as f64, y as f64);
            n += 1.0;
            sx += fx;
            sy += fy;
            sxx += fx * fx;
            sxy += fx * fy;
            syy += fy * fy;
            border |= x == 0 || y == 0 || x == w - 1 || y == h - 1;
            for dy in -1i64..=1 {
                for dx in -1i64..=1 {
                    let (nx, ny) = (x as i64 + dx, y as i64 + dy);
                    if nx < 0 || ny < 0 || nx >= w as i64 || ny >= h as i64 {
                        continue;
                    }
                    let j = ny as usize * w + nx as usize;
                    if fg[j] && !seen[j] {
                        seen[j] = true;
                        stack.push(j);
                    }
                }
            }
        }
        if border || n < 12.0 || n > (w * h) as f64 / 50.0 {
            continue;
        }
        let (cx, cy) = (sx / n, sy / n);
        let (vxx, vxy, vyy) = (sxx / n - cx * cx, sxy / n - cx * cy, syy / n - cy * cy);
        let det = vxx * vyy - vxy * vxy;
        if det <= 0.0 {
            continue;
        }
        // A filled ellipse of area A has 4 pi sqrt(det cov) = A; its axes' ratio is bounded.
        // A ring of hole ratio q fills (1 - q^2) / (1 + q^2) of that: 0.34-0.83 for the
        // 0.3-0.7 holes a target file allows.
        let fill = n / (4.0 * std::f64::consts::PI * det.sqrt());
        let tr = vxx + vyy;
        let disc = (tr * tr / 4.0 - det).max(0.0).sqrt();
        let ratio = ((tr / 2.0 + disc) / (tr / 2.0 - disc).max(1e-12)).sqrt();
        let (ix, iy) = (cx.round() as usize, cy.round() as usize);
        let hollow = !fg[iy.min(h - 1) * w + ix.min(w - 1)];
        let shape_ok = if hollow {
            rings && (0.25..=0.9).contains(&fill)
        } else {
            (0.75..=1.3).contains(&fill)
        };
        if !shape_ok || ratio > 6.0 {
            continue;
        }
        out.push(Blob {
            area: n,
            centre: Vector2::new(cx, cy),
            hollow,
        });
    }
    Ok(out)
}

/// The affine map (as a 3 x 3 matrix) taking three plane points to three image points.
fn affine3(src: &[Vector2<f64>; 3], dst: &[Vector2<f64>; 3]) -> Option<Matrix3<f64>> {
    let s = Matrix3::new(
        src[0].x, src[1].x, src[2].x, src[0].y, src[1].y, src[2].y, 1.0, 1.0, 1.0,
    );
    let d = Matrix3::new(
        dst[0].x, dst[1].x, dst[2].x, dst[0].y, dst[1].y, dst[2].y, 1.0, 1.0, 1.0,
    );
    Some(d * s.try_inverse()?)
}

fn dot_grid(img: &GrayImage, spec: &TargetSpec) -> Result<Vec<Feature>, String> {
    let hollow = spec.marker == MarkerStyle::Hollow;
    let blobs = blobs(img, spec.dots == DotColour::White, hollow)?;
    if blobs.len() < 8 {
        return Err(format!("only {} dots found", blobs.len()));
    }
    // Markers: the rings, or blobs clearly larger than their neighbours (perspective
    // changes sizes across the image, so the comparison is local).
    // The geometric mean of 1 and the expected area ratio, the diameters' ratio.
    let threshold = spec.marker_diameter_mm() / spec.dot_diameter_mm();
    let mut is_marker = vec![false; blobs.len()];
    for (i, b) in blobs.iter().enumerate() {
        if hollow {
            is_marker[i] = b.hollow;
            continue;
        }
        let mut near: Vec<(f64, f64)> = blobs
            .iter()
            .enumerate()
            .filter(|&(j, _)| j != i)
            .map(|(_, o)| ((o.centre - b.centre).norm_squared(), o.area))
            .collect();
        near.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut areas: Vec<f64> = near.iter().take(8).map(|n| n.1).collect();
        areas.sort_by(f64::total_cmp);
        let median = areas[areas.len() / 2];
        is_marker[i] = b.area > threshold * median;
    }
    let markers: Vec<usize> = (0..blobs.len()).filter(|&i| is_marker[i]).collect();
    if markers.len() != 3 {
        return Err(format!(
            "{} marker dots found, 3 expected (are the target file's marker style and size \
             right?)",
            markers.len()
        ));
    }
    let [nr, nc] = spec.feature_dims();
    let grid_xy = |r: u32, c: u32| spec.xy_of(r as f64, c as f64);
    let spec_m: [Vector2<f64>; 3] =
        [0, 1, 2].map(|k| grid_xy(spec.markers[k][0], spec.markers[k][1]));
    // (matched count, anisotropy, the matches)
    let mut best: Option<(usize, f64, Vec<Option<usize>>)> = None;
    for perm in [
        [0, 1, 2],
        [0, 2, 1],
        [1, 0, 2],
        [1, 2, 0],
        [2, 0, 1],
        [2, 1, 0],
    ] {
        let img_m = perm.map(|k| blobs[markers[k]].centre);
        let Some(a) = affine3(&spec_m, &img_m) else {
            continue;
        };
        // Viewed from the front, target +Y (up) goes up the image (y down): a mirror.
        if a.fixed_view::<2, 2>(0, 0).determinant() >= 0.0 {
            continue;
        }
        let mut matched = vec![None; (nr * nc) as usize];
        for k in 0..3 {
            let [r, c] = spec.markers[k];
            matched[(r * nc + c) as usize] = Some(markers[perm[k]]);
        }
        let h = grow(spec, &blobs, &is_marker, &mut matched, a);
        let count = matched.iter().flatten().count();
        // Among equal counts, the map closest to a similarity (least sheared) wins.
        let j = homography::jacobian(&h, Vector2::zeros());
        let sv = j.singular_values();
        let aniso = sv.max() / sv.min().max(1e-300);
        let better = match &best {
            None => true,
            Some((n, an, _)) => count > *n || (count == *n && aniso < *an),
        };
        if better {
            best = Some((count, aniso, matched));
        }
    }
    let Some((_, _, matched)) = best else {
        return Err("the three markers do not fit the target file's layout".into());
    };
    let mut feats: Vec<Feature> = Vec::new();
    for r in 0..nr {
        for c in 0..nc {
            if let Some(b) = matched[(r * nc + c) as usize] {
                let c0 = blobs[b].centre;
                feats.push(Feature {
                    row: r,
                    col: c,
                    xy_mm: grid_xy(r, c),
                    px: Point2::new(c0.x, c0.y),
                });
            }
        }
    }
    // Two passes: the second uses neighbours refined by the first.
    for _ in 0..2 {
        let current = feats.clone();
        feats = current
            .iter()
            .filter_map(|f| refine_dot(img, spec, f, &current))
            .collect();
    }
    Ok(feats)
}

/// Grows the matches outward from those in `matched`, refitting the plane-to-image map;
/// returns the final map.
fn grow(
    spec: &TargetSpec,
    blobs: &[Blob],
    is_marker: &[bool],
    matched: &mut [Option<usize>],
    start: Matrix3<f64>,
) -> Matrix3<f64> {
    let [nr, nc] = spec.feature_dims();
    let mut used = vec![false; blobs.len()];
    for b in matched.iter().flatten() {
        used[*b] = true;
    }
    let mut h = start;
    for _ in 0..(nr + nc) * 2 {
        let mut added = 0;
        let snapshot: Vec<bool> = matched.iter().map(Option::is_some).collect();
        for r in 0..nr {
            for c in 0..nc {
                let idx = (r * nc + c) as usize;
                if snapshot[idx] {
                    continue;
                }
                let near = (r.saturating_sub(2)..=(r + 2).min(nr - 1)).any(|rr| {
                    (c.saturating_sub(2)..=(c + 2).min(nc - 1))
                        .any(|cc| snapshot[(rr * nc + cc) as usize])
                });
                if !near {
                    continue;
                }
                let xy = spec.xy_of(r as f64, c as f64);
                let pred = homography::apply(&h, xy);
                let j = homography::jacobian(&h, xy);
                let pitch_px = spec.pitch_mm * j.column(0).norm().min(j.column(1).norm());
                let tol = 0.3 * pitch_px;
                let want_marker = spec.is_marker(r, c);
                let hit = blobs
                    .iter()
                    .enumerate()
                    .filter(|&(k, _)| !used[k] && is_marker[k] == want_marker)
                    .map(|(k, b)| (k, (b.centre - pred).norm()))
                    .filter(|&(_, d)| d < tol)
                    .min_by(|a, b| a.1.total_cmp(&b.1));
                if let Some((k, _)) = hit {
                    matched[idx] = Some(k);
                    used[k] = true;
                    added += 1;
                }
            }
        }
        if added == 0 {
            break;
        }
        let (src, dst): (Vec<_>, Vec<_>) = (0..nr * nc)
            .filter_map(|i| {
                let b = matched[i as usize]?;
                Some((
                    spec.xy_of((i / nc) as f64, (i % nc) as f64),
                    blobs[b].centre,
                ))
            })
            .unzip();
        if let Some(g) = homography::fit(&src, &dst) {
            h = g;
        }
    }
    h
}

/// A least-squares plane `a + b x + c y` through samples `(x, y, v)`.
fn plane(samples: &[(f64, f64, f64)]) -> Option<[f64; 3]> {
    let mut m = nalgebra::Matrix3::zeros();
    let mut rhs = nalgebra::Vector3::zeros();
    for &(x, y, v) in samples {
        let a = nalgebra::Vector3::new(1.0, x, y);
        m += a * a.transpose();
        rhs += a * v;
    }
    let s = m.cholesky()?.solve(&rhs);
    Some([s[0], s[1], s[2]])
}

/// The dot's centre refined in the target plane (see the module docs); `None` when the
/// dot's window leaves the image or holds no dot.
fn refine_dot(img: &GrayImage, spec: &TargetSpec, f: &Feature, all: &[Feature]) -> Option<Feature> {
    let (src, dst): (Vec<_>, Vec<_>) = all
        .iter()
        .filter(|o| o.row.abs_diff(f.row) <= 2 && o.col.abs_diff(f.col) <= 2)
        .map(|o| (o.xy_mm, o.px.coords))
        .unzip();
    let h = homography::fit(&src, &dst)?;
    let hinv = h.try_inverse()?;
    let r_dot = spec.dot_diameter_mm() / 2.0;
    let (r_self, r_hole) = if spec.is_marker(f.row, f.col) {
        (spec.marker_diameter_mm() / 2.0, spec.marker_hole_mm() / 2.0)
    } else {
        (r_dot, 0.0)
    };
    let gap = spec.pitch_mm - r_dot - r_self;
    let r_win = r_self + gap / 2.0;
    let r_ring = r_self + gap / 4.0;
    // The dot's level comes from its core; a ring's from the middle of its band (the hole
    // is plate, weighted about 0 like the plate around it, so the centroid stays centred).
    let band = r_self - r_hole;
    let (core_lo, core_hi) = if r_hole > 0.0 {
        (r_hole + 0.25 * band, r_self - 0.25 * band)
    } else {
        (0.0, 0.6 * r_self)
    };
    let mut centre = homography::apply(&hinv, f.px.coords);
    let j: Matrix2<f64> = homography::jacobian(&h, centre);
    let px_per_mm = j.singular_values().max();
    let step = (0.5 / px_per_mm).max(r_win / 40.0);
    let n = (r_win / step).ceil() as i64;
    for _ in 0..4 {
        let mut samples = Vec::with_capacity(((2 * n + 1) * (2 * n + 1)) as usize);
        for jy in -n..=n {
            for jx in -n..=n {
                let o = Vector2::new(jx as f64 * step, jy as f64 * step);
                let rr = o.norm();
                if rr > r_win {
                    continue;
                }
                let p = homography::apply(&h, centre + o);
                samples.push((o, rr, sample(img, p.x, p.y)?));
            }
        }
        let ring: Vec<_> = samples
            .iter()
            .filter(|s| s.1 >= r_ring)
            .map(|s| (s.0.x, s.0.y, s.2))
            .collect();
        let core: Vec<_> = samples
            .iter()
            .filter(|s| s.1 >= core_lo && s.1 <= core_hi)
            .map(|s| (s.0.x, s.0.y, s.2))
            .collect();
        let bg = plane(&ring)?;
        let fg = plane(&core)?;
        let at = |p: &[f64; 3], o: Vector2<f64>| p[0] + p[1] * o.x + p[2] * o.y;
        let (mut sw, mut so) = (0.0, Vector2::zeros());
        for (o, _, v) in &samples {
            let span = at(&fg, *o) - at(&bg, *o);
            if span.abs() < 1e-9 {
                return None;
            }
            let w = (v - at(&bg, *o)) / span;
            sw += w;
            so += o * w;
        }
        if sw <= 0.0 || (fg[0] - bg[0]).abs() < 1e-6 {
            return None;
        }
        let shift = so / sw;
        if shift.norm() > 0.5 * r_self {
            return None;
        }
        centre += shift;
        if shift.norm() < 1e-5 * spec.pitch_mm {
            break;
        }
    }
    let p = homography::apply(&h, centre);
    Some(Feature {
        px: Point2::new(p.x, p.y),
        ..*f
    })
}

/// A Gaussian-smoothed copy, f64.
fn smoothed(img: &GrayImage, sigma: f64) -> Vec<f64> {
    let (w, h) = (img.width, img.height);
    let r = (3.0 * sigma).ceil() as i64;
    let k: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f64 = k.iter().sum();
    let mut tmp = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let sx = (x as i64 + i as i64 - r).clamp(0, w as i64 - 1) as usize;
                acc += kv * img.at(sx, y) as f64;
            }
            tmp[y * w + x] = acc / sum;
        }
    }
    let mut out = vec![0.0; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for (i, kv) in k.iter().enumerate() {
                let sy = (y as i64 + i as i64 - r).clamp(0, h as i64 - 1) as usize;
                acc += kv * tmp[sy * w + x];
            }
            out[y * w + x] = acc / sum;
        }
    }
    out
}

/// The saddle point near `start`: a quadric fitted with Gaussian weights on a window
/// resampled around the current estimate, moved to the quadric's saddle until it stays.
fn refine_saddle(s: &GrayImage, start: Vector2<f64>) -> Option<Vector2<f64>> {
    let r = 4i64;
    let sigma_w = 2.5;
    let mut c = start;
    for _ in 0..20 {
        let mut m = Matrix6::zeros();
        let mut rhs = Vector6::zeros();
        for dy in -r..=r {
            for dx in -r..=r {
                let (u, v) = (dx as f64, dy as f64);
                let val = sample(s, c.x + u, c.y + v)?;
                let w = (-(u * u + v * v) / (2.0 * sigma_w * sigma_w)).exp();
                let a = Vector6::new(u * u, u * v, v * v, u, v, 1.0);
                m += a * a.transpose() * w;
                rhs += a * (w * val);
            }
        }
        let q = m.cholesky()?.solve(&rhs);
        let hess = Matrix2::new(2.0 * q[0], q[1], q[1], 2.0 * q[2]);
        if hess.determinant() >= 0.0 {
            return None;
        }
        let d = -(hess.try_inverse()? * Vector2::new(q[3], q[4]));
        if d.norm() > 2.0 {
            return None;
        }
        c += d;
        if (c - start).norm() > 4.0 {
            return None;
        }
        if d.norm() < 1e-4 {
            return Some(c);
        }
    }
    Some(c)
}

fn checkerboard(img: &GrayImage, spec: &TargetSpec) -> Result<Vec<Feature>, String> {
    let (w, h) = (img.width, img.height);
    let sm = smoothed(img, 1.5);
    let s_img = GrayImage {
        width: w,
        height: h,
        data: sm.iter().map(|&v| v as f32).collect(),
    };
    let at = |x: usize, y: usize| sm[y * w + x];
    let mut resp = vec![0.0; w * h];
    let mut max_r: f64 = 0.0;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let ixx = at(x + 1, y) - 2.0 * at(x, y) + at(x - 1, y);
            let iyy = at(x, y + 1) - 2.0 * at(x, y) + at(x, y - 1);
            let ixy =
                (at(x + 1, y + 1) - at(x + 1, y - 1) - at(x - 1, y + 1) + at(x - 1, y - 1)) / 4.0;
            let r = ixy * ixy - ixx * iyy;
            resp[y * w + x] = r;
            max_r = max_r.max(r);
        }
    }
    if max_r <= 0.0 {
        return Err("no checkerboard corners".into());
    }
    let nms = 4usize;
    let mut cands: Vec<Vector2<f64>> = Vec::new();
    for y in nms + 1..h.saturating_sub(nms + 1) {
        for x in nms + 1..w.saturating_sub(nms + 1) {
            let r = resp[y * w + x];
            if r < 0.03 * max_r {
                continue;
            }
            let is_max = (y - nms..=y + nms).all(|yy| {
                (x - nms..=x + nms).all(|xx| resp[yy * w + xx] <= r || (xx == x && yy == y))
            });
            if !is_max {
                continue;
            }
            if let Some(p) = refine_saddle(&s_img, Vector2::new(x as f64, y as f64))
                && cands.iter().all(|q| (q - p).norm() > 2.0)
            {
                cands.push(p);
            }
        }
    }
    if cands.len() < 8 {
        return Err(format!("only {} checkerboard corners found", cands.len()));
    }
    let grown = grow_lattice(&cands)?;
    let [nr, nc] = spec.feature_dims();
    let extent = |l: &[(i64, i64, usize)]| {
        let (imin, imax) = l
            .iter()
            .fold((i64::MAX, i64::MIN), |a, l| (a.0.min(l.0), a.1.max(l.0)));
        let (jmin, jmax) = l
            .iter()
            .fold((i64::MAX, i64::MIN), |a, l| (a.0.min(l.1), a.1.max(l.1)));
        (
            imin,
            jmin,
            (imax - imin + 1) as u32,
            (jmax - jmin + 1) as u32,
        )
    };
    // The seed's basis may be a sheared one of the lattice (under perspective a diagonal
    // can be as short as a side): re-base with the unimodular map that makes the labels
    // the board's full rectangle.
    let fits = |l: &[(i64, i64, usize)]| {
        let (_, _, ni, nj) = extent(l);
        l.len() as u32 == ni * nj && ((ni == nc && nj == nr) || (ni == nr && nj == nc))
    };
    let mut labels = None;
    'search: for m in [
        [1, 0, 0, 1],
        [1, 1, 0, 1],
        [1, -1, 0, 1],
        [1, 0, 1, 1],
        [1, 0, -1, 1],
    ] {
        let l: Vec<(i64, i64, usize)> = grown
            .iter()
            .map(|&(i, j, k)| (m[0] * i + m[1] * j, m[2] * i + m[3] * j, k))
            .collect();
        if fits(&l) {
            labels = Some(l);
            break 'search;
        }
    }
    let Some(labels) = labels else {
        let (_, _, ni, nj) = extent(&grown);
        return Err(format!(
            "the whole checkerboard must be visible: found {} corners spanning {} x {}, \
             expected {} x {}",
            grown.len(),
            nj,
            ni,
            nr,
            nc
        ));
    };
    let (imin, jmin, ni, nj) = extent(&labels);
    let mut grid = vec![Vector2::zeros(); (ni * nj) as usize];
    for &(i, j, k) in &labels {
        grid[((j - jmin) as u32 * ni + (i - imin) as u32) as usize] = cands[k];
    }
    // Lattice index (a, b) -> (row, col) under the four turns that keep the orientation;
    // `true` marks the quarter turns, which put a along the rows.
    type Turn = fn(u32, u32, u32, u32) -> (u32, u32);
    let turns: [(bool, Turn); 4] = [
        (false, |a, b, _, _| (b, a)),
        (false, |a, b, ni, nj| (nj - 1 - b, ni - 1 - a)),
        (true, |a, b, _, nj| (a, nj - 1 - b)),
        (true, |a, b, ni, _| (ni - 1 - a, b)),
    ];
    for (quarter, turn) in turns {
        let dims_ok = if quarter {
            ni == nr && nj == nc
        } else {
            ni == nc && nj == nr
        };
        if !dims_ok {
            continue;
        }
        let mut by_rc = vec![Vector2::zeros(); (nr * nc) as usize];
        for b in 0..nj {
            for a in 0..ni {
                let (row, col) = turn(a, b, ni, nj);
                by_rc[(row * nc + col) as usize] = grid[(b * ni + a) as usize];
            }
        }
        let p = |r: u32, c: u32| by_rc[(r * nc + c) as usize];
        // Square (1, 1), between corners (0,0) and (1,1), is dark; square (1, 2) is bright.
        let centre = |r: u32, c: u32| (p(r, c) + p(r + 1, c) + p(r, c + 1) + p(r + 1, c + 1)) / 4.0;
        let dark = centre(0, 0);
        let bright = centre(0, 1);
        let (Some(vd), Some(vb)) = (
            sample(&s_img, dark.x, dark.y),
            sample(&s_img, bright.x, bright.y),
        ) else {
            continue;
        };
        if vd < vb {
            let mut feats = Vec::with_capacity((nr * nc) as usize);
            for r in 0..nr {
                for c in 0..nc {
                    let q = p(r, c);
                    feats.push(Feature {
                        row: r,
                        col: c,
                        xy_mm: spec.xy_of(r as f64, c as f64),
                        px: Point2::new(q.x, q.y),
                    });
                }
            }
            return Ok(feats);
        }
    }
    Err("the checkerboard's orientation could not be told (is the top-left square dark?)".into())
}

/// Labels candidate corners with lattice indices `(i, j, candidate)`, grown from the one
/// nearest the middle; `i` runs along the first basis vector, `j` along the second, with
/// the pair oriented like the image's x and y.
fn grow_lattice(pts: &[Vector2<f64>]) -> Result<Vec<(i64, i64, usize)>, String> {
    let n = pts.len() as f64;
    let mid = pts.iter().fold(Vector2::zeros(), |a, p| a + p) / n;
    let seed = (0..pts.len())
        .min_by(|&a, &b| (pts[a] - mid).norm().total_cmp(&(pts[b] - mid).norm()))
        .ok_or("no corners")?;
    let mut others: Vec<usize> = (0..pts.len()).filter(|&k| k != seed).collect();
    others.sort_by(|&a, &b| {
        (pts[a] - pts[seed])
            .norm()
            .total_cmp(&(pts[b] - pts[seed]).norm())
    });
    let e1 = pts[others[0]] - pts[seed];
    let e2 = others[1..]
        .iter()
        .map(|&k| pts[k] - pts[seed])
        .find(|d| (d.dot(&e1) / (d.norm() * e1.norm())).abs() < 0.5)
        .ok_or("the corners do not form a lattice")?;
    let cross = |a: Vector2<f64>, b: Vector2<f64>| a.x * b.y - a.y * b.x;
    let e2 = if cross(e1, e2) < 0.0 { -e2 } else { e2 };
    let mut label: std::collections::HashMap<(i64, i64), usize> = Default::default();
    let mut basis: std::collections::HashMap<(i64, i64), (Vector2<f64>, Vector2<f64>)> =
        Default::default();
    let mut used = vec![false; pts.len()];
    label.insert((0, 0), seed);
    basis.insert((0, 0), (e1, e2));
    used[seed] = true;
    let mut queue = std::collections::VecDeque::from([(0i64, 0i64)]);
    while let Some((i, j)) = queue.pop_front() {
        let k = label[&(i, j)];
        let (b1, b2) = basis[&(i, j)];
        for (di, dj) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
            let key = (i + di, j + dj);
            if label.contains_key(&key) {
                continue;
            }
            let pred = pts[k] + b1 * di as f64 + b2 * dj as f64;
            let tol = 0.3 * b1.norm().min(b2.norm());
            let hit = (0..pts.len())
                .filter(|&q| !used[q])
                .map(|q| (q, (pts[q] - pred).norm()))
                .filter(|&(_, d)| d < tol)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            if let Some((q, _)) = hit {
                used[q] = true;
                label.insert(key, q);
                let step = pts[q] - pts[k];
                let nb = if di != 0 {
                    (step * di as f64, b2)
                } else {
                    (b1, step * dj as f64)
                };
                basis.insert(key, nb);
                queue.push_back(key);
            }
        }
    }
    let mut out: Vec<(i64, i64, usize)> = label.into_iter().map(|((i, j), k)| (i, j, k)).collect();
    out.sort_unstable();
    Ok(out)
}
