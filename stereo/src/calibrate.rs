//! Stereo calibration from target features: Zhang's closed form for each camera
//! (homographies -> intrinsics -> per-pose extrinsics), the stereo pose from the poses both
//! cameras saw, then a Levenberg-Marquardt bundle adjustment of both cameras' intrinsics
//! (fx, fy, skew, cx, cy, k1..k3, p1, p2), the stereo pose and every target pose.
//!
//! World frame: the target's frame in the first pose both cameras saw (Vic-3D's
//! convention). Reprojection errors are root-mean-square distances in px over points.

use nalgebra::{DMatrix, DVector, Matrix3, Rotation3, SymmetricEigen, Vector2, Vector3};

use crate::camera::{Camera, Distortion, Intrinsics, StereoPair};
use crate::detect::Feature;
use crate::error::{Result, StereoError};
use crate::homography;
use crate::lm::{LeastSquares, LmOptions, levenberg_marquardt};

/// What one stereo pair of target images gave: the features each camera found.
#[derive(Debug, Clone, PartialEq)]
pub struct ViewFeatures {
    pub name: String,
    pub cameras: [Option<Vec<Feature>>; 2],
}

/// Which parameters the adjustment holds fixed.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct CalibrateOptions {
    /// Hold p1 = p2 = 0 (Vic-3D's cal.xml has no tangential terms).
    pub fix_tangential: bool,
    /// Hold k3 = 0: over a narrow field r^6 is too small to be measured, and a k3 fitted
    /// to noise grows without bound outside the image, where searches project.
    pub fix_k3: bool,
}

/// Per-pose result.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct ViewResult {
    pub name: String,
    /// Points used in each camera (0 where the target was not found).
    pub points: [usize; 2],
    /// RMS reprojection error of each camera's points, px.
    pub rms_px: [Option<f64>; 2],
}

/// A calibration and its quality.
#[derive(Debug, Clone, PartialEq)]
pub struct Calibration {
    pub pair: StereoPair,
    pub views: Vec<ViewResult>,
    /// RMS reprojection error over every point of both cameras, px.
    pub rms_px: f64,
    /// Poses both cameras saw.
    pub stereo_views: usize,
    /// Points dropped as outliers after the first adjustment.
    pub outliers: usize,
    /// Share of each camera's field (an 8 x 6 grid of cells) holding target points.
    pub coverage: [f64; 2],
    /// Mean distance from the cameras to the target's origin over the poses, mm.
    pub working_distance_mm: f64,
    pub iterations: usize,
}

impl Calibration {
    /// The angle between the two optical axes, degrees.
    pub fn camera_angle_deg(&self) -> f64 {
        self.pair.camera_angle_deg()
    }

    /// Warnings about a calibration too weak to trust.
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if self.stereo_views < 10 {
            w.push(format!(
                "only {} poses seen by both cameras; 10 or more make a reliable calibration",
                self.stereo_views
            ));
        }
        if self.rms_px > 0.1 {
            w.push(format!(
                "reprojection error {:.3} px is over 0.1 px: check focus, target flatness and \
                 the target file",
                self.rms_px
            ));
        }
        for (k, c) in self.coverage.iter().enumerate() {
            if *c < 0.5 {
                w.push(format!(
                    "the target covered only {:.0}% of camera {k}'s field; add poses near the \
                     edges and corners",
                    100.0 * c
                ));
            }
        }
        if self.outliers > 0 {
            w.push(format!("{} points dropped as outliers", self.outliers));
        }
        w
    }
}

/// Target-to-camera pose.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Rt {
    r: Matrix3<f64>,
    t: Vector3<f64>,
}

impl Rt {
    fn then(&self, outer: &Rt) -> Rt {
        Rt {
            r: outer.r * self.r,
            t: outer.r * self.t + outer.t,
        }
    }

    fn inverse(&self) -> Rt {
        Rt {
            r: self.r.transpose(),
            t: -(self.r.transpose() * self.t),
        }
    }

    fn params(&self) -> [f64; 6] {
        let v = Rotation3::from_matrix_unchecked(self.r).scaled_axis();
        [v.x, v.y, v.z, self.t.x, self.t.y, self.t.z]
    }

    fn from_params(p: &[f64]) -> Rt {
        Rt {
            r: *Rotation3::new(Vector3::new(p[0], p[1], p[2])).matrix(),
            t: Vector3::new(p[3], p[4], p[5]),
        }
    }
}

/// The nearest rotation (SVD).
fn orthonormalise(m: &Matrix3<f64>) -> Matrix3<f64> {
    let svd = m.svd(true, true);
    let (Some(u), Some(vt)) = (svd.u, svd.v_t) else {
        return Matrix3::identity();
    };
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        let mut u2 = u;
        u2.column_mut(2).neg_mut();
        r = u2 * vt;
    }
    r
}

/// Zhang's closed form for K from the plane-to-image homographies, computed in image
/// coordinates centred and scaled to about one; `None` when it gives no real camera.
fn zhang_intrinsics(hs: &[Matrix3<f64>], size: [u32; 2]) -> Option<Intrinsics> {
    let (w, h) = (size[0] as f64, size[1] as f64);
    let s = 2.0 / (w + h);
    let (cx0, cy0) = ((w - 1.0) / 2.0, (h - 1.0) / 2.0);
    let n = Matrix3::new(s, 0.0, -s * cx0, 0.0, s, -s * cy0, 0.0, 0.0, 1.0);
    let v = |h: &Matrix3<f64>, i: usize, j: usize| -> [f64; 6] {
        let (a, b) = (h.column(i), h.column(j));
        [
            a[0] * b[0],
            a[0] * b[1] + a[1] * b[0],
            a[1] * b[1],
            a[2] * b[0] + a[0] * b[2],
            a[2] * b[1] + a[1] * b[2],
            a[2] * b[2],
        ]
    };
    let mut vtv = nalgebra::Matrix6::<f64>::zeros();
    for hm in hs {
        let hn = n * hm;
        let hn = hn / hn.norm();
        let v12 = nalgebra::Vector6::from(v(&hn, 0, 1));
        let d = nalgebra::Vector6::from(v(&hn, 0, 0)) - nalgebra::Vector6::from(v(&hn, 1, 1));
        vtv += v12 * v12.transpose() + d * d.transpose();
    }
    let eig = SymmetricEigen::new(vtv);
    let (imin, _) = eig.eigenvalues.argmin();
    let b = eig.eigenvectors.column(imin);
    let (b11, b12, b22, b13, b23, b33) = (b[0], b[1], b[2], b[3], b[4], b[5]);
    let den = b11 * b22 - b12 * b12;
    let v0 = (b12 * b13 - b11 * b23) / den;
    let lambda = b33 - (b13 * b13 + v0 * (b12 * b13 - b11 * b23)) / b11;
    let alpha = (lambda / b11).sqrt();
    let beta = (lambda * b11 / den).sqrt();
    let gamma = -b12 * alpha * alpha * beta / lambda;
    let u0 = gamma * v0 / beta - b13 * alpha * alpha / lambda;
    let k = Intrinsics {
        fx: alpha / s,
        fy: beta / s,
        skew: gamma / s,
        cx: u0 / s + cx0,
        cy: v0 / s + cy0,
    };
    let sane = [k.fx, k.fy, k.skew, k.cx, k.cy]
        .iter()
        .all(|v| v.is_finite())
        && k.fx > 0.0
        && (k.fy / k.fx - 1.0).abs() < 0.2
        && (k.cx - cx0).abs() < 0.25 * w
        && (k.cy - cy0).abs() < 0.25 * h
        && k.skew.abs() < 0.05 * k.fx;
    sane.then_some(k)
}

/// The focal length alone, with the principal point at the centre, no skew and square
/// pixels: the fallback when the full closed form is ill-conditioned (few poses, long
/// lenses).
fn focal_only(hs: &[Matrix3<f64>], size: [u32; 2]) -> Option<Intrinsics> {
    let (cx, cy) = ((size[0] as f64 - 1.0) / 2.0, (size[1] as f64 - 1.0) / 2.0);
    let t = Matrix3::new(1.0, 0.0, -cx, 0.0, 1.0, -cy, 0.0, 0.0, 1.0);
    let (mut num, mut den) = (0.0, 0.0);
    for hm in hs {
        let g = t * hm;
        let g = g / g.norm();
        let (a, b) = (g.column(0), g.column(1));
        let rows = [
            (a[0] * b[0] + a[1] * b[1], a[2] * b[2]),
            (
                a[0] * a[0] + a[1] * a[1] - b[0] * b[0] - b[1] * b[1],
                a[2] * a[2] - b[2] * b[2],
            ),
        ];
        for (p, q) in rows {
            num -= p * q;
            den += p * p;
        }
    }
    let wgt = num / den;
    let f = 1.0 / wgt.sqrt();
    (f.is_finite() && f > 0.0).then_some(Intrinsics {
        fx: f,
        fy: f,
        skew: 0.0,
        cx,
        cy,
    })
}

fn matrix_k(k: &Intrinsics) -> Matrix3<f64> {
    Matrix3::new(k.fx, k.skew, k.cx, 0.0, k.fy, k.cy, 0.0, 0.0, 1.0)
}

/// A pose from a homography and K.
fn pose_from_homography(h: &Matrix3<f64>, k: &Intrinsics) -> Option<Rt> {
    let a = matrix_k(k).try_inverse()? * h;
    let mut lam = 1.0 / a.column(0).norm();
    if (a * lam).column(2)[2] < 0.0 {
        lam = -lam;
    }
    let r1: Vector3<f64> = a.column(0) * lam;
    let r2: Vector3<f64> = a.column(1) * lam;
    let t: Vector3<f64> = a.column(2) * lam;
    let r = orthonormalise(&Matrix3::from_columns(&[r1, r2, r1.cross(&r2)]));
    Some(Rt { r, t })
}

/// Intrinsics and distortion as the 10 adjusted numbers.
fn camera_params(k: &Intrinsics, d: &Distortion) -> [f64; 10] {
    [k.fx, k.fy, k.skew, k.cx, k.cy, d.k1, d.k2, d.k3, d.p1, d.p2]
}

fn camera_of(p: &[f64], pose: &Rt) -> Camera {
    Camera {
        intrinsics: Intrinsics {
            fx: p[0],
            fy: p[1],
            skew: p[2],
            cx: p[3],
            cy: p[4],
        },
        distortion: Distortion {
            k1: p[5],
            k2: p[6],
            k3: p[7],
            p1: p[8],
            p2: p[9],
        },
        rotation: pose.r,
        translation_mm: pose.t,
    }
}

const CAM: usize = 10;
const STEREO: usize = 2 * CAM;
const VIEWS: usize = STEREO + 6;

/// One camera's observations of one pose.
struct Group {
    view: usize,
    cam: usize,
    points: Vec<(Vector3<f64>, Vector2<f64>)>,
}

struct Bundle {
    groups: Vec<Group>,
    /// Full parameter vector with the fixed values; the solver moves the free ones.
    base: DVector<f64>,
    free: Vec<usize>,
    /// Full index -> free index.
    slot: Vec<Option<usize>>,
}

impl Bundle {
    fn full(&self, x: &DVector<f64>) -> DVector<f64> {
        let mut f = self.base.clone();
        for (i, &k) in self.free.iter().enumerate() {
            f[k] = x[i];
        }
        f
    }

    fn group_camera(&self, f: &DVector<f64>, g: &Group) -> Camera {
        let view = Rt::from_params(&f.as_slice()[VIEWS + 6 * g.view..VIEWS + 6 * g.view + 6]);
        let pose = if g.cam == 0 {
            view
        } else {
            view.then(&Rt::from_params(&f.as_slice()[STEREO..STEREO + 6]))
        };
        camera_of(&f.as_slice()[g.cam * CAM..g.cam * CAM + CAM], &pose)
    }

    fn group_residuals(&self, f: &DVector<f64>, g: &Group, out: &mut Vec<f64>) -> Option<()> {
        let cam = self.group_camera(f, g);
        for (x, px) in &g.points {
            let p = cam.project(x)?;
            out.push(p.x - px.x);
            out.push(p.y - px.y);
        }
        Some(())
    }

    /// The full indices a group's residuals depend on.
    fn group_params(&self, g: &Group) -> Vec<usize> {
        let mut v: Vec<usize> = (g.cam * CAM..g.cam * CAM + CAM).collect();
        if g.cam == 1 {
            v.extend(STEREO..STEREO + 6);
        }
        v.extend(VIEWS + 6 * g.view..VIEWS + 6 * g.view + 6);
        v
    }
}

impl LeastSquares for Bundle {
    fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>> {
        let f = self.full(x);
        let mut out = Vec::new();
        for g in &self.groups {
            self.group_residuals(&f, g, &mut out)?;
        }
        Some(DVector::from_vec(out))
    }

    fn normal_equations(&self, x: &DVector<f64>) -> Option<(DMatrix<f64>, DVector<f64>)> {
        let f = self.full(x);
        let n = self.free.len();
        let mut jtj = DMatrix::zeros(n, n);
        let mut jtr = DVector::zeros(n);
        let mut r0 = Vec::new();
        let (mut rp, mut rm) = (Vec::new(), Vec::new());
        for g in &self.groups {
            r0.clear();
            self.group_residuals(&f, g, &mut r0)?;
            let params: Vec<(usize, usize)> = self
                .group_params(g)
                .into_iter()
                .filter_map(|k| Some((k, self.slot[k]?)))
                .collect();
            let mut cols: Vec<Vec<f64>> = Vec::with_capacity(params.len());
            for &(k, _) in &params {
                let h = 1e-6 * (1.0 + f[k].abs());
                let mut fp = f.clone();
                fp[k] += h;
                rp.clear();
                self.group_residuals(&fp, g, &mut rp)?;
                fp[k] -= 2.0 * h;
                rm.clear();
                self.group_residuals(&fp, g, &mut rm)?;
                cols.push(
                    rp.iter()
                        .zip(&rm)
                        .map(|(a, b)| (a - b) / (2.0 * h))
                        .collect(),
                );
            }
            for (a, &(_, ia)) in params.iter().enumerate() {
                jtr[ia] += cols[a].iter().zip(&r0).map(|(j, r)| j * r).sum::<f64>();
                for (b, &(_, ib)) in params.iter().enumerate().skip(a) {
                    let v: f64 = cols[a].iter().zip(&cols[b]).map(|(p, q)| p * q).sum();
                    jtj[(ia, ib)] += v;
                    if ia != ib {
                        jtj[(ib, ia)] += v;
                    }
                }
            }
        }
        Some((jtj, jtr))
    }
}

fn io_err(msg: String) -> StereoError {
    StereoError::Input(msg)
}

/// Calibrates a stereo pair of `image_size` from the target features of each pose.
pub fn calibrate(
    views: &[ViewFeatures],
    image_size: [u32; 2],
    opts: &CalibrateOptions,
) -> Result<Calibration> {
    let stereo_views = views
        .iter()
        .filter(|v| v.cameras.iter().all(Option::is_some))
        .count();
    if stereo_views == 0 {
        return Err(io_err(
            "the target was not found by both cameras in any pose".into(),
        ));
    }
    if stereo_views < 3 {
        return Err(io_err(format!(
            "the target was found by both cameras in only {stereo_views} poses; at least 3 \
             are needed (10 or more for a reliable calibration)"
        )));
    }
    // Per camera: homographies, intrinsics, poses.
    let mut intr = [None, None];
    let mut poses: Vec<[Option<Rt>; 2]> = vec![[None, None]; views.len()];
    for cam in 0..2 {
        let hs: Vec<(usize, Matrix3<f64>)> = views
            .iter()
            .enumerate()
            .filter_map(|(i, v)| {
                let f = v.cameras[cam].as_ref()?;
                let (src, dst): (Vec<_>, Vec<_>) = f.iter().map(|f| (f.xy_mm, f.px.coords)).unzip();
                Some((i, homography::fit(&src, &dst)?))
            })
            .collect();
        let just: Vec<Matrix3<f64>> = hs.iter().map(|h| h.1).collect();
        let k = zhang_intrinsics(&just, image_size)
            .or_else(|| focal_only(&just, image_size))
            .ok_or_else(|| {
                io_err(format!(
                    "camera {cam}: no initial intrinsics from the poses"
                ))
            })?;
        for (i, h) in &hs {
            poses[*i][cam] = pose_from_homography(h, &k);
        }
        intr[cam] = Some(k);
    }
    let (Some(k0), Some(k1)) = (intr[0], intr[1]) else {
        return Err(io_err("no initial intrinsics".into()));
    };
    // Stereo pose: the mean over poses both cameras saw.
    let (mut rsum, mut tsum, mut n) = (Matrix3::zeros(), Vector3::zeros(), 0.0);
    for p in &poses {
        if let [Some(l), Some(r)] = p {
            let s = l.inverse().then(r);
            rsum += s.r;
            tsum += s.t;
            n += 1.0;
        }
    }
    let stereo = Rt {
        r: orthonormalise(&(rsum / n)),
        t: tsum / n,
    };
    // Parameters: both cameras, the stereo pose, each pose's target-to-left transform.
    let used: Vec<usize> = (0..views.len())
        .filter(|&i| poses[i][0].is_some() || poses[i][1].is_some())
        .collect();
    let mut base = DVector::zeros(VIEWS + 6 * used.len());
    base.as_mut_slice()[..CAM].copy_from_slice(&camera_params(&k0, &Distortion::default()));
    base.as_mut_slice()[CAM..2 * CAM].copy_from_slice(&camera_params(&k1, &Distortion::default()));
    base.as_mut_slice()[STEREO..STEREO + 6].copy_from_slice(&stereo.params());
    let mut groups = Vec::new();
    for (slot, &i) in used.iter().enumerate() {
        let left = match poses[i] {
            [Some(l), _] => l,
            [None, Some(r)] => r.then(&stereo.inverse()),
            [None, None] => continue,
        };
        base.as_mut_slice()[VIEWS + 6 * slot..VIEWS + 6 * slot + 6].copy_from_slice(&left.params());
        for (cam, (f, pose)) in views[i].cameras.iter().zip(poses[i]).enumerate() {
            if let (Some(f), Some(_)) = (f, pose) {
                groups.push(Group {
                    view: slot,
                    cam,
                    points: f
                        .iter()
                        .map(|f| (Vector3::new(f.xy_mm.x, f.xy_mm.y, 0.0), f.px.coords))
                        .collect(),
                });
            }
        }
    }
    let fixed = |k: usize| {
        k < STEREO
            && ((opts.fix_tangential && matches!(k % CAM, 8 | 9)) || (opts.fix_k3 && k % CAM == 7))
    };
    let free: Vec<usize> = (0..base.len()).filter(|&k| !fixed(k)).collect();
    let mut slot = vec![None; base.len()];
    for (i, &k) in free.iter().enumerate() {
        slot[k] = Some(i);
    }
    let mut bundle = Bundle {
        groups,
        base,
        free,
        slot,
    };
    let lm = LmOptions::default();
    let x0 = DVector::from_iterator(
        bundle.free.len(),
        bundle.free.iter().map(|&k| bundle.base[k]),
    );
    let fail =
        || io_err("the bundle adjustment failed (a target point went behind a camera)".into());
    let mut rep = levenberg_marquardt(&bundle, x0, &lm).ok_or_else(fail)?;
    let mut iterations = rep.iterations;
    // Drop gross outliers (a mislabelled or damaged dot) and adjust again.
    let mut outliers = 0;
    {
        let f = bundle.full(&rep.x);
        let total: usize = bundle.groups.iter().map(|g| g.points.len()).sum();
        let rms = (2.0 * rep.cost / total as f64).sqrt();
        let limit = (5.0 * rms).max(0.5);
        for gi in 0..bundle.groups.len() {
            let cam = bundle.group_camera(&f, &bundle.groups[gi]);
            let before = bundle.groups[gi].points.len();
            bundle.groups[gi].points.retain(|(x, px)| {
                cam.project(x)
                    .is_some_and(|p| (p.coords - px).norm() <= limit)
            });
            outliers += before - bundle.groups[gi].points.len();
        }
        if outliers > 0 {
            rep = levenberg_marquardt(&bundle, rep.x.clone(), &lm).ok_or_else(fail)?;
            iterations += rep.iterations;
        }
    }
    let f = bundle.full(&rep.x);
    // Results per pose and camera.
    let mut results: Vec<ViewResult> = views
        .iter()
        .map(|v| ViewResult {
            name: v.name.clone(),
            points: [0, 0],
            rms_px: [None, None],
        })
        .collect();
    let (mut sum2, mut count) = (0.0, 0usize);
    let mut cells = [vec![false; 48], vec![false; 48]];
    let mut dist = (0.0, 0usize);
    for g in &bundle.groups {
        let cam = bundle.group_camera(&f, g);
        let mut r = Vec::new();
        bundle.group_residuals(&f, g, &mut r).ok_or_else(fail)?;
        let s2: f64 = r.iter().map(|v| v * v).sum();
        let np = g.points.len();
        let vr = &mut results[used[g.view]];
        vr.points[g.cam] = np;
        vr.rms_px[g.cam] = (np > 0).then(|| (s2 / np as f64).sqrt());
        sum2 += s2;
        count += np;
        for (_, px) in &g.points {
            let cx = ((px.x / image_size[0] as f64) * 8.0).clamp(0.0, 7.0) as usize;
            let cy = ((px.y / image_size[1] as f64) * 6.0).clamp(0.0, 5.0) as usize;
            cells[g.cam][cy * 8 + cx] = true;
        }
        dist.0 += cam.to_camera(&Vector3::zeros()).norm();
        dist.1 += 1;
    }
    let first = used
        .iter()
        .position(|&i| views[i].cameras.iter().all(Option::is_some))
        .ok_or_else(fail)?;
    let world = Rt::from_params(&f.as_slice()[VIEWS + 6 * first..VIEWS + 6 * first + 6]);
    let s = Rt::from_params(&f.as_slice()[STEREO..STEREO + 6]);
    let left = camera_of(&f.as_slice()[..CAM], &world);
    let right = camera_of(&f.as_slice()[CAM..2 * CAM], &world.then(&s));
    let rms_px = (sum2 / count.max(1) as f64).sqrt();
    let pair = StereoPair {
        cameras: [left, right],
        image_size: Some(image_size),
        reprojection_error_px: Some(rms_px),
    };
    if !pair.is_valid() {
        return Err(io_err(
            "the calibration did not converge to valid cameras".into(),
        ));
    }
    Ok(Calibration {
        pair,
        views: results,
        rms_px,
        stereo_views,
        outliers,
        coverage: cells.map(|c| c.iter().filter(|&&b| b).count() as f64 / 48.0),
        working_distance_mm: dist.0 / dist.1.max(1) as f64,
        iterations,
    })
}

/// How well the bare platform fits a plane.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PlatformFit {
    /// Points the plane was fitted to (after dropping those over 3 rms off it).
    pub points: usize,
    /// RMS distance of those points from the plane, um.
    pub rms_um: f64,
    /// Angle between the plane's normal and the old frame's Z, degrees.
    pub tilt_deg: f64,
}

/// The pair in a new frame with axes `q`'s rows and origin `origin` (both in the old
/// frame): `x_new = q (x_old - origin)`.
fn reframe(pair: &StereoPair, q: &Matrix3<f64>, origin: &Vector3<f64>) -> StereoPair {
    let mut out = *pair;
    for cam in &mut out.cameras {
        cam.translation_mm += cam.rotation * origin;
        cam.rotation *= q.transpose();
    }
    out
}

/// Correlates an image pair of the bare platform and levels the world on its plane (see
/// [`level_to_plane`]). The correlation's seeds assume a surface facing world +Z, which
/// the target's first pose need not be, so the platform is correlated in a frame whose Z
/// bisects the two optical axes (what a platform both cameras look at roughly faces).
pub fn level_on_platform(
    pair: &StereoPair,
    left: &crate::image::GrayImage,
    right: &crate::image::GrayImage,
    prm: &crate::correlate::CorrelateParams,
) -> Result<(StereoPair, PlatformFit)> {
    let axis = |c: &Camera| c.rotation.transpose() * Vector3::z();
    let [l, r] = &pair.cameras;
    let z = -(axis(l) + axis(r)).normalize();
    let base = r.centre() - l.centre();
    let x = (base - z * z.dot(&base)).normalize();
    let q = Matrix3::from_rows(&[x.transpose(), z.cross(&x).transpose(), z.transpose()]);
    // Origin: the middle of the shortest segment between the optical axes.
    let (o1, d1, o2, d2) = (l.centre(), axis(l), r.centre(), axis(r));
    let w0 = o1 - o2;
    let (b, d, e) = (d1.dot(&d2), d1.dot(&w0), d2.dot(&w0));
    let den = (1.0 - b * b).max(1e-12);
    let (s1, s2) = ((b * e - d) / den, (e - b * d) / den);
    let origin = (o1 + d1 * s1 + o2 + d2 * s2) / 2.0;
    let facing = reframe(pair, &q, &origin);
    let c = crate::correlate::correlate(&facing, left, right, prm)?;
    let pts: Vec<[f64; 3]> = c
        .points
        .iter()
        .filter(|p| p.is_valid())
        .map(|p| {
            let v = q.transpose() * Vector3::from(p.world_mm) + origin;
            [v.x, v.y, v.z]
        })
        .collect();
    level_to_plane(pair, &pts)
}

/// Least-squares plane: a point on it and its unit normal.
fn fit_plane(points: &[Vector3<f64>]) -> Option<(Vector3<f64>, Vector3<f64>)> {
    if points.len() < 3 {
        return None;
    }
    let c = points.iter().fold(Vector3::zeros(), |a, p| a + p) / points.len() as f64;
    let cov = points
        .iter()
        .fold(Matrix3::zeros(), |a, p| a + (p - c) * (p - c).transpose());
    let eig = SymmetricEigen::new(cov);
    let (imin, _) = eig.eigenvalues.argmin();
    Some((c, eig.eigenvectors.column(imin).into_owned()))
}

/// Re-frames `pair` so that Z = 0 is the plane through `points` (world mm, e.g. the bare
/// platform correlated with this calibration), Z toward the cameras, X along the old X
/// laid onto the plane, the origin the old origin's foot on the plane.
pub fn level_to_plane(pair: &StereoPair, points: &[[f64; 3]]) -> Result<(StereoPair, PlatformFit)> {
    let points: Vec<Vector3<f64>> = points.iter().map(|&p| Vector3::from(p)).collect();
    let few = || {
        StereoError::Input(format!(
            "the platform gave {} matched points; at least 100 are needed to fit its plane",
            points.len()
        ))
    };
    if points.len() < 100 {
        return Err(few());
    }
    let (c, n) = fit_plane(&points).ok_or_else(few)?;
    let dist = |p: &Vector3<f64>, c: &Vector3<f64>, n: &Vector3<f64>| n.dot(&(p - c));
    let rms =
        (points.iter().map(|p| dist(p, &c, &n).powi(2)).sum::<f64>() / points.len() as f64).sqrt();
    let kept: Vec<Vector3<f64>> = points
        .iter()
        .filter(|p| dist(p, &c, &n).abs() <= 3.0 * rms)
        .copied()
        .collect();
    let (c, mut n) = fit_plane(&kept).ok_or_else(few)?;
    let rms =
        (kept.iter().map(|p| dist(p, &c, &n).powi(2)).sum::<f64>() / kept.len() as f64).sqrt();
    let towards = (pair.cameras[0].centre() + pair.cameras[1].centre()) / 2.0 - c;
    if n.dot(&towards) < 0.0 {
        n = -n;
    }
    let along = |v: Vector3<f64>| v - n * n.dot(&v);
    let x = if along(Vector3::x()).norm() > 1e-6 {
        along(Vector3::x()).normalize()
    } else {
        along(Vector3::y()).normalize()
    };
    let y = n.cross(&x);
    let q = Matrix3::from_rows(&[x.transpose(), y.transpose(), n.transpose()]);
    let out = reframe(pair, &q, &(n * n.dot(&c)));
    Ok((
        out,
        PlatformFit {
            points: kept.len(),
            rms_um: rms * 1000.0,
            tilt_deg: n.z.clamp(-1.0, 1.0).acos().to_degrees(),
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point2;

    /// Exact projections of a flat grid in 6 poses: the adjustment must land on the truth.
    #[test]
    fn exact_features_recover_the_cameras() {
        let truth = crate::target_set::TargetSetParams::standard(
            crate::target::TargetSpec::standard_dot_grid(),
        );
        let pair = truth.world_pair();
        let poses = truth.poses();
        let spec = &truth.spec;
        let views: Vec<ViewFeatures> = poses
            .iter()
            .take(8)
            .enumerate()
            .map(|(i, pose)| ViewFeatures {
                name: format!("v{i}"),
                cameras: [0, 1].map(|c| {
                    let cam = &pair.cameras[c];
                    let f: Vec<Feature> = spec
                        .points()
                        .iter()
                        .filter_map(|p| {
                            let w = pose.apply(&Vector3::new(p.xy_mm.x, p.xy_mm.y, 0.0));
                            let px = cam.project(&w)?;
                            let inside = px.x > 0.0 && px.y > 0.0 && px.x < 639.0 && px.y < 479.0;
                            inside.then_some(Feature {
                                row: p.row,
                                col: p.col,
                                xy_mm: p.xy_mm,
                                px: Point2::new(px.x, px.y),
                            })
                        })
                        .collect();
                    Some(f)
                }),
            })
            .collect();
        let c = calibrate(&views, [640, 480], &CalibrateOptions::default()).expect("calibrates");
        assert!(c.rms_px < 1e-6, "rms {}", c.rms_px);
        for k in 0..2 {
            let (a, b) = (&c.pair.cameras[k].intrinsics, &pair.cameras[k].intrinsics);
            assert!((a.fx - b.fx).abs() < 1e-4 * b.fx, "{a:?} vs {b:?}");
            assert!((a.cx - b.cx).abs() < 0.05, "{a:?} vs {b:?}");
        }
        assert!((c.pair.baseline_mm() - pair.baseline_mm()).abs() < 1e-3 * pair.baseline_mm());
        // Too few poses is an error, not a guess.
        let e = calibrate(&views[..2], [640, 480], &CalibrateOptions::default()).expect_err("two");
        assert!(e.to_string().contains("only 2 poses"), "{e}");
    }

    /// Points on a tilted plane: after levelling they lie at Z = 0 and the cameras keep
    /// their distances to the plane.
    #[test]
    fn levelling_puts_the_plane_at_z_zero() {
        let pair =
            StereoPair::looking_down(2000.0, [640, 480], 600.0, 300.0, Distortion::default());
        let tilt = *Rotation3::from_euler_angles(0.1, -0.05, 0.3).matrix();
        let shift = Vector3::new(3.0, -2.0, 7.0);
        let pts: Vec<Vector3<f64>> = (0..400)
            .map(|i| {
                let (u, v) = ((i % 20) as f64 * 5.0 - 50.0, (i / 20) as f64 * 5.0 - 50.0);
                tilt * Vector3::new(u, v, 0.0) + shift
            })
            .collect();
        let raw: Vec<[f64; 3]> = pts.iter().map(|p| [p.x, p.y, p.z]).collect();
        let (lev, fit) = level_to_plane(&pair, &raw).expect("levels");
        assert!(fit.rms_um < 1e-6 && fit.points == 400, "{fit:?}");
        let want_tilt = (tilt * Vector3::z()).z.acos().to_degrees();
        assert!((fit.tilt_deg - want_tilt).abs() < 1e-9, "{fit:?}");
        let n = tilt * Vector3::z();
        for (a, b) in pair.cameras.iter().zip(&lev.cameras) {
            // The same pixels see the same points, now with Z = 0 on the plane.
            let p = pts[37];
            let px = a.project(&p).expect("in front");
            let (o, d) = b.ray(px);
            let hit = o + d * (-o.z / d.z);
            assert!((b.project(&hit).expect("in front") - px).norm() < 1e-6);
            assert!((b.centre().z - n.dot(&(a.centre() - shift))).abs() < 1e-9);
        }
        assert!(level_to_plane(&pair, &raw[..50]).is_err());
    }
}
