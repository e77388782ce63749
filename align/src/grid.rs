//! A voxel hash grid: voxel downsampling and the spatial index for nearest-neighbour and radius
//! queries (as KISS-ICP's voxel hash map: cells of one size, a query visits the cells its search
//! ball touches).

use std::collections::HashMap;
use std::hash::{BuildHasherDefault, Hasher};

use nalgebra::Vector3;

/// A voxel: the integer cell of a point at a cell size.
pub(crate) type Key = (i64, i64, i64);

/// A multiply-xor hasher for voxel keys: the std SipHash costs more than the rest of a
/// nearest-neighbour query (27 cell lookups per query).
#[derive(Default)]
pub(crate) struct KeyHasher(u64);

impl Hasher for KeyHasher {
    fn finish(&self) -> u64 {
        self.0
    }
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.write_u64(u64::from(*b));
        }
    }
    fn write_i64(&mut self, v: i64) {
        self.write_u64(v as u64);
    }
    fn write_u64(&mut self, v: u64) {
        self.0 = (self.0.rotate_left(5) ^ v).wrapping_mul(0x51_7c_c1_b7_27_22_0a_95);
    }
}

/// Voxels to values, with the fast key hasher.
pub(crate) type CellMap<V> = HashMap<Key, V, BuildHasherDefault<KeyHasher>>;

/// The voxel of `p` at cell size `size`.
pub(crate) fn key(p: &Vector3<f64>, size: f64) -> Key {
    (
        (p.x / size).floor() as i64,
        (p.y / size).floor() as i64,
        (p.z / size).floor() as i64,
    )
}

/// The 27 voxels around and including `k` (KISS-ICP's nearest-neighbour search), as an array so
/// that the hot loops over it stay plain loops.
pub(crate) fn neighbours27(k: Key) -> [Key; 27] {
    let (cx, cy, cz) = k;
    let mut out = [(0, 0, 0); 27];
    let mut i = 0;
    for dx in -1..=1 {
        for dy in -1..=1 {
            for dz in -1..=1 {
                out[i] = (cx + dx, cy + dy, cz + dz);
                i += 1;
            }
        }
    }
    out
}

/// Voxel downsampling: one point per occupied voxel (the centroid), in a deterministic order.
pub fn voxel_downsample(points: &[Vector3<f64>], size: f64) -> Vec<Vector3<f64>> {
    let mut cells: CellMap<(Vector3<f64>, usize)> = CellMap::default();
    for p in points {
        let e = cells.entry(key(p, size)).or_insert((Vector3::zeros(), 0));
        e.0 += p;
        e.1 += 1;
    }
    let mut keyed: Vec<(Key, Vector3<f64>)> = cells
        .into_iter()
        .map(|(k, (s, n))| (k, s / n as f64))
        .collect();
    keyed.sort_by_key(|(k, _)| *k);
    keyed.into_iter().map(|(_, p)| p).collect()
}

/// A spatial index over a point set.
pub struct Grid<'a> {
    points: &'a [Vector3<f64>],
    size: f64,
    cells: CellMap<Vec<u32>>,
}

impl<'a> Grid<'a> {
    /// Indexes `points` in cells of `size` metres (choose about the typical query radius).
    pub fn new(points: &'a [Vector3<f64>], size: f64) -> Grid<'a> {
        let mut cells: CellMap<Vec<u32>> = CellMap::default();
        for (i, p) in points.iter().enumerate() {
            cells.entry(key(p, size)).or_default().push(i as u32);
        }
        Grid {
            points,
            size,
            cells,
        }
    }

    pub fn points(&self) -> &'a [Vector3<f64>] {
        self.points
    }

    /// Calls `f` for every point within `radius` of `q`, visiting only the cells the sphere's
    /// bounding box overlaps (with cells as large as the radius, 8 instead of 27).
    fn visit(&self, q: &Vector3<f64>, radius: f64, mut f: impl FnMut(u32, f64)) {
        let r = Vector3::repeat(radius);
        let (lo, hi) = (key(&(q - r), self.size), key(&(q + r), self.size));
        let r2 = radius * radius;
        for x in lo.0..=hi.0 {
            for y in lo.1..=hi.1 {
                for z in lo.2..=hi.2 {
                    if let Some(ids) = self.cells.get(&(x, y, z)) {
                        for &i in ids {
                            let d2 = (self.points[i as usize] - q).norm_squared();
                            if d2 <= r2 {
                                f(i, d2);
                            }
                        }
                    }
                }
            }
        }
    }

    /// The nearest point within `max_dist`: `(index, distance)`.
    pub fn nearest(&self, q: &Vector3<f64>, max_dist: f64) -> Option<(usize, f64)> {
        let mut best: Option<(u32, f64)> = None;
        self.visit(q, max_dist, |i, d2| {
            if best.is_none_or(|(bi, bd)| d2 < bd || (d2 == bd && i < bi)) {
                best = Some((i, d2));
            }
        });
        best.map(|(i, d2)| (i as usize, d2.sqrt()))
    }

    /// Indices of all points within `radius`, nearest first (ties by index).
    pub fn within(&self, q: &Vector3<f64>, radius: f64) -> Vec<(usize, f64)> {
        let mut out = Vec::new();
        self.visit(q, radius, |i, d2| out.push((i as usize, d2)));
        out.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        out.into_iter().map(|(i, d2)| (i, d2.sqrt())).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_and_within_agree_with_brute_force() {
        let pts: Vec<Vector3<f64>> = (0..500)
            .map(|i| {
                let f = i as f64;
                Vector3::new(
                    (f * 0.37).sin() * 5.0,
                    (f * 0.11).cos() * 5.0,
                    (f * 0.07).sin() * 2.0,
                )
            })
            .collect();
        let grid = Grid::new(&pts, 0.7);
        for k in 0..50 {
            let q = Vector3::new(k as f64 * 0.2 - 5.0, 1.0, 0.3);
            let brute = pts
                .iter()
                .enumerate()
                .map(|(i, p)| (i, (p - q).norm()))
                .filter(|(_, d)| *d <= 1.5)
                .min_by(|a, b| a.1.total_cmp(&b.1));
            assert_eq!(grid.nearest(&q, 1.5).map(|x| x.0), brute.map(|x| x.0));
            let n = pts.iter().filter(|p| (*p - q).norm() <= 1.2).count();
            assert_eq!(grid.within(&q, 1.2).len(), n);
        }
        let down = voxel_downsample(&pts, 1.0);
        assert!(down.len() < pts.len() && !down.is_empty());
    }
}
