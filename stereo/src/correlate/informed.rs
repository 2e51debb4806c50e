//! Feature-informed subsets: per control point, the subset size the texture needs and a
//! shape that stays on the control point's side of a region boundary (fused metal against
//! powder), instead of one fixed square for every point.
//!
//! - Size: the smallest square whose predicted matching noise, `sqrt(2 noise^2 / SSSIG)`
//!   px (Pan et al. 2008; SSSIG the sum of squared intensity gradients over the subset, the
//!   smaller of x and y), meets a target. Rich powder texture gets a small subset and
//!   smooth fused metal a large one.
//! - Shape: where the square holds pixels of the other region, only the pixels of the
//!   control point's own region take part, less a band along the boundary, so a subset on
//!   either side of a part edge sees one surface and the step between them stays sharp.
//!   The band holds what belongs to neither surface: the brightness step itself (which
//!   would outweigh a low-contrast metal texture and pull the match onto the edge), the
//!   walls, and what one camera sees and the other does not.
//!
//! Regions come from a mask the caller gives (the registered part mask of the layer), or
//! from the left image itself: a two-class threshold (Otsu) of the local mean grey level,
//! used only when the image is clearly two-toned.

use serde::{Deserialize, Serialize};

use crate::image::GrayImage;

/// Settings of feature-informed subsets; the largest subset is the correlation's
/// `subset_px`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Informed {
    /// The smallest subset side, px (odd).
    pub min_px: usize,
    /// Predicted matching noise a subset must reach, px (1 sigma).
    pub target_sigma_px: f64,
}

impl Default for Informed {
    fn default() -> Self {
        Informed {
            min_px: 15,
            target_sigma_px: 0.01,
        }
    }
}

/// Side of the box the local mean is taken over, px: wider than a powder particle, so a
/// bright particle does not read as metal.
const BOX_PX: usize = 7;

/// Otsu's separability (between-class over total variance) an image must reach to count
/// as two regions: a single Gaussian mode gives 2 / pi = 0.64, two modes four of their
/// spreads apart 0.8.
const MIN_SEPARABILITY: f64 = 0.8;

/// The smaller region must hold this share of the pixels to count.
const MIN_SHARE: f64 = 0.02;

/// Pixels this close to the other region (Chebyshev distance, px) are the boundary band,
/// which no clipped subset uses: the local mean's box half width, plus one.
const BAND_PX: usize = BOX_PX / 2 + 1;

/// Region labels per pixel: bit 0 the region (0 or 1), bit 1 set in the boundary band.
#[derive(Debug, Clone, PartialEq)]
pub struct Regions {
    pub width: usize,
    pub height: usize,
    pub labels: Vec<u8>,
}

impl Regions {
    /// Regions from a mask: non-zero pixels are one region, the rest the other.
    pub fn from_mask(mask: &GrayImage) -> Regions {
        let labels = mask.data.iter().map(|&v| u8::from(v > 0.0)).collect();
        Regions::banded(mask.width, mask.height, labels)
    }

    /// Marks the band: pixels whose `2 BAND_PX + 1` box holds both regions.
    fn banded(width: usize, height: usize, mut labels: Vec<u8>) -> Regions {
        let img = GrayImage {
            width,
            height,
            data: labels.iter().map(|&l| l as f32).collect(),
        };
        // The box mean of 0s and 1s is exactly 0 or 1 only where the box is one region.
        for (l, m) in labels.iter_mut().zip(box_mean(&img, 2 * BAND_PX + 1)) {
            if m != 0.0 && m != 1.0 {
                *l |= 2;
            }
        }
        Regions {
            width,
            height,
            labels,
        }
    }

    /// Regions of the left image, when it holds two: the local mean grey level split at
    /// Otsu's threshold. `None` when the image is one region (separability under 0.8, or
    /// the smaller side under 2 % of the pixels).
    pub fn from_image(img: &GrayImage) -> Option<Regions> {
        let mean = box_mean(img, BOX_PX);
        let threshold = otsu(&mean)?;
        let labels: Vec<u8> = mean.iter().map(|&v| u8::from(v > threshold)).collect();
        let ones = labels.iter().filter(|&&l| l == 1).count() as f64 / labels.len() as f64;
        (ones.min(1.0 - ones) >= MIN_SHARE).then(|| Regions::banded(img.width, img.height, labels))
    }

    /// The region of (x, y), 0 or 1.
    #[inline]
    pub fn region(&self, x: usize, y: usize) -> u8 {
        self.labels[y * self.width + x] & 1
    }

    /// Whether (x, y) lies in the boundary band.
    #[inline]
    pub fn in_band(&self, x: usize, y: usize) -> bool {
        self.labels[y * self.width + x] & 2 != 0
    }
}

/// Mean over a `side` x `side` box around each pixel (clipped at the border), by running
/// sums along rows and then columns.
fn box_mean(img: &GrayImage, side: usize) -> Vec<f32> {
    let (w, h) = (img.width, img.height);
    let r = side / 2;
    let run = |src: &[f64], n: usize, out: &mut [f64]| {
        // prefix[k] = sum of src[..k]
        let mut prefix = Vec::with_capacity(n + 1);
        prefix.push(0.0);
        for v in src {
            prefix.push(prefix[prefix.len() - 1] + v);
        }
        for (k, o) in out.iter_mut().enumerate() {
            let (a, b) = (k.saturating_sub(r), (k + r + 1).min(n));
            *o = (prefix[b] - prefix[a]) / (b - a) as f64;
        }
    };
    let mut rows = vec![0f64; w * h];
    let src: Vec<f64> = img.data.iter().map(|&v| v as f64).collect();
    for y in 0..h {
        run(&src[y * w..(y + 1) * w], w, &mut rows[y * w..(y + 1) * w]);
    }
    let mut out = vec![0f32; w * h];
    let (mut col, mut res) = (vec![0f64; h], vec![0f64; h]);
    for x in 0..w {
        for (y, c) in col.iter_mut().enumerate() {
            *c = rows[y * w + x];
        }
        run(&col, h, &mut res);
        for (y, v) in res.iter().enumerate() {
            out[y * w + x] = *v as f32;
        }
    }
    out
}

/// Otsu's threshold of `values` over 256 bins, when the two classes it makes are
/// separable enough (see [`MIN_SEPARABILITY`]).
fn otsu(values: &[f32]) -> Option<f32> {
    let (lo, hi) = values
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
            (a.min(v), b.max(v))
        });
    // NaN-safe: no range (or no finite value) gives no threshold.
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
        return None;
    }
    const BINS: usize = 256;
    let width = (hi - lo) as f64 / BINS as f64;
    let bin = |v: f32| (((v - lo) as f64 / width) as usize).min(BINS - 1);
    let mut hist = [0f64; BINS];
    for &v in values {
        hist[bin(v)] += 1.0;
    }
    let centre = |k: usize| lo as f64 + (k as f64 + 0.5) * width;
    let n: f64 = hist.iter().sum();
    let total: f64 = hist.iter().enumerate().map(|(k, c)| c * centre(k)).sum();
    let mean = total / n;
    let var: f64 = hist
        .iter()
        .enumerate()
        .map(|(k, c)| c * (centre(k) - mean).powi(2))
        .sum::<f64>()
        / n;
    let (mut w0, mut s0) = (0.0, 0.0);
    let mut best: Option<(f64, usize)> = None;
    for (k, &c) in hist.iter().enumerate().take(BINS - 1) {
        w0 += c;
        s0 += c * centre(k);
        let w1 = n - w0;
        if w0 == 0.0 || w1 == 0.0 {
            continue;
        }
        let (m0, m1) = (s0 / w0, (total - s0) / w1);
        let between = w0 * w1 * (m0 - m1).powi(2) / (n * n);
        if best.is_none_or(|(b, _)| between > b) {
            best = Some((between, k));
        }
    }
    let (between, k) = best?;
    (var > 0.0 && between / var >= MIN_SEPARABILITY)
        .then(|| (lo as f64 + (k + 1) as f64 * width) as f32)
}

/// The grey-level noise of an image, 1 sigma (Immerkaer 1996: the image convolved with
/// the difference of two Laplacians, which cancels smooth structure, mean absolute value
/// scaled to sigma).
pub fn noise_sigma(img: &GrayImage) -> f64 {
    let (w, h) = (img.width, img.height);
    if w < 3 || h < 3 {
        return 0.0;
    }
    const K: [[f64; 3]; 3] = [[1.0, -2.0, 1.0], [-2.0, 4.0, -2.0], [1.0, -2.0, 1.0]];
    let mut acc = 0.0;
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let mut v = 0.0;
            for (j, kr) in K.iter().enumerate() {
                for (i, k) in kr.iter().enumerate() {
                    v += k * img.at(x + i - 1, y + j - 1) as f64;
                }
            }
            acc += v.abs();
        }
    }
    (std::f64::consts::FRAC_PI_2).sqrt() * acc / (6.0 * ((w - 2) * (h - 2)) as f64)
}

/// One control point's subset: half its side, and which pixels of the square take part
/// when it is clipped to its own region.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Shape {
    pub(super) half: usize,
    pub(super) mask: Option<Vec<f32>>,
}

/// The subset of the control point at (x, y): squares of half side from `min_half` to
/// `max_half` are tried smallest first, counting only the pixels of the point's own region;
/// the first whose predicted noise `sqrt(2 noise^2 / SSSIG)` meets the target, with at
/// least as many pixels as the smallest full square, is the one (the largest when none
/// is). `gx`, `gy` are the image's gradients, row-major.
#[allow(clippy::too_many_arguments)]
pub(super) fn shape(
    gx: &[f32],
    gy: &[f32],
    regions: Option<&Regions>,
    width: usize,
    (x, y): (usize, usize),
    (min_half, max_half): (usize, usize),
    noise: f64,
    target_sigma_px: f64,
) -> Shape {
    let own = regions.map(|r| r.region(x, y));
    let keep = |px: usize, py: usize| match (regions, own) {
        (Some(r), Some(l)) => r.region(px, py) == l && !r.in_band(px, py),
        _ => true,
    };
    let min_pixels = (2 * min_half + 1).pow(2);
    // Grow the square ring by ring (ring k: the pixels with max(|dx|, |dy|) = k) until it
    // meets the target; the largest when none does.
    let (mut sx, mut sy, mut n, mut clipped) = (0.0, 0.0, 0usize, false);
    let mut half = max_half;
    for k in 0..=max_half {
        for py in y - k..=y + k {
            // Rows inside the ring hold only its two ends.
            let step = if py.abs_diff(y) == k { 1 } else { 2 * k };
            for px in (x - k..=x + k).step_by(step.max(1)) {
                if keep(px, py) {
                    let i = py * width + px;
                    sx += (gx[i] as f64).powi(2);
                    sy += (gy[i] as f64).powi(2);
                    n += 1;
                } else {
                    clipped = true;
                }
            }
        }
        let sssig = f64::min(sx, sy);
        if k >= min_half
            && n >= min_pixels
            && sssig > 0.0
            && (2.0 * noise * noise / sssig).sqrt() <= target_sigma_px
        {
            half = k;
            break;
        }
    }
    let mask = clipped.then(|| {
        let side = 2 * half + 1;
        let mut m = Vec::with_capacity(side * side);
        for py in y - half..=y + half {
            for px in x - half..=x + half {
                m.push(if keep(px, py) { 1.0 } else { 0.0 });
            }
        }
        m
    });
    Shape { half, mask }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Speckle-like noise of amplitude `amp` on `base`, from a fixed LCG.
    fn noisy(w: usize, h: usize, base: impl Fn(usize, usize) -> f32, amp: f32) -> GrayImage {
        let mut state = 99u64;
        let mut img = GrayImage::filled(w, h, 0.0);
        for y in 0..h {
            for x in 0..w {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let u = (state >> 40) as f32 / (1u64 << 24) as f32 - 0.5;
                img.data[y * w + x] = base(x, y) + amp * u;
            }
        }
        img
    }

    #[test]
    fn a_two_toned_image_splits_at_its_edge_and_a_plain_one_does_not() {
        // Dark textured powder left of x = 60, bright metal right of it.
        let img = noisy(120, 80, |x, _| if x < 60 { 40.0 } else { 180.0 }, 60.0);
        let r = Regions::from_image(&img).expect("two regions");
        for y in [5, 40, 75] {
            assert_ne!(r.region(30, y), r.region(90, y));
            // The label changes within the box's half width of the edge.
            assert_eq!(r.region(56, y), r.region(30, y));
            assert_eq!(r.region(63, y), r.region(90, y));
        }
        // One region of the same texture: no split.
        let plain = noisy(120, 80, |_, _| 100.0, 60.0);
        assert!(Regions::from_image(&plain).is_none());
        // A sliver of metal along the border, its local mean a few columns wide (1 % of
        // the image), is not a region either.
        let sliver = noisy(400, 100, |x, _| if x < 399 { 40.0 } else { 180.0 }, 60.0);
        assert!(Regions::from_image(&sliver).is_none());
    }

    #[test]
    fn the_noise_estimate_recovers_the_added_noise() {
        // Uniform noise of amplitude 24: sigma 24 / sqrt(12), on a smooth ramp.
        let img = noisy(200, 150, |x, y| 0.3 * x as f32 + 0.2 * y as f32, 24.0);
        let want = 24.0 / 12f64.sqrt();
        let got = noise_sigma(&img);
        assert!((got - want).abs() < 0.05 * want, "{got} vs {want}");
    }

    #[test]
    fn subsets_grow_where_texture_is_poor_and_clip_at_a_boundary() {
        let (w, h) = (200usize, 120usize);
        // Gradients: strong left of x = 100, weak right of it.
        let g = |x: usize| if x < 100 { 20.0f32 } else { 2.0 };
        let gx: Vec<f32> = (0..w * h).map(|i| g(i % w)).collect();
        let gy = gx.clone();
        let mask = GrayImage {
            width: w,
            height: h,
            data: (0..w * h)
                .map(|i| if i % w < 100 { 0.0 } else { 1.0 })
                .collect(),
        };
        let regions = Regions::from_mask(&mask);
        // noise 2, target 0.01 px: SSSIG >= 2 * 4 / 1e-4 = 80,000, i.e. 200 pixels at
        // 20^2 (a 15 px square) or 20,000 at 2^2 (beyond a 61 px one).
        let at = |x, regions| shape(&gx, &gy, regions, w, (x, 60), (7, 27), 2.0, 0.01);
        let powder = at(40, Some(&regions));
        assert_eq!((powder.half, powder.mask.is_none()), (7, true));
        let metal = at(160, Some(&regions));
        assert_eq!((metal.half, metal.mask.is_none()), (27, true));
        // The band: within 4 px of the other region, on either side.
        let band: Vec<bool> = [95, 96, 103, 104].map(|x| regions.in_band(x, 60)).to_vec();
        assert_eq!(band, [false, true, true, false]);
        // Four px left of the edge, in the band: only columns up to x = 95 take part, 7 of
        // the 15 px square's, and the square grows until they are 225 pixels or more
        // (11 of 23 columns).
        let edge = at(96, Some(&regions));
        assert_eq!(edge.half, 11);
        let m = edge.mask.expect("clipped");
        let side = 23;
        assert_eq!(m.len(), side * side);
        assert_eq!(m.iter().filter(|&&v| v > 0.0).count(), 11 * side);
        // Columns left of the point (dx <= -1) take part, the point's own column does not.
        assert_eq!((m[11 - 1], m[11]), (1.0, 0.0));
        // Without regions the square takes in the weak side's pixels: SSSIG 66,240 at
        // 15 px falls short, 81,940 at 17 px does not.
        let free = at(96, None);
        assert_eq!((free.half, free.mask.is_none()), (8, true));
    }
}
