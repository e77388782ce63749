//! Surface normals by principal component analysis of each point's neighbourhood.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};
use rayon::prelude::*;

use crate::grid::Grid;

/// A surface's second spread must exceed its smallest (the noise across it) this many times...
const PLANARITY: f64 = 3.0;
/// ... and be at least this fraction of its largest (else the neighbours lie along a line).
const SURFACE: f64 = 0.05;

/// Unit normals (smallest-eigenvalue direction of the neighbourhood covariance within `radius`,
/// at most `max_neighbours` nearest), oriented towards `viewpoint`. Points with fewer than 3
/// neighbours, or neighbours along a line rather than a surface, get `None`.
pub fn estimate_normals(
    grid: &Grid,
    radius: f64,
    max_neighbours: usize,
    viewpoint: &Vector3<f64>,
) -> Vec<Option<Vector3<f64>>> {
    grid.points()
        .par_iter()
        .map(|p| normal_at(grid, p, radius, max_neighbours, viewpoint))
        .collect()
}

/// The normal at `p` (a point of `grid`) as `estimate_normals` gives it, for one point: ICP asks
/// only for the target points it matches.
pub fn normal_at(
    grid: &Grid,
    p: &Vector3<f64>,
    radius: f64,
    max_neighbours: usize,
    viewpoint: &Vector3<f64>,
) -> Option<Vector3<f64>> {
    thread_local! {
        static NEIGHBOURS: std::cell::RefCell<Vec<(f64, u32, Vector3<f64>)>> =
            const { std::cell::RefCell::new(Vec::new()) };
    }
    let cov = NEIGHBOURS.with_borrow_mut(|nb| {
        grid.nearest_k(p, radius, max_neighbours, nb);
        if nb.len() < 3 {
            return None;
        }
        let mean = nb.iter().map(|x| x.2).sum::<Vector3<f64>>() / nb.len() as f64;
        let mut cov = Matrix3::zeros();
        for x in nb.iter() {
            let d = x.2 - mean;
            cov += d * d.transpose();
        }
        Some(cov)
    })?;
    let eig = SymmetricEigen::new(cov);
    let k = eig.eigenvalues.imin();
    // A neighbourhood along a line (one ring of a spinning lidar, one scan line) has no
    // normal: across the line its spreads are the range noise's, whose smallest direction
    // is the beam's geometry, not the surface's. A surface spreads in two directions.
    let mut ev: [f64; 3] = eig.eigenvalues.into();
    ev.sort_by(f64::total_cmp);
    if ev[1] < SURFACE * ev[2] || ev[1] < PLANARITY * ev[0] {
        return None;
    }
    let mut n: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
    if n.norm() < 1e-12 {
        return None;
    }
    n.normalize_mut();
    if n.dot(&(viewpoint - p)) < 0.0 {
        n = -n;
    }
    Some(n)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn points_along_a_line_have_no_normal() {
        // One ring of a spinning lidar on a wall: a line with range noise across it. Its smallest
        // spread is the noise's, not the wall's: no normal rather than a wrong one.
        let pts: Vec<Vector3<f64>> = (0..200)
            .map(|i| {
                let n = ((i * 7919) % 13) as f64 / 13.0 - 0.5;
                Vector3::new(i as f64 * 0.02, 5.0 + 0.02 * n, 1.0 + 0.004 * n)
            })
            .collect();
        let grid = Grid::new(&pts, 0.3);
        let n = estimate_normals(&grid, 0.3, 30, &Vector3::zeros());
        assert!(n.iter().all(Option::is_none), "{:?}", &n[..3]);
    }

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
