//! Local shape of a point set: eigenvalues and eigenvectors of its 3×3 covariance (nalgebra),
//! and orthonormal bases around an axis.
use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// An orthonormal pair spanning the plane normal to the unit vector `a`.
pub(crate) fn basis(a: &Vector3<f64>) -> (Vector3<f64>, Vector3<f64>) {
    let helper = if a.z.abs() < 0.9 {
        Vector3::z()
    } else {
        Vector3::x()
    };
    let u = a.cross(&helper).normalize();
    (u, a.cross(&u))
}

/// Centroid and covariance of at least three points.
fn covariance<'a>(
    points: impl Iterator<Item = &'a [f32; 3]> + Clone,
) -> Option<(Vector3<f64>, Matrix3<f64>)> {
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
    pub(crate) fn values_of<'a>(
        points: impl Iterator<Item = &'a [f32; 3]> + Clone,
    ) -> Option<[f64; 3]> {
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
    fn plane_and_stem_patch_normals() {
        let plane: Vec<[f32; 3]> = (0..100)
            .map(|i| [(i % 10) as f32, (i / 10) as f32, 0.0])
            .collect();
        let s = Shape::of(plane.iter()).unwrap();
        assert!(s.normal().z.abs() > 0.999);
        assert!(s.values[0] < 1e-9 && s.values[1] > 0.5);
        // A vertical cylinder patch: horizontal normal.
        let patch: Vec<[f32; 3]> = (0..100)
            .map(|i| {
                let t = (i % 10) as f32 * 0.02;
                [0.2 * t.cos(), 0.2 * t.sin(), (i / 10) as f32 * 0.02]
            })
            .collect();
        assert!(Shape::of(patch.iter()).unwrap().normal().z.abs() < 0.01);
    }
}
