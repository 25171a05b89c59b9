//! Neighbourhood graphs over point samples and multi-source shortest paths (Dijkstra): the
//! geodesic distance along a tree's surface that segmentation and QSM both rest on.
use std::cmp::Ordering;
use std::collections::BinaryHeap;

use rayon::prelude::*;

use super::index::Index;

pub const NONE: u32 = u32::MAX;

/// Edges of each sample: every sample within `radius`, plus its `k` nearest within `max_gap`
/// (these bridge small occlusion gaps). Weights are Euclidean distances.
pub(crate) fn neighbours(
    points: &[[f32; 3]],
    index: &Index,
    radius: f32,
    k: usize,
    max_gap: f32,
) -> Vec<Vec<(u32, f32)>> {
    points
        .par_iter()
        .enumerate()
        .map(|(i, q)| {
            let mut e: Vec<(u32, f32)> = index
                .within(q, radius)
                .into_iter()
                .filter(|&j| j as usize != i)
                .map(|j| (j, dist(q, &points[j as usize])))
                .collect();
            // With k neighbours inside the radius already, the k nearest add nothing.
            let bridges = if e.len() >= k {
                Vec::new()
            } else {
                index.knn(q, k + 1)
            };
            for (j, d2) in bridges {
                let d = d2.sqrt();
                if j as usize != i && d <= max_gap && d > radius {
                    e.push((j, d));
                }
            }
            e.sort_unstable_by_key(|x| x.0);
            e.dedup_by_key(|x| x.0);
            e
        })
        .collect()
}

fn dist(a: &[f32; 3], b: &[f32; 3]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
}

/// The union-find root of `x` in `parent`, halving the path on the way.
pub(crate) fn find(parent: &mut [u32], mut x: u32) -> u32 {
    while parent[x as usize] != x {
        parent[x as usize] = parent[parent[x as usize] as usize];
        x = parent[x as usize];
    }
    x
}

/// Connected component of each node (labels 0.., in order of each component's lowest node)
/// and the size of each component.
pub(crate) fn components(adj: &[Vec<(u32, f32)>]) -> (Vec<u32>, Vec<usize>) {
    let mut label = vec![NONE; adj.len()];
    let mut sizes = Vec::new();
    let mut stack = Vec::new();
    for s in 0..adj.len() {
        if label[s] != NONE {
            continue;
        }
        let c = sizes.len() as u32;
        let mut size = 0;
        label[s] = c;
        stack.push(s as u32);
        while let Some(u) = stack.pop() {
            size += 1;
            for &(v, _) in &adj[u as usize] {
                if label[v as usize] == NONE {
                    label[v as usize] = c;
                    stack.push(v);
                }
            }
        }
        sizes.push(size);
    }
    (label, sizes)
}

/// Joins to component `main` the pieces cut off from it by gaps up to `max_gap`: each round,
/// every other piece that `eligible` accepts (given its samples) whose nearest sample to `main`
/// lies within `max_gap`, and above it by at least `min_rise` of the gap, gets one edge there
/// (both ways, its length the gap) and joins `main`, so pieces
/// reached only through pieces that joined come in the next round. Occlusion cuts a tree's
/// upper stem into such pieces (lower whorls hide it from every station), and the graph's
/// own links bridge only small gaps. Returns which samples are now in `main`.
pub(crate) fn bridge(
    points: &[[f32; 3]],
    adj: &mut [Vec<(u32, f32)>],
    label: &[u32],
    main: u32,
    max_gap: f32,
    min_rise: f32,
    eligible: impl Fn(&[u32]) -> bool + Sync,
) -> Vec<bool> {
    let mut joined: Vec<bool> = label.iter().map(|&l| l == main).collect();
    let mut pieces: std::collections::BTreeMap<u32, Vec<u32>> = std::collections::BTreeMap::new();
    for (i, &l) in label.iter().enumerate() {
        if l != main {
            pieces.entry(l).or_default().push(i as u32);
        }
    }
    let mut pending: Vec<Vec<u32>> = pieces.into_values().filter(|m| eligible(m)).collect();
    for _ in 0..BRIDGE_ROUNDS {
        let ids: Vec<u32> = (0..points.len() as u32)
            .filter(|&i| joined[i as usize])
            .collect();
        let sample: Vec<[f32; 3]> = ids.iter().map(|&i| points[i as usize]).collect();
        let Some(index) = Index::new(&sample) else {
            break;
        };
        let links: Vec<Option<(u32, u32, f32)>> = pending
            .par_iter()
            .map(|m| {
                m.iter()
                    .map(|&s| {
                        let (k, d2) = index.nearest(&points[s as usize]);
                        (s, ids[k as usize], d2.sqrt())
                    })
                    .min_by(|a, b| a.2.total_cmp(&b.2))
                    .filter(|&(s, t, d)| {
                        d <= max_gap
                            && points[s as usize][2] - points[t as usize][2] >= min_rise * d
                    })
            })
            .collect();
        if links.iter().all(Option::is_none) {
            break;
        }
        let mut rest = Vec::new();
        for (m, link) in pending.into_iter().zip(links) {
            let Some((s, t, d)) = link else {
                rest.push(m);
                continue;
            };
            adj[s as usize].push((t, d));
            adj[t as usize].push((s, d));
            for &i in &m {
                joined[i as usize] = true;
            }
        }
        pending = rest;
    }
    joined
}

/// Rounds of `bridge`: how many cut-off pieces deep a chain of pieces is followed.
const BRIDGE_ROUNDS: usize = 8;

/// Shortest-path forest from several labelled sources.
pub struct Paths {
    pub dist: Vec<f32>,
    /// Previous node on the path (`NONE` for sources and unreached nodes).
    pub pred: Vec<u32>,
    /// Label of the source the node was reached from (`NONE` if unreached).
    pub label: Vec<u32>,
}

#[derive(PartialEq)]
struct Item(f32, u32);

impl Eq for Item {}

impl Ord for Item {
    // Min-heap on distance; ties by node id so the result does not depend on heap internals.
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.total_cmp(&self.0).then(o.1.cmp(&self.1))
    }
}

impl PartialOrd for Item {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

/// Dijkstra from `(node, label)` sources.
pub(crate) fn shortest_paths(adj: &[Vec<(u32, f32)>], sources: &[(u32, u32)]) -> Paths {
    let started: Vec<(u32, u32, f32)> = sources.iter().map(|&(s, l)| (s, l, 0.0)).collect();
    shortest_paths_from(adj, &started)
}

/// Dijkstra from `(node, label, start distance)` sources: a source already some way along a
/// path (a stem section above breast height) starts with that distance, and keeps its label —
/// a path of another label may not pass through it, however short. A node listed twice keeps
/// its nearest start.
pub(crate) fn shortest_paths_from(adj: &[Vec<(u32, f32)>], sources: &[(u32, u32, f32)]) -> Paths {
    let n = adj.len();
    let mut p = Paths {
        dist: vec![f32::INFINITY; n],
        pred: vec![NONE; n],
        label: vec![NONE; n],
    };
    let mut heap = BinaryHeap::new();
    let mut owner = vec![NONE; n];
    for &(s, l, d) in sources {
        if (s as usize) < n && d < p.dist[s as usize] {
            p.dist[s as usize] = d;
            p.label[s as usize] = l;
            owner[s as usize] = l;
            heap.push(Item(d, s));
        }
    }
    while let Some(Item(d, u)) = heap.pop() {
        if d > p.dist[u as usize] {
            continue;
        }
        let l = p.label[u as usize];
        for &(v, w) in &adj[u as usize] {
            let nd = d + w;
            let claimed = owner[v as usize] != NONE && owner[v as usize] != l;
            if nd < p.dist[v as usize] && !claimed {
                p.dist[v as usize] = nd;
                p.pred[v as usize] = u;
                p.label[v as usize] = p.label[u as usize];
                heap.push(Item(nd, v));
            }
        }
    }
    p
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_sources_split_a_line_at_the_middle() {
        let pts: Vec<[f32; 3]> = (0..11).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
        let idx = Index::new(&pts).unwrap();
        let adj = neighbours(&pts, &idx, 0.11, 2, 0.5);
        let p = shortest_paths(&adj, &[(0, 7), (10, 9)]);
        assert_eq!(&p.label[..5], &[7; 5]);
        assert_eq!(&p.label[6..], &[9; 5]);
        assert!((p.dist[4] - 0.4).abs() < 1e-5);
        assert_eq!(p.pred[3], 2);
    }

    #[test]
    fn a_piece_above_a_gap_is_bridged_and_one_beside_it_is_not() {
        // A vertical line 0..1 m, another 1.5..2.5 m above it (an occluded stem), and one 0.5 m
        // to the side at the same height (a leaf clump beside a twig).
        let mut pts: Vec<[f32; 3]> = (0..=10).map(|i| [0.0, 0.0, i as f32 * 0.1]).collect();
        pts.extend((0..=10).map(|i| [0.0, 0.0, 1.5 + i as f32 * 0.1]));
        pts.extend((0..=10).map(|i| [0.5 + i as f32 * 0.1, 0.0, 1.0]));
        let idx = Index::new(&pts).unwrap();
        let mut adj = neighbours(&pts, &idx, 0.11, 2, 0.15);
        let (label, _) = components(&adj);
        let joined = bridge(&pts, &mut adj, &label, label[0], 1.0, 0.7, |m| m.len() >= 5);
        assert!(joined[..22].iter().all(|j| *j), "the piece above joins");
        assert!(
            joined[22..].iter().all(|j| !j),
            "the piece beside stays out"
        );
        let p = shortest_paths(&adj, &[(0, 0)]);
        assert!((p.dist[21] - 2.5).abs() < 1e-4, "{}", p.dist[21]);
    }

    #[test]
    fn a_claimed_source_is_not_crossed_by_another_label() {
        // A line 0..10: label 7 starts at node 0; label 9 claims nodes 4..=6 with start 5.0
        // (far along its own stem). Label 7 reaches node 4 sooner but may not pass; node 3 is
        // its, nodes 4.. are 9's.
        let pts: Vec<[f32; 3]> = (0..11).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
        let idx = Index::new(&pts).unwrap();
        let adj = neighbours(&pts, &idx, 0.11, 2, 0.5);
        let p = shortest_paths_from(&adj, &[(0, 7, 0.0), (4, 9, 5.0), (5, 9, 5.0), (6, 9, 5.0)]);
        assert_eq!(&p.label[..4], &[7; 4]);
        assert_eq!(&p.label[4..], &[9; 7]);
        assert!((p.dist[4] - 5.0).abs() < 1e-5 && (p.dist[10] - 5.4).abs() < 1e-5);
    }
}
