//! A minimal P3P solver (Grunert's formulation: the law of cosines on the three viewing rays,
//! reduced to a quartic by polynomial arithmetic, its real roots from the companion matrix, the pose
//! from the three camera points by Kabsch).

use nalgebra::{DMatrix, Point3, Vector3};
use relockit_core::pose::{Pose, is_finite, kabsch};

/// `p(x) q(x)`, coefficients from the constant term up.
fn poly_mul(p: &[f64], q: &[f64]) -> Vec<f64> {
    let mut out = vec![0.0; p.len() + q.len() - 1];
    for (i, a) in p.iter().enumerate() {
        for (j, b) in q.iter().enumerate() {
            out[i + j] += a * b;
        }
    }
    out
}

fn poly_add(p: &[f64], q: &[f64], k: f64) -> Vec<f64> {
    let mut out = vec![0.0; p.len().max(q.len())];
    for (i, a) in p.iter().enumerate() {
        out[i] += a;
    }
    for (i, b) in q.iter().enumerate() {
        out[i] += k * b;
    }
    out
}

fn poly_eval(p: &[f64], x: f64) -> f64 {
    p.iter().rev().fold(0.0, |acc, c| acc * x + c)
}

/// The real roots of a polynomial of degree <= 4 (companion-matrix eigenvalues, each polished by
/// Newton steps).
fn real_roots(p: &[f64]) -> Vec<f64> {
    let scale = p.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if scale == 0.0 || !scale.is_finite() {
        return Vec::new();
    }
    let mut deg = p.len() - 1;
    while deg > 0 && p[deg].abs() <= 1e-12 * scale {
        deg -= 1;
    }
    if deg == 0 {
        return Vec::new();
    }
    let lead = p[deg];
    let mut m = DMatrix::<f64>::zeros(deg, deg);
    for i in 0..deg {
        m[(0, i)] = -p[deg - 1 - i] / lead;
        if i + 1 < deg {
            m[(i + 1, i)] = 1.0;
        }
    }
    let dp: Vec<f64> = (1..=deg).map(|i| i as f64 * p[i]).collect();
    m.complex_eigenvalues()
        .iter()
        .filter(|z| z.im.abs() <= 1e-6 * (1.0 + z.re.abs()))
        .map(|z| {
            let mut x = z.re;
            for _ in 0..3 {
                let d = poly_eval(&dp, x);
                if d != 0.0 {
                    x -= poly_eval(&p[..=deg], x) / d;
                }
            }
            x
        })
        .filter(|x| x.is_finite())
        .collect()
}

/// The poses `querycam_from_refcam` (up to four) that map three reference points onto three
/// query viewing rays (unit vectors).
pub(super) fn p3p(x: [Point3<f64>; 3], f: [Vector3<f64>; 3]) -> Vec<Pose> {
    let (d12, d13, d23) = (
        (x[0] - x[1]).norm_squared(),
        (x[0] - x[2]).norm_squared(),
        (x[1] - x[2]).norm_squared(),
    );
    if d12.min(d13).min(d23) < 1e-12 {
        return Vec::new();
    }
    let (c12, c13, c23) = (f[0].dot(&f[1]), f[0].dot(&f[2]), f[1].dot(&f[2]));
    // Depths s_i along the rays, s2 = u s1, s3 = v s1:
    //   s1^2 (1 + u^2 - 2 u c12) = d12, s1^2 q(v) = d13 with q(v) = 1 + v^2 - 2 v c13,
    //   s1^2 (u^2 + v^2 - 2 u v c23) = d23.
    // With a = d23 / d13, b = d12 / d13, the difference of the first and third gives
    //   u = N(v) / D(v), N = (a - b) q(v) + 1 - v^2, D = 2 (c12 - c23 v),
    // and the first becomes N^2 - 2 c12 N D + (1 - b q(v)) D^2 = 0, a quartic in v.
    let (a, b) = (d23 / d13, d12 / d13);
    let q = [1.0, -2.0 * c13, 1.0];
    let n = poly_add(&[1.0, 0.0, -1.0], &q, a - b);
    let d = [2.0 * c12, -2.0 * c23];
    let quartic = poly_add(
        &poly_add(&poly_mul(&n, &n), &poly_mul(&n, &d), -2.0 * c12),
        &poly_mul(&poly_add(&[1.0], &q, -b), &poly_mul(&d, &d)),
        1.0,
    );
    let mut out = Vec::new();
    for v in real_roots(&quartic) {
        let (dv, qv) = (poly_eval(&d, v), poly_eval(&q, v));
        if v <= 0.0 || dv.abs() < 1e-12 || qv <= 0.0 {
            continue;
        }
        let u = poly_eval(&n, v) / dv;
        if u <= 0.0 {
            continue;
        }
        let s1 = (d13 / qv).sqrt();
        let c = [f[0] * s1, f[1] * (u * s1), f[2] * (v * s1)];
        if let Some(t) = kabsch(&x.map(|p| p.coords), &c).filter(is_finite) {
            out.push(t);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::indirect::tests::random_points;
    use nalgebra::Isometry3;

    #[test]
    fn quartic_roots_are_found_and_polished() {
        // (x - 1)(x + 2)(x - 0.5)(x^2 + 1) has degree 5: use (x - 1)(x + 2)(x - 0.5)(x - 3).
        let p = poly_mul(
            &poly_mul(&[-1.0, 1.0], &[2.0, 1.0]),
            &poly_mul(&[-0.5, 1.0], &[-3.0, 1.0]),
        );
        let mut r = real_roots(&p);
        r.sort_by(f64::total_cmp);
        let want = [-2.0, 0.5, 1.0, 3.0];
        assert_eq!(r.len(), 4, "{r:?}");
        for (a, b) in r.iter().zip(want) {
            assert!((a - b).abs() < 1e-10, "{r:?}");
        }
        // x^2 + 1 has none; a zero leading coefficient lowers the degree.
        assert!(real_roots(&[1.0, 0.0, 1.0]).is_empty());
        assert_eq!(real_roots(&[-2.0, 1.0, 0.0, 0.0]).len(), 1);
    }

    #[test]
    fn p3p_has_the_true_pose_among_its_solutions() {
        for seed in 0..20 {
            let t = Isometry3::new(
                Vector3::new(0.3, -0.1, 0.5) * (1.0 + seed as f64 * 0.1),
                Vector3::new(0.05, -0.1, 0.02 * seed as f64),
            );
            let x = random_points(3, seed);
            let f = [0, 1, 2].map(|i| (t * x[i]).coords.normalize());
            let sols = p3p([x[0], x[1], x[2]], f);
            assert!(
                !sols.is_empty() && sols.len() <= 4,
                "seed {seed}: {}",
                sols.len()
            );
            let best = sols
                .iter()
                .map(|s| {
                    (s.translation.vector - t.translation.vector).norm()
                        + s.rotation.angle_to(&t.rotation)
                })
                .fold(f64::INFINITY, f64::min);
            assert!(best < 1e-6, "seed {seed}: {best}");
        }
    }
}
