//! Circle fitting: Taubin's algebraic fit (a start that is unbiased on partial arcs),
//! geometric least squares by Levenberg–Marquardt, and RANSAC with iterative outlier rejection.
use nalgebra::Vector3;
use rand::rngs::SmallRng;
use rand::{RngExt, SeedableRng};

use super::lsq::{self, Normal};

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Circle {
    pub cx: f64,
    pub cy: f64,
    pub r: f64,
}

impl Circle {
    /// Signed distance of `p` from the circle (outside positive). A plain square root: `hypot`
    /// guards against overflow that plot-sized coordinates never reach, at several times the cost.
    pub fn residual(&self, p: &[f64; 2]) -> f64 {
        ((p[0] - self.cx).powi(2) + (p[1] - self.cy).powi(2)).sqrt() - self.r
    }
}

#[derive(Clone, Copy, Debug)]
pub struct Fit {
    pub circle: Circle,
    /// RMS of geometric residuals over the inliers (m).
    pub rmse: f64,
    pub inliers: usize,
    pub points: usize,
    /// Angular coverage of the inliers around the centre: 360° minus the largest gap.
    pub arc_deg: f64,
}

/// Taubin fit (Chernov's Newton iteration on the characteristic polynomial).
pub(crate) fn taubin(pts: &[[f64; 2]]) -> Option<Circle> {
    let n = pts.len();
    if n < 3 {
        return None;
    }
    let (mx, my) = mean(pts);
    let (mut mxx, mut myy, mut mxy, mut mxz, mut myz, mut mzz) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for p in pts {
        let (x, y) = (p[0] - mx, p[1] - my);
        let z = x * x + y * y;
        mxx += x * x;
        myy += y * y;
        mxy += x * y;
        mxz += x * z;
        myz += y * z;
        mzz += z * z;
    }
    let nf = n as f64;
    let (mxx, myy, mxy, mxz, myz, mzz) =
        (mxx / nf, myy / nf, mxy / nf, mxz / nf, myz / nf, mzz / nf);
    let mz = mxx + myy;
    let cov_xy = mxx * myy - mxy * mxy;
    let var_z = mzz - mz * mz;
    let a3 = 4.0 * mz;
    let a2 = -3.0 * mz * mz - mzz;
    let a1 = var_z * mz + 4.0 * cov_xy * mz - mxz * mxz - myz * myz;
    let a0 = mxz * (mxz * myy - myz * mxy) + myz * (myz * mxx - mxz * mxy) - var_z * cov_xy;
    let (mut x, mut y) = (0.0f64, a0);
    for _ in 0..99 {
        let dy = a1 + x * (2.0 * a2 + 3.0 * a3 * x);
        let xn = x - y / dy;
        if !xn.is_finite() || xn == x {
            break;
        }
        let yn = a0 + xn * (a1 + xn * (a2 + xn * a3));
        if yn.abs() >= y.abs() {
            break;
        }
        x = xn;
        y = yn;
    }
    let det = x * x - x * mz + cov_xy;
    let xc = (mxz * (myy - x) - myz * mxy) / det / 2.0;
    let yc = (myz * (mxx - x) - mxz * mxy) / det / 2.0;
    let c = Circle {
        cx: xc + mx,
        cy: yc + my,
        r: (xc * xc + yc * yc + mz).sqrt(),
    };
    (c.cx.is_finite() && c.cy.is_finite() && c.r.is_finite()).then_some(c)
}

/// Geometric fit minimising Σ(‖p − c‖ − r)² by Levenberg–Marquardt from `start`.
pub(crate) fn geometric(pts: &[[f64; 2]], start: Circle) -> Circle {
    let normal = |x: &Vector3<f64>| {
        let c = Circle::from(*x);
        let mut n = Normal::zeros();
        for p in pts {
            let (j, r) = gradient(p, &c);
            n.add(&j, r, 1.0);
        }
        n
    };
    Circle::from(lsq::levenberg_marquardt(start.into(), 50, normal, |x| {
        cost_of(pts, &Circle::from(*x))
    }))
}

/// The residual of `p` and its gradient with respect to (cx, cy, r).
fn gradient(p: &[f64; 2], c: &Circle) -> (Vector3<f64>, f64) {
    let (dx, dy) = (p[0] - c.cx, p[1] - c.cy);
    let d = (dx * dx + dy * dy).sqrt().max(1e-12);
    (Vector3::new(-dx / d, -dy / d, -1.0), d - c.r)
}

impl From<Vector3<f64>> for Circle {
    fn from(v: Vector3<f64>) -> Circle {
        Circle {
            cx: v[0],
            cy: v[1],
            r: v[2],
        }
    }
}

impl From<Circle> for Vector3<f64> {
    fn from(c: Circle) -> Vector3<f64> {
        Vector3::new(c.cx, c.cy, c.r)
    }
}

fn cost_of(pts: &[[f64; 2]], c: &Circle) -> f64 {
    pts.iter().map(|p| c.residual(p).powi(2)).sum()
}

fn mean(pts: &[[f64; 2]]) -> (f64, f64) {
    let n = pts.len() as f64;
    (
        pts.iter().map(|p| p[0]).sum::<f64>() / n,
        pts.iter().map(|p| p[1]).sum::<f64>() / n,
    )
}

fn through3(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> Option<Circle> {
    let d = 2.0 * (a[0] * (b[1] - c[1]) + b[0] * (c[1] - a[1]) + c[0] * (a[1] - b[1]));
    if d.abs() < 1e-12 {
        return None;
    }
    let (a2, b2, c2) = (
        a[0] * a[0] + a[1] * a[1],
        b[0] * b[0] + b[1] * b[1],
        c[0] * c[0] + c[1] * c[1],
    );
    let cx = (a2 * (b[1] - c[1]) + b2 * (c[1] - a[1]) + c2 * (a[1] - b[1])) / d;
    let cy = (a2 * (c[0] - b[0]) + b2 * (a[0] - c[0]) + c2 * (b[0] - a[0])) / d;
    Some(Circle {
        cx,
        cy,
        r: (a[0] - cx).hypot(a[1] - cy),
    })
}

/// Limits and tolerances of a robust fit.
#[derive(Clone, Copy, Debug)]
pub struct RobustOpts {
    pub iterations: usize,
    pub inlier_m: f64,
    pub r_min: f64,
    pub r_max: f64,
    pub seed: u64,
}

/// RANSAC on 3-point circles; the best few distinct hypotheses are each refined (geometric
/// least squares on their inliers, then a Tukey biweight fit on all points) and the one of
/// lowest robust cost wins. Judging refined candidates,
/// not raw samples, keeps a half-seen stem from flipping between two readings when the input
/// changes slightly.
pub(crate) fn robust(pts: &[[f64; 2]], o: &RobustOpts) -> Option<Fit> {
    if pts.len() < 5 {
        return None;
    }
    let mut rng = SmallRng::seed_from_u64(o.seed);
    let n = pts.len();
    let mut hyps: Vec<(usize, f64, Circle)> = Vec::new();
    let mut best = 0usize;
    let mut needed = o.iterations;
    let mut it = 0;
    while it < needed.min(o.iterations) {
        it += 1;
        let (i, j, k) = (
            rng.random_range(0..n),
            rng.random_range(0..n),
            rng.random_range(0..n),
        );
        if i == j || j == k || i == k {
            continue;
        }
        let Some(c) = through3(pts[i], pts[j], pts[k]) else {
            continue;
        };
        if c.r < o.r_min || c.r > o.r_max {
            continue;
        }
        let (mut count, mut sse) = (0usize, 0.0);
        for p in pts {
            let e = c.residual(p);
            if e.abs() <= o.inlier_m {
                count += 1;
                sse += e * e;
            }
        }
        if count > best {
            best = count;
            // Stop once a clean 3-point sample is 99.99 % sure to have been drawn (after ≥ 60 draws).
            let w = (count as f64 / n as f64).clamp(1e-3, 0.999);
            needed = (((1.0 - 0.9999f64).ln() / (1.0 - w.powi(3)).ln()).ceil() as usize).max(60);
        }
        hyps.push((count, sse, c));
    }
    hyps.sort_by(|a, b| b.0.cmp(&a.0).then(a.1.total_cmp(&b.1)));
    let mut starts: Vec<Circle> = Vec::new();
    for (_, _, c) in hyps {
        if starts.len() == 5 {
            break;
        }
        let distinct = starts
            .iter()
            .all(|s| (s.cx - c.cx).hypot(s.cy - c.cy) + (s.r - c.r).abs() > 0.2 * c.r.max(0.01));
        if distinct {
            starts.push(c);
        }
    }
    let (c, scale, _) = starts
        .into_iter()
        .map(|c| tukey(pts, least_squares_start(pts, c, o), o.inlier_m))
        .filter(|(c, _)| c.r >= o.r_min && c.r <= o.r_max)
        .map(|(c, scale)| (c, scale, robust_cost(pts, &c, o.inlier_m)))
        .min_by(|a, b| a.2.total_cmp(&b.2))?;
    let tol = (2.5 * scale).clamp(o.inlier_m, 3.0 * o.inlier_m);
    let inl: Vec<[f64; 2]> = pts
        .iter()
        .filter(|p| c.residual(p).abs() <= tol)
        .copied()
        .collect();
    if inl.len() < 5 {
        return None;
    }
    let rmse = (cost_of(&inl, &c) / inl.len() as f64).sqrt();
    Some(Fit {
        circle: c,
        rmse,
        inliers: inl.len(),
        points: pts.len(),
        arc_deg: arc_coverage(&inl, &c),
    })
}

/// Geometric least squares (Taubin start, Levenberg–Marquardt) on the hypothesis' inliers.
fn least_squares_start(pts: &[[f64; 2]], c: Circle, o: &RobustOpts) -> Circle {
    let inl: Vec<[f64; 2]> = pts
        .iter()
        .filter(|p| c.residual(p).abs() <= o.inlier_m)
        .copied()
        .collect();
    if inl.len() < 5 {
        return c;
    }
    let start = taubin(&inl).filter(|t| t.r < o.r_max * 2.0).unwrap_or(c);
    geometric(&inl, start)
}

/// Tukey ρ at a fixed scale (k = 3·inlier), so candidates compare fairly.
fn robust_cost(pts: &[[f64; 2]], c: &Circle, inlier: f64) -> f64 {
    let k = 3.0 * inlier;
    pts.iter()
        .map(|p| {
            let u = (c.residual(p) / k).clamp(-1.0, 1.0);
            1.0 - (1.0 - u * u).powi(3)
        })
        .sum()
}

/// Iteratively reweighted geometric fit with Tukey's biweight (Gauss–Newton steps). Its
/// optimum moves smoothly with the data, so tiny changes of the input (re-rounding,
/// reordering) cannot flip the result between RANSAC hypotheses. Scale: 1.4826·MAD of the
/// residuals within 3·`inlier`, clamped to [inlier/2, 2·inlier]. Returns the circle and scale.
fn tukey(pts: &[[f64; 2]], start: Circle, inlier: f64) -> (Circle, f64) {
    let mut scale = inlier;
    let normal = |x: &Vector3<f64>| {
        let c = Circle::from(*x);
        let res: Vec<f64> = pts.iter().map(|p| c.residual(p)).collect();
        let mut abs: Vec<f64> = res
            .iter()
            .map(|r| r.abs())
            .filter(|r| *r <= 3.0 * inlier)
            .collect();
        if abs.len() < 3 {
            return None;
        }
        let mid = abs.len() / 2;
        let (_, median, _) = abs.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
        scale = (1.4826 * *median).clamp(inlier / 2.0, 2.0 * inlier);
        let k = 4.685 * scale;
        let mut n = Normal::zeros();
        for (p, r) in pts.iter().zip(&res) {
            let w = if r.abs() < k {
                (1.0 - (r / k).powi(2)).powi(2)
            } else {
                0.0
            };
            if w != 0.0 {
                n.add(&gradient(p, &c).0, *r, w);
            }
        }
        Some(n)
    };
    let c = Circle::from(lsq::gauss_newton(start.into(), 30, 1e-7, normal).x);
    (c, scale)
}

/// 360° minus the largest angular gap between points around the centre.
pub(crate) fn arc_coverage(pts: &[[f64; 2]], c: &Circle) -> f64 {
    if pts.len() < 2 {
        return 0.0;
    }
    let mut a: Vec<f64> = pts
        .iter()
        .map(|p| (p[1] - c.cy).atan2(p[0] - c.cx).to_degrees())
        .collect();
    a.sort_by(|x, y| x.total_cmp(y));
    let mut gap = a[0] + 360.0 - a[a.len() - 1];
    for w in a.windows(2) {
        gap = gap.max(w[1] - w[0]);
    }
    360.0 - gap
}

#[cfg(test)]
mod tests {
    use super::*;

    fn arc(cx: f64, cy: f64, r: f64, from: f64, to: f64, n: usize, noise: f64) -> Vec<[f64; 2]> {
        (0..n)
            .map(|i| {
                let t = (from + (to - from) * i as f64 / (n - 1) as f64).to_radians();
                // Deterministic pseudo-noise, zero-mean over the arc.
                let e = noise
                    * ((i as f64 * 12.9898).sin() * 43758.5453)
                        .fract()
                        .abs()
                        .mul_add(2.0, -1.0);
                [cx + (r + e) * t.cos(), cy + (r + e) * t.sin()]
            })
            .collect()
    }

    fn opts() -> RobustOpts {
        RobustOpts {
            iterations: 300,
            inlier_m: 0.01,
            r_min: 0.01,
            r_max: 1.0,
            seed: 7,
        }
    }

    #[test]
    fn exact_circle_all_methods() {
        let p = arc(1.0, -2.0, 0.15, 0.0, 359.0, 100, 0.0);
        let t = taubin(&p).unwrap();
        assert!(
            (t.cx - 1.0).abs() < 1e-9 && (t.cy + 2.0).abs() < 1e-9 && (t.r - 0.15).abs() < 1e-9
        );
        let g = geometric(
            &p,
            Circle {
                cx: 1.02,
                cy: -1.97,
                r: 0.1,
            },
        );
        assert!((g.r - 0.15).abs() < 1e-9);
        let f = robust(&p, &opts()).unwrap();
        assert!((f.circle.r - 0.15).abs() < 1e-9 && f.arc_deg > 355.0);
    }

    #[test]
    fn partial_90_degree_arc_with_noise() {
        let p = arc(0.0, 0.0, 0.2, 10.0, 100.0, 200, 0.002);
        let f = robust(&p, &opts()).unwrap();
        assert!((f.circle.r - 0.2).abs() < 0.005, "r {}", f.circle.r);
        assert!((f.arc_deg - 90.0).abs() < 2.0);
        assert!(f.rmse < 0.002);
    }

    #[test]
    fn outliers_are_rejected() {
        let mut p = arc(5.0, 5.0, 0.12, 0.0, 300.0, 150, 0.003);
        // A branch stub and scattered leaves.
        for i in 0..60 {
            let t = i as f64 * 0.01;
            p.push([5.12 + t, 5.0 + 0.02 * (i as f64).sin()]);
            p.push([
                5.0 + (i as f64 * 0.7).sin() * 0.4,
                5.0 + (i as f64 * 1.3).cos() * 0.4,
            ]);
        }
        let f = robust(&p, &opts()).unwrap();
        assert!((f.circle.r - 0.12).abs() < 0.003, "r {}", f.circle.r);
        assert!((f.circle.cx - 5.0).abs() < 0.003 && (f.circle.cy - 5.0).abs() < 0.003);
        assert!(f.inliers < p.len() - 80);
    }

    #[test]
    fn too_few_points_is_none() {
        assert!(robust(&[[0.0, 0.0], [1.0, 0.0]], &opts()).is_none());
        assert!(taubin(&[[0.0, 0.0], [1.0, 0.0]]).is_none());
    }
}
