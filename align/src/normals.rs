//! Surface normals by principal component analysis of each point's neighbourhood.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::grid::Grid;

/// Unit normals (smallest-eigenvalue direction of the neighbourhood covariance within `radius`,
/// at most `max_neighbours` nearest), oriented towards `viewpoint`. Points with fewer than 3
/// neighbours get `None`.
pub fn estimate_normals(
    grid: &Grid,
    radius: f64,
    max_neighbours: usize,
    viewpoint: &Vector3<f64>,
) -> Vec<Option<Vector3<f64>>> {
    let pts = grid.points();
    pts.par_iter()
        .map(|p| {
            let nb = grid.within(p, radius);
            if nb.len() < 3 {
                return None;
            }
            let nb = &nb[..nb.len().min(max_neighbours)];
            let mean = nb.iter().map(|(i, _)| pts[*i]).sum::<Vector3<f64>>() / nb.len() as f64;
            let mut cov = Matrix3::zeros();
            for (i, _) in nb {
                let d = pts[*i] - mean;
                cov += d * d.transpose();
            }
            let eig = SymmetricEigen::new(cov);
            let k = eig.eigenvalues.imin();
            let mut n: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
            if n.norm() < 1e-12 {
                return None;
            }
            n.normalize_mut();
            if n.dot(&(viewpoint - p)) < 0.0 {
                n = -n;
            }
            Some(n)
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plane_normals() {
        let pts: Vec<Vector3<f64>> = (0..400)
            .map(|i| Vector3::new((i % 20) as f64 * 0.1, (i / 20) as f64 * 0.1, 2.0))
            .collect();
        let grid = Grid::new(&pts, 0.3);
        let n = estimate_normals(&grid, 0.3, 30, &Vector3::new(0.0, 0.0, 10.0));
        for v in n.iter().flatten() {
            assert!((v - Vector3::z()).norm() < 1e-9);
        }
    }
}
