//! Tree height: the highest canopy cell above each stem, searched around the top of its stem
//! curve and restricted to cells nearer to this stem than to any other (a Voronoi split of the
//! canopy, so a short tree under a tall neighbour is not given the neighbour's height).
use super::dbh::Stem;
use super::raster::Raster;
use crate::params::HeightParams;

pub fn heights(stems: &[Stem], chm: &Raster, p: &HeightParams) -> Vec<f64> {
    let tops: Vec<(f64, f64)> = stems
        .iter()
        .map(|s| s.curve.last().map_or((s.x, s.y), |c| (c.x, c.y)))
        .collect();
    stems
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let (tx, ty) = tops[k];
            let reach = p.search_radius_m + p.radius_per_dbh * s.dbh.diameter_cm / 100.0;
            let (i0, j0) = chm.index((tx - reach) as f32, (ty - reach) as f32);
            let (i1, j1) = chm.index((tx + reach) as f32, (ty + reach) as f32);
            let mut best = s.curve.last().map_or(0.0, |c| c.height_m);
            for j in j0..=j1 {
                for i in i0..=i1 {
                    let v = chm.get(i, j) as f64;
                    if !(v > best) {
                        continue;
                    }
                    let (x, y) = chm.center(i, j);
                    let (x, y) = (x as f64, y as f64);
                    let d = (x - tx).hypot(y - ty);
                    let nearest = tops.iter().all(|&(ox, oy)| (x - ox).hypot(y - oy) >= d - 1e-9);
                    if d <= reach && nearest {
                        best = v;
                    }
                }
            }
            best
        })
        .collect()
}
