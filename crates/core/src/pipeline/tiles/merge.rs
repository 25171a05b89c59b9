//! Tiles' parts back into one plot: each tree kept by the core that holds its stem (stems two
//! tiles both place on a core edge merged), renumbered west to east; curves, models, sections
//! and points follow their trees; points, noise and raster cells kept by the core they fall in;
//! ground hulls joined and the terrain QC combined.
use std::collections::HashMap;

use serde::{Deserialize, Serialize};

use super::{Tile, TileParams};
use crate::cloud::Cloud;
use crate::geometry::raster::Raster;
use crate::pipeline::crowns::{Crown, CrownPoints};
use crate::pipeline::grid::Grid;
use crate::pipeline::ground::DtmQc;
use crate::pipeline::output::{Classified, CrossSection, CurveRow, TreePoints, TreeQsm, TreeRow};

/// What the chain makes of one cloud (the whole plot, or one tile), before the plot-level
/// summary and carbon. A tile's part travels between worker processes as JSON.
#[derive(Serialize, Deserialize)]
pub struct Part {
    pub(crate) trees: Vec<TreeRow>,
    pub(crate) curves: Vec<CurveRow>,
    pub(crate) qsm: Vec<TreeQsm>,
    pub(crate) sections: Vec<CrossSection>,
    pub(crate) tree_points: Vec<TreePoints>,
    pub(crate) classified: Option<Classified>,
    pub(crate) dtm: Raster,
    pub(crate) dsm: Raster,
    pub(crate) chm: Raster,
    pub(crate) noise: Cloud,
    /// The ground and lower stems kept for a later campaign (`pipeline::stable`).
    pub(crate) stable: Cloud,
    /// What the aerial tops did (the whole plot's, after the merge).
    #[serde(default)]
    pub(crate) fusion: Option<crate::pipeline::fusion::FusionReport>,
    /// The crowns seen from above (kept by the core holding their apex).
    #[serde(default)]
    pub(crate) crowns: Vec<Crown>,
    /// The points labelled by crown (`crowns.export_points`).
    #[serde(default)]
    pub(crate) crown_points: Option<CrownPoints>,
    /// The grid metrics (cells and footprints kept by the core holding their centre).
    #[serde(default)]
    pub(crate) grid: Grid,
    pub(crate) qc: DtmQc,
    /// Vertices of the ground points' convex hull (local m).
    pub(crate) hull: Vec<(f64, f64)>,
    /// Points 1–3 m above ground (the stem band).
    pub(crate) band_points: usize,
    /// Stems whose fit crashed.
    pub(crate) crashed: usize,
    /// The plot's survey the part was scaled to (every tile's is the plot's).
    pub(crate) survey: crate::pipeline::survey::Survey,
    /// Per tree (in id order): the plan box of its points, local m (min x, min y, max x, max
    /// y). Read where the tile is run, to see whether a tree reaches its side; not sent on.
    #[serde(skip)]
    pub(crate) reach: Vec<[f32; 4]>,
}

/// The plot from its tiles' parts: trees kept by the tile whose core holds their stem (a tree
/// that each tile places in the other's core is kept by the one that sees it first),
/// renumbered; points, raster cells and noise kept by the core they fall in; the terrain QC
/// combined. Stems within `p.same_tree_m` of each other are one tree.
pub fn merge(parts: Vec<(Tile, Part)>, origin: [f64; 3], p: &TileParams) -> Part {
    let same = p.same_tree_m;
    let mut out = empty(&parts, origin);
    let mut placed: Vec<(f64, f64, u32)> = Vec::new();
    // Per part: every tree's plot id (for point labels) and the trees whose rows it gives.
    let mut ids: Vec<HashMap<u32, u32>> = vec![HashMap::new(); parts.len()];
    let mut owned: Vec<HashMap<u32, u32>> = vec![HashMap::new(); parts.len()];
    let mut strays: Vec<(usize, &TreeRow)> = Vec::new();
    for (k, (tile, part)) in parts.iter().enumerate() {
        for t in &part.trees {
            let (x, y) = ((t.x - origin[0]) as f32, (t.y - origin[1]) as f32);
            if !tile.holds(x, y) {
                strays.push((k, t));
                continue;
            }
            let (id, new) = keep(&mut out, &mut placed, t, same);
            ids[k].insert(t.tree_id, id);
            if new {
                owned[k].insert(t.tree_id, id);
            }
        }
    }
    // A tree outside its tile's core that no tile kept: kept when its stem sits on the core's
    // edge (each of two tiles placing it in the other's core). One deeper in the buffer is
    // what a tile made of a stem it sees from afar: the tile whose core holds that place saw
    // it whole and found no tree there, as the whole plot does not.
    for (k, t) in strays {
        let (x, y) = ((t.x - origin[0]) as f32, (t.y - origin[1]) as f32);
        if !parts[k].0.near(x, y, same as f32) {
            continue;
        }
        let (id, new) = keep(&mut out, &mut placed, t, same);
        ids[k].insert(t.tree_id, id);
        if new {
            owned[k].insert(t.tree_id, id);
        }
    }
    // Ids follow position, as a whole plot's do (west to east, then south to north), so the
    // Monte Carlo draws each tree the same numbers as when the plot is processed whole.
    let renumber = by_position(&mut out.trees);
    for m in ids.iter_mut().chain(owned.iter_mut()) {
        for v in m.values_mut() {
            *v = renumber[*v as usize - 1];
        }
    }
    fill(&mut out.dtm, &parts, |p| &p.dtm);
    fill(&mut out.dsm, &parts, |p| &p.dsm);
    fill(&mut out.chm, &parts, |p| &p.chm);
    (out.crowns, out.crown_points) = crowns(&parts, origin);
    out.grid = grid(&parts, origin);
    for (k, (tile, part)) in parts.into_iter().enumerate() {
        take(&mut out, part, &tile, &ids[k], &owned[k]);
    }
    out
}

/// The grid cells and footprints of the parts, each kept by the tile whose core holds its
/// centre (a cell's centre is in one core only: every cell once).
fn grid(parts: &[(Tile, Part)], origin: [f64; 3]) -> Grid {
    let held =
        |tile: &Tile, x: f64, y: f64| tile.holds((x - origin[0]) as f32, (y - origin[1]) as f32);
    let mut out = Grid::default();
    for (tile, part) in parts {
        let cells = part.grid.cells.iter().filter(|c| held(tile, c.x, c.y));
        out.cells.extend(cells.cloned());
        let feet = part.grid.footprints.iter();
        out.footprints.extend(
            feet.filter(|f| held(tile, f.center[0], f.center[1]))
                .cloned(),
        );
    }
    out.cells
        .sort_by(|a, b| a.y.total_cmp(&b.y).then(a.x.total_cmp(&b.x)));
    out
}

/// The crowns of the parts, each kept by the tile whose core holds its apex, numbered west to
/// east; and their labelled points kept by the core they fall in. A tile also delineates the
/// crowns of its buffer: a point of this core in a crown another tile keeps takes that crown's
/// id (both tiles find its apex at the same return).
fn crowns(parts: &[(Tile, Part)], origin: [f64; 3]) -> (Vec<Crown>, Option<CrownPoints>) {
    let local = |c: &Crown| ((c.x - origin[0]) as f32, (c.y - origin[1]) as f32);
    let mut kept: Vec<Crown> = parts
        .iter()
        .flat_map(|(tile, part)| {
            let held = move |c: &&Crown| {
                let (x, y) = local(c);
                tile.holds(x, y)
            };
            part.crowns.iter().filter(held).cloned()
        })
        .collect();
    kept.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    let key = |c: &Crown| ((c.x * 1e3).round() as i64, (c.y * 1e3).round() as i64);
    let mut id: HashMap<(i64, i64), u32> = HashMap::new();
    for (k, c) in kept.iter_mut().enumerate() {
        c.crown_id = k as u32 + 1;
        id.insert(key(c), c.crown_id);
    }
    let mut points: Option<CrownPoints> = None;
    for (tile, part) in parts {
        let Some(cp) = &part.crown_points else {
            continue;
        };
        let of: HashMap<u32, u32> = (part.crowns.iter())
            .filter_map(|c| Some((c.crown_id, *id.get(&key(c))?)))
            .collect();
        let keep: Vec<bool> = cp
            .cloud
            .xyz
            .iter()
            .map(|q| tile.holds(q[0], q[1]))
            .collect();
        let into = points.get_or_insert_with(|| CrownPoints {
            cloud: Cloud {
                origin,
                ..Default::default()
            },
            crown: Vec::new(),
        });
        into.cloud.append(&cp.cloud.select(&keep));
        into.crown.extend(
            (cp.crown.iter().zip(&keep))
                .filter(|(_, k)| **k)
                .map(|(l, _)| of.get(l).copied().unwrap_or(0)),
        );
    }
    (kept, points)
}

/// Sorts the trees west to east, then south to north, and numbers them from 1 in that order;
/// each old id's new one (old id `k` at index `k - 1`).
fn by_position(trees: &mut [TreeRow]) -> Vec<u32> {
    trees.sort_by(|a, b| a.x.total_cmp(&b.x).then(a.y.total_cmp(&b.y)));
    let mut new = vec![0; trees.len()];
    for (k, t) in trees.iter_mut().enumerate() {
        new[t.tree_id as usize - 1] = k as u32 + 1;
        t.tree_id = k as u32 + 1;
    }
    new
}

/// The id of the kept tree within `same` (m) of `t`, or `t` added under the next id
/// (then `true`).
fn keep(out: &mut Part, placed: &mut Vec<(f64, f64, u32)>, t: &TreeRow, same: f64) -> (u32, bool) {
    if let Some(p) = placed
        .iter()
        .find(|(x, y, _)| (x - t.x).hypot(y - t.y) < same)
    {
        return (p.2, false);
    }
    let id = out.trees.len() as u32 + 1;
    placed.push((t.x, t.y, id));
    out.trees.push(TreeRow {
        tree_id: id,
        ..t.clone()
    });
    (id, true)
}

/// Empty outputs shaped like the parts': rasters covering every tile's, at the same cells.
fn empty(parts: &[(Tile, Part)], origin: [f64; 3]) -> Part {
    let cloud = || Cloud {
        origin,
        ..Default::default()
    };
    let first = parts.first().map(|p| &p.1);
    let grid = |r: fn(&Part) -> &Raster| {
        let rs: Vec<&Raster> = parts.iter().map(|p| r(&p.1)).collect();
        covering(&rs)
    };
    Part {
        trees: Vec::new(),
        curves: Vec::new(),
        qsm: Vec::new(),
        sections: Vec::new(),
        tree_points: Vec::new(),
        classified: first
            .and_then(|p| p.classified.as_ref())
            .map(|_| Classified {
                cloud: cloud(),
                tree: Vec::new(),
                hag: Vec::new(),
                wood: Vec::new(),
            }),
        dtm: grid(|p| &p.dtm),
        dsm: grid(|p| &p.dsm),
        chm: grid(|p| &p.chm),
        noise: cloud(),
        stable: cloud(),
        fusion: None,
        crowns: Vec::new(),
        crown_points: None,
        grid: Grid::default(),
        qc: DtmQc::default(),
        hull: Vec::new(),
        band_points: 0,
        crashed: 0,
        survey: first.map(|p| p.survey.clone()).unwrap_or_default(),
        reach: Vec::new(),
    }
}

/// A NaN grid covering every raster of `rs` (they share cell size and alignment: each is laid
/// on multiples of its cell in the same local frame).
fn covering(rs: &[&Raster]) -> Raster {
    let Some(cell) = rs.first().map(|r| r.cell) else {
        return Raster::default();
    };
    let x0 = rs.iter().map(|r| r.x0).fold(f32::INFINITY, f32::min);
    let y0 = rs.iter().map(|r| r.y0).fold(f32::INFINITY, f32::min);
    let x1 = rs
        .iter()
        .map(|r| r.x0 + r.nx as f32 * cell)
        .fold(f32::NEG_INFINITY, f32::max);
    let y1 = rs
        .iter()
        .map(|r| r.y0 + r.ny as f32 * cell)
        .fold(f32::NEG_INFINITY, f32::max);
    let nx = ((x1 - x0) / cell).round() as usize;
    let ny = ((y1 - y0) / cell).round() as usize;
    Raster::nan(x0, y0, cell, nx, ny)
}

/// Fills each cell of `into` from the raster `of` the part whose core holds the cell's centre,
/// at the same cell (each part's raster may stop short of its core at the plot's margin, where
/// its nearest cell stands in, as a single raster's own edge cells do).
fn fill(into: &mut Raster, parts: &[(Tile, Part)], of: fn(&Part) -> &Raster) {
    for j in 0..into.ny {
        for i in 0..into.nx {
            let (x, y) = into.center(i, j);
            let Some((_, part)) = parts.iter().find(|(t, _)| t.holds(x, y)) else {
                continue;
            };
            let r = of(part);
            if r.nx > 0 && r.ny > 0 {
                let (a, b) = r.index(x, y);
                into.set(i, j, r.get(a, b));
            }
        }
    }
}

/// Moves what `part` contributes into `out`: the rows of the trees it gives (`owned`, renumbered
/// to plot ids), and what lies in `tile`'s core, its points labelled by `ids`.
fn take(
    out: &mut Part,
    part: Part,
    tile: &Tile,
    ids: &HashMap<u32, u32>,
    owned: &HashMap<u32, u32>,
) {
    let mine = |id: u32| owned.get(&id).copied();
    out.curves.extend(
        part.curves
            .into_iter()
            .filter_map(|c| mine(c.tree_id).map(|g| CurveRow { tree_id: g, ..c })),
    );
    out.qsm.extend(
        part.qsm
            .into_iter()
            .filter_map(|q| mine(q.tree_id).map(|g| TreeQsm { tree_id: g, ..q })),
    );
    out.sections.extend(
        part.sections
            .into_iter()
            .filter_map(|s| mine(s.tree_id).map(|g| CrossSection { tree_id: g, ..s })),
    );
    out.tree_points.extend(
        part.tree_points
            .into_iter()
            .filter_map(|t| mine(t.tree_id).map(|g| TreePoints { tree_id: g, ..t })),
    );
    if let (Some(into), Some(c)) = (out.classified.as_mut(), part.classified) {
        let keep: Vec<bool> = c.cloud.xyz.iter().map(|q| tile.holds(q[0], q[1])).collect();
        into.cloud.append(&c.cloud.select(&keep));
        let kept = |k: &usize| keep[*k];
        into.tree.extend(
            (0..c.tree.len())
                .filter(kept)
                .map(|k| ids.get(&c.tree[k]).copied().unwrap_or(0)),
        );
        into.hag
            .extend((0..c.hag.len()).filter(kept).map(|k| c.hag[k]));
        into.wood
            .extend((0..c.wood.len()).filter(kept).map(|k| c.wood[k]));
    }
    for (into, c) in [
        (&mut out.noise, &part.noise),
        (&mut out.stable, &part.stable),
    ] {
        let keep: Vec<bool> = c.xyz.iter().map(|q| tile.holds(q[0], q[1])).collect();
        into.append(&c.select(&keep));
    }
    combine(&mut out.qc, &part.qc);
    out.hull.extend(part.hull);
    out.band_points += part.band_points;
    out.crashed += part.crashed;
}

/// Folds one tile's terrain QC into the plot's: counts add, shares and RMS are weighted by
/// ground points, the largest hole is the largest of any tile, and the plot passes only when
/// every tile does (a failing tile's reasons are kept).
fn combine(into: &mut DtmQc, q: &DtmQc) {
    let (a, b) = (into.ground_points as f64, q.ground_points as f64);
    let w = if a + b > 0.0 { b / (a + b) } else { 1.0 };
    let mix = |x: f64, y: f64| x + (y - x) * w;
    let first = into.method.is_empty();
    into.coverage = mix(into.coverage, q.coverage);
    into.below_share = mix(into.below_share, q.below_share);
    into.residual_rms_m = mix(into.residual_rms_m.powi(2), q.residual_rms_m.powi(2)).sqrt();
    into.input_rmse_m = match (into.input_rmse_m, q.input_rmse_m) {
        (Some(x), Some(y)) => Some(mix(x * x, y * y).sqrt()),
        (x, y) => x.or(y),
    };
    into.input_within_0_5 = match (into.input_within_0_5, q.input_within_0_5) {
        (Some(x), Some(y)) => Some(mix(x, y)),
        (x, y) => x.or(y),
    };
    into.largest_hole_m2 = into.largest_hole_m2.max(q.largest_hole_m2);
    into.ground_points += q.ground_points;
    into.pass = (first || into.pass) && q.pass;
    for r in &q.reasons {
        if !into.reasons.contains(r) {
            into.reasons.push(r.clone());
        }
    }
    if first {
        into.source = q.source.clone();
        into.method = q.method.clone();
    } else if into.method != q.method && !into.method.contains(&q.method) {
        into.method = format!("{} + {}", into.method, q.method);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A part of one tree at (5, 5) whose points span `x0..x1` in x.
    fn part(x0: f32, x1: f32) -> Part {
        let mut p = empty(&[], [0.0; 3]);
        p.trees.push(TreeRow {
            tree_id: 1,
            x: 5.0,
            y: 5.0,
            ..Default::default()
        });
        p.reach.push([x0, 4.0, x1, 6.0]);
        p
    }

    #[test]
    fn a_tile_is_read_wider_for_a_tree_reaching_its_side_inside_the_plot() {
        let p = TileParams::default();
        let tile = Tile {
            lo: [0.0, 0.0],
            hi: [10.0, 10.0],
        };
        let plot = ([-30.0, -30.0], [40.0, 40.0]);
        // The window is the core ± 12 m: x from -12 to 22.
        assert_eq!(
            p.wider(&part(1.0, 21.9), &tile, [0.0; 3], 12.0, plot),
            Some(24.0)
        );
        assert_eq!(
            p.wider(&part(-11.9, 9.0), &tile, [0.0; 3], 12.0, plot),
            Some(24.0)
        );
        assert_eq!(p.wider(&part(1.0, 21.0), &tile, [0.0; 3], 12.0, plot), None);
        // Where the plot ends, nothing lies beyond the side: the tree is whole.
        let narrow = ([-30.0, -30.0], [22.0, 40.0]);
        assert_eq!(
            p.wider(&part(1.0, 21.9), &tile, [0.0; 3], 12.0, narrow),
            None
        );
        // Doubled `widen_rounds` times already: no further.
        assert_eq!(p.wider(&part(1.0, 47.9), &tile, [0.0; 3], 48.0, plot), None);
        // A tree kept by another tile's core is that tile's to read whole.
        let mut other = part(1.0, 21.9);
        other.trees[0].x = 15.0;
        assert_eq!(p.wider(&other, &tile, [0.0; 3], 12.0, plot), None);
    }
}
