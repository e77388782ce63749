//! The shared least-squares machinery of ICP and direct image alignment: robust kernels, the
//! normal equations of a 6-DoF problem, and one damped Gauss-Newton (Levenberg-Marquardt) step on
//! SE(3).
//!
//! Parameterisation: a left perturbation `T <- exp(delta) * T` with `delta = [v; w]` (translation
//! first, then rotation as a scaled axis), applied with [`apply_left`].

use nalgebra::{
    Isometry3, Matrix3x6, SMatrix, SVector, Translation3, UnitQuaternion, Vector3, Vector6,
};

/// A robust kernel: `weight(r)` is the IRLS weight `rho'(r) / r` of residual `r`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Kernel {
    /// Plain least squares.
    L2,
    /// Quadratic within `k`, linear beyond (DSO, KISS-ICP style).
    Huber(f64),
    /// `rho = k^2/2 log(1 + (r/k)^2)`: strongly down-weights outliers.
    Cauchy(f64),
    /// `rho = (k^2 r^2 / 2) / (k^2 + r^2)`: bounded, as KISS-ICP's point-to-point ICP.
    GemanMcClure(f64),
}

impl Kernel {
    /// `rho(r)`, the robust cost of residual `r`.
    #[inline]
    pub fn cost(&self, r: f64) -> f64 {
        match *self {
            Kernel::L2 => 0.5 * r * r,
            Kernel::Huber(k) => {
                let a = r.abs();
                if a <= k {
                    0.5 * r * r
                } else {
                    k * (a - 0.5 * k)
                }
            }
            Kernel::Cauchy(k) => 0.5 * k * k * (1.0 + (r / k).powi(2)).ln(),
            Kernel::GemanMcClure(k) => 0.5 * k * k * r * r / (k * k + r * r),
        }
    }

    /// The IRLS weight `rho'(r) / r`.
    #[inline]
    pub fn weight(&self, r: f64) -> f64 {
        match *self {
            Kernel::L2 => 1.0,
            Kernel::Huber(k) => {
                let a = r.abs();
                if a <= k { 1.0 } else { k / a }
            }
            Kernel::Cauchy(k) => 1.0 / (1.0 + (r / k).powi(2)),
            Kernel::GemanMcClure(k) => {
                let k2 = k * k;
                k2 * k2 / (k2 + r * r).powi(2)
            }
        }
    }
}

/// The normal equations `H delta = -g` of an `N`-parameter problem (6 for a pose; 8 for a pose and
/// an affine brightness change), accumulated residual by residual.
#[derive(Clone, Copy, Debug)]
pub struct NormalEquationsN<const N: usize> {
    /// `sum w J^T J`.
    pub h: SMatrix<f64, N, N>,
    /// `sum w J^T r`.
    pub g: SVector<f64, N>,
    /// `sum rho(r)`.
    pub cost: f64,
    pub count: usize,
}

/// The 6-DoF normal equations of a pose.
pub type NormalEquations = NormalEquationsN<6>;

impl<const N: usize> Default for NormalEquationsN<N> {
    fn default() -> Self {
        NormalEquationsN {
            h: SMatrix::zeros(),
            g: SVector::zeros(),
            cost: 0.0,
            count: 0,
        }
    }
}

impl<const N: usize> NormalEquationsN<N> {
    /// Adds one scalar residual `r` with Jacobian row `j` (1xN) under `kernel`.
    pub fn add(&mut self, j: &SVector<f64, N>, r: f64, kernel: Kernel) {
        let w = kernel.weight(r);
        self.add_weighted(j, r, w);
        self.cost += kernel.cost(r);
    }

    /// Adds `w j j^T` and `w j r` with a weight chosen by the caller (e.g. one robust weight for all
    /// channels of a multi-channel residual); the cost is the caller's to add.
    pub fn add_weighted(&mut self, j: &SVector<f64, N>, r: f64, w: f64) {
        // In place, one pass: h += w j j^T, g += w r j.
        self.h.ger(w, j, j, 1.0);
        self.g.axpy(w * r, j, 1.0);
        self.count += 1;
    }

    /// Sums two systems (for parallel accumulation).
    pub fn merge(mut self, other: &NormalEquationsN<N>) -> NormalEquationsN<N> {
        self.h += other.h;
        self.g += other.g;
        self.cost += other.cost;
        self.count += other.count;
        self
    }
}

/// One Levenberg-Marquardt step: solves `(H + lambda diag(H)) delta = -g`; `None` if singular.
pub fn lm_step<const N: usize>(eq: &NormalEquationsN<N>, lambda: f64) -> Option<SVector<f64, N>> {
    let mut a = eq.h;
    for i in 0..N {
        a[(i, i)] += lambda * eq.h[(i, i)].max(1e-12);
    }
    a.cholesky().map(|c| -c.solve(&eq.g))
}

/// `exp(delta) * pose` for `delta = [v; w]`.
pub fn apply_left(delta: &Vector6<f64>, pose: &Isometry3<f64>) -> Isometry3<f64> {
    let v = Vector3::new(delta[0], delta[1], delta[2]);
    let w = Vector3::new(delta[3], delta[4], delta[5]);
    let inc = Isometry3::from_parts(Translation3::from(v), UnitQuaternion::from_scaled_axis(w));
    inc * pose
}

/// The Jacobian `d p' / d delta` (3x6) of `p' = exp(delta) * p` at `delta = 0`: `[I | -[p']_x]`.
pub fn point_jacobian(p_transformed: &Vector3<f64>) -> Matrix3x6<f64> {
    let p = p_transformed;
    Matrix3x6::new(
        1.0, 0.0, 0.0, 0.0, p.z, -p.y, //
        0.0, 1.0, 0.0, -p.z, 0.0, p.x, //
        0.0, 0.0, 1.0, p.y, -p.x, 0.0,
    )
}

/// The Jacobian of `p' = exp(delta) * p` at `delta = 0` with respect to `delta`, as the three
/// rows `[I | -[p']_x]`, contracted with `n`: `n^T [I | -[p']_x] = [n^T, (p' x n)^T]`.
pub fn point_jacobian_along(p_transformed: &Vector3<f64>, n: &Vector3<f64>) -> Vector6<f64> {
    let c = p_transformed.cross(n);
    Vector6::new(n.x, n.y, n.z, c.x, c.y, c.z)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Point3;

    #[test]
    fn kernels_weights_are_derivatives() {
        for k in [Kernel::L2, Kernel::Huber(0.5), Kernel::Cauchy(0.3)] {
            for r in [-2.0, -0.4, 0.1, 0.7, 3.0] {
                let h = 1e-6;
                let d = (k.cost(r + h) - k.cost(r - h)) / (2.0 * h);
                assert!((d - k.weight(r) * r).abs() < 1e-6, "{k:?} at {r}");
            }
        }
    }

    #[test]
    fn point_to_plane_jacobian_matches_finite_differences() {
        let pose = Isometry3::new(Vector3::new(0.3, -1.0, 2.0), Vector3::new(0.1, 0.2, -0.3));
        let p = Point3::new(1.0, 2.0, -0.5);
        let q = Vector3::new(0.5, 1.0, 1.5);
        let n = Vector3::new(0.2, -0.5, 0.84).normalize();
        let residual = |t: &Isometry3<f64>| n.dot(&((t * p).coords - q));
        let j = point_jacobian_along(&(pose * p).coords, &n);
        for i in 0..6 {
            let mut d = Vector6::zeros();
            d[i] = 1e-6;
            let fd =
                (residual(&apply_left(&d, &pose)) - residual(&apply_left(&(-d), &pose))) / 2e-6;
            assert!((fd - j[i]).abs() < 1e-6, "component {i}: {fd} vs {}", j[i]);
        }
        // The full 3x6 point Jacobian contracted with n is the same row.
        let full = n.transpose() * point_jacobian(&(pose * p).coords);
        assert!((full.transpose() - j).norm() < 1e-12);
    }

    #[test]
    fn gauss_newton_solves_a_linear_problem_in_one_step() {
        // Residuals r_i = a_i^T x - b_i with a known x: one step from 0 lands on x.
        let x = Vector6::new(0.1, -0.2, 0.3, 0.01, 0.02, -0.03);
        let mut eq = NormalEquations::default();
        for i in 0..20 {
            let a = Vector6::from_fn(|k, _| ((i * 7 + k * 3) % 11) as f64 - 5.0);
            eq.add(&a, -a.dot(&x), Kernel::L2);
        }
        let delta = lm_step(&eq, 0.0).expect("regular");
        assert!((delta - x).norm() < 1e-9);
    }
}
