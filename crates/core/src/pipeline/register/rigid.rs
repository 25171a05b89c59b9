//! Closed-form transforms between matched point sets: rigid (Kabsch) and similarity
//! (Umeyama 1991, the 7-parameter Helmert of surveying), plus GCP adjustment with
//! held-out check points and gross-error rejection.
use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

pub use crate::plot::control::Gcp;

/// `y = scale · R · x + t`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Similarity {
    pub rotation: Matrix3<f64>,
    pub translation: Vector3<f64>,
    pub scale: f64,
}

impl Default for Similarity {
    fn default() -> Self {
        Similarity {
            rotation: Matrix3::identity(),
            translation: Vector3::zeros(),
            scale: 1.0,
        }
    }
}

impl Similarity {
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * p) + self.translation
    }

    /// `self ∘ inner`: applies `inner` first.
    pub fn compose(&self, inner: &Similarity) -> Similarity {
        Similarity {
            rotation: self.rotation * inner.rotation,
            translation: self.scale * (self.rotation * inner.translation) + self.translation,
            scale: self.scale * inner.scale,
        }
    }

    /// Rotation angle (degrees) of the rotation part.
    pub fn angle_deg(&self) -> f64 {
        angle_deg(&self.rotation)
    }

    /// Row-major 4×4 matrix, as scanner software exchanges transforms.
    pub fn matrix(&self) -> [[f64; 4]; 4] {
        let m = self.scale * self.rotation;
        let t = self.translation;
        [
            [m[(0, 0)], m[(0, 1)], m[(0, 2)], t.x],
            [m[(1, 0)], m[(1, 1)], m[(1, 2)], t.y],
            [m[(2, 0)], m[(2, 1)], m[(2, 2)], t.z],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }
}

/// Rotation angle of a rotation matrix (degrees); clamped so rounding near identity gives 0, not NaN.
pub fn angle_deg(r: &Matrix3<f64>) -> f64 {
    ((r.trace() - 1.0) / 2.0)
        .clamp(-1.0, 1.0)
        .acos()
        .to_degrees()
}

/// Least-squares transform taking `from[i]` onto `to[i]` (Umeyama); `scale` false gives the
/// rigid (Kabsch) solution. Needs three non-collinear pairs; `None` when degenerate.
pub fn fit(from: &[Vector3<f64>], to: &[Vector3<f64>], scale: bool) -> Option<Similarity> {
    let n = from.len();
    if n < 3 || to.len() != n {
        return None;
    }
    let mean = |v: &[Vector3<f64>]| v.iter().sum::<Vector3<f64>>() / n as f64;
    let (ca, cb) = (mean(from), mean(to));
    let mut cov = Matrix3::zeros();
    let mut var_a = 0.0;
    for (a, b) in from.iter().zip(to) {
        let (da, db) = (a - ca, b - cb);
        cov += db * da.transpose();
        var_a += da.norm_squared();
    }
    cov /= n as f64;
    var_a /= n as f64;
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let sv = svd.singular_values;
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| sv[b].total_cmp(&sv[a]));
    // A rank-deficient covariance (collinear points) leaves the rotation about that line free.
    if sv[order[1]] <= 1e-12 * sv[order[0]].max(1e-300) {
        return None;
    }
    // A reflection is turned into the nearest rotation by flipping the weakest axis.
    let mut s = Matrix3::identity();
    if (u.determinant() * vt.determinant()) < 0.0 {
        s[(order[2], order[2])] = -1.0;
    }
    let rotation = u * s * vt;
    let k = if scale && var_a > 0.0 {
        (sv[0] * s[(0, 0)] + sv[1] * s[(1, 1)] + sv[2] * s[(2, 2)]) / var_a
    } else {
        1.0
    };
    let translation = cb - k * (rotation * ca);
    Some(Similarity {
        rotation,
        translation,
        scale: k,
    })
}

pub fn rmse(res: &[Vector3<f64>]) -> f64 {
    if res.is_empty() {
        return f64::NAN;
    }
    (res.iter().map(|r| r.norm_squared()).sum::<f64>() / res.len() as f64).sqrt()
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GcpResidual {
    pub id: String,
    /// `control`, `check` or `rejected` (a control point dropped as a gross error).
    pub role: String,
    pub dx: f64,
    pub dy: f64,
    pub dz: f64,
    pub d: f64,
}

/// RMSE per axis and in 3D (m).
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct AxisRmse {
    pub n: usize,
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub xyz: f64,
}

impl AxisRmse {
    fn of(rs: &[&GcpResidual]) -> AxisRmse {
        let n = rs.len();
        if n == 0 {
            return AxisRmse::default();
        }
        let q = |f: &dyn Fn(&GcpResidual) -> f64| {
            (rs.iter().map(|r| f(r).powi(2)).sum::<f64>() / n as f64).sqrt()
        };
        AxisRmse {
            n,
            x: q(&|r| r.dx),
            y: q(&|r| r.dy),
            z: q(&|r| r.dz),
            xyz: q(&|r| r.d),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct GeorefReport {
    /// `helmert7` or `rigid6`.
    pub model: String,
    /// Row-major 4×4 scan → map.
    pub matrix: [[f64; 4]; 4],
    pub scale_ppm: f64,
    pub rotation_deg: f64,
    pub control: AxisRmse,
    pub check: AxisRmse,
    pub residuals: Vec<GcpResidual>,
    pub rejected: Vec<String>,
}

/// Fits the map transform on the control points, dropping the worst one while its
/// leave-one-out residual exceeds `gross_m` (and at least 4 controls remain), then reports
/// residuals of controls, rejected points and check points.
pub fn georeference(
    gcps: &[Gcp],
    scale: bool,
    gross_m: f64,
) -> Result<(Similarity, GeorefReport), String> {
    let v = |a: &[f64; 3]| Vector3::new(a[0], a[1], a[2]);
    let mut control: Vec<&Gcp> = gcps.iter().filter(|g| !g.check).collect();
    let mut rejected: Vec<&Gcp> = Vec::new();
    let solve = |set: &[&Gcp]| {
        let from: Vec<_> = set.iter().map(|g| v(&g.scan)).collect();
        let to: Vec<_> = set.iter().map(|g| v(&g.map)).collect();
        fit(&from, &to, scale)
    };
    while control.len() > 4 {
        // Leave-one-out: a gross error hides in its own fit but stands out when held out.
        let worst = (0..control.len())
            .filter_map(|i| {
                let rest: Vec<&Gcp> = control
                    .iter()
                    .enumerate()
                    .filter(|(j, _)| *j != i)
                    .map(|(_, g)| *g)
                    .collect();
                let t = solve(&rest)?;
                Some((
                    i,
                    (v(&control[i].map) - t.apply(&v(&control[i].scan))).norm(),
                ))
            })
            .max_by(|a, b| a.1.total_cmp(&b.1));
        match worst {
            Some((i, d)) if d > gross_m => rejected.push(control.remove(i)),
            _ => break,
        }
    }
    let t = solve(&control).ok_or_else(|| {
        format!(
            "georeferencing needs 3 non-collinear control points, have {}",
            control.len()
        )
    })?;
    let residual = |g: &Gcp, role: &str| {
        let r = v(&g.map) - t.apply(&v(&g.scan));
        GcpResidual {
            id: g.id.clone(),
            role: role.into(),
            dx: r.x,
            dy: r.y,
            dz: r.z,
            d: r.norm(),
        }
    };
    let mut residuals: Vec<GcpResidual> = control.iter().map(|g| residual(g, "control")).collect();
    residuals.extend(rejected.iter().map(|g| residual(g, "rejected")));
    residuals.extend(
        gcps.iter()
            .filter(|g| g.check)
            .map(|g| residual(g, "check")),
    );
    let of_role = |role: &str| {
        AxisRmse::of(
            &residuals
                .iter()
                .filter(|r| r.role == role)
                .collect::<Vec<_>>(),
        )
    };
    let report = GeorefReport {
        model: if scale { "helmert7" } else { "rigid6" }.into(),
        matrix: t.matrix(),
        scale_ppm: (t.scale - 1.0) * 1e6,
        rotation_deg: t.angle_deg(),
        control: of_role("control"),
        check: of_role("check"),
        rejected: rejected.iter().map(|g| g.id.clone()).collect(),
        residuals,
    };
    Ok((t, report))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    fn known() -> Similarity {
        let axis = Unit::new_normalize(Vector3::new(0.1, -0.2, 1.0));
        Similarity {
            rotation: *Rotation3::from_axis_angle(&axis, 2.5).matrix(),
            translation: Vector3::new(512_345.6, 5_123_456.7, 310.2),
            scale: 1.0 + 35e-6,
        }
    }

    fn cloud(n: usize) -> Vec<Vector3<f64>> {
        (0..n)
            .map(|i| {
                let f = i as f64;
                Vector3::new(
                    30.0 * (f * 1.7).sin(),
                    25.0 * (f * 0.9).cos(),
                    2.0 + 3.0 * (f * 2.3).sin(),
                )
            })
            .collect()
    }

    #[test]
    fn umeyama_recovers_an_exact_similarity() {
        let t = known();
        let a = cloud(6);
        let b: Vec<_> = a.iter().map(|p| t.apply(p)).collect();
        let f = fit(&a, &b, true).unwrap();
        // Map coordinates of ~5e6 m carry ~1e-9 m of f64 rounding.
        assert!((f.scale - t.scale).abs() < 1e-10, "{} {}", f.scale, t.scale);
        assert!((f.rotation - t.rotation).norm() < 1e-10);
        assert!((f.translation - t.translation).norm() < 1e-6);
        let rigid = fit(&a, &b, false).unwrap();
        assert_eq!(rigid.scale, 1.0);
        assert!((rigid.rotation - t.rotation).norm() < 1e-6);
    }

    #[test]
    fn collinear_points_are_refused() {
        let a: Vec<_> = (0..5)
            .map(|i| Vector3::new(i as f64, 2.0 * i as f64, 0.0))
            .collect();
        assert!(fit(&a, &a, false).is_none());
    }

    #[test]
    fn helmert_finds_a_gross_error_and_reports_check_points() {
        let t = known();
        let pts = cloud(26);
        let mut gcps: Vec<Gcp> = pts
            .iter()
            .enumerate()
            .map(|(i, p)| {
                let m = t.apply(p);
                // Deterministic ±2 mm "survey noise".
                let e = 0.002
                    * Vector3::new(
                        (i as f64 * 3.1).sin(),
                        (i as f64 * 1.3).cos(),
                        (i as f64 * 7.7).sin(),
                    );
                Gcp {
                    id: format!("g{i}"),
                    scan: [p.x, p.y, p.z],
                    map: [m.x + e.x, m.y + e.y, m.z + e.z],
                    check: i >= 5,
                }
            })
            .collect();
        gcps.push(Gcp {
            id: "bad".into(),
            scan: [5.0, 5.0, 1.0],
            map: {
                let m = t.apply(&Vector3::new(5.0, 5.0, 1.0));
                [m.x + 0.25, m.y, m.z]
            },
            check: false,
        });
        let (f, r) = georeference(&gcps, true, 0.05).unwrap();
        assert_eq!(r.rejected, vec!["bad".to_string()]);
        assert_eq!(r.control.n, 5);
        assert_eq!(r.check.n, 21);
        assert!(r.check.xyz < 0.006, "check RMSE {}", r.check.xyz);
        assert!(r.check.x > 0.0 && r.check.z > 0.0);
        assert!((f.scale - t.scale).abs() < 2e-4, "scale {}", f.scale);
        let bad = r.residuals.iter().find(|g| g.id == "bad").unwrap();
        assert_eq!(bad.role, "rejected");
        assert!((bad.dx - 0.25).abs() < 0.02, "{}", bad.dx);
    }
}
