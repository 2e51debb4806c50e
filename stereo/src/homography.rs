//! Plane-to-image homographies: the normalised DLT fit and its application.

use nalgebra::{DMatrix, Matrix3, Vector2, Vector3};

/// `H` applied to a plane point.
pub fn apply(h: &Matrix3<f64>, p: Vector2<f64>) -> Vector2<f64> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    Vector2::new(q.x / q.z, q.y / q.z)
}

/// A similarity that moves the points' centroid to the origin and their mean distance
/// from it to sqrt(2) (Hartley's normalisation).
fn normaliser(pts: &[Vector2<f64>]) -> Matrix3<f64> {
    let n = pts.len().max(1) as f64;
    let c = pts.iter().fold(Vector2::zeros(), |a, p| a + p) / n;
    let d = pts.iter().map(|p| (p - c).norm()).sum::<f64>() / n;
    let s = if d > 1e-300 {
        std::f64::consts::SQRT_2 / d
    } else {
        1.0
    };
    Matrix3::new(s, 0.0, -s * c.x, 0.0, s, -s * c.y, 0.0, 0.0, 1.0)
}

/// The homography mapping `src[i]` to `dst[i]` (least squares on the normalised DLT), or
/// `None` with fewer than 4 pairs or a degenerate configuration.
pub fn fit(src: &[Vector2<f64>], dst: &[Vector2<f64>]) -> Option<Matrix3<f64>> {
    if src.len() < 4 || src.len() != dst.len() {
        return None;
    }
    let (ts, td) = (normaliser(src), normaliser(dst));
    let mut a = DMatrix::zeros(2 * src.len(), 9);
    for (i, (s, d)) in src.iter().zip(dst).enumerate() {
        let s = apply(&ts, *s);
        let d = apply(&td, *d);
        let row0 = [s.x, s.y, 1.0, 0.0, 0.0, 0.0, -d.x * s.x, -d.x * s.y, -d.x];
        let row1 = [0.0, 0.0, 0.0, s.x, s.y, 1.0, -d.y * s.x, -d.y * s.y, -d.y];
        for k in 0..9 {
            a[(2 * i, k)] = row0[k];
            a[(2 * i + 1, k)] = row1[k];
        }
    }
    // The null vector of A is the eigenvector of A^T A with the smallest eigenvalue.
    let ata = a.transpose() * &a;
    let eig = ata.symmetric_eigen();
    let (imin, _) = eig.eigenvalues.argmin();
    let v = eig.eigenvectors.column(imin);
    let hn = Matrix3::from_row_slice(v.as_slice());
    let h = td.try_inverse()? * hn * ts;
    let scale = h[(2, 2)];
    if !h.iter().all(|v| v.is_finite()) || scale.abs() < 1e-300 {
        return None;
    }
    let h = h / scale;
    (h.determinant().abs() > 1e-300).then_some(h)
}

/// The local Jacobian of `H` at `p` (columns: d/dx, d/dy of the image point).
pub fn jacobian(h: &Matrix3<f64>, p: Vector2<f64>) -> nalgebra::Matrix2<f64> {
    let q = h * Vector3::new(p.x, p.y, 1.0);
    let w2 = q.z * q.z;
    nalgebra::Matrix2::new(
        (h[(0, 0)] * q.z - q.x * h[(2, 0)]) / w2,
        (h[(0, 1)] * q.z - q.x * h[(2, 1)]) / w2,
        (h[(1, 0)] * q.z - q.y * h[(2, 0)]) / w2,
        (h[(1, 1)] * q.z - q.y * h[(2, 1)]) / w2,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fit_recovers_a_projective_map() {
        let h = Matrix3::new(2.0, 0.3, 100.0, -0.2, 1.8, 50.0, 1e-3, -2e-3, 1.0);
        let src: Vec<Vector2<f64>> = (0..5)
            .flat_map(|i| (0..4).map(move |j| Vector2::new(i as f64 * 10.0, j as f64 * 10.0)))
            .collect();
        let dst: Vec<_> = src.iter().map(|p| apply(&h, *p)).collect();
        let g = fit(&src, &dst).expect("fits");
        for p in &src {
            assert!((apply(&g, *p) - apply(&h, *p)).norm() < 1e-8);
        }
        let p = Vector2::new(13.0, 7.0);
        let e = 1e-6;
        let num =
            (apply(&h, p + Vector2::new(e, 0.0)) - apply(&h, p - Vector2::new(e, 0.0))) / (2.0 * e);
        assert!((jacobian(&h, p).column(0) - num).norm() < 1e-6);
        assert!(fit(&src[..3], &dst[..3]).is_none());
    }
}
