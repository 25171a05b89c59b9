//! Neighbour search (kiddo) and local shape (eigenvalues of the 3×3 covariance, nalgebra).
use std::num::NonZeroUsize;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

pub struct Index {
    tree: ImmutableKdTree<f32, 3>,
}

impl Index {
    pub fn new(points: &[[f32; 3]]) -> Option<Index> {
        if points.is_empty() {
            return None;
        }
        ImmutableKdTree::new_from_slice(points).ok().map(|tree| Index { tree })
    }

    /// The `k` nearest points (including a point at `q` itself), nearest first: (index, squared distance).
    pub fn knn(&self, q: &[f32; 3], k: usize) -> Vec<(u32, f32)> {
        let Some(k) = NonZeroUsize::new(k) else { return Vec::new() };
        self.tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute()
            .into_iter()
            .map(|r| (r.item, r.distance))
            .collect()
    }

    /// The nearest point to `q`: (index, squared distance).
    pub fn nearest(&self, q: &[f32; 3]) -> (u32, f32) {
        let r = self.tree.query(q).nearest_one::<SquaredEuclidean<f32>>().execute();
        (r.item, r.distance)
    }

    /// Indices within radius `r` (unsorted).
    pub fn within(&self, q: &[f32; 3], r: f32) -> Vec<u32> {
        self.tree
            .query(q)
            .within::<SquaredEuclidean<f32>>(r * r)
            .unsorted()
            .execute()
            .into_iter()
            .map(|r| r.item)
            .collect()
    }
}

/// Median nearest-neighbour distance over an evenly spread sample of at most `sample` points:
/// the scan's point spacing, from which density-dependent radii are scaled.
pub fn spacing(points: &[[f32; 3]], index: &Index, sample: usize) -> f32 {
    if points.len() < 2 {
        return 0.0;
    }
    let step = (points.len() / sample.max(1)).max(1);
    let mut d: Vec<f32> = points.iter().step_by(step).filter_map(|q| index.knn(q, 2).get(1).map(|r| r.1.sqrt())).collect();
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    let (_, v, _) = d.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *v
}

/// An orthonormal pair spanning the plane normal to the unit vector `a`.
pub fn basis(a: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if a.z.abs() < 0.9 { Vector3::z() } else { Vector3::x() };
    let u = a.cross(&helper).normalize();
    (u, a.cross(&u))
}

/// Centroid and covariance of at least three points.
fn covariance<'a>(points: impl Iterator<Item = &'a [f32; 3]> + Clone) -> Option<(Vector3<f64>, Matrix3<f64>)> {
    let mut n = 0usize;
    let mut c = Vector3::zeros();
    for p in points.clone() {
        c += Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        n += 1;
    }
    if n < 3 {
        return None;
    }
    c /= n as f64;
    let mut m = Matrix3::zeros();
    for p in points {
        let d = Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64) - c;
        m += d * d.transpose();
    }
    Some((c, m / n as f64))
}

/// Principal axes of a point set: eigenvalues ascending and their unit eigenvectors.
#[derive(Clone, Copy, Debug)]
pub struct Shape {
    pub centroid: Vector3<f64>,
    pub values: [f64; 3],
    pub vectors: [Vector3<f64>; 3],
}

impl Shape {
    pub fn of<'a>(points: impl Iterator<Item = &'a [f32; 3]> + Clone) -> Option<Shape> {
        let (c, m) = covariance(points)?;
        let eig = SymmetricEigen::new(m);
        let mut order = [0usize, 1, 2];
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        Some(Shape {
            centroid: c,
            values: order.map(|i| eig.eigenvalues[i].max(0.0)),
            vectors: order.map(|i| eig.eigenvectors.column(i).into_owned()),
        })
    }

    /// Eigenvalues only, ascending: a fraction of the cost where no axis is needed.
    pub fn values_of<'a>(points: impl Iterator<Item = &'a [f32; 3]> + Clone) -> Option<[f64; 3]> {
        let (_, m) = covariance(points)?;
        let mut v: [f64; 3] = m.symmetric_eigenvalues().into();
        v.sort_by(|a, b| a.total_cmp(b));
        Some(v.map(|x| x.max(0.0)))
    }

    /// Surface normal (smallest axis).
    pub fn normal(&self) -> Vector3<f64> {
        self.vectors[0]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn knn_matches_brute_force() {
        let pts: Vec<[f32; 3]> = (0..500).map(|i| {
            let t = i as f32;
            [(t * 0.37).sin() * 5.0, (t * 0.91).cos() * 5.0, (t * 0.13).sin() * 2.0]
        }).collect();
        let idx = Index::new(&pts).unwrap();
        let q = [0.3, -0.2, 0.1];
        let got = idx.knn(&q, 5);
        let mut brute: Vec<(usize, f32)> = pts.iter().enumerate().map(|(i, p)| {
            (i, (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2))
        }).collect();
        brute.sort_by(|a, b| a.1.total_cmp(&b.1));
        for (g, b) in got.iter().zip(&brute) {
            assert!((g.1 - b.1).abs() < 1e-6);
        }
        let r = 1.5f32;
        let n = brute.iter().filter(|b| b.1 <= r * r).count();
        assert_eq!(idx.within(&q, r).len(), n);
    }

    #[test]
    fn plane_and_stem_patch_normals() {
        let plane: Vec<[f32; 3]> = (0..100).map(|i| [(i % 10) as f32, (i / 10) as f32, 0.0]).collect();
        let s = Shape::of(plane.iter()).unwrap();
        assert!(s.normal().z.abs() > 0.999);
        assert!(s.values[0] < 1e-9 && s.values[1] > 0.5);
        // A vertical cylinder patch: horizontal normal.
        let patch: Vec<[f32; 3]> = (0..100).map(|i| {
            let t = (i % 10) as f32 * 0.02;
            [0.2 * t.cos(), 0.2 * t.sin(), (i / 10) as f32 * 0.02]
        }).collect();
        assert!(Shape::of(patch.iter()).unwrap().normal().z.abs() < 0.01);
    }
}
