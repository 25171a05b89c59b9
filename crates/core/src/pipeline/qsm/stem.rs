//! Stem following: each node's continuation (its main child), and the stem's own line from
//! the base up, across whorls and occlusions, so that the stem does not walk out along a
//! crown branch.
use nalgebra::Vector3;

use super::QsmParams;
use super::skeleton::{Node, parents_first};
use crate::geometry::graph::NONE;

/// Each node's continuation: the child with the most points above it, discounted by the
/// squared cosine of its turn, so that a heavy side branch (or a foliage clump) does not take
/// over the stem at a whorl. Directions span several nodes: a fork's own centroid sits
/// between stem and branch and would bend any one-step direction toward the branch.
pub(super) fn choose_main(mut nodes: Vec<Node>, params: &QsmParams) -> Vec<Node> {
    let back = |mut i: usize, k: usize| {
        for _ in 0..k {
            if nodes[i].parent == NONE {
                break;
            }
            i = nodes[i].parent as usize;
        }
        i
    };
    let mut best: Vec<(f64, u32)> = vec![(f64::NEG_INFINITY, NONE); nodes.len()];
    for i in 0..nodes.len() {
        let p = nodes[i].parent;
        if p == NONE {
            continue;
        }
        let a = back(p as usize, params.turn_reach);
        let b = back(a, params.turn_reach);
        let incoming = if a == b {
            Vector3::z()
        } else {
            nodes[a].centre - nodes[b].centre
        };
        let out = nodes[i].centre - nodes[a].centre;
        let cos = if incoming.norm() > 1e-9 && out.norm() > 1e-9 {
            incoming.normalize().dot(&out.normalize()).max(0.1)
        } else {
            1.0
        };
        let score = nodes[i].weight as f64 * cos * cos;
        if score > best[p as usize].0 {
            best[p as usize] = (score, i as u32);
        }
    }
    for (n, b) in nodes.iter_mut().zip(best) {
        n.main_child = b.1;
    }
    follow_stem(&mut nodes, params);
    parents_first(nodes)
}

/// The stem continues only upward and straight: from the base, each stem node's continuation
/// is the next node on the stem's own line (`on_line`: across whorls and occlusions, whatever
/// node the graph hangs it from); where none lies on it (the first shells, a fork, a bend),
/// the heaviest child whose subtree comes back within `stem_max_turn_deg` of the stem's own
/// recent axis within `stem_lookahead` shells — at a whorl the first node back on the axis is
/// re-attached to the stem directly and the pieces beside it stay a branch; else the seen
/// stem ends there and its children are branches. Without this the heaviest-subtree rule walks
/// the stem out along a crown branch (stems longer than the tree).
fn follow_stem(nodes: &mut [Node], p: &QsmParams) {
    let Some(mut i) = stem_root(nodes) else {
        return;
    };
    let mut children = children_of(nodes);
    let heaviest = |nodes: &[Node], children: &[Vec<usize>], k: usize| {
        children[k]
            .iter()
            .copied()
            .max_by_key(|&c| (nodes[c].weight, usize::MAX - c))
    };
    let min_cos = p.stem_max_turn_deg.to_radians().cos();
    let mut chain = vec![i];
    loop {
        let from = chain[chain.len().saturating_sub(2 * p.turn_reach + 1)];
        let stem_axis = if from == i {
            Vector3::z()
        } else {
            (nodes[i].centre - nodes[from].centre).normalize()
        };
        let reach = nodes[chain[chain.len().saturating_sub(p.turn_reach + 1)]].centre;
        let on_axis = |k: usize| {
            let d = nodes[k].centre - reach;
            d.norm() > 1e-9 && {
                let d = d.normalize();
                d.dot(&stem_axis) >= min_cos && d.z >= min_cos
            }
        };
        // Per child: the first node of its heaviest line back on the axis, scored by the
        // child's weight discounted by that node's distance beside the stem's axis line, in
        // stem radii: at a whorl the leader and a branch base both lie within the turn limit,
        // the leader on the line and the branch a radius or more off it.
        let scale = nodes[i].radius.max(p.stem_min_radius_m);
        let score = |c: usize, k: usize| {
            let off = nodes[k].centre - nodes[i].centre;
            let beside = (off - stem_axis * off.dot(&stem_axis)).norm() / scale;
            nodes[c].weight as f64 / (1.0 + beside * beside)
        };
        let next = children[i]
            .iter()
            .filter_map(|&c| {
                let mut k = c;
                for _ in 0..=p.stem_lookahead {
                    if on_axis(k) {
                        return Some((score(c, k), c, k));
                    }
                    k = heaviest(nodes, &children, k)?;
                }
                None
            })
            .max_by(|a, b| a.0.total_cmp(&b.0).then(b.1.cmp(&a.1)))
            .map(|(_, _, k)| k);
        let Some(k) = on_line(nodes, &chain, p).or(next) else {
            nodes[i].main_child = NONE;
            break;
        };
        reattach(nodes, &mut children, k, i);
        nodes[i].main_child = k as u32;
        chain.push(k);
        i = k;
    }
}

/// Each node's children.
fn children_of(nodes: &[Node]) -> Vec<Vec<usize>> {
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); nodes.len()];
    for (k, n) in nodes.iter().enumerate() {
        if n.parent != NONE {
            children[n.parent as usize].push(k);
        }
    }
    children
}

/// Hangs node `k` from stem node `i`: a node found past a whorl or across a gap hangs from
/// another node, which loses it as a child (and as its continuation).
fn reattach(nodes: &mut [Node], children: &mut [Vec<usize>], k: usize, i: usize) {
    if nodes[k].parent != i as u32 {
        if nodes[k].parent != NONE {
            let old = nodes[k].parent as usize;
            children[old].retain(|&x| x != k);
            if nodes[old].main_child == k as u32 {
                nodes[old].main_child = NONE;
            }
        }
        nodes[k].parent = i as u32;
        children[i].push(k);
    }
}

/// The root node the stem grows from: the heaviest root (the first of equals).
pub(super) fn stem_root(nodes: &[Node]) -> Option<usize> {
    (0..nodes.len())
        .filter(|&i| nodes[i].parent == NONE)
        .max_by_key(|&i| (nodes[i].weight, usize::MAX - i))
}

/// The next node up the stem's own line: the stem's recent centres (`line_nodes` of them)
/// give a line, and the node of the lowest shell above the top, within `stem_gap_m` along
/// it and inside the stem's cross-section beside it, continues the stem, whatever the graph
/// says: at a whorl the graph hangs the leader from a piece that joins the ring with the
/// branch bases (its centre beside the stem), and past an occlusion it reaches the leader only
/// through a branch. Nodes of the chain itself are not candidates (that would close a loop).
fn on_line(nodes: &[Node], chain: &[usize], p: &QsmParams) -> Option<usize> {
    let i = *chain.last()?;
    let recent = &chain[chain.len().saturating_sub(p.line_nodes)..];
    let mean = |ids: &[usize]| {
        ids.iter().map(|&k| nodes[k].centre).sum::<Vector3<f64>>() / ids.len().max(1) as f64
    };
    // Too short a chain for a line (at the base, where the root's shell may hold a shrub or
    // a buttress): the graph's own continuation leads.
    if recent.len() < p.line_nodes / 2 {
        return None;
    }
    let (lower, upper) = recent.split_at(recent.len() / 2);
    let dir = {
        let d = mean(upper) - mean(lower);
        let min_cos = p.stem_max_turn_deg.to_radians().cos();
        if d.norm() > 1e-9 && d.normalize().z >= min_cos {
            d.normalize()
        } else {
            Vector3::z()
        }
    };
    // The line through the upper half's mean, read at the top node's height along it.
    let through = mean(upper);
    let top = through + dir * (nodes[i].centre - through).dot(&dir);
    let mut radii: Vec<f64> = recent.iter().map(|&k| nodes[k].radius).collect();
    radii.sort_by(f64::total_cmp);
    let r = radii[radii.len() / 2];
    let tol = (p.line_tolerance * r).max(p.line_min_tolerance_m);
    let in_chain: std::collections::HashSet<usize> = chain.iter().copied().collect();
    let shells = |k: usize| (nodes[k].bin - nodes[i].bin) as f64;
    (0..nodes.len())
        .filter(|&k| nodes[k].bin > nodes[i].bin && !in_chain.contains(&k))
        .filter_map(|k| {
            let d = nodes[k].centre - top;
            let along = d.dot(&dir);
            let beside = (d - dir * along).norm() / (tol + p.line_spread * along);
            // The lowest shell up the line, a node on it preferred to one at its edge.
            (along > 0.0 && along <= p.stem_gap_m && beside <= 1.0)
                .then(|| (shells(k) + p.line_edge_shells * beside * beside, k))
        })
        .min_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)))
        .map(|t| t.1)
}
