//! The canopy height model crowns are found on: pit-free (Ben-Arie et al. 2009's median pit
//! filling after a point-to-raster with footprints, as lidR's `p2r(subcircle)` does).
use super::CrownsParams;
use crate::cloud::Cloud;
use crate::geometry::raster::{NEIGHBOURS8 as RING, Raster};

/// The values of the 8 neighbours of (i, j) that hold data.
fn neighbours(r: &Raster, i: usize, j: usize) -> impl Iterator<Item = f32> + '_ {
    RING.iter().filter_map(move |&(a, b)| {
        let (u, t) = r.offset(i, j, a, b)?;
        Some(r.get(u, t)).filter(|v| v.is_finite())
    })
}

/// The highest height above ground per cell over `[lo, hi]`, each return spread over its
/// footprint; holes inside the canopy closed; pits raised. Cells no return reaches stay NaN.
/// Returns the raster and the pits raised.
pub fn pit_free(
    cloud: &Cloud,
    hag: &[f32],
    cell: f32,
    lo: [f32; 2],
    hi: [f32; 2],
    p: &CrownsParams,
) -> (Raster, usize) {
    let mut r = Raster::covering(lo, hi, cell);
    let foot = p.footprint_m as f32;
    for (q, h) in cloud.xyz.iter().zip(hag) {
        if !h.is_finite() {
            continue;
        }
        let h = h.max(0.0);
        let (a, b) = r.index(q[0] - foot, q[1] - foot);
        let (c, d) = r.index(q[0] + foot, q[1] + foot);
        let own = r.index(q[0], q[1]);
        for j in b..=d {
            for i in a..=c {
                let (x, y) = r.center(i, j);
                let reached = (x - q[0]).hypot(y - q[1]) <= foot || (i, j) == own;
                if reached && !(r.get(i, j) >= h) {
                    r.set(i, j, h);
                }
            }
        }
    }
    close_holes(&mut r);
    let pits = raise_pits(&mut r, p.pit_m as f32);
    (r, pits)
}

/// Empty cells with data on at least 5 of their 8 sides take the mean of those (twice: a hole
/// two cells wide between sparse returns).
fn close_holes(r: &mut Raster) {
    for _ in 0..2 {
        let mut next = r.clone();
        for j in 0..r.ny {
            for i in 0..r.nx {
                if r.get(i, j).is_finite() {
                    continue;
                }
                let v: Vec<f32> = neighbours(r, i, j).collect();
                if v.len() >= 5 {
                    next.set(i, j, v.iter().sum::<f32>() / v.len() as f32);
                }
            }
        }
        *r = next;
    }
}

/// Cells more than `pit` below the median of their (at least 5) neighbours take that median;
/// how many did.
fn raise_pits(r: &mut Raster, pit: f32) -> usize {
    let mut next = r.clone();
    let mut pits = 0;
    for j in 0..r.ny {
        for i in 0..r.nx {
            let v = r.get(i, j);
            if !v.is_finite() {
                continue;
            }
            let mut n: Vec<f32> = neighbours(r, i, j).collect();
            if n.len() < 5 {
                continue;
            }
            n.sort_by(f32::total_cmp);
            let m = n[n.len() / 2];
            if v < m - pit {
                next.set(i, j, m);
                pits += 1;
            }
        }
    }
    *r = next;
    pits
}

/// `passes` of a 3 × 3 binomial kernel over the cells that hold data (NaN stays NaN).
pub fn smoothed(r: &Raster, passes: usize) -> Raster {
    let mut out = r.clone();
    for _ in 0..passes {
        let src = out.clone();
        for j in 0..src.ny {
            for i in 0..src.nx {
                let v = src.get(i, j);
                if !v.is_finite() {
                    continue;
                }
                let (mut sum, mut w) = (4.0 * v, 4.0);
                for (a, b) in RING {
                    let Some((u, t)) = src.offset(i, j, a, b) else {
                        continue;
                    };
                    let o = src.get(u, t);
                    if o.is_finite() {
                        let k = if a == 0 || b == 0 { 2.0 } else { 1.0 };
                        sum += k * o;
                        w += k;
                    }
                }
                out.set(i, j, sum / w);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pulse_deep_in_a_crown_is_raised_and_a_gap_is_not() {
        let mut r = Raster::nan(0.0, 0.0, 0.5, 9, 9);
        r.data.fill(20.0);
        r.set(4, 4, 8.0); // one pulse that went deep: a pit
        for j in 0..9 {
            for i in 6..9 {
                r.set(i, j, 0.0); // a gap three cells wide: ground
            }
        }
        let pits = raise_pits(&mut r, 1.0);
        assert_eq!(pits, 1);
        assert_eq!(r.get(4, 4), 20.0);
        assert_eq!(r.get(7, 4), 0.0);
    }
}
