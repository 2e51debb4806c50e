//! The camera model shared by calibration, correlation and synthesis: a pinhole with Brown
//! lens distortion, and a stereo pair of two such cameras posed in one world frame.
//!
//! Pixel coordinates: (0, 0) is the centre of the top-left pixel, x right, y down.
//! Camera frame: x right, y down, z along the optical axis (into the scene).
//! A pose maps world to camera: `x_cam = R X_world + t`, lengths in mm.

use nalgebra::{Matrix2, Matrix3, Matrix3x4, Point2, Vector2, Vector3, Vector4};
use serde::{Deserialize, Serialize};

/// Focal lengths, skew and principal point, in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    /// The x pixel offset per unit of normalised y (OpenCV's `alpha * fx`, Vic-3D's `fs`).
    #[serde(default)]
    pub skew: f64,
    pub cx: f64,
    pub cy: f64,
}

/// Brown-Conrady distortion on normalised coordinates: radial `k1 r^2 + k2 r^4 + k3 r^6`,
/// tangential `p1`, `p2` (OpenCV's order and meaning).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct Distortion {
    pub k1: f64,
    pub k2: f64,
    pub k3: f64,
    pub p1: f64,
    pub p2: f64,
}

impl Distortion {
    /// Distorted normalised coordinates of the ideal (pinhole) ones.
    pub fn apply(&self, xn: Vector2<f64>) -> Vector2<f64> {
        let (x, y) = (xn.x, xn.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        Vector2::new(
            x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        )
    }

    /// Jacobian of [`Distortion::apply`] (for the Newton inversion).
    fn jacobian(&self, xn: Vector2<f64>) -> Matrix2<f64> {
        let (x, y) = (xn.x, xn.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        // d radial / d r2
        let dr = self.k1 + r2 * (2.0 * self.k2 + 3.0 * r2 * self.k3);
        Matrix2::new(
            radial + x * dr * 2.0 * x + 2.0 * self.p1 * y + self.p2 * 6.0 * x,
            x * dr * 2.0 * y + 2.0 * self.p1 * x + self.p2 * 2.0 * y,
            y * dr * 2.0 * x + self.p1 * 2.0 * x + 2.0 * self.p2 * y,
            radial + y * dr * 2.0 * y + self.p1 * 6.0 * y + 2.0 * self.p2 * x,
        )
    }

    /// Ideal normalised coordinates of distorted ones: Newton's method from the distorted
    /// point, which converges in a few steps for any lens a DIC set-up uses.
    pub fn remove(&self, xd: Vector2<f64>) -> Vector2<f64> {
        let mut x = xd;
        for _ in 0..20 {
            let r = self.apply(x) - xd;
            if r.norm_squared() < 1e-26 {
                break;
            }
            let Some(inv) = self.jacobian(x).try_inverse() else {
                break;
            };
            x -= inv * r;
        }
        x
    }
}

/// One calibrated camera: intrinsics, distortion and its world-to-camera pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub distortion: Distortion,
    /// World to camera rotation.
    pub rotation: Matrix3<f64>,
    /// World to camera translation, mm.
    pub translation_mm: Vector3<f64>,
}

impl Camera {
    /// The camera frame coordinates of a world point.
    pub fn to_camera(&self, world: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * world + self.translation_mm
    }

    /// The camera's centre in world coordinates.
    pub fn centre(&self) -> Vector3<f64> {
        -(self.rotation.transpose() * self.translation_mm)
    }

    /// Pixel of normalised distorted coordinates.
    fn pixel_of(&self, xd: Vector2<f64>) -> Point2<f64> {
        let k = &self.intrinsics;
        Point2::new(k.fx * xd.x + k.skew * xd.y + k.cx, k.fy * xd.y + k.cy)
    }

    /// Projects a world point to a pixel; `None` behind or on the camera's plane.
    pub fn project(&self, world: &Vector3<f64>) -> Option<Point2<f64>> {
        let c = self.to_camera(world);
        if c.z <= 1e-9 {
            return None;
        }
        let xn = Vector2::new(c.x / c.z, c.y / c.z);
        Some(self.pixel_of(self.distortion.apply(xn)))
    }

    /// [`Camera::project`] with its derivative by the world point (2 x 3, px per mm).
    fn project_with_jacobian(
        &self,
        world: &Vector3<f64>,
    ) -> Option<(Point2<f64>, nalgebra::Matrix2x3<f64>)> {
        let c = self.to_camera(world);
        if c.z <= 1e-9 {
            return None;
        }
        let xn = Vector2::new(c.x / c.z, c.y / c.z);
        let k = &self.intrinsics;
        let pixel = Matrix2::new(k.fx, k.skew, 0.0, k.fy);
        let normalise = nalgebra::Matrix2x3::new(1.0, 0.0, -xn.x, 0.0, 1.0, -xn.y) / c.z;
        let j = pixel * self.distortion.jacobian(xn) * normalise * self.rotation;
        Some((self.pixel_of(self.distortion.apply(xn)), j))
    }

    /// Ideal normalised coordinates (distortion removed) of a pixel.
    pub fn undistort(&self, pixel: Point2<f64>) -> Vector2<f64> {
        let k = &self.intrinsics;
        let yd = (pixel.y - k.cy) / k.fy;
        let xd = (pixel.x - k.cx - k.skew * yd) / k.fx;
        self.distortion.remove(Vector2::new(xd, yd))
    }

    /// The viewing ray of a pixel: origin (the camera centre) and unit direction, world frame.
    pub fn ray(&self, pixel: Point2<f64>) -> (Vector3<f64>, Vector3<f64>) {
        let n = self.undistort(pixel);
        let d = self.rotation.transpose() * Vector3::new(n.x, n.y, 1.0);
        (self.centre(), d.normalize())
    }

    /// `[R | t]`: the projection to normalised coordinates, for the linear triangulation.
    fn projection_matrix(&self) -> Matrix3x4<f64> {
        let mut rt = Matrix3x4::zeros();
        rt.fixed_view_mut::<3, 3>(0, 0).copy_from(&self.rotation);
        rt.set_column(3, &self.translation_mm);
        rt
    }

    /// Whether every number is finite and the focal lengths positive.
    pub fn is_valid(&self) -> bool {
        let k = &self.intrinsics;
        let d = &self.distortion;
        [k.fx, k.fy, k.skew, k.cx, k.cy, d.k1, d.k2, d.k3, d.p1, d.p2]
            .iter()
            .chain(self.rotation.iter())
            .chain(self.translation_mm.iter())
            .all(|v| v.is_finite())
            && k.fx > 0.0
            && k.fy > 0.0
            && (self.rotation.determinant() - 1.0).abs() < 1e-6
    }
}

/// Rotation from Cardan-Bryant angles in degrees, `R = Rz(gamma) Ry(beta) Rx(alpha)`: the
/// convention of Vic-3D's calibration files (as DICe reads them).
pub fn rotation_from_cardan_deg(alpha: f64, beta: f64, gamma: f64) -> Matrix3<f64> {
    let (sx, cx) = alpha.to_radians().sin_cos();
    let (sy, cy) = beta.to_radians().sin_cos();
    let (sz, cz) = gamma.to_radians().sin_cos();
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cx, -sx, 0.0, sx, cx);
    let ry = Matrix3::new(cy, 0.0, sy, 0.0, 1.0, 0.0, -sy, 0.0, cy);
    let rz = Matrix3::new(cz, -sz, 0.0, sz, cz, 0.0, 0.0, 0.0, 1.0);
    rz * ry * rx
}

/// The Cardan-Bryant angles (degrees) of a rotation; inverse of [`rotation_from_cardan_deg`]
/// (beta within +-90 degrees).
pub fn cardan_deg_from_rotation(r: &Matrix3<f64>) -> [f64; 3] {
    let beta = (-r[(2, 0)]).clamp(-1.0, 1.0).asin();
    let alpha = r[(2, 1)].atan2(r[(2, 2)]);
    let gamma = r[(1, 0)].atan2(r[(0, 0)]);
    [alpha.to_degrees(), beta.to_degrees(), gamma.to_degrees()]
}

/// A calibrated stereo pair: `cameras[0]` left, `cameras[1]` right, both posed in the
/// world frame (the left camera's, or a target's).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StereoPair {
    pub cameras: [Camera; 2],
    /// Sensor size (width, height) in pixels the calibration was made for, when known.
    pub image_size: Option<[u32; 2]>,
    /// Calibration reprojection error, px, when known.
    pub reprojection_error_px: Option<f64>,
}

/// A triangulated point and how well it fits both rays.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Triangulated {
    pub world_mm: Vector3<f64>,
    /// RMS of the four reprojection residuals, px.
    pub reprojection_px: f64,
}

impl StereoPair {
    /// Distance between the camera centres, mm.
    pub fn baseline_mm(&self) -> f64 {
        (self.cameras[0].centre() - self.cameras[1].centre()).norm()
    }

    /// The angle between the two optical axes, degrees.
    pub fn camera_angle_deg(&self) -> f64 {
        let axis = |c: &Camera| c.rotation.transpose() * Vector3::z();
        let [l, r] = &self.cameras;
        axis(l).dot(&axis(r)).clamp(-1.0, 1.0).acos().to_degrees()
    }

    /// Right camera pose relative to the left: `x_right = R x_left + t`.
    pub fn right_from_left(&self) -> (Matrix3<f64>, Vector3<f64>) {
        let [l, r] = &self.cameras;
        let rot = r.rotation * l.rotation.transpose();
        (rot, r.translation_mm - rot * l.translation_mm)
    }

    /// A pair in the left camera's frame from the right camera's pose relative to the left.
    pub fn from_relative(
        left: (Intrinsics, Distortion),
        right: (Intrinsics, Distortion),
        rotation: Matrix3<f64>,
        translation_mm: Vector3<f64>,
    ) -> StereoPair {
        StereoPair {
            cameras: [
                Camera {
                    intrinsics: left.0,
                    distortion: left.1,
                    rotation: Matrix3::identity(),
                    translation_mm: Vector3::zeros(),
                },
                Camera {
                    intrinsics: right.0,
                    distortion: right.1,
                    rotation,
                    translation_mm,
                },
            ],
            image_size: None,
            reprojection_error_px: None,
        }
    }

    /// Linear (DLT) triangulation on undistorted pixels, refined by Gauss-Newton on the
    /// reprojection error with distortion. `None` when the rays are (nearly) parallel or
    /// the point lands behind a camera.
    pub fn triangulate(&self, left: Point2<f64>, right: Point2<f64>) -> Option<Triangulated> {
        // Linear start: each ray's two DLT rows, X solved by least squares on the
        // undistorted points. Rows scaled to unit norm so neither camera dominates.
        let mut a = nalgebra::Matrix4x3::zeros();
        let mut b = Vector4::zeros();
        for (i, (cam, px)) in self.cameras.iter().zip([left, right]).enumerate() {
            let n = cam.undistort(px);
            let p = cam.projection_matrix();
            for (k, row) in [p.row(2) * n.x - p.row(0), p.row(2) * n.y - p.row(1)]
                .iter()
                .enumerate()
            {
                let row = row / row.norm().max(1e-300);
                a.set_row(2 * i + k, &row.fixed_columns::<3>(0));
                b[2 * i + k] = -row[3];
            }
        }
        let mut x = (a.transpose() * a).cholesky()?.solve(&(a.transpose() * b));
        // Then Gauss-Newton on the reprojection error in pixels, with the exact Jacobian.
        let residuals = |x: &Vector3<f64>| {
            let (pl, jl) = self.cameras[0].project_with_jacobian(x)?;
            let (pr, jr) = self.cameras[1].project_with_jacobian(x)?;
            let r = Vector4::new(pl.x - left.x, pl.y - left.y, pr.x - right.x, pr.y - right.y);
            let mut j = nalgebra::Matrix4x3::zeros();
            j.fixed_rows_mut::<2>(0).copy_from(&jl);
            j.fixed_rows_mut::<2>(2).copy_from(&jr);
            Some((r, j))
        };
        let (mut r, mut j) = residuals(&x)?;
        for _ in 0..10 {
            let delta = (j.transpose() * j).cholesky()?.solve(&(j.transpose() * r));
            x -= delta;
            (r, j) = residuals(&x)?;
            if delta.norm() < 1e-10 * (1.0 + x.norm()) {
                break;
            }
        }
        if !x.iter().all(|v| v.is_finite()) {
            return None;
        }
        Some(Triangulated {
            world_mm: x,
            reprojection_px: (r.norm_squared() / 4.0).sqrt(),
        })
    }

    /// Whether both cameras are valid.
    pub fn is_valid(&self) -> bool {
        self.cameras.iter().all(Camera::is_valid)
    }

    /// The same pair moved rigidly by `by` (mm, world frame): each camera's centre moves by
    /// `by`, its orientation stays. A pair aimed at the origin is then aimed at `by`.
    pub fn moved_by(&self, by: Vector3<f64>) -> StereoPair {
        let mut out = *self;
        for c in &mut out.cameras {
            c.translation_mm -= c.rotation * by;
        }
        out
    }

    /// A pair looking down at the plane Z = 0 of a bed frame (X right, Y away from the
    /// viewer, Z up): both cameras at `distance_mm` from the origin, `baseline_mm` apart
    /// along X, aimed at the origin; the dissertation's geometry with `focal_px`.
    pub fn looking_down(
        focal_px: f64,
        image_size: [u32; 2],
        distance_mm: f64,
        baseline_mm: f64,
        distortion: Distortion,
    ) -> StereoPair {
        let intr = Intrinsics {
            fx: focal_px,
            fy: focal_px,
            skew: 0.0,
            cx: (image_size[0] as f64 - 1.0) / 2.0,
            cy: (image_size[1] as f64 - 1.0) / 2.0,
        };
        let half = baseline_mm / 2.0;
        let height = (distance_mm * distance_mm - half * half).max(1.0).sqrt();
        let make = |cx: f64| {
            let centre = Vector3::new(cx, 0.0, height);
            // Camera z toward the origin; camera y down the image ~ world -Y.
            let z = (-centre).normalize();
            let x = Vector3::new(0.0, -1.0, 0.0).cross(&z).normalize();
            let y = z.cross(&x);
            let rot = Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]);
            Camera {
                intrinsics: intr,
                distortion,
                rotation: rot,
                translation_mm: -(rot * centre),
            }
        };
        StereoPair {
            cameras: [make(-half), make(half)],
            image_size: Some(image_size),
            reprojection_error_px: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pair() -> StereoPair {
        StereoPair::looking_down(
            11328.0,
            [400, 300],
            600.0,
            676.0,
            Distortion {
                k1: -0.2,
                k2: 0.1,
                k3: 0.0,
                p1: 1e-3,
                p2: -5e-4,
            },
        )
    }

    #[test]
    fn a_moved_pair_sees_the_moved_point_where_it_saw_the_origin() {
        let p = pair();
        let by = Vector3::new(51.0, 38.0, 0.5);
        let q = p.moved_by(by);
        for (a, b) in p.cameras.iter().zip(&q.cameras) {
            assert!((b.centre() - a.centre() - by).norm() < 1e-9);
            let pa = a.project(&Vector3::new(3.0, -2.0, 0.1)).expect("in front");
            let pb = b
                .project(&(Vector3::new(3.0, -2.0, 0.1) + by))
                .expect("in front");
            assert!((pa - pb).norm() < 1e-9, "{pa} vs {pb}");
        }
        assert!((q.baseline_mm() - p.baseline_mm()).abs() < 1e-9);
    }

    #[test]
    fn distortion_inverts() {
        let d = Distortion {
            k1: -0.3,
            k2: 0.12,
            k3: -0.02,
            p1: 2e-3,
            p2: -1e-3,
        };
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.4, 0.35), (0.01, 0.5)] {
            let v = Vector2::new(x, y);
            let back = d.remove(d.apply(v));
            assert!((back - v).norm() < 1e-12, "{v:?} -> {back:?}");
        }
    }

    #[test]
    fn looking_down_sees_the_origin_at_the_centre() {
        let p = pair();
        for cam in &p.cameras {
            let px = cam.project(&Vector3::zeros()).expect("in front");
            assert!((px.x - 199.5).abs() < 1e-9 && (px.y - 149.5).abs() < 1e-9);
        }
        assert!((p.baseline_mm() - 676.0).abs() < 1e-9);
        // World +X goes right in both images, world +Y goes up (smaller y).
        let c = &p.cameras[0];
        let a = c.project(&Vector3::new(1.0, 0.0, 0.0)).expect("in front");
        let b = c.project(&Vector3::new(0.0, 1.0, 0.0)).expect("in front");
        assert!(a.x > 199.5 + 10.0 && b.y < 149.5 - 10.0);
    }

    #[test]
    fn project_triangulate_round_trip() {
        let p = pair();
        for &(x, y, z) in &[(0.0, 0.0, 0.0), (5.0, -3.0, 0.2), (-7.0, 6.0, -1.5)] {
            let w = Vector3::new(x, y, z);
            let l = p.cameras[0].project(&w).expect("left");
            let r = p.cameras[1].project(&w).expect("right");
            let t = p.triangulate(l, r).expect("triangulates");
            assert!((t.world_mm - w).norm() < 1e-7, "{w:?} -> {:?}", t.world_mm);
            assert!(t.reprojection_px < 1e-6);
        }
        // A shifted right pixel moves the point in depth, by ~Z^2/(B f) mm per px.
        let w = Vector3::zeros();
        let l = p.cameras[0].project(&w).expect("left");
        let r = p.cameras[1].project(&w).expect("right");
        let t = p
            .triangulate(l, Point2::new(r.x + 1.0, r.y))
            .expect("triangulates");
        let dz = (t.world_mm - w).norm();
        let expect = 600.0 * 600.0 / (676.0 * 11328.0);
        assert!(dz > 0.5 * expect && dz < 2.0 * expect, "{dz} vs {expect}");
    }

    /// Pixels far from consistent (40 px apart from the epipolar line, so the two rays pass
    /// far apart, through a distorting lens) still give the least-reprojection-error point:
    /// the error's gradient there, by central differences, vanishes.
    #[test]
    fn triangulation_converges_on_inconsistent_pixels() {
        let p = pair();
        let w = Vector3::new(-30.0, 25.0, 1.0);
        let l = p.cameras[0].project(&w).expect("left") + Vector2::new(15.0, -10.0);
        let r = p.cameras[1].project(&w).expect("right") + Vector2::new(-20.0, 40.0);
        let t = p.triangulate(l, r).expect("triangulates");
        let err = |x: &Vector3<f64>| {
            let a = p.cameras[0].project(x).expect("left") - l;
            let b = p.cameras[1].project(x).expect("right") - r;
            a.norm_squared() + b.norm_squared()
        };
        assert!(t.reprojection_px > 5.0, "{}", t.reprojection_px);
        let h = 1e-5;
        let gradient = Vector3::from_fn(|k, _| {
            let (mut a, mut b) = (t.world_mm, t.world_mm);
            a[k] += h;
            b[k] -= h;
            (err(&a) - err(&b)) / (2.0 * h)
        });
        // The error changes by about 2 * 20 px * 20 px/mm = 800 a mm where it is not at its
        // minimum; at the minimum the differences leave only rounding.
        assert!(
            gradient.norm() < 1e-3,
            "gradient {gradient} at {}",
            t.world_mm
        );
    }

    /// With noisy pixels the result minimises the reprojection error: no small step in
    /// any direction lowers it, and the exact Jacobian agrees with central differences.
    #[test]
    fn triangulation_is_the_least_reprojection_error_point() {
        let p = pair();
        let w = Vector3::new(4.0, -2.0, 0.3);
        let l = p.cameras[0].project(&w).expect("left") + Vector2::new(0.3, -0.2);
        let r = p.cameras[1].project(&w).expect("right") + Vector2::new(-0.4, 0.25);
        let t = p.triangulate(l, r).expect("triangulates");
        let err = |x: &Vector3<f64>| {
            let a = p.cameras[0].project(x).expect("left") - l;
            let b = p.cameras[1].project(x).expect("right") - r;
            a.norm_squared() + b.norm_squared()
        };
        let e0 = err(&t.world_mm);
        assert!((t.reprojection_px - (e0 / 4.0).sqrt()).abs() < 1e-12);
        assert!(t.reprojection_px > 0.1, "{}", t.reprojection_px);
        for k in 0..3 {
            for h in [1e-4, -1e-4] {
                let mut x = t.world_mm;
                x[k] += h;
                assert!(
                    err(&x) >= e0 - 1e-12,
                    "axis {k} step {h}: {} < {e0}",
                    err(&x)
                );
            }
        }
        let (_, j) = p.cameras[1].project_with_jacobian(&w).expect("right");
        for k in 0..3 {
            let mut xp = w;
            let mut xm = w;
            xp[k] += 1e-5;
            xm[k] -= 1e-5;
            let d = (p.cameras[1].project(&xp).expect("in")
                - p.cameras[1].project(&xm).expect("in"))
                / 2e-5;
            assert!(
                (d - j.column(k)).norm() < 1e-4 * d.norm().max(1.0),
                "{d} vs {}",
                j.column(k)
            );
        }
    }

    #[test]
    fn cardan_round_trip_and_convention() {
        let r = rotation_from_cardan_deg(10.0, -20.0, 30.0);
        let a = cardan_deg_from_rotation(&r);
        assert!((a[0] - 10.0).abs() < 1e-9 && (a[1] + 20.0).abs() < 1e-9);
        assert!((a[2] - 30.0).abs() < 1e-9);
        // gamma alone turns about z: x axis goes to (cos, sin, 0).
        let rz = rotation_from_cardan_deg(0.0, 0.0, 90.0);
        let v = rz * Vector3::x();
        assert!((v - Vector3::y()).norm() < 1e-12);
        // R(2,0) = -sin(beta), as DICe spells the matrix out.
        assert!((r[(2, 0)] + (-20.0f64).to_radians().sin()).abs() < 1e-12);
    }

    #[test]
    fn relative_pose_round_trip() {
        let p = pair();
        let (rot, t) = p.right_from_left();
        let q = StereoPair::from_relative(
            (p.cameras[0].intrinsics, p.cameras[0].distortion),
            (p.cameras[1].intrinsics, p.cameras[1].distortion),
            rot,
            t,
        );
        assert!((q.baseline_mm() - 676.0).abs() < 1e-9);
        // The same world point seen in the left frame projects to the same pixels.
        let w = Vector3::new(2.0, 1.0, 0.5);
        let wl = p.cameras[0].to_camera(&w);
        for i in 0..2 {
            let a = p.cameras[i].project(&w).expect("a");
            let b = q.cameras[i].project(&wl).expect("b");
            assert!((a - b).norm() < 1e-9);
        }
    }

    /// Each term alone at (0.3, -0.2), where r^2 = 0.13, r^4 = 0.0169, r^6 = 0.002197:
    /// OpenCV's `x' (1 + k1 r^2 + k2 r^4 + k3 r^6) + 2 p1 x'y' + p2 (r^2 + 2 x'^2)` and
    /// `y' (...) + p1 (r^2 + 2 y'^2) + 2 p2 x'y'`, evaluated by hand.
    #[test]
    fn distortion_terms_by_hand() {
        let v = Vector2::new(0.3, -0.2);
        let zero = Distortion::default();
        let cases = [
            (Distortion { k1: 0.1, ..zero }, (0.3 * 1.013, -0.2 * 1.013)),
            (
                Distortion { k2: 0.1, ..zero },
                (0.3 * 1.00169, -0.2 * 1.00169),
            ),
            (
                Distortion { k3: 0.1, ..zero },
                (0.3 * 1.0002197, -0.2 * 1.0002197),
            ),
            (Distortion { k1: -0.1, ..zero }, (0.3 * 0.987, -0.2 * 0.987)),
            // 2 p1 x y = -0.0012, p1 (r^2 + 2 y^2) = 0.0021.
            (Distortion { p1: 0.01, ..zero }, (0.2988, -0.1979)),
            // p2 (r^2 + 2 x^2) = 0.0031, 2 p2 x y = -0.0012.
            (Distortion { p2: 0.01, ..zero }, (0.3031, -0.2012)),
        ];
        for (d, (x, y)) in cases {
            let got = d.apply(v);
            assert!(
                (got - Vector2::new(x, y)).norm() < 1e-15,
                "{d:?}: {got:?} vs ({x}, {y})"
            );
        }
        // No distortion, or the optical axis: unchanged.
        assert_eq!(zero.apply(v), v);
        let strong = Distortion {
            k1: -0.3,
            k2: 0.1,
            k3: 0.05,
            p1: 0.01,
            p2: 0.02,
        };
        assert_eq!(strong.apply(Vector2::zeros()), Vector2::zeros());
    }

    /// The Newton step needs the exact derivative: every term against central differences.
    #[test]
    fn distortion_jacobian_matches_central_differences() {
        let d = Distortion {
            k1: -0.31,
            k2: 0.17,
            k3: -0.053,
            p1: 3.1e-3,
            p2: -4.3e-3,
        };
        for &(x, y) in &[(0.3, -0.2), (-0.45, 0.35), (0.6, 0.5), (-0.1, -0.7)] {
            let v = Vector2::new(x, y);
            let j = d.jacobian(v);
            for k in 0..2 {
                let mut h = Vector2::zeros();
                h[k] = 1e-6;
                let num = (d.apply(v + h) - d.apply(v - h)) / 2e-6;
                assert!(
                    (num - j.column(k)).norm() < 1e-8,
                    "({x}, {y}) column {k}: {num} vs {}",
                    j.column(k)
                );
            }
        }
    }

    /// Near the fold of a strong barrel lens (d r_d / d r = 1 - 0.9 r^2 -> 0.1 at r = 1)
    /// Newton needs many steps, and the answer must still be exact.
    #[test]
    fn distortion_removal_converges_near_the_fold() {
        let d = Distortion {
            k1: -0.3,
            ..Distortion::default()
        };
        for &(x, y) in &[
            (1.0, 0.0),
            (0.0, -1.0),
            (0.6, 0.8),
            (-0.7, 0.7),
            (1.03, 0.0),
        ] {
            let v = Vector2::new(x, y);
            // r_d = r (1 - 0.3 r^2), along the same direction.
            let r2 = x * x + y * y;
            let xd = v * (1.0 - 0.3 * r2);
            assert!((d.apply(v) - xd).norm() < 1e-15);
            let back = d.remove(xd);
            // The stopping rule's residual, then the point it implies.
            assert!((d.apply(back) - xd).norm() < 1e-13, "{v:?} -> {back:?}");
            assert!((back - v).norm() < 1e-11, "{v:?} -> {back:?}");
        }
    }

    /// A camera with every intrinsic distinct and a rotation that is not its own transpose:
    /// R turns world x into camera y (R = [0 -1 0; 1 0 0; 0 0 1]), t = (10, -20, 500).
    fn hand_camera(distortion: Distortion) -> Camera {
        Camera {
            intrinsics: Intrinsics {
                fx: 1000.0,
                fy: 1200.0,
                skew: 5.0,
                cx: 300.0,
                cy: 200.0,
            },
            distortion,
            rotation: Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0),
            translation_mm: Vector3::new(10.0, -20.0, 500.0),
        }
    }

    #[test]
    fn projection_by_hand() {
        let cam = hand_camera(Distortion::default());
        // World (50, -50, 100): R X = (50, 50, 100), + t = (60, 30, 600), normalised
        // (0.1, 0.05); pixel x = 1000 * 0.1 + 5 * 0.05 + 300, y = 1200 * 0.05 + 200.
        let w = Vector3::new(50.0, -50.0, 100.0);
        assert!((cam.to_camera(&w) - Vector3::new(60.0, 30.0, 600.0)).norm() < 1e-12);
        let px = cam.project(&w).expect("in front");
        assert!((px - Point2::new(400.25, 260.0)).norm() < 1e-9, "{px}");
        // The centre -R^T t: R^T t = (-20, -10, 500).
        assert!((cam.centre() - Vector3::new(20.0, 10.0, -500.0)).norm() < 1e-12);
        // On the optical axis: the principal point.
        let on_axis = cam.centre() + cam.rotation.transpose() * Vector3::new(0.0, 0.0, 250.0);
        let px = cam.project(&on_axis).expect("in front");
        assert!((px - Point2::new(300.0, 200.0)).norm() < 1e-9, "{px}");
        // Undistorting gives back the normalised coordinates, the skew taken out.
        let n = cam.undistort(Point2::new(400.25, 260.0));
        assert!((n - Vector2::new(0.1, 0.05)).norm() < 1e-14, "{n:?}");
        // The ray from the centre through the pixel passes through the point.
        let (o, d) = cam.ray(Point2::new(400.25, 260.0));
        assert!((o - cam.centre()).norm() < 1e-12);
        let to = (w - o).normalize();
        assert!((d - to).norm() < 1e-12, "{d:?} vs {to:?}");
        // Behind the camera, or on its plane: no pixel.
        assert!(
            cam.project(&(cam.centre() - on_axis + cam.centre()))
                .is_none()
        );
        assert!(cam.project(&Vector3::new(-30.0, 40.0, -500.0)).is_none());
    }

    #[test]
    fn projection_with_distortion_by_hand() {
        // k1 = 0.1 at normalised (0.1, 0.05): r^2 = 0.0125, factor 1.00125.
        let cam = hand_camera(Distortion {
            k1: 0.1,
            ..Distortion::default()
        });
        let w = Vector3::new(50.0, -50.0, 100.0);
        let px = cam.project(&w).expect("in front");
        let (xd, yd) = (0.1 * 1.00125, 0.05 * 1.00125);
        let expect = Point2::new(1000.0 * xd + 5.0 * yd + 300.0, 1200.0 * yd + 200.0);
        assert!((px - expect).norm() < 1e-9, "{px} vs {expect}");
        let n = cam.undistort(expect);
        assert!((n - Vector2::new(0.1, 0.05)).norm() < 1e-13, "{n:?}");
    }

    /// The exact Jacobian with skew, unequal focal lengths and every distortion term.
    #[test]
    fn projection_jacobian_matches_central_differences() {
        let cam = hand_camera(Distortion {
            k1: -0.21,
            k2: 0.13,
            k3: -0.07,
            p1: 2.3e-3,
            p2: -1.7e-3,
        });
        for w in [
            Vector3::new(50.0, -50.0, 100.0),
            Vector3::new(-120.0, 90.0, -40.0),
        ] {
            let (p, j) = cam.project_with_jacobian(&w).expect("in front");
            assert_eq!(p, cam.project(&w).expect("in front"));
            for k in 0..3 {
                let mut h = Vector3::zeros();
                h[k] = 1e-4;
                let num = (cam.project(&(w + h)).expect("in") - cam.project(&(w - h)).expect("in"))
                    / 2e-4;
                assert!(
                    (num - j.column(k)).norm() < 1e-6 * num.norm().max(1.0),
                    "column {k}: {num} vs {}",
                    j.column(k)
                );
            }
        }
    }

    #[test]
    fn validity() {
        let good = hand_camera(Distortion::default());
        assert!(good.is_valid());
        let mut c = good;
        c.intrinsics.fx = 0.0;
        assert!(!c.is_valid());
        let mut c = good;
        c.intrinsics.fy = -1200.0;
        assert!(!c.is_valid());
        let mut c = good;
        c.distortion.k3 = f64::NAN;
        assert!(!c.is_valid());
        let mut c = good;
        c.translation_mm.z = f64::INFINITY;
        assert!(!c.is_valid());
        // A mirror is not a rotation.
        let mut c = good;
        c.rotation[(2, 2)] = -1.0;
        assert!(!c.is_valid());
    }

    /// A single rotation about one axis by +90 degrees, right-handed.
    #[test]
    fn cardan_single_axes_and_order() {
        let close = |a: Vector3<f64>, b: Vector3<f64>| (a - b).norm() < 1e-12;
        // alpha about x: y -> z; beta about y: z -> x; gamma about z: x -> y.
        assert!(close(
            rotation_from_cardan_deg(90.0, 0.0, 0.0) * Vector3::y(),
            Vector3::z()
        ));
        assert!(close(
            rotation_from_cardan_deg(0.0, 90.0, 0.0) * Vector3::z(),
            Vector3::x()
        ));
        assert!(close(
            rotation_from_cardan_deg(0.0, 0.0, 90.0) * Vector3::x(),
            Vector3::y()
        ));
        // R = Rz Ry Rx: x first. With alpha = beta = 90: y -> z (about x) -> x (about y);
        // the other order would give y -> y -> z.
        assert!(close(
            rotation_from_cardan_deg(90.0, 90.0, 0.0) * Vector3::y(),
            Vector3::x()
        ));
        // beta = gamma = 90: z -> x (about y) -> y (about z); Ry Rz would give z -> z -> x.
        assert!(close(
            rotation_from_cardan_deg(0.0, 90.0, 90.0) * Vector3::z(),
            Vector3::y()
        ));
        // DICe's matrix, element by element, at alpha 10, beta -20, gamma 30 degrees.
        let (sx, cx) = 10f64.to_radians().sin_cos();
        let (sy, cy) = (-20f64).to_radians().sin_cos();
        let (sz, cz) = 30f64.to_radians().sin_cos();
        let dice = Matrix3::new(
            cy * cz,
            sx * sy * cz - cx * sz,
            cx * sy * cz + sx * sz,
            cy * sz,
            sx * sy * sz + cx * cz,
            cx * sy * sz - sx * cz,
            -sy,
            sx * cy,
            cx * cy,
        );
        let r = rotation_from_cardan_deg(10.0, -20.0, 30.0);
        assert!((r - dice).norm() < 1e-14, "{r} vs {dice}");
    }

    #[test]
    fn cardan_angles_round_trip_over_the_range() {
        for &(a, b, g) in &[
            (0.0, 0.0, 0.0),
            (179.96, 9.0, 0.03),
            (-170.0, -80.0, 150.0),
            (45.0, 60.0, -120.0),
            (-5.0, 85.0, 175.0),
        ] {
            let r = rotation_from_cardan_deg(a, b, g);
            let got = cardan_deg_from_rotation(&r);
            let want = [a, b, g];
            for k in 0..3 {
                assert!((got[k] - want[k]).abs() < 1e-9, "{want:?} -> {got:?}");
            }
        }
    }

    #[test]
    fn angle_between_the_optical_axes() {
        // Left R = Rz(90) Ry(20): its axis in the world is R's third row, (-sin 20, 0, cos 20);
        // right R = Rx(30): (0, sin 30, cos 30). Their angle is acos(cos 20 cos 30).
        let (s2, c2) = 20f64.to_radians().sin_cos();
        let (s3, c3) = 30f64.to_radians().sin_cos();
        let rz = Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let ry = Matrix3::new(c2, 0.0, s2, 0.0, 1.0, 0.0, -s2, 0.0, c2);
        let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, c3, -s3, 0.0, s3, c3);
        let mut p = pair();
        p.cameras[0].rotation = rz * ry;
        p.cameras[1].rotation = rx;
        let want = (c2 * c3).acos().to_degrees();
        assert!(
            (p.camera_angle_deg() - want).abs() < 1e-9,
            "{}",
            p.camera_angle_deg()
        );
        // The dissertation's rig: 338 mm either side at 600 mm from the aim point.
        let want = 2.0 * (338.0f64 / 600.0).asin().to_degrees();
        assert!((pair().camera_angle_deg() - want).abs() < 1e-9);
    }

    #[test]
    fn right_from_left_maps_left_camera_coordinates_to_right() {
        let mut p = pair();
        p.cameras[0] = hand_camera(Distortion::default());
        p.cameras[1].translation_mm = Vector3::new(-7.0, 13.0, 590.0);
        let (rot, t) = p.right_from_left();
        for w in [Vector3::new(1.0, 2.0, 3.0), Vector3::new(-40.0, 25.0, -6.0)] {
            let l = p.cameras[0].to_camera(&w);
            let r = p.cameras[1].to_camera(&w);
            assert!((rot * l + t - r).norm() < 1e-10);
        }
    }

    #[test]
    fn moved_by_and_projection_matrix_with_an_asymmetric_rotation() {
        let cam = hand_camera(Distortion::default());
        let mut p = pair();
        p.cameras[0] = cam;
        let by = Vector3::new(7.0, -3.0, 2.0);
        let q = p.moved_by(by);
        assert!((q.cameras[0].centre() - cam.centre() - by).norm() < 1e-12);
        assert_eq!(q.cameras[0].rotation, cam.rotation);
        let w = Vector3::new(50.0, -50.0, 100.0);
        let a = cam.project(&w).expect("a");
        let b = q.cameras[0].project(&(w + by)).expect("b");
        assert!((a - b).norm() < 1e-9);
        // [R | t] times the homogeneous point is the camera frame point.
        let x = cam.projection_matrix() * Vector4::new(w.x, w.y, w.z, 1.0);
        assert!((x - Vector3::new(60.0, 30.0, 600.0)).norm() < 1e-12, "{x}");
    }
}
