//! Synthetic calibration image sets: a target in varied poses rendered through both cameras
//! of a known stereo pair (anti-aliased features, lens blur, uneven light, sensor noise,
//! 8- or 16-bit quantisation), with the true calibration, for the truth round trip and for
//! users who want to try `calibrate` without a rig.

use std::path::Path;

use nalgebra::{Matrix3, Point2, Vector2, Vector3};
use rayon::prelude::*;

use crate::calib_file::to_toml;
use crate::camera::{Camera, Distortion, Intrinsics, StereoPair, rotation_from_cardan_deg};
use crate::error::{Result, StereoError};
use crate::image::GrayImage;
use crate::render::{mix, unit, write_tiff};
use crate::target::TargetSpec;

/// How target images are rendered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TargetRenderParams {
    /// Samples per pixel side.
    pub supersample: u32,
    /// Gaussian lens blur, px (sigma).
    pub blur_px: f64,
    /// Grey levels of the plate's dark and bright parts and of the scene around the plate,
    /// fractions of full scale.
    pub dark: f64,
    pub bright: f64,
    pub scene: f64,
    /// Light falls off by this fraction from the brightest point to the image corners.
    pub light_falloff: f64,
    /// Gaussian sensor noise, fraction of full scale.
    pub noise: f64,
    /// Stored bits: 8, or 9..=16 in 16-bit pixels.
    pub bits: u8,
}

impl Default for TargetRenderParams {
    fn default() -> Self {
        TargetRenderParams {
            supersample: 4,
            blur_px: 0.8,
            dark: 0.08,
            bright: 0.85,
            scene: 0.2,
            light_falloff: 0.3,
            noise: 0.004,
            bits: 8,
        }
    }
}

/// A rigid transform `x_to = R x_from + t`, mm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    pub rotation: Matrix3<f64>,
    pub translation_mm: Vector3<f64>,
}

impl Pose {
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * x + self.translation_mm
    }
}

/// Ideal normalised coordinates of every pixel corner of a camera, so the undistortion is
/// done once per camera, not once per sample and pose.
struct CornerRays {
    width: usize,
    rays: Vec<Vector2<f64>>,
}

impl CornerRays {
    fn new(cam: &Camera, size: [usize; 2]) -> CornerRays {
        let w = size[0] + 1;
        let rays = (0..(size[1] + 1) * w)
            .into_par_iter()
            .map(|i| {
                let (x, y) = ((i % w) as f64 - 0.5, (i / w) as f64 - 0.5);
                cam.undistort(Point2::new(x, y))
            })
            .collect();
        CornerRays { width: w, rays }
    }

    fn at(&self, x: usize, y: usize) -> Vector2<f64> {
        self.rays[y * self.width + x]
    }
}

/// One pixel's hashed standard normal deviate.
fn gauss(seed: u64) -> f64 {
    let a = mix(seed);
    let b = mix(a);
    let u1 = unit(a).max(1e-300);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * unit(b)).cos()
}

/// A separable Gaussian blur with clamped edges.
fn blur(data: &mut [f64], size: [usize; 2], sigma: f64) {
    if sigma <= 0.0 {
        return;
    }
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f64> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let sum: f64 = k.iter().sum();
    let k: Vec<f64> = k.iter().map(|v| v / sum).collect();
    let [w, h] = size;
    let pass = |src: &[f64], along_x: bool| -> Vec<f64> {
        let mut out = vec![0.0; src.len()];
        out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            for (x, o) in row.iter_mut().enumerate() {
                let mut acc = 0.0;
                for (j, kv) in k.iter().enumerate() {
                    let d = j as isize - r;
                    let (sx, sy) = if along_x {
                        ((x as isize + d).clamp(0, w as isize - 1) as usize, y)
                    } else {
                        (x, (y as isize + d).clamp(0, h as isize - 1) as usize)
                    };
                    acc += kv * src[sy * w + sx];
                }
                *o = acc;
            }
        });
        out
    };
    let a = pass(data, true);
    let b = pass(&a, false);
    data.copy_from_slice(&b);
}

/// Renders what `cam` records of the target at `target_to_world`; `seed` varies the noise
/// and the light.
fn render_view(
    cam: &Camera,
    rays: &CornerRays,
    size: [usize; 2],
    spec: &TargetSpec,
    target_to_world: &Pose,
    p: &TargetRenderParams,
    seed: u64,
) -> GrayImage {
    // Target plane (X, Y, 1) to camera normalised homogeneous coordinates, and back.
    let r = cam.rotation * target_to_world.rotation;
    let t = cam.rotation * target_to_world.translation_mm + cam.translation_mm;
    let h = Matrix3::from_columns(&[r.column(0).into(), r.column(1).into(), t]);
    let hinv = h.try_inverse().unwrap_or_else(Matrix3::zeros);
    // The plate is seen from its front when the camera centre is on its +Z side.
    let front = r.column(2).dot(&(-t)) > 0.0;
    let n = p.supersample.max(1) as usize;
    let [w, hgt] = size;
    let to_plane = |v: Vector2<f64>| -> Option<Vector2<f64>> {
        let q = hinv * Vector3::new(v.x, v.y, 1.0);
        // The camera-frame point is (n, 1) / q.z: in front when q.z > 0.
        (q.z > 1e-15).then(|| Vector2::new(q.x / q.z, q.y / q.z))
    };
    let mut radiance = vec![p.scene; w * hgt];
    radiance.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        if !front {
            return;
        }
        for (x, out) in row.iter_mut().enumerate() {
            let c = [
                rays.at(x, y),
                rays.at(x + 1, y),
                rays.at(x, y + 1),
                rays.at(x + 1, y + 1),
            ];
            let (Some(a), Some(b), Some(cc), Some(d)) = (
                to_plane(c[0]),
                to_plane(c[1]),
                to_plane(c[2]),
                to_plane(c[3]),
            ) else {
                continue;
            };
            let aa = ((d - a).norm().max((cc - b).norm())) / (std::f64::consts::SQRT_2 * n as f64);
            let mut acc = 0.0;
            for sj in 0..n {
                let v = (sj as f64 + 0.5) / n as f64;
                for si in 0..n {
                    let u = (si as f64 + 0.5) / n as f64;
                    let ray = (c[0] * (1.0 - u) + c[1] * u) * (1.0 - v)
                        + (c[2] * (1.0 - u) + c[3] * u) * v;
                    acc += to_plane(ray)
                        .and_then(|xy| spec.reflectance(xy, aa))
                        .map_or(p.scene, |refl| p.dark + (p.bright - p.dark) * refl);
                }
            }
            *out = acc / (n * n) as f64;
        }
    });
    // Uneven light: a bright spot off the centre, falling off toward the corners.
    let (lx, ly) = (
        w as f64 * (0.3 + 0.4 * unit(mix(seed ^ 11))),
        hgt as f64 * (0.3 + 0.4 * unit(mix(seed ^ 12))),
    );
    let r2max = (w * w + hgt * hgt) as f64;
    for (i, v) in radiance.iter_mut().enumerate() {
        let (x, y) = ((i % w) as f64, (i / w) as f64);
        let d2 = (x - lx).powi(2) + (y - ly).powi(2);
        *v *= 1.0 - p.light_falloff * d2 / r2max;
    }
    blur(&mut radiance, size, p.blur_px);
    let full = ((1u32 << p.bits.clamp(8, 16)) - 1) as f64;
    let data = radiance
        .iter()
        .enumerate()
        .map(|(i, &v)| {
            let g = gauss(seed ^ mix(i as u64));
            ((v + p.noise * g).clamp(0.0, 1.0) * full).round() as f32
        })
        .collect();
    GrayImage {
        width: w,
        height: hgt,
        data,
    }
}

/// What a synthetic set looks like.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetSetParams {
    pub spec: TargetSpec,
    /// Image width, height, px.
    pub size: [usize; 2],
    /// The left camera's focal length; the right one's is 0.4 % shorter.
    pub focal_px: f64,
    pub distance_mm: f64,
    pub baseline_mm: f64,
    pub views: usize,
    /// How many of the views leave part of the target outside the images (dot grids only:
    /// a checkerboard must be seen whole).
    pub partial_views: usize,
    /// Largest tilt of the target about its X and Y axes, degrees.
    pub max_tilt_deg: f64,
    pub seed: u64,
    pub render: TargetRenderParams,
}

impl TargetSetParams {
    /// The dissertation's geometry (600 mm, 676 mm baseline, the 35 mm lenses' field of
    /// view) on a 640 x 480 sensor, 14 poses of the standard dot grid.
    pub fn standard(spec: TargetSpec) -> TargetSetParams {
        let partial = match spec.kind {
            crate::target::TargetKind::DotGrid => 2,
            crate::target::TargetKind::Checkerboard => 0,
        };
        TargetSetParams {
            spec,
            size: [640, 480],
            focal_px: 11328.0 * 640.0 / 4240.0,
            distance_mm: 600.0,
            baseline_mm: 676.0,
            views: 14,
            partial_views: partial,
            max_tilt_deg: 25.0,
            seed: 1,
            render: TargetRenderParams::default(),
        }
    }

    /// The true stereo pair in the bed frame (X right, Y away, Z up), each camera with its
    /// own intrinsics and distortion.
    pub fn world_pair(&self) -> StereoPair {
        let mut pair = StereoPair::looking_down(
            self.focal_px,
            [self.size[0] as u32, self.size[1] as u32],
            self.distance_mm,
            self.baseline_mm,
            Distortion::default(),
        );
        let (cx, cy) = (
            (self.size[0] as f64 - 1.0) / 2.0,
            (self.size[1] as f64 - 1.0) / 2.0,
        );
        let f = self.focal_px;
        pair.cameras[0].intrinsics = Intrinsics {
            fx: f,
            fy: f * 1.0006,
            skew: 0.0,
            cx: cx + 3.2,
            cy: cy - 2.1,
        };
        pair.cameras[0].distortion = Distortion {
            k1: -0.12,
            k2: 0.15,
            k3: 0.0,
            p1: 3e-4,
            p2: -2e-4,
        };
        pair.cameras[1].intrinsics = Intrinsics {
            fx: f * 0.996,
            fy: f * 0.9963,
            skew: 0.0,
            cx: cx - 4.0,
            cy: cy + 1.5,
        };
        pair.cameras[1].distortion = Distortion {
            k1: -0.09,
            k2: 0.1,
            k3: 0.0,
            p1: -2e-4,
            p2: 1e-4,
        };
        pair
    }

    /// Each view's target-to-world pose: tilted up to `max_tilt_deg`, turned about its
    /// normal (two views by a quarter and a half turn), shifted and moved in depth.
    pub fn poses(&self) -> Vec<Pose> {
        let [nr, nc] = self.spec.feature_dims();
        let centre = self
            .spec
            .xy_of((nr as f64 - 1.0) / 2.0, (nc as f64 - 1.0) / 2.0);
        let field_mm = self.distance_mm * self.size[0] as f64 / self.focal_px;
        (0..self.views)
            .map(|v| {
                let s = mix(self.seed ^ mix(v as u64 + 1));
                let u = |k: u64| 2.0 * unit(mix(s ^ k)) - 1.0;
                let tilt = self.max_tilt_deg;
                // Alternate tilt signs so the set spans both directions whatever the seed.
                let sign = |k: usize| if (v >> k) & 1 == 0 { 1.0 } else { -1.0 };
                let alpha = sign(0) * tilt * (0.3 + 0.7 * u(1).abs());
                let beta = sign(1) * tilt * (0.3 + 0.7 * u(2).abs());
                let mut gamma = 15.0 * u(3);
                if v % 7 == 3 {
                    gamma += 90.0;
                }
                if v % 7 == 5 {
                    gamma += 180.0;
                }
                let rotation = rotation_from_cardan_deg(alpha, beta, gamma);
                let partial = v >= self.views.saturating_sub(self.partial_views);
                let reach = if partial { 0.25 } else { 0.04 };
                let mut shift = Vector3::new(
                    reach * field_mm * u(4),
                    reach * field_mm * u(5),
                    0.06 * self.distance_mm * u(6),
                );
                if partial {
                    shift.x = reach * field_mm * if v % 2 == 0 { 1.0 } else { -1.0 };
                }
                // The grid's centre lands at the shifted point.
                let c = rotation * Vector3::new(centre.x, centre.y, 0.0);
                Pose {
                    rotation,
                    translation_mm: shift - c,
                }
            })
            .collect()
    }
}

/// A rendered set: the truth and the images.
#[derive(Debug, Clone, PartialEq)]
pub struct TargetSet {
    /// The true calibration in the target's frame of the first pose (Vic-3D's convention).
    pub truth: StereoPair,
    pub poses: Vec<Pose>,
    /// Left and right image of each pose.
    pub images: Vec<[GrayImage; 2]>,
}

/// Renders the set `p` describes.
pub fn synth_target_set(p: &TargetSetParams) -> Result<TargetSet> {
    synth_target_set_with(p, &p.world_pair(), p.poses())
}

/// Renders the target of `p` at `poses` (target to world) through the cameras of `world`
/// (of `p.size`), e.g. a build's own cameras, whose first pose then fixes the truth's frame.
pub fn synth_target_set_with(
    p: &TargetSetParams,
    world: &StereoPair,
    poses: Vec<Pose>,
) -> Result<TargetSet> {
    p.spec.check().map_err(StereoError::Usage)?;
    if p.size[0] < 16 || p.size[1] < 16 || p.size[0] * p.size[1] > 50_000_000 || p.views == 0 {
        return Err(StereoError::Usage(format!(
            "image size {} x {} or {} views out of range",
            p.size[0], p.size[1], p.views
        )));
    }
    if poses.is_empty() {
        return Err(StereoError::Usage(
            "a target set needs at least one pose".into(),
        ));
    }
    let world = *world;
    let rays = world.cameras.map(|c| CornerRays::new(&c, p.size));
    let images = poses
        .iter()
        .enumerate()
        .map(|(v, pose)| {
            [0, 1].map(|k| {
                let seed = mix(p.seed ^ mix((v as u64) << 1 | k as u64));
                render_view(
                    &world.cameras[k],
                    &rays[k],
                    p.size,
                    &p.spec,
                    pose,
                    &p.render,
                    seed,
                )
            })
        })
        .collect();
    let first = poses[0];
    let mut truth = world;
    for cam in &mut truth.cameras {
        let rot = cam.rotation * first.rotation;
        let t = cam.rotation * first.translation_mm + cam.translation_mm;
        cam.rotation = rot;
        cam.translation_mm = t;
    }
    Ok(TargetSet {
        truth,
        poses,
        images,
    })
}

/// Writes `pose_NN_0.tif` / `pose_NN_1.tif` (Vic-3D's naming), `target.toml` and the true
/// calibration `truth.toml` into `dir` (created).
pub fn write_target_set(dir: &Path, set: &TargetSet, spec: &TargetSpec, bits: u8) -> Result<()> {
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| StereoError::Io { path, source }
    };
    std::fs::create_dir_all(dir).map_err(io(dir))?;
    for (v, pair) in set.images.iter().enumerate() {
        for (k, img) in pair.iter().enumerate() {
            write_tiff(&dir.join(format!("pose_{:02}_{k}.tif", v + 1)), img, bits)?;
        }
    }
    let t = dir.join("target.toml");
    std::fs::write(&t, spec.to_toml()).map_err(io(&t))?;
    let c = dir.join("truth.toml");
    std::fs::write(&c, to_toml(&set.truth)).map_err(io(&c))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_deterministically_with_the_dots_where_the_camera_puts_them() {
        let mut p = TargetSetParams::standard(TargetSpec::standard_dot_grid());
        p.views = 1;
        p.size = [320, 240];
        p.focal_px /= 2.0;
        let a = synth_target_set(&p).expect("renders");
        let b = synth_target_set(&p).expect("renders");
        assert_eq!(a, b);
        let img = &a.images[0][0];
        assert!(img.check_usable().is_ok());
        // The origin marker's centre is bright, a point between dots is dark.
        let cam = &a.truth.cameras[0];
        let at = |x: f64, y: f64| {
            let px = cam.project(&Vector3::new(x, y, 0.0)).expect("in front");
            img.at(px.x.round() as usize, px.y.round() as usize)
        };
        assert!(at(0.0, 0.0) > 150.0, "{}", at(0.0, 0.0));
        assert!(at(6.0, 6.0) < 60.0, "{}", at(6.0, 6.0));
        assert!(at(12.0, 0.0) > 150.0);
    }
}
