//! Tree tops and the crowns grown from them over a canopy height model.
use std::cmp::Ordering;
use std::collections::BinaryHeap;

use super::CrownsParams;
use crate::geometry::graph::find;
use crate::geometry::raster::Raster;

/// A tree top: its cell and the CHM's height there (m).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Top {
    /// Its column.
    pub i: usize,
    /// Its row.
    pub j: usize,
    /// The CHM there (m).
    pub h: f32,
}

/// Whether cell (u, t) of height `o` beats (i, j) of height `v` as a top: higher, or as high
/// and first in row order (a plateau keeps one top).
fn beats(o: f32, v: f32, (u, t): (usize, usize), (i, j): (usize, usize)) -> bool {
    o > v || (o == v && (t, u) < (j, i))
}

/// Cells no cell within half the window diameter at their height beats (`crowns.window_*`),
/// at least `crowns.min_height_m` high.
pub fn tops(chm: &Raster, p: &CrownsParams) -> Vec<Top> {
    let mut out = Vec::new();
    for j in 0..chm.ny {
        for i in 0..chm.nx {
            let v = chm.get(i, j);
            if !(v as f64 >= p.min_height_m) || !peak(chm, i, j, v, 1.5) {
                continue;
            }
            let radius = p.window_m(v as f64) as f32 / 2.0;
            if peak(chm, i, j, v, radius / chm.cell) {
                out.push(Top { i, j, h: v });
            }
        }
    }
    out
}

/// Whether no cell within `n` cells of (i, j) beats it.
fn peak(chm: &Raster, i: usize, j: usize, v: f32, n: f32) -> bool {
    let k = n.floor() as i64;
    for b in -k..=k {
        for a in -k..=k {
            if (a, b) == (0, 0) || ((a * a + b * b) as f32).sqrt() > n {
                continue;
            }
            if let Some(c) = chm.offset(i, j, a, b)
                && beats(chm.get(c.0, c.1), v, c, (i, j))
            {
                return false;
            }
        }
    }
    true
}

/// A cell waiting in the flood, highest first.
#[derive(PartialEq)]
struct Wave {
    h: f32,
    cell: (usize, usize),
    crown: u32,
}

impl Eq for Wave {}

impl Ord for Wave {
    fn cmp(&self, o: &Self) -> Ordering {
        self.h
            .total_cmp(&o.h)
            .then_with(|| (o.cell.1, o.cell.0).cmp(&(self.cell.1, self.cell.0)))
    }
}

impl PartialOrd for Wave {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

/// Whether cell `c` of height `h` is within the reach of `top` and high enough for any crown.
fn reaches(chm: &Raster, top: &Top, c: (usize, usize), h: f32, p: &CrownsParams) -> bool {
    let reach = (p.reach * p.window_m(top.h as f64)) as f32;
    let d = ((c.0 as f32 - top.i as f32).hypot(c.1 as f32 - top.j as f32)) * chm.cell;
    h.is_finite()
        && h as f64 >= p.min_height_m
        && h as f64 >= p.floor_share * top.h as f64
        && d <= reach
}

/// Crown labels per cell (row-major; 0 = none, k + 1 = the crown of `tops[k]`) by a
/// marker-controlled watershed: the cells flood from the tops, the highest cell waiting first,
/// so two crowns meet at the pass between them. Where they meet less than
/// `crowns.min_depth_m` below the lower top, the two are one crown (the lower top was a bump
/// of it: the watershed's dynamics, as an h-maxima transform would merge them) and the higher
/// top keeps it.
pub fn watershed(chm: &Raster, tops: &[Top], p: &CrownsParams) -> Vec<u32> {
    let mut label = vec![0u32; chm.data.len()];
    // Each crown's keeper: itself, or the crown it was merged into.
    let mut keeper: Vec<u32> = (0..=tops.len() as u32).collect();
    let mut heap = BinaryHeap::new();
    for (k, t) in tops.iter().enumerate() {
        label[t.j * chm.nx + t.i] = k as u32 + 1;
        heap.push(Wave {
            h: t.h,
            cell: (t.i, t.j),
            crown: k as u32 + 1,
        });
    }
    while let Some(w) = heap.pop() {
        let crown = find(&mut keeper, w.crown);
        let top = tops[crown as usize - 1];
        for b in -1..=1 {
            for a in -1..=1 {
                let Some(c) = chm.offset(w.cell.0, w.cell.1, a, b) else {
                    continue;
                };
                let k = c.1 * chm.nx + c.0;
                let h = chm.data[k];
                if label[k] == 0 {
                    if h <= top.h && reaches(chm, &top, c, h, p) {
                        label[k] = crown;
                        heap.push(Wave { h, cell: c, crown });
                    }
                    continue;
                }
                let other = find(&mut keeper, label[k]);
                if other != crown {
                    merge_shallow(&mut keeper, tops, crown, other, w.h, p);
                }
            }
        }
    }
    for l in &mut label {
        if *l > 0 {
            *l = find(&mut keeper, *l);
        }
    }
    label
}

/// Crowns `a` and `b` meet at height `pass`: the lower one joins the higher when the pass lies
/// less than `crowns.min_depth_m` below its top.
fn merge_shallow(keeper: &mut [u32], tops: &[Top], a: u32, b: u32, pass: f32, p: &CrownsParams) {
    let (ta, tb) = (tops[a as usize - 1].h, tops[b as usize - 1].h);
    let (high, low, low_h) = if ta >= tb { (a, b, tb) } else { (b, a, ta) };
    if ((low_h - pass) as f64) < p.min_depth_m {
        keeper[low as usize] = high;
    }
}

/// Crown labels per cell as [`watershed`]'s, by Dalponte & Coomes (2016)'s region growing:
/// round by round every crown takes the free 4-neighbours of its cells that are above
/// `floor_share` of its top, above `mean_share` of its mean height, no higher than 1.05 × its
/// top, and within its reach.
pub fn dalponte(chm: &Raster, tops: &[Top], p: &CrownsParams) -> Vec<u32> {
    let mut label = vec![0u32; chm.data.len()];
    let mut sums: Vec<(f64, usize)> = tops.iter().map(|t| (t.h as f64, 1)).collect();
    let mut front: Vec<Vec<(usize, usize)>> = tops.iter().map(|t| vec![(t.i, t.j)]).collect();
    for (k, t) in tops.iter().enumerate() {
        label[t.j * chm.nx + t.i] = k as u32 + 1;
    }
    let mut growing = true;
    while growing {
        growing = false;
        for (k, top) in tops.iter().enumerate() {
            let mean = sums[k].0 / sums[k].1 as f64;
            let mut next = Vec::new();
            for &(i, j) in &front[k] {
                for (a, b) in [(-1, 0), (1, 0), (0, -1), (0, 1)] {
                    let Some(c) = chm.offset(i, j, a, b) else {
                        continue;
                    };
                    let n = c.1 * chm.nx + c.0;
                    let h = chm.data[n];
                    let ok = label[n] == 0
                        && h <= 1.05 * top.h
                        && h as f64 > p.mean_share * mean
                        && reaches(chm, top, c, h, p);
                    if ok {
                        label[n] = k as u32 + 1;
                        sums[k].0 += h as f64;
                        sums[k].1 += 1;
                        next.push(c);
                    }
                }
            }
            growing |= !next.is_empty();
            front[k] = next;
        }
    }
    label
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two cone crowns of 20 and 15 m, 6 m apart, on a 0.5 m grid.
    fn two_cones() -> Raster {
        let mut r = Raster::nan(0.0, 0.0, 0.5, 40, 20);
        for j in 0..r.ny {
            for i in 0..r.nx {
                let (x, y) = r.center(i, j);
                let a = 20.0 - 3.0 * (x - 7.0).hypot(y - 5.0);
                let b = 15.0 - 3.0 * (x - 13.0).hypot(y - 5.0);
                r.set(i, j, a.max(b).max(0.0));
            }
        }
        r
    }

    #[test]
    fn two_crowns_meet_at_their_valley_by_either_method() {
        let r = two_cones();
        let p = CrownsParams::default();
        let t = tops(&r, &p);
        assert_eq!(t.len(), 2, "{t:?}");
        for labels in [watershed(&r, &t, &p), dalponte(&r, &t, &p)] {
            // The valley between the cones: where 20 − 3d₁ = 15 − 3d₂, x = 7 + (6 + 5/3)/2.
            let split = 7.0 + (6.0 + 5.0 / 3.0) / 2.0;
            for i in 0..r.nx {
                let (x, _) = r.center(i, 10);
                let l = labels[10 * r.nx + i];
                if l == 0 {
                    continue;
                }
                let expect = if x < split { 1 } else { 2 };
                assert!(l == expect || (x - split).abs() < 0.6, "x {x}: crown {l}");
            }
        }
    }
}
