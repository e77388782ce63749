//! One image's keypoints and descriptors (binary or unit-length), their distances and how two sets
//! are matched.

use crate::orb::{Descriptor, Keypoint, hamming};

/// One image's keypoints (level-0 pixels) and their descriptors, from ORB or a learned detector.
#[derive(Clone, Debug, Default)]
pub struct KeypointSet {
    pub keypoints: Vec<Keypoint>,
    pub descriptors: Descriptors,
}

impl KeypointSet {
    /// A learned detector's keypoints (level 0, no orientation) with unit descriptors of `dim`
    /// values each, in the keypoints' order.
    pub fn unit(xy: &[[f64; 2]], scores: &[f32], dim: usize, values: Vec<f32>) -> KeypointSet {
        KeypointSet {
            keypoints: xy
                .iter()
                .zip(scores)
                .map(|(&[x, y], &score)| Keypoint {
                    x,
                    y,
                    level: 0,
                    scale: 1.0,
                    angle: 0.0,
                    score,
                })
                .collect(),
            descriptors: Descriptors::Unit { dim, values },
        }
    }
}

/// Descriptors of a [`KeypointSet`], one per keypoint.
#[derive(Clone, Debug)]
pub enum Descriptors {
    /// 256-bit binary (ORB): Hamming distance.
    Binary(Vec<Descriptor>),
    /// Unit vectors of `dim` values (XFeat): distance `1e6 (1 - cos)`, an integer in
    /// [0, 2e6] so that the matching code is the same.
    Unit { dim: usize, values: Vec<f32> },
}

impl Default for Descriptors {
    fn default() -> Self {
        Descriptors::Binary(Vec::new())
    }
}

impl Descriptors {
    pub fn len(&self) -> usize {
        match self {
            Descriptors::Binary(d) => d.len(),
            Descriptors::Unit { dim, values } => values.len() / dim.max(&1),
        }
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Every distance of `self`'s descriptors to `other`'s, query-major (`[j * self.len() + i]`),
    /// for unit descriptors of the same length: the dot products as a matrix product (the
    /// reference descriptors transposed, each query's row accumulated over the dimensions, which
    /// vectorises along the references), as [`Descriptors::distance`] would give them up to
    /// rounding. `None` for binary descriptors (Hamming distances are cheap one at a time).
    pub fn distance_table(&self, other: &Descriptors) -> Option<Vec<u32>> {
        let (Descriptors::Unit { dim, values: a }, Descriptors::Unit { dim: d2, values: b }) =
            (self, other)
        else {
            return None;
        };
        if dim != d2 || *dim == 0 {
            return None;
        }
        let (nr, nq) = (a.len() / dim, b.len() / dim);
        let mut at = vec![0.0f32; dim * nr];
        for i in 0..nr {
            for d in 0..*dim {
                at[d * nr + i] = a[i * dim + d];
            }
        }
        let mut out = vec![0u32; nq * nr];
        let mut acc = vec![0.0f32; nr];
        for (j, row) in out.chunks_exact_mut(nr.max(1)).enumerate().take(nq) {
            acc.fill(0.0);
            for (d, col) in at.chunks_exact(nr.max(1)).enumerate() {
                let v = b[j * dim + d];
                for (s, &x) in acc.iter_mut().zip(col) {
                    *s += v * x;
                }
            }
            for (o, &dot) in row.iter_mut().zip(&acc) {
                *o = unit_distance(dot);
            }
        }
        Some(out)
    }

    /// The distance of descriptor `i` of `self` to descriptor `j` of `other` (of the same kind;
    /// `u32::MAX` between kinds).
    pub fn distance(&self, i: usize, other: &Descriptors, j: usize) -> u32 {
        match (self, other) {
            (Descriptors::Binary(a), Descriptors::Binary(b)) => hamming(&a[i], &b[j]),
            (Descriptors::Unit { dim, values: a }, Descriptors::Unit { dim: d2, values: b })
                if dim == d2 =>
            {
                unit_distance(dot_f32(
                    &a[i * dim..(i + 1) * dim],
                    &b[j * dim..(j + 1) * dim],
                ))
            }
            _ => u32::MAX,
        }
    }
}

/// The integer distance of two unit descriptors whose dot product is `dot`: `1e6 (1 - dot)`.
fn unit_distance(dot: f32) -> u32 {
    ((1.0 - f64::from(dot)).max(0.0) * 1e6).round() as u32
}

/// `a . b` with eight partial sums, so that the compiler vectorises it (a plain sum of products
/// is one dependent chain of f32 additions; it was a fifth of `relockit track --method xfeat`'s
/// samples in `perf record`).
fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0.0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for k in 0..8 {
            acc[k] += x[k] * y[k];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// How two [`KeypointSet`]s are matched: mutual nearest neighbours at most `max_dist` apart that
/// pass Lowe's `ratio` (also in the search by projection).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Matching {
    pub ratio: f64,
    pub max_dist: u32,
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    #[test]
    fn the_distance_table_is_the_pairwise_distance() {
        let unit = |n: usize, seed: u64| {
            let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
            let mut v: Vec<f32> = (0..n * 64).map(|_| rng.random_range(-1.0..1.0)).collect();
            for d in v.chunks_exact_mut(64) {
                let norm = d.iter().map(|x| x * x).sum::<f32>().sqrt();
                d.iter_mut().for_each(|x| *x /= norm);
            }
            Descriptors::Unit { dim: 64, values: v }
        };
        let (r, q) = (unit(37, 1), unit(11, 2));
        let table = r.distance_table(&q).expect("unit descriptors");
        assert_eq!(table.len(), 37 * 11);
        for j in 0..11 {
            for i in 0..37 {
                let d = i64::from(table[j * 37 + i]) - i64::from(r.distance(i, &q, j));
                assert!(d.abs() <= 2, "{i} {j}: {d}");
            }
        }
        assert!(
            Descriptors::Binary(vec![[0; 4]])
                .distance_table(&Descriptors::Binary(vec![[0; 4]]))
                .is_none()
        );
    }

    #[test]
    fn the_lane_dot_product_is_the_plain_one() {
        for n in [64usize, 13, 8, 3] {
            let a: Vec<f32> = (0..n).map(|i| (i as f32 * 0.37).sin()).collect();
            let b: Vec<f32> = (0..n).map(|i| (i as f32 * 0.11).cos()).collect();
            let plain: f32 = a.iter().zip(&b).map(|(x, y)| x * y).sum();
            assert!((dot_f32(&a, &b) - plain).abs() < 1e-5, "{n}");
        }
    }
}
