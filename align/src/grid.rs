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
        floor_i64(p.x / size),
        floor_i64(p.y / size),
        floor_i64(p.z / size),
    )
}

/// `v.floor() as i64` without the call into libm that `floor` is on the baseline x86-64 (no
/// SSE4.1 rounding instruction): the truncation, one less where it rounded up. The same value for
/// every input, NaN (0) and the saturated ends included.
#[inline]
fn floor_i64(v: f64) -> i64 {
    let t = v as i64;
    t.saturating_sub(i64::from(t as f64 > v))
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

/// A voxel packed into one integer: 21 bits per axis, each offset by 2^20 so that the packed
/// keys sort as the voxels do (lexicographically) within +-2^20 cells (+-100 km at 0.1 m).
/// Beyond that the axes wrap and distant voxels may share a key; every query still checks each
/// point's distance, so that costs time, never a wrong answer.
fn packed(p: &Vector3<f64>, size: f64) -> u64 {
    let (x, y, z) = key(p, size);
    pack(x, y, z)
}

/// The packed key of voxel `(x, y, z)` (`packed`'s layout).
fn pack(x: i64, y: i64, z: i64) -> u64 {
    const BIAS: i64 = 1 << 20;
    const MASK: u64 = (1 << 21) - 1;
    let axis = |c: i64| ((c + BIAS) as u64) & MASK;
    (axis(x) << 42) | (axis(y) << 21) | axis(z)
}

/// An open-addressing table from packed voxel keys to slots `0..len` (linear probing, at most
/// half full): a lookup is one multiply and, for an empty voxel, usually one compare.
struct CellTable {
    keys: Vec<u64>,
    slots: Vec<u32>,
    shift: u32,
    len: usize,
}

/// The first place of `key` in a table of `2^(64 - shift)` places (Fibonacci hashing).
#[inline]
fn home(key: u64, shift: u32) -> usize {
    (key.wrapping_mul(0x9E37_79B9_7F4A_7C15) >> shift) as usize
}

/// No packed key has its top bit set.
const EMPTY: u64 = u64::MAX;

impl CellTable {
    fn with_capacity(n: usize) -> Self {
        let bits = (2 * n.max(1)).next_power_of_two().trailing_zeros().max(4);
        CellTable {
            keys: vec![EMPTY; 1 << bits],
            slots: vec![0; 1 << bits],
            shift: 64 - bits,
            len: 0,
        }
    }

    #[inline]
    fn home(&self, key: u64) -> usize {
        home(key, self.shift)
    }

    /// The slot of `key`, inserted as the next slot when absent (the table never fills: it
    /// holds at most `n` keys in twice as many places).
    fn slot_or_insert(&mut self, key: u64) -> (u32, bool) {
        let mask = self.keys.len() - 1;
        let mut i = self.home(key);
        loop {
            let k = self.keys[i];
            if k == key {
                return (self.slots[i], false);
            }
            if k == EMPTY {
                self.keys[i] = key;
                let s = self.len as u32;
                self.slots[i] = s;
                self.len += 1;
                return (s, true);
            }
            i = (i + 1) & mask;
        }
    }
}

/// The centroids of the voxels of the points added so far: `voxel_downsample` of everything
/// added, kept up to date point by point (a growing map's downsampled copy without
/// downsampling it again after each addition; the sums run in the order of addition, so the
/// centroids are exactly `voxel_downsample`'s of the concatenation).
pub struct VoxelCentroids {
    size: f64,
    table: CellTable,
    cells: Vec<(u64, Vector3<f64>, u32)>,
}

impl VoxelCentroids {
    pub fn new(size: f64, capacity: usize) -> Self {
        VoxelCentroids {
            size,
            table: CellTable::with_capacity(capacity),
            cells: Vec::new(),
        }
    }

    pub fn extend(&mut self, points: &[Vector3<f64>]) {
        if 2 * (self.table.len + points.len()) > self.table.keys.len() {
            self.rehash(self.table.len + points.len());
        }
        for p in points {
            let k = packed(p, self.size);
            let (s, new) = self.table.slot_or_insert(k);
            if new {
                self.cells.push((k, *p, 1));
            } else {
                let c = &mut self.cells[s as usize];
                c.1 += p;
                c.2 += 1;
            }
        }
    }

    /// A table for at least `n` voxels holding the present ones at their slots.
    fn rehash(&mut self, n: usize) {
        let mut table = CellTable::with_capacity(2 * n);
        for (k, _, _) in &self.cells {
            table.slot_or_insert(*k);
        }
        self.table = table;
    }

    /// The centroids in the order their voxels were first met (no sort: for a cloud whose order
    /// does not matter, such as an ICP target, which only ties between equidistant points see).
    pub fn centroids_as_met(&self) -> Vec<Vector3<f64>> {
        self.cells
            .iter()
            .map(|(_, s, n)| s / f64::from(*n))
            .collect()
    }

    /// The centroids in the voxels' lexicographic order.
    pub fn centroids(&self) -> Vec<Vector3<f64>> {
        let mut order: Vec<(u64, u32)> = self
            .cells
            .iter()
            .enumerate()
            .map(|(i, c)| (c.0, i as u32))
            .collect();
        order.sort_unstable_by_key(|c| c.0);
        order
            .into_iter()
            .map(|(_, i)| {
                let (_, s, n) = &self.cells[i as usize];
                s / f64::from(*n)
            })
            .collect()
    }
}

/// Voxel downsampling: one point per occupied voxel (the centroid), in a deterministic order
/// (the voxels' lexicographic order).
pub fn voxel_downsample(points: &[Vector3<f64>], size: f64) -> Vec<Vector3<f64>> {
    let mut c = VoxelCentroids::new(size, points.len());
    c.extend(points);
    c.centroids()
}

/// At most `max` of `points` (0 = all), an even stride through them.
pub fn thin(points: Vec<Vector3<f64>>, max: usize) -> Vec<Vector3<f64>> {
    if max == 0 || points.len() <= max {
        return points;
    }
    let stride = points.len().div_ceil(max);
    points.into_iter().step_by(stride).collect()
}

/// The reach of a nearest-neighbour search whose answer is known to be at most `d` away (a point
/// at that distance is a candidate): a hair more than `d`, so that the point stays inside after
/// rounding, and never more than `max`.
pub fn reach_beyond(d: f64, max: f64) -> f64 {
    (d * (1.0 + 1e-9) + 1e-12).min(max)
}

/// A spatial index over a point set: the point indices grouped by voxel (ascending within
/// each), found through a packed-key table.
pub struct Grid<'a> {
    points: &'a [Vector3<f64>],
    size: f64,
    /// The packed-key table's slots as `(key, start, end)`: voxel `key`'s points are
    /// `ids[start..end]` and `sorted[start..end]` (one memory access finds a voxel's range).
    ranges: Vec<(u64, u32, u32)>,
    shift: u32,
    /// The point indices grouped by voxel, and the points in that order (a voxel's points
    /// side by side in memory).
    ids: Vec<u32>,
    sorted: Vec<Vector3<f64>>,
}

impl<'a> Grid<'a> {
    /// Indexes `points` in cells of `size` metres (choose about the typical query radius).
    pub fn new(points: &'a [Vector3<f64>], size: f64) -> Grid<'a> {
        let mut table = CellTable::with_capacity(points.len());
        let mut of_point = Vec::with_capacity(points.len());
        let mut count: Vec<u32> = Vec::new();
        for p in points {
            let (s, new) = table.slot_or_insert(packed(p, size));
            if new {
                count.push(0);
            }
            count[s as usize] += 1;
            of_point.push(s);
        }
        // Counting sort of the points by voxel.
        let mut start = Vec::with_capacity(count.len() + 1);
        let mut total = 0u32;
        start.push(0);
        for c in &count {
            total += c;
            start.push(total);
        }
        let mut fill: Vec<u32> = start[..count.len()].to_vec();
        let mut ids = vec![0u32; points.len()];
        let mut sorted = vec![Vector3::zeros(); points.len()];
        for (i, s) in of_point.into_iter().enumerate() {
            let f = &mut fill[s as usize];
            ids[*f as usize] = i as u32;
            sorted[*f as usize] = points[i];
            *f += 1;
        }
        let ranges = (table.keys.iter().zip(&table.slots))
            .map(|(&k, &s)| {
                if k == EMPTY {
                    (EMPTY, 0, 0)
                } else {
                    (k, start[s as usize], start[s as usize + 1])
                }
            })
            .collect();
        Grid {
            points,
            size,
            ranges,
            shift: table.shift,
            ids,
            sorted,
        }
    }

    /// The range of voxel `key` in `ids` and `sorted` (empty when it holds no point).
    #[inline]
    fn range(&self, key: u64) -> (usize, usize) {
        let mask = self.ranges.len() - 1;
        let mut i = home(key, self.shift);
        loop {
            let (k, a, b) = self.ranges[i];
            if k == key {
                return (a as usize, b as usize);
            }
            if k == EMPTY {
                return (0, 0);
            }
            i = (i + 1) & mask;
        }
    }

    pub fn points(&self) -> &'a [Vector3<f64>] {
        self.points
    }

    /// Calls `f` for every point within `radius` of `q`, visiting only the cells the sphere's
    /// bounding box overlaps (with cells as large as the radius, 8 instead of 27).
    #[inline]
    fn visit(&self, q: &Vector3<f64>, radius: f64, mut f: impl FnMut(u32, f64, &Vector3<f64>)) {
        let r = Vector3::repeat(radius);
        let (lo, hi) = (key(&(q - r), self.size), key(&(q + r), self.size));
        let r2 = radius * radius;
        for x in lo.0..=hi.0 {
            for y in lo.1..=hi.1 {
                for z in lo.2..=hi.2 {
                    let (a, b) = self.range(pack(x, y, z));
                    for (&i, p) in self.ids[a..b].iter().zip(&self.sorted[a..b]) {
                        let d2 = (p - q).norm_squared();
                        if d2 <= r2 {
                            f(i, d2, p);
                        }
                    }
                }
            }
        }
    }

    /// The nearest point within `max_dist`: `(index, distance)`.
    pub fn nearest(&self, q: &Vector3<f64>, max_dist: f64) -> Option<(usize, f64)> {
        let mut best: Option<(u32, f64)> = None;
        self.visit(q, max_dist, |i, d2, _| {
            if best.is_none_or(|(bi, bd)| d2 < bd || (d2 == bd && i < bi)) {
                best = Some((i, d2));
            }
        });
        best.map(|(i, d2)| (i as usize, d2.sqrt()))
    }

    /// Indices of all points within `radius`, nearest first (ties by index).
    pub fn within(&self, q: &Vector3<f64>, radius: f64) -> Vec<(usize, f64)> {
        let mut out = Vec::new();
        self.visit(q, radius, |i, d2, _| out.push((i as usize, d2)));
        out.sort_unstable_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        out.into_iter().map(|(i, d2)| (i, d2.sqrt())).collect()
    }

    /// The first `k` of `within(q, radius)` into `out` (cleared first) as `(squared distance,
    /// index, point)`, in the same order: the `k` nearest are selected before only they are
    /// sorted, and the buffer is the caller's (one per thread in `normals`).
    pub fn nearest_k(
        &self,
        q: &Vector3<f64>,
        radius: f64,
        k: usize,
        out: &mut Vec<(f64, u32, Vector3<f64>)>,
    ) {
        out.clear();
        self.visit(q, radius, |i, d2, p| out.push((d2, i, *p)));
        let order = |a: &(f64, u32, Vector3<f64>), b: &(f64, u32, Vector3<f64>)| {
            a.0.total_cmp(&b.0).then(a.1.cmp(&b.1))
        };
        if k == 0 {
            out.clear();
        } else if out.len() > k {
            out.select_nth_unstable_by(k - 1, order);
            out.truncate(k);
        }
        out.sort_unstable_by(order);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn floor_i64_is_floor_as_i64() {
        let mut v = vec![
            0.0,
            -0.0,
            0.5,
            -0.5,
            -1.0,
            1.0,
            -1e-300,
            2f64.powi(53) + 2.0,
            -(2f64.powi(53)) - 2.0,
            1e300,
            -1e300,
            f64::NAN,
            f64::INFINITY,
            f64::NEG_INFINITY,
        ];
        v.extend((0..2000).map(|i| ((i as f64) * 0.7331).sin() * 10f64.powi(i % 12 - 4)));
        for x in v {
            assert_eq!(floor_i64(x), x.floor() as i64, "{x}");
        }
    }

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
            let all = grid.within(&q, 1.2);
            assert_eq!(all.len(), n);
            let mut first = Vec::new();
            for k in [0, 1, 7, n, n + 3] {
                grid.nearest_k(&q, 1.2, k, &mut first);
                let ids: Vec<usize> = first.iter().map(|x| x.1 as usize).collect();
                let want: Vec<usize> = all.iter().take(k).map(|x| x.0).collect();
                assert_eq!(ids, want, "k = {k}");
                assert!(first.iter().all(|(d2, i, p)| *p == pts[*i as usize]
                    && (d2.sqrt() - (p - q).norm()).abs() < 1e-12));
            }
        }
        let down = voxel_downsample(&pts, 1.0);
        assert!(down.len() < pts.len() && !down.is_empty());
    }
}
