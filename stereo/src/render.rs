//! Synthetic stereo pairs of a known surface, for the truth tests and synth: each pixel's
//! rays are cast onto the height field and sample a random particle texture fixed to the
//! surface, so both images see the same texture where the geometry says they should.

use std::path::Path;

use nalgebra::{Point2, Vector3};
use rayon::prelude::*;

use crate::camera::{Camera, StereoPair};
use crate::error::{Result, StereoError};
use crate::image::GrayImage;

/// A surface `Z = height(X, Y)` in the world frame, mm.
pub trait HeightField: Sync {
    fn height_mm(&self, x_mm: f64, y_mm: f64) -> f64;
}

impl<F: Fn(f64, f64) -> f64 + Sync> HeightField for F {
    fn height_mm(&self, x_mm: f64, y_mm: f64) -> f64 {
        self(x_mm, y_mm)
    }
}

/// Heights on a regular grid (x fastest), bilinear between nodes and clamped at the edges.
#[derive(Debug, Clone, PartialEq)]
pub struct HeightGrid {
    pub origin_mm: [f64; 2],
    pub spacing_mm: f64,
    pub nx: usize,
    pub ny: usize,
    pub z_mm: Vec<f64>,
}

impl HeightField for HeightGrid {
    fn height_mm(&self, x_mm: f64, y_mm: f64) -> f64 {
        if self.nx == 0 || self.ny == 0 || self.z_mm.len() < self.nx * self.ny {
            return 0.0;
        }
        let fx = ((x_mm - self.origin_mm[0]) / self.spacing_mm).clamp(0.0, (self.nx - 1) as f64);
        let fy = ((y_mm - self.origin_mm[1]) / self.spacing_mm).clamp(0.0, (self.ny - 1) as f64);
        let (i, j) = (fx.floor() as usize, fy.floor() as usize);
        let (i1, j1) = ((i + 1).min(self.nx - 1), (j + 1).min(self.ny - 1));
        let (tx, ty) = (fx - i as f64, fy - j as f64);
        let z = |i: usize, j: usize| self.z_mm[j * self.nx + i];
        (z(i, j) * (1.0 - tx) + z(i1, j) * tx) * (1.0 - ty)
            + (z(i, j1) * (1.0 - tx) + z(i1, j1) * tx) * ty
    }
}

/// A random field of Gaussian particles on the surface: one particle per square cell of
/// `cell_mm`, jittered, of radius `sigma_mm` and random brightness. Band-limited by the
/// particle size, unlike white noise, as the optics make a real powder look.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Texture {
    pub seed: u64,
    pub cell_mm: f64,
    pub sigma_mm: f64,
}

impl Texture {
    /// Particles of about 3 px across (sigma 1.2 px) at `mm_per_px`.
    pub fn speckle(seed: u64, mm_per_px: f64) -> Texture {
        Texture {
            seed,
            cell_mm: 3.0 * mm_per_px,
            sigma_mm: 1.2 * mm_per_px,
        }
    }

    /// Texture value at a surface point, roughly in [0, 1].
    pub fn value(&self, x_mm: f64, y_mm: f64) -> f64 {
        let (gx, gy) = (x_mm / self.cell_mm, y_mm / self.cell_mm);
        let (ci, cj) = (gx.floor() as i64, gy.floor() as i64);
        let inv = 1.0 / (2.0 * self.sigma_mm * self.sigma_mm);
        let mut sum = 0.0;
        for dj in -2..=2 {
            for di in -2..=2 {
                let (i, j) = (ci + di, cj + dj);
                let h = mix(self.seed ^ mix((i as u64) ^ mix(j as u64)));
                let px = (i as f64 + unit(h)) * self.cell_mm;
                let py = (j as f64 + unit(mix(h))) * self.cell_mm;
                let a = 0.3 + 0.7 * unit(mix(mix(h)));
                let d2 = (px - x_mm).powi(2) + (py - y_mm).powi(2);
                sum += a * (-d2 * inv).exp();
            }
        }
        sum.min(1.5) / 1.5
    }
}

/// splitmix64's finaliser: a well-mixed hash of 64 bits.
pub(crate) fn mix(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9e37_79b9_7f4a_7c15);
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

pub(crate) fn unit(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// How to render.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RenderParams {
    pub texture: Texture,
    /// Samples per pixel side: the pixel's area is integrated over `n x n` rays.
    pub supersample: u32,
    /// Stored bits per pixel: 8 (u8) or 9..=16 (u16 holding that many bits).
    pub bits: u8,
    /// Grey level of a dark surface and the texture's contrast, as fractions of full scale.
    pub background: f64,
    pub contrast: f64,
    /// Light falloff toward the image corners (vignetting): the fraction of the light lost
    /// at a corner, falling off with the squared distance from the centre.
    pub vignetting: f64,
    /// Gaussian sensor noise, fraction of full scale.
    pub noise: f64,
    /// Seed of the noise (the texture has its own).
    pub noise_seed: u64,
}

impl RenderParams {
    /// 8-bit speckle of 3 px particles, 2 x 2 samples a pixel, 0.5 % noise.
    pub fn speckle(seed: u64, mm_per_px: f64) -> RenderParams {
        RenderParams {
            texture: Texture::speckle(seed, mm_per_px),
            supersample: 2,
            bits: 8,
            background: 0.1,
            contrast: 0.8,
            vignetting: 0.0,
            noise: 0.005,
            noise_seed: seed ^ 0x5eed,
        }
    }
}

/// What the surface looks like at one place: its texture and how bright it is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    pub texture: Texture,
    /// Grey level of the texture's dark parts and its contrast, fractions of full scale.
    pub background: f64,
    pub contrast: f64,
}

impl Material {
    /// The grey level (fraction of full scale) at a surface point.
    pub fn shade(&self, x_mm: f64, y_mm: f64) -> f64 {
        self.background + self.contrast * self.texture.value(x_mm, y_mm)
    }
}

/// Where a camera pixel's ray meets the surface: fixed-point iteration on the ray length,
/// which converges while the surface is less steep than the ray (any bed seen from above).
pub fn surface_point(
    cam: &Camera,
    pixel: Point2<f64>,
    surface: &dyn HeightField,
) -> Option<Vector3<f64>> {
    let (o, d) = cam.ray(pixel);
    if d.z.abs() < 1e-9 {
        return None;
    }
    let mut t = (surface.height_mm(o.x, o.y) - o.z) / d.z;
    for _ in 0..100 {
        let p = o + d * t;
        let t_new = (surface.height_mm(p.x, p.y) - o.z) / d.z;
        if !t_new.is_finite() {
            return None;
        }
        if (t_new - t).abs() < 1e-10 {
            t = t_new;
            break;
        }
        t = t_new;
    }
    (t > 0.0).then(|| o + d * t)
}

/// Renders the left and right images of `surface` seen by `pair`, `size` = (width, height).
pub fn render_pair(
    pair: &StereoPair,
    size: [usize; 2],
    surface: &dyn HeightField,
    p: &RenderParams,
) -> Result<[GrayImage; 2]> {
    let material = Material {
        texture: p.texture,
        background: p.background,
        contrast: p.contrast,
    };
    render_pair_with(pair, size, surface, &|_, _| material, p)
}

/// [`render_pair`] of a surface whose material changes from place to place (`look` at world
/// X, Y in mm); `p`'s texture, background and contrast are then unused, except that a ray
/// missing the surface sees `p.background`.
pub fn render_pair_with(
    pair: &StereoPair,
    size: [usize; 2],
    surface: &dyn HeightField,
    look: &(dyn Fn(f64, f64) -> Material + Sync),
    p: &RenderParams,
) -> Result<[GrayImage; 2]> {
    if size[0] == 0 || size[1] == 0 || size[0] * size[1] > 100_000_000 {
        return Err(StereoError::Usage(format!(
            "image size {} x {} out of range",
            size[0], size[1]
        )));
    }
    if !(8..=16).contains(&p.bits) || p.supersample == 0 || p.supersample > 16 {
        return Err(StereoError::Usage(format!(
            "bits {} (8..=16) or supersample {} (1..=16) out of range",
            p.bits, p.supersample
        )));
    }
    if !(0.0..1.0).contains(&p.vignetting) {
        return Err(StereoError::Usage(format!(
            "vignetting {} out of range [0, 1)",
            p.vignetting
        )));
    }
    let full = ((1u32 << p.bits) - 1) as f64;
    let n = p.supersample as usize;
    let centre = [(size[0] as f64 - 1.0) / 2.0, (size[1] as f64 - 1.0) / 2.0];
    let r2_corner = (centre[0] * centre[0] + centre[1] * centre[1]).max(1.0);
    let images = [0usize, 1].map(|which| {
        let cam = &pair.cameras[which];
        let mut data = vec![0f32; size[0] * size[1]];
        data.par_chunks_mut(size[0])
            .enumerate()
            .for_each(|(y, row)| {
                let mut rng = mix(p.noise_seed ^ mix((which as u64) << 32 | y as u64));
                for (x, out) in row.iter_mut().enumerate() {
                    let mut acc = 0.0;
                    for sj in 0..n {
                        for si in 0..n {
                            let px = Point2::new(
                                x as f64 - 0.5 + (si as f64 + 0.5) / n as f64,
                                y as f64 - 0.5 + (sj as f64 + 0.5) / n as f64,
                            );
                            acc += surface_point(cam, px, surface)
                                .map_or(p.background, |w| look(w.x, w.y).shade(w.x, w.y));
                        }
                    }
                    let r2 = (x as f64 - centre[0]).powi(2) + (y as f64 - centre[1]).powi(2);
                    let light = 1.0 - p.vignetting * r2 / r2_corner;
                    // Box-Muller from two hashed uniforms: deterministic per pixel.
                    rng = mix(rng);
                    let u1 = unit(rng).max(1e-300);
                    rng = mix(rng);
                    let u2 = unit(rng);
                    let g = (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos();
                    let v = (light * acc / (n * n) as f64 + p.noise * g).clamp(0.0, 1.0);
                    *out = (v * full).round() as f32;
                }
            });
        GrayImage {
            width: size[0],
            height: size[1],
            data,
        }
    });
    Ok(images)
}

/// Writes an image as TIFF: 8 bit when `bits` is 8, else 16 bit holding `bits` bits.
pub fn write_tiff(path: &Path, img: &GrayImage, bits: u8) -> Result<()> {
    let (w, h) = (img.width as u32, img.height as u32);
    let res = if bits <= 8 {
        let raw = img
            .data
            .iter()
            .map(|&v| v.clamp(0.0, 255.0) as u8)
            .collect();
        image::GrayImage::from_raw(w, h, raw)
            .map(|b| b.save_with_format(path, image::ImageFormat::Tiff))
    } else {
        let raw = img
            .data
            .iter()
            .map(|&v| v.clamp(0.0, 65535.0) as u16)
            .collect();
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(w, h, raw)
            .map(|b| b.save_with_format(path, image::ImageFormat::Tiff))
    };
    match res {
        Some(Ok(())) => Ok(()),
        Some(Err(e)) => Err(StereoError::image(path, format!("cannot write: {e}"))),
        None => Err(StereoError::image(
            path,
            "pixel count does not match the size",
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::Distortion;

    #[test]
    fn ray_cast_lands_on_the_surface_and_projects_back() {
        let pair =
            StereoPair::looking_down(11328.0, [400, 300], 600.0, 676.0, Distortion::default());
        let surf =
            |x: f64, y: f64| 0.3 + 0.05 * x - 0.02 * y + 0.1 * (-(x * x + y * y) / 8.0).exp();
        for cam in &pair.cameras {
            let px = Point2::new(123.0, 77.0);
            let w = surface_point(cam, px, &surf).expect("hits");
            assert!((w.z - surf(w.x, w.y)).abs() < 1e-8);
            let back = cam.project(&w).expect("in front");
            assert!((back - px).norm() < 1e-6);
        }
    }

    #[test]
    fn texture_is_deterministic_band_limited_and_seeded() {
        let t = Texture::speckle(7, 0.05);
        assert_eq!(
            t.value(1.234, -5.6),
            Texture::speckle(7, 0.05).value(1.234, -5.6)
        );
        let other = Texture::speckle(8, 0.05);
        let mut diff = 0.0;
        let mut jump: f64 = 0.0;
        let mut mean = 0.0;
        for i in 0..2000 {
            let x = i as f64 * 0.005;
            diff += (t.value(x, 0.3) - other.value(x, 0.3)).abs();
            mean += t.value(x, 0.3);
            // Neighbours a tenth of a pixel apart differ little: no white noise.
            jump = jump.max((t.value(x, 0.3) - t.value(x + 0.005, 0.3)).abs());
        }
        assert!(diff / 2000.0 > 0.05, "seeds give different textures");
        assert!(jump < 0.2, "largest step {jump}");
        let mean = mean / 2000.0;
        assert!(mean > 0.15 && mean < 0.85, "mean {mean}");
    }

    #[test]
    fn materials_change_by_place_and_vignetting_darkens_the_corners() {
        let pair = StereoPair::looking_down(11328.0, [64, 48], 600.0, 676.0, Distortion::default());
        let p = RenderParams {
            noise: 0.0,
            vignetting: 0.2,
            ..RenderParams::speckle(3, 0.053)
        };
        let flat = |_: f64, _: f64| 0.0;
        // No texture contrast: the grey is the material's, times the light.
        let plain = |background: f64| Material {
            texture: p.texture,
            background,
            contrast: 0.0,
        };
        let look = |x: f64, _: f64| if x < 0.0 { plain(0.8) } else { plain(0.4) };
        let [l, _] = render_pair_with(&pair, [64, 48], &flat, &look, &p).expect("renders");
        // World -X is the left of the image; light falls with the squared distance from
        // the centre, to 80 % in a corner.
        let expect = |x: usize, y: usize, grey: f64| {
            let r2 = (x as f64 - 31.5).powi(2) + (y as f64 - 23.5).powi(2);
            (grey * (1.0 - 0.2 * r2 / (31.5f64.powi(2) + 23.5f64.powi(2))) * 255.0).round() as f32
        };
        for (x, y, grey) in [(20, 24, 0.8), (44, 24, 0.4), (0, 0, 0.8), (63, 47, 0.4)] {
            assert_eq!(l.at(x, y), expect(x, y, grey), "pixel ({x}, {y})");
        }
        assert_eq!(expect(0, 0, 0.8), (0.8f64 * 0.8 * 255.0).round() as f32);
        let bad = RenderParams {
            vignetting: 1.0,
            ..p
        };
        assert!(render_pair_with(&pair, [64, 48], &flat, &look, &bad).is_err());
    }

    #[test]
    fn rendering_is_deterministic_and_sized() {
        let pair = StereoPair::looking_down(11328.0, [64, 48], 600.0, 676.0, Distortion::default());
        let p = RenderParams::speckle(3, 0.053);
        let flat = |_: f64, _: f64| 0.0;
        let a = render_pair(&pair, [64, 48], &flat, &p).expect("renders");
        let b = render_pair(&pair, [64, 48], &flat, &p).expect("renders");
        assert_eq!(a, b);
        assert_eq!(a[0].data.len(), 64 * 48);
        assert!(a[0].check_usable().is_ok());
        assert!(
            a[0].data
                .iter()
                .all(|&v| (0.0..=255.0).contains(&v) && v.fract() == 0.0)
        );
        assert!(render_pair(&pair, [0, 48], &flat, &p).is_err());
    }
}
