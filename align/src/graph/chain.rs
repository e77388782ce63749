//! The chain's linear algebra: the 8-unknown blocks of a pair, the block-tridiagonal solve by
//! block Cholesky with the marginal covariances, and the SE(3) helpers the factors need.

use nalgebra::{Isometry3, Matrix6, SMatrix, SVector, Vector6};

/// The 6x6 diagonal with `t` on the three translation entries and `r` on the three rotation ones.
pub(crate) fn diagonal(t: f64, r: f64) -> Matrix6<f64> {
    Matrix6::from_diagonal(&Vector6::new(t, t, t, r, r, r))
}

/// The 6-vector `[translation; rotation scaled axis]` of a near-identity pose.
pub(crate) fn vee(e: &Isometry3<f64>) -> Vector6<f64> {
    let mut v = Vector6::zeros();
    v.fixed_rows_mut::<3>(0).copy_from(&e.translation.vector);
    v.fixed_rows_mut::<3>(3)
        .copy_from(&e.rotation.scaled_axis());
    v
}

/// The adjoint of `a` for the left perturbation `[v; w]`: `a exp(d) = exp(Ad d) a`.
pub(crate) fn adjoint(a: &Isometry3<f64>) -> Matrix6<f64> {
    let r = a.rotation.to_rotation_matrix().into_inner();
    let mut m = Matrix6::zeros();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m.fixed_view_mut::<3, 3>(3, 3).copy_from(&r);
    m.fixed_view_mut::<3, 3>(0, 3)
        .copy_from(&(a.translation.vector.cross_matrix() * r));
    m
}

/// A pair's unknowns: the left perturbation of its pose (6) and the scale errors of the
/// reference and the query odometry at it.
pub const N: usize = 8;
/// A block of the chain's normal equations.
pub type Block = SMatrix<f64, N, N>;
/// A pair's part of a vector of unknowns.
pub type Part = SVector<f64, N>;

/// The solution of a chain and the diagonal blocks of its inverse.
pub type ChainSolution = (Vec<Part>, Vec<Block>);

/// Solves the symmetric positive definite block-tridiagonal system `H x = b` (`diag[k] = H_kk`,
/// `sub[k] = H_{k+1,k}`) by block Cholesky; returns `x` and the diagonal blocks of `H^-1`.
pub fn solve_chain(diag: &[Block], sub: &[Block], b: &[Part]) -> Option<ChainSolution> {
    let n = diag.len();
    // H = L L^T, L block lower bidiagonal: D_k on the diagonal, E_k = L_{k+1,k} below it.
    let mut dinv: Vec<Block> = Vec::with_capacity(n);
    let mut e: Vec<Block> = Vec::with_capacity(n.saturating_sub(1));
    for k in 0..n {
        let mut a = diag[k];
        if k > 0 {
            a -= e[k - 1] * e[k - 1].transpose();
        }
        let d = a.cholesky()?.l();
        let di = d.try_inverse()?;
        if k + 1 < n {
            e.push(sub[k] * di.transpose());
        }
        dinv.push(di);
    }
    // L y = b, then L^T x = y.
    let mut y: Vec<Part> = Vec::with_capacity(n);
    for k in 0..n {
        let mut r = b[k];
        if k > 0 {
            r -= e[k - 1] * y[k - 1];
        }
        y.push(dinv[k] * r);
    }
    let mut x = vec![Part::zeros(); n];
    let mut s = vec![Block::zeros(); n];
    for k in (0..n).rev() {
        let mut r = y[k];
        let mut inner = Block::identity();
        if k + 1 < n {
            r -= e[k].transpose() * x[k + 1];
            inner += e[k].transpose() * s[k + 1] * e[k];
        }
        x[k] = dinv[k].transpose() * r;
        // Sigma_kk = D^-T (I + E^T Sigma_{k+1,k+1} E) D^-1.
        s[k] = dinv[k].transpose() * inner * dinv[k];
    }
    Some((x, s))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    fn random_block(seed: u64) -> Block {
        Block::from_fn(|i, j| (((seed * 31 + (i * N + j) as u64 * 17) % 97) as f64) / 97.0 - 0.5)
    }

    #[test]
    fn the_chain_solve_equals_the_dense_one() {
        let n = 5;
        let sub: Vec<Block> = (0..n - 1).map(|k| random_block(k as u64 + 1)).collect();
        let diag: Vec<Block> = (0..n)
            .map(|k| {
                let g = random_block(k as u64 + 11);
                g * g.transpose() + Block::identity() * 4.0
            })
            .collect();
        let b: Vec<Part> = (0..n)
            .map(|k| Part::from_fn(|i, _| (k * N + i) as f64 * 0.1 - 1.0))
            .collect();
        let mut h = DMatrix::<f64>::zeros(N * n, N * n);
        let mut rhs = DVector::<f64>::zeros(N * n);
        for k in 0..n {
            h.view_mut((N * k, N * k), (N, N)).copy_from(&diag[k]);
            rhs.rows_mut(N * k, N).copy_from(&b[k]);
            if k + 1 < n {
                h.view_mut((N * k + N, N * k), (N, N)).copy_from(&sub[k]);
                h.view_mut((N * k, N * k + N), (N, N))
                    .copy_from(&sub[k].transpose());
            }
        }
        let inv = h.clone().try_inverse().expect("invertible");
        let dense = &inv * &rhs;
        let (x, s) = solve_chain(&diag, &sub, &b).expect("positive definite");
        for k in 0..n {
            let dx = (x[k] - dense.rows(N * k, N)).norm();
            let ds = (s[k] - inv.view((N * k, N * k), (N, N))).norm();
            assert!(dx < 1e-9 && ds < 1e-9, "block {k}: {dx} {ds}");
        }
    }
}
