//! Fast Point Feature Histograms (Rusu et al., ICRA 2009): 33 bins = 11 for each of the three
//! Darboux-frame angles (alpha, phi, theta) between a point and its neighbours.
//!
//! SPFH(p) histograms the angles to the neighbours within `radius`; FPFH(p) = SPFH(p) +
//! (1/k) sum_i SPFH(p_i) / |p - p_i|, each 11-bin block normalised to sum 100 (as Open3D does).

use nalgebra::Vector3;
use rayon::prelude::*;

use crate::grid::Grid;

pub type Feature = [f32; 33];

fn bin(v: f64, lo: f64, hi: f64) -> usize {
    (((v - lo) / (hi - lo) * 11.0).floor() as isize).clamp(0, 10) as usize
}

/// The three angles between point `p` (normal `np`) and `q` (normal `nq`).
fn pair_features(
    p: &Vector3<f64>,
    np: &Vector3<f64>,
    q: &Vector3<f64>,
    nq: &Vector3<f64>,
) -> Option<(f64, f64, f64)> {
    let d = q - p;
    let dist = d.norm();
    if dist < 1e-9 {
        return None;
    }
    let dn = d / dist;
    let u = *np;
    let v = dn.cross(&u);
    if v.norm() < 1e-9 {
        return None;
    }
    let v = v.normalize();
    let w = u.cross(&v);
    let alpha = v.dot(nq);
    let phi = u.dot(&dn);
    let theta = w.dot(nq).atan2(u.dot(nq));
    Some((alpha, phi, theta))
}

fn normalise(h: &mut Feature) {
    for block in 0..3 {
        let s: f32 = h[block * 11..block * 11 + 11].iter().sum();
        if s > 0.0 {
            for v in &mut h[block * 11..block * 11 + 11] {
                *v *= 100.0 / s;
            }
        }
    }
}

/// FPFH of every point that has a normal (`None` otherwise or without neighbours).
pub fn compute_fpfh(
    grid: &Grid,
    normals: &[Option<Vector3<f64>>],
    radius: f64,
) -> Vec<Option<Feature>> {
    let pts = grid.points();
    let neighbours: Vec<Vec<(usize, f64)>> =
        pts.par_iter().map(|p| grid.within(p, radius)).collect();
    let spfh: Vec<Option<Feature>> = (0..pts.len())
        .into_par_iter()
        .map(|i| {
            let np = normals[i]?;
            let mut h = [0f32; 33];
            let mut n = 0;
            for &(j, _) in &neighbours[i] {
                if j == i {
                    continue;
                }
                let Some(nq) = normals[j] else { continue };
                if let Some((a, ph, th)) = pair_features(&pts[i], &np, &pts[j], &nq) {
                    h[bin(a, -1.0, 1.0)] += 1.0;
                    h[11 + bin(ph, -1.0, 1.0)] += 1.0;
                    h[22 + bin(th, -std::f64::consts::PI, std::f64::consts::PI)] += 1.0;
                    n += 1;
                }
            }
            if n == 0 {
                return None;
            }
            normalise(&mut h);
            Some(h)
        })
        .collect();
    (0..pts.len())
        .into_par_iter()
        .map(|i| {
            let own = spfh[i]?;
            let mut f = own;
            let mut k = 0;
            let mut acc = [0f32; 33];
            for &(j, d) in &neighbours[i] {
                if j == i || d < 1e-9 {
                    continue;
                }
                if let Some(s) = &spfh[j] {
                    let w = (1.0 / d) as f32;
                    for b in 0..33 {
                        acc[b] += w * s[b];
                    }
                    k += 1;
                }
            }
            if k > 0 {
                for b in 0..33 {
                    f[b] += acc[b] / k as f32;
                }
            }
            normalise(&mut f);
            Some(f)
        })
        .collect()
}
