//! Nonlinear least squares for the shape fits (circles, spheres): Gauss–Newton and
//! Levenberg–Marquardt on the normal equations JᵀJ·δ = −Jᵀr that the caller accumulates.
use nalgebra::{Const, DimMin, SMatrix, SVector};

/// The normal equations at one parameter vector.
pub struct Normal<const N: usize> {
    pub jtj: SMatrix<f64, N, N>,
    pub jtr: SVector<f64, N>,
}

impl<const N: usize> Normal<N> {
    pub(crate) fn zeros() -> Normal<N> {
        Normal {
            jtj: SMatrix::zeros(),
            jtr: SVector::zeros(),
        }
    }

    /// Adds one residual `r` with gradient `j`, weighted by `w`.
    pub(crate) fn add(&mut self, j: &SVector<f64, N>, r: f64, w: f64) {
        if w == 1.0 {
            self.jtj += j * j.transpose();
            self.jtr += j * r;
        } else {
            self.jtj += j * j.transpose() * w;
            self.jtr += j * (r * w);
        }
    }
}

/// How a Gauss–Newton run ended.
pub struct Outcome<const N: usize> {
    pub x: SVector<f64, N>,
    /// The normal matrix became singular (the last `x` is the last good one).
    pub singular: bool,
}

/// Gauss–Newton from `x`: at most `iterations` steps, stopping when a step is shorter than
/// `tol` or `normal` returns `None` (too little data left to go on).
pub(crate) fn gauss_newton<const N: usize>(
    mut x: SVector<f64, N>,
    iterations: usize,
    tol: f64,
    mut normal: impl FnMut(&SVector<f64, N>) -> Option<Normal<N>>,
) -> Outcome<N>
where
    Const<N>: DimMin<Const<N>, Output = Const<N>>,
{
    for _ in 0..iterations {
        let Some(n) = normal(&x) else { break };
        let Some(step) = n.jtj.lu().solve(&(-n.jtr)) else {
            return Outcome { x, singular: true };
        };
        x += step;
        if step.norm() < tol {
            break;
        }
    }
    Outcome { x, singular: false }
}

/// Levenberg–Marquardt from `x` (damping λ starts at 10⁻³, ×0.3 on success, ×10 on failure,
/// ten tries a step): stops when no damped step lowers `cost` or a step is below 10⁻⁹.
pub(crate) fn levenberg_marquardt<const N: usize>(
    mut x: SVector<f64, N>,
    iterations: usize,
    normal: impl Fn(&SVector<f64, N>) -> Normal<N>,
    cost: impl Fn(&SVector<f64, N>) -> f64,
) -> SVector<f64, N>
where
    Const<N>: DimMin<Const<N>, Output = Const<N>>,
{
    let mut lambda = 1e-3;
    let mut c = cost(&x);
    for _ in 0..iterations {
        let n = normal(&x);
        let mut improved = false;
        for _ in 0..10 {
            let mut a = n.jtj;
            for k in 0..N {
                a[(k, k)] *= 1.0 + lambda;
            }
            let Some(step) = a.lu().solve(&(-n.jtr)) else {
                break;
            };
            let next = x + step;
            let nc = cost(&next);
            if nc < c {
                let small = step.norm() < 1e-9;
                x = next;
                c = nc;
                lambda = (lambda * 0.3).max(1e-12);
                improved = !small;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    x
}

/// Least-squares plane z = a + b x + c y through `pts` as `[a, b, c]` (flat through the mean
/// when the points are collinear in plan); `None` with fewer than three.
pub(crate) fn plane_z(pts: &[[f64; 3]]) -> Option<[f64; 3]> {
    if pts.len() < 3 {
        return None;
    }
    let n = pts.len() as f64;
    let mean = |k: usize| pts.iter().map(|p| p[k]).sum::<f64>() / n;
    let (mx, my, mz) = (mean(0), mean(1), mean(2));
    let (mut sxx, mut sxy, mut syy, mut sxz, mut syz) = (0.0, 0.0, 0.0, 0.0, 0.0);
    for p in pts {
        let (x, y, z) = (p[0] - mx, p[1] - my, p[2] - mz);
        (sxx, sxy, syy, sxz, syz) = (
            sxx + x * x,
            sxy + x * y,
            syy + y * y,
            sxz + x * z,
            syz + y * z,
        );
    }
    let det = sxx * syy - sxy * sxy;
    if det.abs() < 1e-9 {
        return Some([mz, 0.0, 0.0]);
    }
    let (b, c) = ((sxz * syy - syz * sxy) / det, (syz * sxx - sxz * sxy) / det);
    Some([mz - b * mx - c * my, b, c])
}
