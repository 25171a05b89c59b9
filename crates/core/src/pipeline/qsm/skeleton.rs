//! The skeleton: the tree's patch graph (bridged across occlusions), its geodesic shells
//! split into connected pieces (the nodes, each hung from the piece its shortest paths come
//! from), and the node-tree edits that keep parents before children (merging split sections,
//! pruning foliage, weighing subtrees).
use nalgebra::Vector3;

use super::QsmParams;
use crate::geometry::graph::{self, NONE, find};
use crate::geometry::{Index, Shape};

/// A patch graph: per patch, its linked patches and the link lengths.
pub(super) type Adjacency = Vec<Vec<(u32, f32)>>;

/// A skeleton node: the points of one connected piece of one geodesic shell.
pub(super) struct Node {
    pub(super) parent: u32,
    pub(super) points: Vec<u32>,
    pub(super) centre: Vector3<f64>,
    pub(super) radius: f64,
    pub(super) fitted: bool,
    pub(super) weight: usize,
    /// Wood points in the subtree.
    pub(super) wood: usize,
    pub(super) main_child: u32,
    /// Geodesic shell index.
    pub(super) bin: i64,
}

/// The graph of the tree's patches (`centres`, their points `members`): patches linked within
/// `link_patches` edges and to their nearest within `max_gap_m`, then the cut-off pieces that
/// look like wood bridged back. Returns the graph, each patch's piece and the tree's piece:
/// the largest connected piece that reaches the stem, so that a stray patch below the base (a
/// ground remnant, a root, noise) does not become the root of a one-node model.
pub(super) fn tree_graph(
    centres: &[[f32; 3]],
    members: &[Vec<u32>],
    wood: &[bool],
    stem_xy: Option<[f64; 2]>,
    p: &QsmParams,
) -> Option<(Adjacency, Vec<u32>, u32)> {
    let index = Index::new(centres)?;
    let adj = graph::neighbours(
        centres,
        &index,
        (p.link_patches * p.patch_m) as f32,
        p.bridge_neighbours,
        p.max_gap_m as f32,
    );
    let (piece, sizes) = graph::components(&adj);
    let tree = (0..centres.len())
        .filter(|&i| near_stem(&centres[i], stem_xy))
        .map(|i| piece[i])
        .max_by_key(|&c| (sizes[c as usize], u32::MAX - c))?;
    let mut adj = adj;
    graph::bridge(
        centres,
        &mut adj,
        &piece,
        tree,
        p.bridge_gap_m as f32,
        p.bridge_min_rise as f32,
        |piece| {
            piece.len() >= p.bridge_min_patches
                && mostly_wood(piece, members, wood)
                && Shape::values_of(piece.iter().map(|&k| &centres[k as usize]))
                    .is_some_and(|v| v[1] < p.bridge_max_flatness * v[2])
        },
    );
    Some((adj, piece, tree))
}

/// The stem base: the lowest height of the tree's patches near the stem, and those within one
/// shell of it as the roots of the shortest paths.
pub(super) fn stem_base(
    centres: &[[f32; 3]],
    piece: &[u32],
    tree: u32,
    stem_xy: Option<[f64; 2]>,
    shell: f64,
) -> (f64, Vec<(u32, u32)>) {
    let base_patch = |i: usize| piece[i] == tree && near_stem(&centres[i], stem_xy);
    let zmin = (0..centres.len())
        .filter(|&i| base_patch(i))
        .map(|i| centres[i][2] as f64)
        .fold(f64::INFINITY, f64::min);
    let roots: Vec<(u32, u32)> = (0..centres.len())
        .filter(|&i| base_patch(i) && (centres[i][2] as f64) <= zmin + shell)
        .map(|i| (i as u32, 0))
        .collect();
    (zmin, roots)
}

/// Whether a patch centre is within 1 m of the stem position (everywhere when it is unknown).
fn near_stem(c: &[f32; 3], stem_xy: Option<[f64; 2]>) -> bool {
    stem_xy.is_none_or(|s| (c[0] as f64 - s[0]).hypot(c[1] as f64 - s[1]) < 1.0)
}

/// Whether most points of these patches are wood.
fn mostly_wood(patches: &[u32], members: &[Vec<u32>], wood: &[bool]) -> bool {
    let (mut all, mut w) = (0, 0);
    for &k in patches {
        all += members[k as usize].len();
        w += members[k as usize]
            .iter()
            .filter(|&&i| wood[i as usize])
            .count();
    }
    2 * w > all
}

/// Shells of geodesic distance `shell` split into connected pieces; a piece's parent is the
/// piece holding the predecessor of its nearest-to-base patch.
// Patch ids index several parallel arrays (bins, adjacency, paths, union-find).
#[allow(clippy::needless_range_loop)]
pub(super) fn skeleton(
    adj: &[Vec<(u32, f32)>],
    paths: &graph::Paths,
    members: &[Vec<u32>],
    shell: f64,
) -> Vec<Node> {
    let n = adj.len();
    let bin = shell_bins(paths, shell);
    let mut uf = join_shell_pieces(adj, &bin);
    // Nodes in order of their nearest patch's distance, so parents come before children.
    let (first, node_of_root) = nearest_patches(paths, &bin, &mut uf);
    let order = by_distance(&first);
    let mut rank = vec![0u32; first.len()];
    for (k, &i) in order.iter().enumerate() {
        rank[i] = k as u32;
    }
    let mut nodes: Vec<Node> = order
        .iter()
        .map(|&i| {
            let pred = paths.pred[first[i].1 as usize];
            let parent = if pred == NONE {
                NONE
            } else {
                rank[node_of_root[find(&mut uf, pred) as usize] as usize]
            };
            Node {
                parent,
                points: Vec::new(),
                centre: Vector3::zeros(),
                radius: 0.0,
                fitted: false,
                weight: 0,
                wood: 0,
                main_child: NONE,
                bin: bin[first[i].1 as usize],
            }
        })
        .collect();
    for u in 0..n {
        if bin[u] >= 0 {
            let k = rank[node_of_root[find(&mut uf, u as u32) as usize] as usize];
            nodes[k as usize].points.extend_from_slice(&members[u]);
        }
    }
    nodes
}

/// Each patch's geodesic shell index (−1 for patches the paths did not reach).
fn shell_bins(paths: &graph::Paths, shell: f64) -> Vec<i64> {
    paths
        .dist
        .iter()
        .map(|d| {
            if d.is_finite() {
                (*d as f64 / shell).floor() as i64
            } else {
                -1
            }
        })
        .collect()
}

/// A union-find over the patches that joins linked patches of the same shell: its roots are
/// the shells' connected pieces.
// Patch ids index the bins and the adjacency alike.
#[allow(clippy::needless_range_loop)]
fn join_shell_pieces(adj: &[Vec<(u32, f32)>], bin: &[i64]) -> Vec<u32> {
    let n = adj.len();
    let mut uf: Vec<u32> = (0..n as u32).collect();
    for u in 0..n {
        if bin[u] < 0 {
            continue;
        }
        for &(v, _) in &adj[u] {
            if bin[v as usize] == bin[u] {
                let (a, b) = (find(&mut uf, u as u32), find(&mut uf, v));
                if a != b {
                    uf[a.max(b) as usize] = a.min(b);
                }
            }
        }
    }
    uf
}

/// Per piece, its patch nearest to the base (distance, patch, union-find root), in the order
/// the pieces are met, and per union-find root the piece's index in that list.
// Patch ids index the bins, the distances and the union-find alike.
#[allow(clippy::needless_range_loop)]
fn nearest_patches(
    paths: &graph::Paths,
    bin: &[i64],
    uf: &mut [u32],
) -> (Vec<(f32, u32, u32)>, Vec<u32>) {
    let n = uf.len();
    let mut first: Vec<(f32, u32, u32)> = Vec::new();
    let mut node_of_root = vec![NONE; n];
    for u in 0..n {
        if bin[u] < 0 {
            continue;
        }
        let r = find(uf, u as u32) as usize;
        if node_of_root[r] == NONE {
            node_of_root[r] = first.len() as u32;
            first.push((paths.dist[u], u as u32, r as u32));
        } else {
            let k = node_of_root[r] as usize;
            if (paths.dist[u], u as u32) < (first[k].0, first[k].1) {
                first[k] = (paths.dist[u], u as u32, r as u32);
            }
        }
    }
    (first, node_of_root)
}

/// The pieces ordered by the distance of their nearest patch (then its id).
fn by_distance(first: &[(f32, u32, u32)]) -> Vec<usize> {
    let mut order: Vec<usize> = (0..first.len()).collect();
    order.sort_by(|&a, &b| {
        first[a]
            .0
            .total_cmp(&first[b].0)
            .then(first[a].1.cmp(&first[b].1))
    });
    order
}

/// Joins pieces of one shell that are one section seen in parts: occlusion can cut a stem's
/// ring into disconnected arcs, each of which would otherwise grow its own chain up the
/// stem. Their circle fits (each gathers the whole disc) then share a centre. Returns the
/// nodes re-ordered parents first, with subtree weights recomputed.
pub(super) fn merge_split_sections(mut nodes: Vec<Node>) -> Vec<Node> {
    let mut into: Vec<u32> = (0..nodes.len() as u32).collect();
    let mut by_bin: std::collections::BTreeMap<i64, Vec<usize>> = std::collections::BTreeMap::new();
    for (i, n) in nodes.iter().enumerate() {
        if n.fitted {
            by_bin.entry(n.bin).or_default().push(i);
        }
    }
    // Same shell, or the next one (the arcs of one ring can straddle a shell boundary).
    let bins: Vec<i64> = by_bin.keys().copied().collect();
    for b in bins {
        let mut ids = by_bin[&b].clone();
        let same = ids.len();
        ids.extend(by_bin.get(&(b + 1)).into_iter().flatten());
        for a in 0..same {
            let i = ids[a];
            for &j in &ids[a + 1..] {
                let (ri, rj) = (into[i] as usize, into[j] as usize);
                let linked = |x: usize, y: usize| {
                    nodes[y].parent != NONE
                        && into[nodes[y].parent as usize] as usize == into[x] as usize
                };
                if ri == rj || linked(i, j) || linked(j, i) {
                    continue;
                }
                let (ni, nj) = (&nodes[ri], &nodes[rj]);
                if (ni.centre - nj.centre).norm() < 0.5 * ni.radius.max(nj.radius) {
                    let (keep, gone) = if ni.points.len() >= nj.points.len() {
                        (ri, rj)
                    } else {
                        (rj, ri)
                    };
                    let moved = std::mem::take(&mut nodes[gone].points);
                    nodes[keep].points.extend(moved);
                    for v in into.iter_mut().filter(|v| **v as usize == gone) {
                        *v = keep as u32;
                    }
                }
            }
        }
    }
    // Parents through the merge map; a node merged into its own parent's group would loop.
    let kept: Vec<usize> = (0..nodes.len())
        .filter(|&i| into[i] as usize == i)
        .collect();
    let mut compact = vec![NONE; nodes.len()];
    for (k, &i) in kept.iter().enumerate() {
        compact[i] = k as u32;
    }
    let mut slots: Vec<Option<Node>> = nodes.into_iter().map(Some).collect();
    let out: Vec<Node> = kept
        .iter()
        .filter_map(|&i| {
            let mut node = slots[i].take()?;
            let p = node.parent;
            let p = if p == NONE { NONE } else { into[p as usize] };
            node.parent = if p == NONE || p as usize == i {
                NONE
            } else {
                compact[p as usize]
            };
            node.main_child = NONE;
            Some(node)
        })
        .collect();
    parents_first(out)
}

/// The nodes re-ordered depth first from the roots, so that parents precede children, with
/// parents and main children re-numbered and subtree weights recomputed.
pub(super) fn parents_first(nodes: Vec<Node>) -> Vec<Node> {
    let n = nodes.len();
    let mut children: Vec<Vec<usize>> = vec![Vec::new(); n];
    let mut roots = Vec::new();
    for (i, node) in nodes.iter().enumerate() {
        if node.parent == NONE {
            roots.push(i);
        } else {
            children[node.parent as usize].push(i);
        }
    }
    let mut order = Vec::with_capacity(n);
    let mut stack: Vec<usize> = roots.into_iter().rev().collect();
    while let Some(i) = stack.pop() {
        order.push(i);
        stack.extend(children[i].iter().rev());
    }
    let mut new_id = vec![NONE; n];
    for (k, &i) in order.iter().enumerate() {
        new_id[i] = k as u32;
    }
    let renumber = |x: u32| if x == NONE { NONE } else { new_id[x as usize] };
    let mut slots: Vec<Option<Node>> = nodes.into_iter().map(Some).collect();
    let mut out: Vec<Node> = order
        .iter()
        .filter_map(|&i| slots[i].take())
        .map(|mut node| {
            node.parent = renumber(node.parent);
            node.main_child = renumber(node.main_child);
            node.weight = 0;
            node
        })
        .collect();
    for i in (0..out.len()).rev() {
        out[i].weight += out[i].points.len();
        let p = out[i].parent;
        if p != NONE {
            let w = out[i].weight;
            out[p as usize].weight += w;
        }
    }
    out
}

/// Subtree point and wood counts. Parents precede children in `nodes`, so one reverse pass
/// sums them.
pub(super) fn weigh(nodes: &mut [Node], wood: &[bool]) {
    for i in (0..nodes.len()).rev() {
        nodes[i].weight += nodes[i].points.len();
        nodes[i].wood += nodes[i]
            .points
            .iter()
            .filter(|&&k| wood[k as usize])
            .count();
        let p = nodes[i].parent;
        if p != NONE {
            let (w, d) = (nodes[i].weight, nodes[i].wood);
            nodes[p as usize].weight += w;
            nodes[p as usize].wood += d;
        }
    }
}

/// Drops nodes that are foliage themselves and carry mostly foliage above them (their
/// subtrees go with them, so parents still precede children). A node of bark under a leafy
/// crown stays: in a broadleaf or a handheld scan the whole tree is mostly foliage, and the
/// stem must not go with it.
pub(super) fn prune_foliage(nodes: Vec<Node>, wood: &[bool], min_wood: usize) -> Vec<Node> {
    let mut new_id = vec![NONE; nodes.len()];
    let mut out: Vec<Node> = Vec::with_capacity(nodes.len());
    for (i, mut n) in nodes.into_iter().enumerate() {
        let parent_kept = n.parent == NONE || new_id[n.parent as usize] != NONE;
        let own_wood = n.points.iter().filter(|&&k| wood[k as usize]).count();
        let foliage = 2 * n.wood < n.weight && 2 * own_wood < n.points.len() && own_wood < min_wood;
        if !parent_kept || foliage {
            continue;
        }
        n.parent = if n.parent == NONE {
            NONE
        } else {
            new_id[n.parent as usize]
        };
        new_id[i] = out.len() as u32;
        out.push(n);
    }
    out
}

/// Local axis: from the parent's centre to the main child's (one-sided at the ends). Longer
/// reaches smooth the stem but bend the axes of short, curved branches.
pub(super) fn axis(nodes: &[Node], i: usize) -> Vector3<f64> {
    let n = &nodes[i];
    let back = if n.parent == NONE {
        n.centre
    } else {
        nodes[n.parent as usize].centre
    };
    let ahead = if n.main_child == NONE {
        n.centre
    } else {
        nodes[n.main_child as usize].centre
    };
    let d = ahead - back;
    if d.norm() > 1e-9 {
        d.normalize()
    } else {
        Vector3::z()
    }
}
