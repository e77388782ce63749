//! A synthetic street point cloud with known geometry, for tests and benchmarks of the
//! registration: ground, two facades with recessed windows at irregular spacing, poles, and boxes
//! (parked cars) placed asymmetrically, so the street has neither a 180-degree symmetry nor a free
//! direction along it.

use nalgebra::Vector3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn sample_rect(
    out: &mut Vec<Vector3<f64>>,
    origin: Vector3<f64>,
    a: Vector3<f64>,
    b: Vector3<f64>,
    step: f64,
    rng: &mut ChaCha8Rng,
) {
    let (na, nb) = (
        (a.norm() / step).ceil() as usize,
        (b.norm() / step).ceil() as usize,
    );
    for i in 0..na {
        for j in 0..nb {
            let s = (i as f64 + rng.random_range(0.0..1.0)) / na as f64;
            let t = (j as f64 + rng.random_range(0.0..1.0)) / nb as f64;
            out.push(origin + a * s + b * t);
        }
    }
}

fn sample_box(
    out: &mut Vec<Vector3<f64>>,
    min: Vector3<f64>,
    max: Vector3<f64>,
    step: f64,
    rng: &mut ChaCha8Rng,
) {
    let d = max - min;
    let (x, y, z) = (
        Vector3::new(d.x, 0.0, 0.0),
        Vector3::new(0.0, d.y, 0.0),
        Vector3::new(0.0, 0.0, d.z),
    );
    sample_rect(out, min, x, z, step, rng);
    sample_rect(out, min + y, x, z, step, rng);
    sample_rect(out, min, y, z, step, rng);
    sample_rect(out, min + x, y, z, step, rng);
    sample_rect(out, min + z, x, y, step, rng);
}

/// Points on a street `length` metres long (along x, centred at 0), sampled every `step` metres.
/// `seed` fixes the geometry; `sample_seed` the jitter of the samples (the same street sampled
/// twice with different `sample_seed`s gives two independent scans of one scene).
pub fn street_cloud(length: f64, step: f64, seed: u64, sample_seed: u64) -> Vec<Vector3<f64>> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut srng = ChaCha8Rng::seed_from_u64(sample_seed ^ 0x5a5a_5a5a);
    let rng_s = &mut srng;
    let mut out = Vec::new();
    let h = length / 2.0;
    sample_rect(
        &mut out,
        Vector3::new(-h, -8.0, 0.0),
        Vector3::new(length, 0.0, 0.0),
        Vector3::new(0.0, 16.0, 0.0),
        step,
        rng_s,
    );
    for side in [-8.0, 8.0] {
        sample_rect(
            &mut out,
            Vector3::new(-h, side, 0.0),
            Vector3::new(length, 0.0, 0.0),
            Vector3::new(0.0, 0.0, 10.0),
            step,
            rng_s,
        );
        // Window recesses: boxes behind the facade plane... modelled as frames standing out of it.
        let mut x = -h + rng.random_range(0.5..2.0);
        while x < h - 2.0 {
            let w = rng.random_range(0.8..1.6);
            for floor in 0..3 {
                let z0 = 1.0 + 3.0 * floor as f64 + rng.random_range(0.0..0.3);
                let inward = if side > 0.0 { -0.25 } else { 0.0 };
                sample_box(
                    &mut out,
                    Vector3::new(x, side + inward, z0),
                    Vector3::new(x + w, side + inward + 0.25, z0 + 1.4),
                    step,
                    rng_s,
                );
            }
            x += w + rng.random_range(1.0..4.5);
        }
    }
    // Poles and parked cars, different on the two sides.
    for k in 0..((length / 9.0) as usize) {
        let x = -h + 3.0 + k as f64 * 9.0 + rng.random_range(-2.0..2.0);
        let y = if k % 3 == 0 { 6.5 } else { -6.5 };
        sample_box(
            &mut out,
            Vector3::new(x, y, 0.0),
            Vector3::new(x + 0.2, y + 0.2, rng.random_range(3.0..6.0)),
            step,
            rng_s,
        );
    }
    for k in 0..((length / 14.0) as usize) {
        let x = -h + 5.0 + k as f64 * 14.0 + rng.random_range(-3.0..3.0);
        let y = if k % 2 == 0 { 4.2 } else { -5.8 };
        let l = rng.random_range(3.5..4.8);
        sample_box(
            &mut out,
            Vector3::new(x, y, 0.0),
            Vector3::new(x + l, y + 1.6, rng.random_range(1.3..1.8)),
            step,
            rng_s,
        );
    }
    out
}
