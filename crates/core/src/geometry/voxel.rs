//! One voxel vocabulary: a packed grid-cell key (21 bits per axis, ±2²⁰ cells around the
//! local origin), points grouped by the voxel they fall in, and voxel centroids. Keys sort
//! x-major, so any output built in key order is independent of the input point order.
use std::collections::HashMap;

use nalgebra::Vector3;
use rayon::prelude::*;

use super::hash::FastHash;

const MASK: u64 = (1 << 21) - 1;
const HALF: i64 = 1 << 20;

/// The cell of a point in a grid of `cell` metres, packed into 63 bits.
#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct VoxelKey(pub u64);

impl VoxelKey {
    /// The cell of `p`; coordinates beyond ±2²⁰ cells wrap (callers that cannot accept that
    /// use [`VoxelKey::checked`]).
    pub fn of(p: [f64; 3], cell: f64) -> VoxelKey {
        let k = |x: f64| ((x / cell).floor() as i64 + HALF) as u64 & MASK;
        VoxelKey((k(p[0]) << 42) | (k(p[1]) << 21) | k(p[2]))
    }

    /// [`VoxelKey::of`] for a local `f32` point.
    pub(crate) fn of_f32(p: &[f32; 3], cell: f64) -> VoxelKey {
        VoxelKey::of([p[0] as f64, p[1] as f64, p[2] as f64], cell)
    }

    /// The cell of `p`, or `None` when it lies beyond ±2²⁰ cells.
    pub(crate) fn checked(p: &[f32; 3], cell: f64) -> Option<VoxelKey> {
        let ok = p
            .iter()
            .all(|v| ((*v as f64 / cell).floor() as i64).abs() < HALF);
        ok.then(|| VoxelKey::of_f32(p, cell))
    }

    /// The cell `d` cells away.
    pub fn neighbour(self, d: (i64, i64, i64)) -> VoxelKey {
        let shift =
            |v: u64, off: u32, by: i64| ((((v >> off) & MASK) as i64 + by) as u64 & MASK) << off;
        VoxelKey(shift(self.0, 42, d.0) | shift(self.0, 21, d.1) | shift(self.0, 0, d.2))
    }

    /// Cell index along x.
    pub fn x(self) -> i64 {
        ((self.0 >> 42) & MASK) as i64 - HALF
    }

    /// Cell index along z.
    pub fn z(self) -> i64 {
        (self.0 & MASK) as i64 - HALF
    }

    /// This cell and the 26 around it.
    pub fn block(self) -> impl Iterator<Item = VoxelKey> {
        std::iter::once(self).chain(NEIGHBOURS26.into_iter().map(move |d| self.neighbour(d)))
    }
}

/// The 26 cells around a cell.
pub const NEIGHBOURS26: [(i64, i64, i64); 26] = {
    let mut out = [(0, 0, 0); 26];
    let mut k = 0;
    let mut i = 0;
    while i < 27 {
        let (dx, dy, dz) = (i as i64 / 9 - 1, (i as i64 / 3) % 3 - 1, i as i64 % 3 - 1);
        if !(dx == 0 && dy == 0 && dz == 0) {
            out[k] = (dx, dy, dz);
            k += 1;
        }
        i += 1;
    }
    out
};

/// (key, point index) of every point, sorted by key then index.
pub(crate) fn sorted_keys(points: &[[f32; 3]], cell: f64) -> Vec<(u64, u32)> {
    let mut keyed: Vec<(u64, u32)> = points
        .par_iter()
        .enumerate()
        .map(|(i, q)| (VoxelKey::of_f32(q, cell).0, i as u32))
        .collect();
    keyed.par_sort_unstable();
    keyed
}

/// The runs of equal keys of a sorted (key, index) list: one slice per voxel.
pub fn runs(keyed: &[(u64, u32)]) -> impl Iterator<Item = &[(u64, u32)]> {
    keyed.chunk_by(|a, b| a.0 == b.0)
}

/// Centroid of the points of one run.
pub(crate) fn centroid(points: &[[f32; 3]], run: &[(u64, u32)]) -> [f32; 3] {
    let mut c = [0.0f64; 3];
    for (_, i) in run {
        for a in 0..3 {
            c[a] += points[*i as usize][a] as f64;
        }
    }
    c.map(|v| (v / run.len() as f64) as f32)
}

/// Voxel patches: centroids, and the point indices of each (in voxel-key order).
pub(crate) fn patches(points: &[[f32; 3]], cell: f64) -> (Vec<[f32; 3]>, Vec<Vec<u32>>) {
    let keyed = sorted_keys(points, cell);
    runs(&keyed)
        .map(|run| (centroid(points, run), run.iter().map(|g| g.1).collect()))
        .unzip()
}

/// Voxel centroids of f64 points, in voxel-key order (independent of the input order).
pub fn centroids(points: &[Vector3<f64>], cell: f64) -> Vec<[f32; 3]> {
    let mut acc: HashMap<u64, (Vector3<f64>, u32), FastHash> = HashMap::with_hasher(FastHash);
    for q in points {
        let e = acc
            .entry(VoxelKey::of([q.x, q.y, q.z], cell).0)
            .or_insert((Vector3::zeros(), 0));
        e.0 += q;
        e.1 += 1;
    }
    let mut cells: Vec<(u64, [f32; 3])> = acc
        .into_iter()
        .map(|(key, (s, n))| {
            let c = s / n as f64;
            (key, [c.x as f32, c.y as f32, c.z as f32])
        })
        .collect();
    cells.sort_unstable_by_key(|c| c.0);
    cells.into_iter().map(|c| c.1).collect()
}

/// Squared distance of two points.
pub fn dist2(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)
}

/// True for points with at least `min_n` other points nearby, by a hash grid of cell `r` over
/// the points sorted by cell (linear time, no tree): other points in the same cell count
/// (they lie within r·√3), otherwise points of the 26 neighbouring cells within `r`.
pub fn not_isolated(xyz: &[[f32; 3]], r: f32, min_n: usize) -> Vec<bool> {
    let cell = r as f64;
    let order = sorted_keys(xyz, cell);
    let mut ranges: HashMap<u64, (usize, usize), FastHash> = HashMap::with_hasher(FastHash);
    let mut start = 0;
    for run in runs(&order) {
        ranges.insert(run[0].0, (start, start + run.len()));
        start += run.len();
    }
    xyz.par_iter()
        .enumerate()
        .map(|(i, p)| {
            let c = VoxelKey::of_f32(p, cell);
            let mut count = 0;
            // Fast path: enough others in the point's own cell (all within r·√3) settles it.
            if ranges.get(&c.0).is_some_and(|&(a, b)| b - a > min_n) {
                return true;
            }
            // The point's own cell first: in dense parts it settles the question.
            for d in std::iter::once((0, 0, 0)).chain(NEIGHBOURS26.iter().copied()) {
                let Some(&(a, b)) = ranges.get(&c.neighbour(d).0) else {
                    continue;
                };
                for &(_, j) in &order[a..b] {
                    if j as usize != i && dist2(p, &xyz[j as usize]) <= r * r {
                        count += 1;
                        if count >= min_n {
                            return true;
                        }
                    }
                }
            }
            false
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_order_by_x_and_neighbours_step_one_cell() {
        // Cell centres, so no coordinate sits on a cell boundary.
        let a = VoxelKey::of([0.05, 0.35, -0.95], 0.1);
        let b = VoxelKey::of([0.15, -3.05, -0.95], 0.1);
        assert!(a < b);
        assert_eq!(a.neighbour((1, 0, 0)).x(), b.x());
        assert_eq!(
            VoxelKey::of([0.25, 0.35, -0.85], 0.1),
            a.neighbour((2, 0, 1))
        );
        assert!(VoxelKey::checked(&[2e6, 0.0, 0.0], 1.0).is_none());
        let (c, m) = patches(
            &[[0.01, 0.01, 0.0], [0.03, 0.01, 0.0], [0.5, 0.5, 0.5]],
            0.1,
        );
        assert_eq!(m, vec![vec![0, 1], vec![2]]);
        assert!((c[0][0] - 0.02).abs() < 1e-7);
    }
}
