//! Tree matching across campaigns: a one-to-one optimal assignment (Kuhn–Munkres, per group of
//! trees that could be the same) on stem position after co-registration, with a cost that
//! knows trees grow; then every tree's fate.
use nalgebra::Vector3;
use pathfinding::prelude::{Matrix, kuhn_munkres};
use serde::{Deserialize, Serialize};

use super::{ChangeParams, Epoch};
use crate::pipeline::register::icp::inverse;
use crate::pipeline::register::rigid::Similarity;

/// What became of a tree between the campaigns.
#[derive(Clone, Copy, Debug, Default, Serialize, Deserialize, PartialEq, Eq)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
#[serde(rename_all = "snake_case")]
pub enum Fate {
    /// Measured in both.
    Survivor,
    /// Gone from the later campaign with no stump, or standing dead (its stem measured, its
    /// crown gone).
    Died,
    /// A stump stands where its stem stood.
    Felled,
    /// New in the later campaign.
    Ingrowth,
    /// Cannot be told: two candidates within the tolerance, or a new tree too large to have
    /// grown in.
    #[default]
    Ambiguous,
}

impl Fate {
    /// Its name in the outputs.
    pub fn as_str(&self) -> &'static str {
        match self {
            Fate::Survivor => "survivor",
            Fate::Died => "died",
            Fate::Felled => "felled",
            Fate::Ingrowth => "ingrowth",
            Fate::Ambiguous => "ambiguous",
        }
    }
}

/// A tree of either campaign and what became of it.
#[derive(Clone, Debug)]
pub struct Pairing {
    /// Index of the tree in the earlier campaign.
    pub from: Option<usize>,
    /// Index of the tree in the later campaign.
    pub to: Option<usize>,
    /// Its fate.
    pub fate: Fate,
    /// Distance of the pair after co-registration (m).
    pub distance_m: Option<f64>,
    /// Why this fate.
    pub reason: String,
}

/// Matches the trees of `to` (under `to_from`, into `from`'s frame) to those of `from`, one to
/// one at least total cost, and gives every tree of either its fate.
pub fn assign(
    from: &Epoch,
    to: &Epoch,
    to_from: &Similarity,
    years: Option<f64>,
    p: &ChangeParams,
) -> Vec<Pairing> {
    let a: Vec<Vector3<f64>> = from.trees.iter().map(|t| at(&t.row)).collect();
    let b: Vec<Vector3<f64>> = to
        .trees
        .iter()
        .map(|t| to_from.apply(&at(&t.row)))
        .collect();
    let cost = |i: usize, j: usize| {
        pair_cost(
            &a[i],
            &b[j],
            from.trees[i].row.dbh_cm,
            to.trees[j].row.dbh_cm,
            years,
            p,
        )
    };
    let near = |i: usize, j: usize| cost(i, j).map(|_| (a[i] - b[j]).xy().norm());
    let matched = optimal(a.len(), b.len(), &cost);
    let mut out = Vec::new();
    let mut seen_b = vec![false; b.len()];
    for (i, m) in matched.iter().enumerate() {
        match *m {
            Some(j) => {
                seen_b[j] = true;
                let d = (a[i] - b[j]).xy().norm();
                out.push(survivor(from, to, i, j, d, &near, p));
            }
            None => out.push(lost(from, to, i, to_from, p)),
        }
    }
    for (j, seen) in seen_b.iter().enumerate() {
        if !seen {
            out.push(new_tree(to, j, years, p));
        }
    }
    out
}

/// A tree's stem position (x, y, terrain height).
fn at(t: &crate::pipeline::output::TreeRow) -> Vector3<f64> {
    Vector3::new(t.x, t.y, t.z_ground)
}

/// The cost of taking `b` for `a` (m): their distance in plan plus the DBH's departure from
/// typical growth; `None` when they cannot be the same tree (too far, shrunk, grown too fast).
fn pair_cost(
    a: &Vector3<f64>,
    b: &Vector3<f64>,
    da: Option<f64>,
    db: Option<f64>,
    years: Option<f64>,
    p: &ChangeParams,
) -> Option<f64> {
    let d = (a - b).xy().norm();
    if d > p.match_radius_m {
        return None;
    }
    let (Some(da), Some(db)) = (da, db) else {
        return Some(d);
    };
    let gain = db - da;
    let y = years.unwrap_or(0.0);
    let unbounded = years.is_none();
    if gain < -p.max_shrink_cm || (!unbounded && gain > p.max_gain_cm(y)) {
        return None;
    }
    Some(d + p.dbh_cost_m_per_cm * (gain - p.typical_growth_cm_yr * y).abs())
}

/// Integer weights of the assignment: micrometres of cost.
const WEIGHT_PER_M: f64 = 1e6;

/// The one-to-one assignment of `na` to `nb` trees at least total cost, each group of trees
/// linked by possible pairs solved on its own; `None` for a tree of `a` left unmatched.
fn optimal(na: usize, nb: usize, cost: &dyn Fn(usize, usize) -> Option<f64>) -> Vec<Option<usize>> {
    let mut groups = Groups::new(na + nb);
    let mut worst: f64 = 0.0;
    for i in 0..na {
        for j in 0..nb {
            if let Some(c) = cost(i, j) {
                groups.join(i, na + j);
                worst = worst.max(c);
            }
        }
    }
    let mut out = vec![None; na];
    for members in groups.sets() {
        let (ga, gb): (Vec<usize>, Vec<usize>) = {
            let ga: Vec<usize> = members.iter().copied().filter(|&k| k < na).collect();
            let gb: Vec<usize> = members
                .iter()
                .filter(|&&k| k >= na)
                .map(|k| k - na)
                .collect();
            (ga, gb)
        };
        if ga.is_empty() || gb.is_empty() {
            continue;
        }
        for (k, j) in solve(&ga, &gb, cost, worst + 1.0).into_iter().enumerate() {
            out[ga[k]] = j.map(|j| gb[j]);
        }
    }
    out
}

/// Kuhn–Munkres on one group: rows are its `a` trees then one "unmatched" row per `b` tree,
/// columns its `b` trees then one "unmatched" column per `a` tree; leaving a tree unmatched
/// costs `leave`, more than any possible pair.
fn solve(
    ga: &[usize],
    gb: &[usize],
    cost: &dyn Fn(usize, usize) -> Option<f64>,
    leave: f64,
) -> Vec<Option<usize>> {
    let (na, nb) = (ga.len(), gb.len());
    let n = na + nb;
    let never = -(leave * WEIGHT_PER_M * n as f64 * 4.0) as i64;
    let w = |c: f64| -(c * WEIGHT_PER_M).round() as i64;
    let weights = Matrix::from_fn(n, n, |(r, c)| match (r < na, c < nb) {
        (true, true) => cost(ga[r], gb[c]).map_or(never, w),
        (true, false) => {
            if c - nb == r {
                w(leave)
            } else {
                never
            }
        }
        (false, true) => {
            if r - na == c {
                w(leave)
            } else {
                never
            }
        }
        (false, false) => 0,
    });
    let (_, rows) = kuhn_munkres(&weights);
    (0..na)
        .map(|r| {
            let c = rows[r];
            (c < nb && cost(ga[r], gb[c]).is_some()).then_some(c)
        })
        .collect()
}

/// Union–find over the trees of both campaigns.
struct Groups(Vec<usize>);

impl Groups {
    fn new(n: usize) -> Groups {
        Groups((0..n).collect())
    }

    fn root(&mut self, mut k: usize) -> usize {
        while self.0[k] != k {
            self.0[k] = self.0[self.0[k]];
            k = self.0[k];
        }
        k
    }

    fn join(&mut self, x: usize, y: usize) {
        let (rx, ry) = (self.root(x), self.root(y));
        self.0[rx] = ry;
    }

    /// The members of each group, in index order.
    fn sets(&mut self) -> Vec<Vec<usize>> {
        let mut by_root: std::collections::BTreeMap<usize, Vec<usize>> = Default::default();
        for k in 0..self.0.len() {
            let r = self.root(k);
            by_root.entry(r).or_default().push(k);
        }
        by_root.into_values().collect()
    }
}

/// A matched pair: a survivor, standing dead when its height collapsed, ambiguous when
/// another candidate lies within `ambiguity_m` of the match's distance (`near`: the distance
/// of a possible pair).
fn survivor(
    from: &Epoch,
    to: &Epoch,
    i: usize,
    j: usize,
    d: f64,
    near: &dyn Fn(usize, usize) -> Option<f64>,
    p: &ChangeParams,
) -> Pairing {
    let (ta, tb) = (&from.trees[i].row, &to.trees[j].row);
    let close = |i2: usize, j2: usize| near(i2, j2).is_some_and(|d2| d2 <= d + p.ambiguity_m);
    let rival_b = (0..to.trees.len()).find(|&j2| j2 != j && close(i, j2));
    let rival_a = (0..from.trees.len()).find(|&i2| i2 != i && close(i2, j));
    let pairing = |fate, reason: String| Pairing {
        from: Some(i),
        to: Some(j),
        fate,
        distance_m: Some(d),
        reason,
    };
    if let Some(k) = rival_b {
        return pairing(
            Fate::Ambiguous,
            format!(
                "tree {} of {} is as near as tree {}",
                to.trees[k].row.tree_id, to.label, tb.tree_id
            ),
        );
    }
    if let Some(k) = rival_a {
        return pairing(
            Fate::Ambiguous,
            format!(
                "tree {} of {} is as near as tree {}",
                from.trees[k].row.tree_id, from.label, ta.tree_id
            ),
        );
    }
    match (ta.height_m, tb.height_m) {
        (Some(ha), Some(hb)) if hb < p.dead_height_share * ha => pairing(
            Fate::Died,
            format!(
                "standing dead or broken: stem measured, height fell from {ha:.1} m to {hb:.1} m"
            ),
        ),
        _ => pairing(
            Fate::Survivor,
            format!("tree {} of {} at {d:.3} m", tb.tree_id, to.label),
        ),
    }
}

/// A tree of the earlier campaign with no match: felled when the later canopy height model
/// shows a stump where it stood, else died.
fn lost(from: &Epoch, to: &Epoch, i: usize, to_from: &Similarity, p: &ChangeParams) -> Pairing {
    let here = inverse(to_from).apply(&at(&from.trees[i].row));
    let (fate, reason) = match stump_height(to, &here, p) {
        Some(h) => (
            Fate::Felled,
            format!(
                "a stump {h:.2} m high stands where its stem stood in {}",
                to.label
            ),
        ),
        None => (
            Fate::Died,
            format!("absent from {}, no stump where it stood", to.label),
        ),
    };
    Pairing {
        from: Some(i),
        to: None,
        fate,
        distance_m: None,
        reason,
    }
}

/// The tallest canopy height within `stump_search_m` of `at` (the later campaign's frame)
/// when it is stump-high.
fn stump_height(e: &Epoch, at: &Vector3<f64>, p: &ChangeParams) -> Option<f64> {
    let chm = e.chm.as_ref()?;
    let o = e.summary.origin;
    let (x, y) = ((at.x - o[0]) as f32, (at.y - o[1]) as f32);
    let r = p.stump_search_m as f32;
    let (i0, j0) = chm.index(x - r, y - r);
    let (i1, j1) = chm.index(x + r, y + r);
    let mut top = f64::NEG_INFINITY;
    for j in j0..=j1 {
        for i in i0..=i1 {
            let (cx, cy) = chm.center(i, j);
            let v = chm.get(i, j);
            if v.is_finite() && (cx - x).hypot(cy - y) <= r + chm.cell / 2.0 {
                top = top.max(v as f64);
            }
        }
    }
    (top >= p.stump_min_m && top <= p.stump_max_m).then_some(top)
}

/// A tree of the later campaign with no match: ingrowth, unless too large to have grown past
/// the threshold over the interval (missed by the earlier campaign).
fn new_tree(to: &Epoch, j: usize, years: Option<f64>, p: &ChangeParams) -> Pairing {
    let t = &to.trees[j].row;
    let limit = years.map(|y| p.dbh_threshold_cm + p.max_gain_cm(y));
    let (fate, reason) = match (t.dbh_cm, limit) {
        (Some(d), Some(l)) if d > l => (
            Fate::Ambiguous,
            format!(
                "new tree of {d:.1} cm, larger than ingrowth can be ({l:.1} cm): missed by the earlier campaign?"
            ),
        ),
        _ => (Fate::Ingrowth, format!("new in {}", to.label)),
    };
    Pairing {
        from: None,
        to: Some(j),
        fate,
        distance_m: None,
        reason,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_assignment_is_optimal_not_greedy() {
        // Greedy takes a0–b0 (the cheapest pair) and leaves a1 alone; the optimum matches both.
        let cost = |i: usize, j: usize| match (i, j) {
            (0, 0) => Some(0.30),
            (0, 1) => Some(0.40),
            (1, 0) => Some(0.35),
            _ => None,
        };
        assert_eq!(optimal(2, 2, &cost), vec![Some(1), Some(0)]);
        // A tree with no possible partner stays unmatched; separate groups are solved apart.
        let apart = |i: usize, j: usize| (i == j && i != 1).then_some(0.1);
        assert_eq!(optimal(3, 3, &apart), vec![Some(0), None, Some(2)]);
    }

    #[test]
    fn the_cost_knows_trees_grow() {
        let p = ChangeParams::default();
        let (a, b) = (Vector3::zeros(), Vector3::new(0.1, 0.0, 0.0));
        let c = |db: f64| pair_cost(&a, &b, Some(30.0), Some(db), Some(5.0), &p);
        // Typical growth (2.5 cm over 5 years) costs the distance alone; shrinking beyond the
        // error or growing beyond the fastest rate is no pair.
        assert!(c(32.5).is_some_and(|v| (v - 0.1).abs() < 1e-12));
        assert!(c(30.0).is_some_and(|v| v > 0.1));
        assert!(c(28.0).is_none());
        assert!(c(30.0 + p.max_gain_cm(5.0) + 0.1).is_none());
    }
}
