//! A small Levenberg-Marquardt solver on the normal equations, with Marquardt's diagonal
//! scaling and Nielsen's damping update. The bundle adjustment is its main user; problems
//! supply `J^T J` and `J^T r` themselves so they can exploit their sparsity.

use nalgebra::{DMatrix, DVector};

/// A nonlinear least-squares problem: minimise `0.5 |r(x)|^2`.
pub trait LeastSquares {
    /// The residuals at `x`; `None` where they are undefined (a point behind a camera).
    fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>>;

    /// `(J^T J, J^T r)` at `x`.
    fn normal_equations(&self, x: &DVector<f64>) -> Option<(DMatrix<f64>, DVector<f64>)>;
}

/// When to stop.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LmOptions {
    pub max_iterations: usize,
    /// Stop when the step is below this times `|x|` (plus this).
    pub step_tolerance: f64,
    /// Stop when the cost falls by less than this fraction.
    pub cost_tolerance: f64,
}

impl Default for LmOptions {
    fn default() -> Self {
        LmOptions {
            max_iterations: 200,
            step_tolerance: 1e-12,
            cost_tolerance: 1e-14,
        }
    }
}

/// The solution and how it was reached.
#[derive(Debug, Clone, PartialEq)]
pub struct LmReport {
    pub x: DVector<f64>,
    /// `0.5 |r|^2` at `x`.
    pub cost: f64,
    pub iterations: usize,
    /// Whether a tolerance (not the iteration limit) stopped it.
    pub converged: bool,
}

fn cost_of(p: &impl LeastSquares, x: &DVector<f64>) -> Option<f64> {
    let r = p.residuals(x)?;
    let c = 0.5 * r.norm_squared();
    c.is_finite().then_some(c)
}

/// Minimises from `x0`. `None` when the residuals are undefined at `x0`.
pub fn levenberg_marquardt(
    p: &impl LeastSquares,
    x0: DVector<f64>,
    opts: &LmOptions,
) -> Option<LmReport> {
    let mut x = x0;
    let mut cost = cost_of(p, &x)?;
    let mut lambda = 1e-3;
    let mut nu = 2.0;
    let mut iterations = 0;
    let mut converged = false;
    let Some((mut jtj, mut jtr)) = p.normal_equations(&x) else {
        return Some(LmReport {
            x,
            cost,
            iterations,
            converged,
        });
    };
    while iterations < opts.max_iterations {
        iterations += 1;
        if jtr.amax() < 1e-300 || cost == 0.0 {
            converged = true;
            break;
        }
        let max_diag = jtj.diagonal().amax().max(1e-300);
        let mut a = jtj.clone();
        for i in 0..a.nrows() {
            a[(i, i)] += lambda * jtj[(i, i)].max(1e-12 * max_diag);
        }
        let Some(chol) = a.cholesky() else {
            lambda *= nu;
            nu *= 2.0;
            continue;
        };
        let delta = -chol.solve(&jtr);
        let x_new = &x + &delta;
        // Predicted reduction of the quadratic model.
        let predicted = -(delta.dot(&jtr) + 0.5 * delta.dot(&(&jtj * &delta)));
        match cost_of(p, &x_new) {
            Some(c_new) if c_new < cost && predicted > 0.0 => {
                let rho = (cost - c_new) / predicted;
                let small_step =
                    delta.norm() < opts.step_tolerance * (x.norm() + opts.step_tolerance);
                let small_fall = cost - c_new < opts.cost_tolerance * cost;
                x = x_new;
                cost = c_new;
                lambda *= (1.0f64 / 3.0).max(1.0 - (2.0 * rho - 1.0).powi(3));
                nu = 2.0;
                if small_step || small_fall {
                    converged = true;
                    break;
                }
                match p.normal_equations(&x) {
                    Some((a, b)) => {
                        jtj = a;
                        jtr = b;
                    }
                    None => break,
                }
            }
            _ => {
                if delta.norm() < opts.step_tolerance * (x.norm() + opts.step_tolerance) {
                    converged = true;
                    break;
                }
                lambda *= nu;
                nu *= 2.0;
                if lambda > 1e30 {
                    converged = true;
                    break;
                }
            }
        }
    }
    Some(LmReport {
        x,
        cost,
        iterations,
        converged,
    })
}

/// `(J^T J, J^T r)` by central differences of `residuals`, for small dense problems.
pub fn numeric_normal_equations(
    residuals: impl Fn(&DVector<f64>) -> Option<DVector<f64>>,
    x: &DVector<f64>,
) -> Option<(DMatrix<f64>, DVector<f64>)> {
    let r0 = residuals(x)?;
    let mut j = DMatrix::zeros(r0.len(), x.len());
    for k in 0..x.len() {
        let h = 1e-6 * (1.0 + x[k].abs());
        let mut xp = x.clone();
        let mut xm = x.clone();
        xp[k] += h;
        xm[k] -= h;
        let d = (residuals(&xp)? - residuals(&xm)?) / (2.0 * h);
        j.set_column(k, &d);
    }
    Some((j.transpose() * &j, j.transpose() * r0))
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Rosenbrock;

    impl LeastSquares for Rosenbrock {
        fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>> {
            Some(DVector::from_vec(vec![
                10.0 * (x[1] - x[0] * x[0]),
                1.0 - x[0],
            ]))
        }
        fn normal_equations(&self, x: &DVector<f64>) -> Option<(DMatrix<f64>, DVector<f64>)> {
            numeric_normal_equations(|x| self.residuals(x), x)
        }
    }

    /// `y = a exp(-b t) + c` sampled without noise.
    struct Decay {
        t: Vec<f64>,
        y: Vec<f64>,
    }

    impl LeastSquares for Decay {
        fn residuals(&self, x: &DVector<f64>) -> Option<DVector<f64>> {
            Some(DVector::from_iterator(
                self.t.len(),
                self.t
                    .iter()
                    .zip(&self.y)
                    .map(|(t, y)| x[0] * (-x[1] * t).exp() + x[2] - y),
            ))
        }
        fn normal_equations(&self, x: &DVector<f64>) -> Option<(DMatrix<f64>, DVector<f64>)> {
            numeric_normal_equations(|x| self.residuals(x), x)
        }
    }

    #[test]
    fn rosenbrock_from_the_classic_start() {
        let r = levenberg_marquardt(
            &Rosenbrock,
            DVector::from_vec(vec![-1.2, 1.0]),
            &LmOptions::default(),
        )
        .expect("defined");
        assert!(r.converged, "{r:?}");
        assert!(
            (r.x[0] - 1.0).abs() < 1e-8 && (r.x[1] - 1.0).abs() < 1e-8,
            "{r:?}"
        );
        assert!(r.cost < 1e-18);
    }

    #[test]
    fn exponential_fit_recovers_its_parameters() {
        let t: Vec<f64> = (0..40).map(|i| i as f64 * 0.1).collect();
        let y = t.iter().map(|t| 3.0 * (-1.7 * t).exp() + 0.5).collect();
        let p = Decay { t, y };
        let r = levenberg_marquardt(
            &p,
            DVector::from_vec(vec![1.0, 0.5, 0.0]),
            &LmOptions::default(),
        )
        .expect("defined");
        let want = [3.0, 1.7, 0.5];
        for (got, want) in r.x.iter().zip(want) {
            assert!((got - want).abs() < 1e-7, "{:?}", r.x);
        }
        // Undefined residuals at the start are reported, not solved.
        struct Never;
        impl LeastSquares for Never {
            fn residuals(&self, _: &DVector<f64>) -> Option<DVector<f64>> {
                None
            }
            fn normal_equations(&self, _: &DVector<f64>) -> Option<(DMatrix<f64>, DVector<f64>)> {
                None
            }
        }
        assert!(levenberg_marquardt(&Never, DVector::zeros(1), &LmOptions::default()).is_none());
    }
}
