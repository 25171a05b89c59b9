//! The fusion itself: the aerial canopy over the TLS terrain, its apices, their links to the
//! TLS stems, and the heights they give.
use super::apex::{Apex, apices};
use super::{FusionParams, FusionReport};
use crate::cloud::Cloud;
use crate::geometry::median;
use crate::geometry::raster::Raster;
use crate::pipeline::flag::Flag;
use crate::pipeline::height_model::HeightSource;
use crate::pipeline::output::TreeRow;

/// Fuses the aerial cloud's tops into `trees` (world coordinates; the terrain `dtm` local to
/// `origin`); what it did. Heights change only when the QC passes.
pub fn tops(
    trees: &mut [TreeRow],
    aerial: &Cloud,
    dtm: &Raster,
    origin: [f64; 3],
    p: &FusionParams,
) -> FusionReport {
    let mut r = FusionReport {
        points: aerial.len(),
        ..Default::default()
    };
    let chm = canopy(aerial, dtm, origin, p.cell_m);
    let apices = apices(&chm, p);
    r.apices = apices.len();
    let links = link(trees, &apices, origin, p);
    r.linked = links.len();
    let offsets: Vec<f64> = links.iter().map(|l| l.2).collect();
    r.median_offset_m = median(&offsets);
    let seen: Vec<f64> = links
        .iter()
        .filter_map(|(t, a, _)| Some(apices[*a].2 - seen_top(&trees[*t])?))
        .collect();
    r.median_difference_m = median(&seen);
    r.agreeing = seen.iter().filter(|d| d.abs() <= p.agree_m).count();
    let share = links.len() as f64 / trees.len().max(1) as f64;
    r.reason = if share < p.min_linked_share {
        Some(format!(
            "{} of {} TLS trees under an aerial crown apex (at least {:.0} % needed): is the aerial cloud of this plot, in its frame?",
            links.len(),
            trees.len(),
            p.min_linked_share * 100.0
        ))
    } else {
        r.median_offset_m
            .filter(|m| *m > p.max_offset_m)
            .map(|m| format!("the aerial apices stand {m:.2} m from their stems (median; at most {} m): are the clouds in one frame?", p.max_offset_m))
    };
    r.pass = r.reason.is_none();
    if r.pass {
        for (t, a, _) in links {
            r.heights_from_aerial += usize::from(take(&mut trees[t], apices[a].2, p));
        }
        for t in trees.iter_mut() {
            t.canopy_m = ceiling(t, &chm, origin, p.ceiling_m);
        }
    }
    r
}

/// The canopy's highest cell within `radius` of where `t`'s top stands (its base moved by its
/// lean over its height), to the cm: a tree beside taller crowns may have no apex of its own, but
/// its top is still under the surface seen from above. A lean without a direction puts the top
/// anywhere that far from the base: the highest within the lean's reach and `radius` of it.
fn ceiling(t: &TreeRow, chm: &Raster, origin: [f64; 3], radius: f64) -> Option<f64> {
    let reach = t.height_m.unwrap_or(0.0) * t.lean_deg.unwrap_or(0.0).to_radians().tan();
    let (reach, radius) = match t.lean_azimuth_deg {
        Some(_) => (reach, radius),
        None => (0.0, radius + reach),
    };
    let (sin, cos) = t.lean_azimuth_deg.unwrap_or(0.0).to_radians().sin_cos();
    let (x, y) = (t.x - origin[0] + reach * cos, t.y - origin[1] + reach * sin);
    let r = (radius / chm.cell as f64).ceil() as i64;
    let (ci, cj) = chm.index(x as f32, y as f32);
    let mut top = f32::NAN;
    for dj in -r..=r {
        for di in -r..=r {
            let (i, j) = (ci as i64 + di, cj as i64 + dj);
            if i < 0 || j < 0 || i >= chm.nx as i64 || j >= chm.ny as i64 {
                continue;
            }
            let (cx, cy) = chm.center(i as usize, j as usize);
            if (cx as f64 - x).hypot(cy as f64 - y) > radius + chm.cell as f64 / 2.0 {
                continue;
            }
            let v = chm.get(i as usize, j as usize);
            if !(top >= v) {
                top = v;
            }
        }
    }
    top.is_finite()
        .then(|| (f64::from(top) * 100.0).round() / 100.0)
}

/// The TLS height when the scan saw the top (no occlusion, in a station's view, not the
/// canopy's).
fn seen_top(t: &TreeRow) -> Option<f64> {
    let unseen = [Flag::TopOccluded, Flag::HeightFromChm, Flag::TopUnseen]
        .iter()
        .any(|f| t.flags.contains(f));
    t.height_m.filter(|_| !unseen)
}

/// Gives `t` the apex height when its top was not seen or lies more than `gain_m` below it.
fn take(t: &mut TreeRow, apex: f64, p: &FusionParams) -> bool {
    let why = match (t.height_m, seen_top(t)) {
        (None, _) => "no TLS height".to_string(),
        (Some(h), None) => format!("TLS top {h:.1} m not seen"),
        (_, Some(h)) if apex > h + p.gain_m => format!("TLS top {h:.1} m below the canopy's"),
        _ => return false,
    };
    t.height_measured_m = t.height_m;
    t.height_m = Some((apex * 100.0).round() / 100.0);
    t.height_sd_m = Some(p.height_sd_m);
    t.height_source = Some(HeightSource::Uav);
    t.height_reason = Some(format!("aerial apex {apex:.1} m: {why}"));
    true
}

/// The aerial points' highest height above the terrain per `cell` (local to `origin`, the
/// terrain's cells; NaN where none fell or the terrain has no value).
fn canopy(aerial: &Cloud, dtm: &Raster, origin: [f64; 3], cell: f64) -> Raster {
    let (w, h) = (dtm.nx as f32 * dtm.cell, dtm.ny as f32 * dtm.cell);
    let (nx, ny) = (
        (w / cell as f32).ceil() as usize,
        (h / cell as f32).ceil() as usize,
    );
    let mut chm = Raster::nan(dtm.x0, dtm.y0, cell as f32, nx.max(1), ny.max(1));
    for i in 0..aerial.len() {
        let q = aerial.world(i);
        let (x, y) = ((q[0] - origin[0]) as f32, (q[1] - origin[1]) as f32);
        if x < dtm.x0 || y < dtm.y0 || x >= dtm.x0 + w || y >= dtm.y0 + h {
            continue;
        }
        let (di, dj) = dtm.index(x, y);
        let ground = dtm.get(di, dj);
        if !ground.is_finite() {
            continue;
        }
        let z = (q[2] - origin[2]) as f32 - ground;
        let (ci, cj) = chm.index(x, y);
        let k = cj * chm.nx + ci;
        if !(chm.data[k] >= z) {
            chm.data[k] = z;
        }
    }
    chm
}

/// Tree–apex pairs with their offset (plan distance less the stem's lean over the apex's
/// height), one to one, smallest first: an apex within its reach of where the stem's top
/// should be, the tree not taller than it by more than `gain_m` (at least 1 m).
fn link(
    trees: &[TreeRow],
    apices: &[Apex],
    origin: [f64; 3],
    p: &FusionParams,
) -> Vec<(usize, usize, f64)> {
    let mut pairs: Vec<(f64, usize, usize)> = Vec::new();
    for (t, tree) in trees.iter().enumerate() {
        let (x, y) = (tree.x - origin[0], tree.y - origin[1]);
        // A leaning stem's top stands off its base by the height times the lean's tangent,
        // the way it leans (without a direction, that far any way).
        let lean = tree.lean_deg.unwrap_or(0.0).to_radians().tan();
        let toward = tree.lean_azimuth_deg.map(|a| a.to_radians().sin_cos());
        for (a, &(ax, ay, h)) in apices.iter().enumerate() {
            let (dx, dy) = (ax as f64 - x, ay as f64 - y);
            let off = match toward {
                Some((sin, cos)) => (dx - h * lean * cos).hypot(dy - h * lean * sin),
                None => (dx.hypot(dy) - h * lean).abs(),
            };
            let reach = (p.link_share * h).max(p.link_min_m);
            let fits = seen_top(tree).is_none_or(|th| th <= h + p.gain_m.max(1.0));
            if off <= reach && fits {
                pairs.push((off, t, a));
            }
        }
    }
    crate::geometry::nearest_pairs(pairs, trees.len(), apices.len())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tree(id: u32, x: f64, y: f64, h: f64, flags: Vec<Flag>) -> TreeRow {
        TreeRow {
            tree_id: id,
            x,
            y,
            height_m: Some(h),
            flags,
            ..Default::default()
        }
    }

    /// Two cone crowns seen from above on flat ground: apices 25 m at (5, 5) and 18 m at
    /// (12, 5); a third tree, suppressed under the first, has no apex of its own.
    fn aerial() -> Cloud {
        let mut pts = Vec::new();
        for i in 0..200 {
            for j in 0..100 {
                let (x, y) = (i as f64 * 0.1, j as f64 * 0.1);
                let cone = |cx: f64, top: f64, r: f64| {
                    let d = (x - cx).hypot(y - 5.0);
                    (d < r).then_some(top - 3.0 * d)
                };
                let z = cone(5.0, 25.0, 3.0)
                    .into_iter()
                    .chain(cone(12.0, 18.0, 2.5))
                    .fold(0.0, f64::max);
                pts.push([x, y, z]);
            }
        }
        Cloud::from_world(&pts, 0)
    }

    #[test]
    fn hidden_tops_take_the_apex_and_a_suppressed_tree_keeps_its_own() {
        let dtm = Raster {
            x0: 0.0,
            y0: 0.0,
            cell: 1.0,
            nx: 20,
            ny: 10,
            data: vec![0.0; 200],
        };
        let mut trees = vec![
            tree(1, 5.2, 5.1, 21.0, vec![]),
            tree(2, 12.0, 4.9, 17.9, vec![]),
            tree(3, 6.3, 5.0, 9.0, vec![Flag::TopOccluded]),
        ];
        let r = tops(
            &mut trees,
            &aerial(),
            &dtm,
            [0.0; 3],
            &FusionParams::default(),
        );
        assert!(r.pass, "{r:?}");
        assert_eq!(
            (r.apices, r.linked, r.heights_from_aerial),
            (2, 2, 1),
            "{r:?}"
        );
        // The dominant's top, 4 m short from below, is the apex's; the other agreed.
        assert_eq!(trees[0].height_source, Some(HeightSource::Uav));
        assert!(
            (trees[0].height_m.unwrap() - 25.0).abs() < 0.2,
            "{:?}",
            trees[0]
        );
        assert_eq!(trees[0].height_measured_m, Some(21.0));
        assert_eq!(trees[1].height_m, Some(17.9));
        assert_eq!(
            (trees[2].height_m, trees[2].height_source),
            (Some(9.0), None)
        );

        // The same canopy 50 m away: nothing links, the QC fails, nothing changes.
        let mut far = trees.clone();
        for t in &mut far {
            t.x += 50.0;
        }
        let r = tops(
            &mut far,
            &aerial(),
            &dtm,
            [0.0; 3],
            &FusionParams::default(),
        );
        assert!(
            !r.pass && r.reason.as_deref().unwrap().contains("apex"),
            "{r:?}"
        );
    }

    #[test]
    fn a_lean_without_a_direction_bounds_the_top_all_round() {
        // A 1 m grid, 10 m everywhere but 20 m at (13.5, 5.5); a stem at (10.5, 5.5) leaning
        // 3 m over its 10 m height (16.7°).
        let mut chm = Raster::nan(0.0, 0.0, 1.0, 20, 10);
        chm.data.fill(10.0);
        chm.set(13, 5, 20.0);
        let mut t = tree(1, 10.5, 5.5, 10.0, vec![]);
        t.lean_deg = Some(16.7);
        // Leaning west: its top is over 10 m canopy; east: under the 20 m crown.
        t.lean_azimuth_deg = Some(180.0);
        assert_eq!(ceiling(&t, &chm, [0.0; 3], 0.5), Some(10.0));
        t.lean_azimuth_deg = Some(0.0);
        assert_eq!(ceiling(&t, &chm, [0.0; 3], 0.5), Some(20.0));
        // Which way unknown: the bound holds whichever way it leans.
        t.lean_azimuth_deg = None;
        assert_eq!(ceiling(&t, &chm, [0.0; 3], 0.5), Some(20.0));
    }
}
