//! Target correspondence without labels, by pairwise-distance invariants (a rigid motion keeps
//! every distance), and the least-squares adjustment of all scans on all target ties.
use nalgebra::Vector3;

use super::rigid::{self, Similarity};

/// Correspondences `(a, b)` and the rigid transform taking `b` onto `a`.
#[derive(Clone, Debug)]
pub struct Match {
    pub pairs: Vec<(usize, usize)>,
    pub transform: Similarity,
    pub rmse: f64,
}

/// Finds the largest set of targets in `b` that a single rigid motion puts on targets of `a`
/// within `tol`. Hypotheses come from triangles whose three side lengths agree within `tol`;
/// each is scored on all targets, the best refit on its inliers. Needs 3 matched targets.
pub(crate) fn constellation(a: &[Vector3<f64>], b: &[Vector3<f64>], tol: f64) -> Option<Match> {
    let rules = Rules {
        same: &|_, _| true,
        level: false,
        accept: &|_| true,
    };
    search(a, b, tol, &rules, false).best
}

/// What a match may pair and move.
pub(crate) struct Rules<'a> {
    /// Whether `a[i]` and `b[j]` may be the same object (stems of similar diameter).
    pub same: &'a dyn Fn(usize, usize) -> bool,
    /// Levelled scans: distances in plan (x, y), motions a turn about the vertical plus a
    /// shift, the height shift the median over the pairs (each scan's terrain under a stem
    /// differs by decimetres; a scanner's tilt moves breast height by millimetres).
    pub level: bool,
    /// Whether a motion is possible at all (inside a station's field prior).
    pub accept: &'a dyn Fn(&Similarity) -> bool,
}

impl Rules<'_> {
    fn dist(&self, p: &Vector3<f64>, q: &Vector3<f64>) -> f64 {
        if self.level {
            (p.xy() - q.xy()).norm()
        } else {
            (p - q).norm()
        }
    }

    fn fit(&self, from: &[Vector3<f64>], to: &[Vector3<f64>]) -> Option<Similarity> {
        if self.level {
            fit_level(from, to)
        } else {
            rigid::fit(from, to, false)
        }
    }
}

/// The turn about the vertical and the shift that best put `from` on `to` in plan (2-D
/// Procrustes), the height shift the median of the differences.
pub(crate) fn fit_level(from: &[Vector3<f64>], to: &[Vector3<f64>]) -> Option<Similarity> {
    if from.len() < 2 || from.len() != to.len() {
        return None;
    }
    let n = from.len() as f64;
    let cf = from.iter().map(|p| p.xy()).sum::<nalgebra::Vector2<f64>>() / n;
    let ct = to.iter().map(|p| p.xy()).sum::<nalgebra::Vector2<f64>>() / n;
    let (mut sin, mut cos) = (0.0, 0.0);
    for (f, t) in from.iter().zip(to) {
        let (f, t) = (f.xy() - cf, t.xy() - ct);
        sin += f.x * t.y - f.y * t.x;
        cos += f.x * t.x + f.y * t.y;
    }
    if sin.hypot(cos) < 1e-9 {
        return None;
    }
    let rotation =
        *nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), sin.atan2(cos)).matrix();
    let mut dz: Vec<f64> = from.iter().zip(to).map(|(f, t)| t.z - f.z).collect();
    dz.sort_by(f64::total_cmp);
    let shift = (rotation * Vector3::new(cf.x, cf.y, 0.0)).xy();
    Some(Similarity {
        rotation,
        translation: Vector3::new(ct.x - shift.x, ct.y - shift.y, dz[dz.len() / 2]),
        scale: 1.0,
    })
}

/// The best match and the best one whose motion differs from it (`rival`): when a rival
/// explains nearly as many points, the layout is ambiguous (a symmetric or sparse one).
#[derive(Debug, Default)]
pub(crate) struct Search {
    pub best: Option<Match>,
    pub rival: Option<Match>,
}

/// [`constellation`] over all hypotheses (no early exit) under `rules`, keeping the rival too.
pub(crate) fn search_all(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    tol: f64,
    rules: &Rules,
) -> Search {
    search(a, b, tol, rules, true)
}

fn search(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    tol: f64,
    rules: &Rules,
    exhaustive: bool,
) -> Search {
    let pairs_a = sorted_pairs(a, rules);
    let mut found = Search::default();
    let same = rules.same;
    let d = |p: &[Vector3<f64>], i: usize, j: usize| rules.dist(&p[i], &p[j]);
    for i in 0..b.len() {
        for j in i + 1..b.len() {
            let dij = d(b, i, j);
            let lo = pairs_a.partition_point(|p| p.0 < dij - tol);
            for &(_, ai, aj) in pairs_a[lo..].iter().take_while(|p| p.0 <= dij + tol) {
                for (p, q) in [(ai, aj), (aj, ai)] {
                    if !same(p, i) || !same(q, j) {
                        continue;
                    }
                    for k in (0..b.len()).filter(|&k| k != i && k != j) {
                        for r in (0..a.len()).filter(|&r| r != p && r != q && same(r, k)) {
                            if (d(a, p, r) - d(b, i, k)).abs() > tol
                                || (d(a, q, r) - d(b, j, k)).abs() > tol
                            {
                                continue;
                            }
                            let seed = [(p, i), (q, j), (r, k)];
                            let m = score(a, b, &seed, tol, rules);
                            if let Some(m) = m.filter(|m| (rules.accept)(&m.transform)) {
                                found.offer(m, b, tol, rules);
                            }
                        }
                    }
                    let all = a.len().min(b.len());
                    if !exhaustive && found.best.as_ref().is_some_and(|m| m.pairs.len() == all) {
                        return found;
                    }
                }
            }
        }
    }
    found
}

impl Search {
    /// Keeps `m` as the best or the rival. Two matches are the same motion when they put every
    /// point of `b` within `3·tol` of each other.
    fn offer(&mut self, m: Match, b: &[Vector3<f64>], tol: f64, rules: &Rules) {
        let same_motion = |x: &Match, y: &Match| {
            b.iter()
                .all(|q| rules.dist(&x.transform.apply(q), &y.transform.apply(q)) <= 3.0 * tol)
        };
        match &self.best {
            None => self.best = Some(m),
            Some(best) if same_motion(best, &m) => {
                if better(&m, best) {
                    self.best = Some(m);
                }
            }
            Some(best) if better(&m, best) => self.rival = self.best.replace(m),
            Some(_) => {
                if self.rival.as_ref().is_none_or(|r| better(&m, r)) {
                    self.rival = Some(m);
                }
            }
        }
    }
}

fn better(m: &Match, than: &Match) -> bool {
    m.pairs.len() > than.pairs.len() || (m.pairs.len() == than.pairs.len() && m.rmse < than.rmse)
}

fn sorted_pairs(a: &[Vector3<f64>], rules: &Rules) -> Vec<(f64, usize, usize)> {
    let mut v: Vec<(f64, usize, usize)> = (0..a.len())
        .flat_map(|i| (i + 1..a.len()).map(move |j| (i, j)))
        .map(|(i, j)| (rules.dist(&a[i], &a[j]), i, j))
        .collect();
    v.sort_by(|x, y| x.0.total_cmp(&y.0));
    v
}

/// Transform from a seed triangle, then every `b` target that lands within `tol` of its nearest
/// `a` target (one-to-one), refit on those.
fn score(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    seed: &[(usize, usize)],
    tol: f64,
    rules: &Rules,
) -> Option<Match> {
    let fit = |pairs: &[(usize, usize)]| {
        let from: Vec<_> = pairs.iter().map(|p| b[p.1]).collect();
        let to: Vec<_> = pairs.iter().map(|p| a[p.0]).collect();
        rules.fit(&from, &to)
    };
    let mut t = fit(seed)?;
    let mut pairs = Vec::new();
    for _ in 0..2 {
        pairs = inliers(a, b, &t, tol, rules);
        if pairs.len() < 3 {
            return None;
        }
        t = fit(&pairs)?;
    }
    let res: Vec<f64> = pairs
        .iter()
        .map(|p| rules.dist(&a[p.0], &t.apply(&b[p.1])))
        .collect();
    Some(Match {
        rmse: (res.iter().map(|r| r * r).sum::<f64>() / res.len() as f64).sqrt(),
        pairs,
        transform: t,
    })
}

fn inliers(
    a: &[Vector3<f64>],
    b: &[Vector3<f64>],
    t: &Similarity,
    tol: f64,
    rules: &Rules,
) -> Vec<(usize, usize)> {
    let mut cand: Vec<(f64, usize, usize)> = Vec::new();
    for (j, q) in b.iter().enumerate() {
        let q = t.apply(q);
        for (i, p) in a.iter().enumerate() {
            let e = rules.dist(p, &q);
            if e <= tol && (rules.same)(i, j) {
                cand.push((e, i, j));
            }
        }
    }
    let mut out: Vec<(usize, usize)> = crate::geometry::nearest_pairs(cand, a.len(), b.len())
        .into_iter()
        .map(|(i, j, _)| (i, j))
        .collect();
    out.sort_unstable();
    out
}

/// One target seen from one scan: `(scan, global target id, position in the scan's frame)`.
pub type Tie = (usize, usize, Vector3<f64>);

/// Least squares over all ties: minimises Σ |T_s(p) − X_t|² over the transforms of every scan
/// but `fixed` and the target positions X, by alternating the two closed-form subproblems
/// (mean of the transformed observations; Kabsch per scan) until the cost stops falling.
pub(crate) fn adjust(
    ties: &[Tie],
    transforms: &mut [Similarity],
    fixed: usize,
    targets: usize,
) -> Vec<Vector3<f64>> {
    let mut x = vec![Vector3::zeros(); targets];
    let mut last = f64::INFINITY;
    for _ in 0..200 {
        let mut sum = vec![(Vector3::zeros(), 0usize); targets];
        for (s, t, p) in ties {
            sum[*t].0 += transforms[*s].apply(p);
            sum[*t].1 += 1;
        }
        for (xt, (s, n)) in x.iter_mut().zip(&sum) {
            if *n > 0 {
                *xt = s / *n as f64;
            }
        }
        for (s, tr) in transforms
            .iter_mut()
            .enumerate()
            .filter(|(s, _)| *s != fixed)
        {
            let own: Vec<&Tie> = ties.iter().filter(|t| t.0 == s).collect();
            let from: Vec<_> = own.iter().map(|t| t.2).collect();
            let to: Vec<_> = own.iter().map(|t| x[t.1]).collect();
            if let Some(f) = rigid::fit(&from, &to, false) {
                *tr = f;
            }
        }
        let cost: f64 = ties
            .iter()
            .map(|(s, t, p)| (transforms[*s].apply(p) - x[*t]).norm_squared())
            .sum();
        if last - cost <= 1e-14 * (1.0 + cost) {
            break;
        }
        last = cost;
    }
    x
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Rotation3, Unit};

    fn layout() -> Vec<Vector3<f64>> {
        vec![
            Vector3::new(0.0, 0.0, 1.2),
            Vector3::new(8.1, 1.3, 1.0),
            Vector3::new(3.2, 9.7, 1.6),
            Vector3::new(-6.4, 4.1, 0.9),
            Vector3::new(-2.2, -7.5, 1.4),
            Vector3::new(5.5, -5.9, 1.1),
        ]
    }

    #[test]
    fn matches_a_rotated_subset_with_a_spurious_target() {
        let a = layout();
        let t = Similarity {
            rotation: *Rotation3::from_axis_angle(
                &Unit::new_normalize(Vector3::new(0.02, 0.01, 1.0)),
                2.8,
            )
            .matrix(),
            translation: Vector3::new(12.0, -3.0, 0.4),
            scale: 1.0,
        };
        let inv = Similarity {
            rotation: t.rotation.transpose(),
            translation: -(t.rotation.transpose() * t.translation),
            scale: 1.0,
        };
        // Scan b sees targets 1..5 (shuffled) plus a false detection.
        let mut b: Vec<Vector3<f64>> = [4, 1, 3, 2, 5].iter().map(|&i| inv.apply(&a[i])).collect();
        b.push(Vector3::new(1.0, 1.0, 1.0));
        let m = constellation(&a, &b, 0.01).unwrap();
        assert_eq!(m.pairs, vec![(1, 1), (2, 3), (3, 2), (4, 0), (5, 4)]);
        assert!((m.transform.rotation - t.rotation).norm() < 1e-9);
        assert!(m.rmse < 1e-9);
    }

    #[test]
    fn adjustment_spreads_the_error_over_all_ties() {
        let x = layout();
        let truth = Similarity {
            rotation: *Rotation3::from_euler_angles(0.0, 0.0, 0.7).matrix(),
            translation: Vector3::new(3.0, 1.0, 0.0),
            scale: 1.0,
        };
        let inv = Similarity {
            rotation: truth.rotation.transpose(),
            translation: -(truth.rotation.transpose() * truth.translation),
            scale: 1.0,
        };
        let mut ties: Vec<Tie> = (0..6).map(|t| (0, t, x[t])).collect();
        ties.extend((0..6).map(|t| (1, t, inv.apply(&x[t]))));
        let mut tr = vec![Similarity::default(); 2];
        adjust(&ties, &mut tr, 0, 6);
        assert!(
            (tr[1].rotation - truth.rotation).norm() < 1e-7,
            "{}",
            (tr[1].rotation - truth.rotation).norm()
        );
        assert!((tr[1].translation - truth.translation).norm() < 1e-6);
    }
}
