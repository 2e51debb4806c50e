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
}
