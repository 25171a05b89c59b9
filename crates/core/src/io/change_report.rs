//! The change report: one self-contained HTML page for an auditor of a change between two
//! campaigns — the plot's carbon change with its paired interval beside the naive one, the
//! components, how the epochs were tied (monument movements), a map of the trees by fate and
//! ΔDBH, the ΔDBH histogram, and the terrain's change (M3C2) with its map. Written by `change` (change.html) and served by
//! `GET /v1/plots/{id}/change?format=html`.
use std::fmt::Write;

use super::html::{STYLE, esc, num};
use crate::change::{Change, Coregistration, Fate, SurfaceChange, TreeChange};
use crate::geometry::raster::Raster;
use crate::pipeline::biomass::Interval;

/// The fates in the order the map's legend lists them, with their colours.
const FATES: [(Fate, &str); 5] = [
    (Fate::Survivor, "#2a7"),
    (Fate::Ingrowth, "#27c"),
    (Fate::Died, "#b33"),
    (Fate::Felled, "#e80"),
    (Fate::Ambiguous, "#888"),
];

/// The change as one HTML document.
pub fn html(c: &Change) -> String {
    let mut h = String::with_capacity(32 * 1024);
    let title = format!("Change {} → {}: {}", c.from, c.to, c.plot);
    let _ = write!(
        h,
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>{t}</title><style>{STYLE}</style></head><body><h1>{t}</h1>",
        t = esc(&title)
    );
    carbon(&mut h, c);
    components(&mut h, c);
    coregistration(&mut h, &c.coregistration);
    fates(&mut h, &c.trees);
    map(&mut h, &c.trees);
    growth_histogram(&mut h, &c.trees);
    if let Some(t) = &c.terrain {
        terrain(&mut h, t);
    }
    let _ = write!(
        h,
        "<section id=\"parameters\"><h2>Parameters</h2><pre>{}</pre></section></body></html>",
        esc(&serde_json::to_string_pretty(&c.params).unwrap_or_default())
    );
    h
}

fn interval(i: &Interval) -> String {
    format!("{:+.2} [{:+.2}, {:+.2}]", i.mean, i.p2_5, i.p97_5)
}

fn carbon(h: &mut String, c: &Change) {
    let p = &c.plot_change;
    h.push_str("<section id=\"carbon-change\"><h2>Carbon change</h2>");
    if let Some(r) = &c.reason {
        let _ = write!(h, "<p class=\"bad\"><b>Not usable:</b> {}</p>", esc(r));
    }
    let years = c
        .years
        .map_or("unknown (no rates)".into(), |y| format!("{y:.2}"));
    let per_year = p.carbon_mg_ha_yr.as_ref().map_or("–".into(), interval);
    let _ = write!(
        h,
        "<table><tr><th class=\"l\">years between the campaigns</th><td>{years}</td></tr>\
         <tr><th class=\"l\">carbon change, paired (Mg C ha⁻¹, mean [95 %])</th><td id=\"delta-c\">{}</td></tr>\
         <tr><th class=\"l\">per year (Mg C ha⁻¹ yr⁻¹)</th><td>{per_year}</td></tr>\
         <tr><th class=\"l\">CO₂e (Mg CO₂e ha⁻¹)</th><td>{}</td></tr>\
         <tr><th class=\"l\">naive difference of the two stocks (Mg C ha⁻¹)</th><td>{:+.2} [{:+.2}, {:+.2}]</td></tr>\
         <tr><th class=\"l\">stocks: {} → {} (Mg C ha⁻¹)</th><td>{:.2} → {:.2}</td></tr>\
         <tr><th class=\"l\">paired interval width / naive</th><td>{:.2}</td></tr>\
         <tr><th class=\"l\">plot area (ha); trees left out</th><td>{:.4}; {}</td></tr>\
         <tr><th class=\"l\">Monte Carlo draws, seed</th><td>{}, {}</td></tr></table>",
        interval(&p.carbon_mg_ha),
        interval(&p.co2e_mg_ha),
        p.naive.difference_mg_ha,
        p.naive.p2_5,
        p.naive.p97_5,
        esc(&c.from),
        esc(&c.to),
        p.naive.from_mg_ha.mean,
        p.naive.to_mg_ha.mean,
        p.width_ratio,
        p.area_ha,
        p.trees_left_out,
        p.draws,
        p.seed
    );
    h.push_str(
        "<p>The paired interval draws the errors both campaigns share (allometry residual, wood \
         density, carbon fraction, coefficients) once per tree and the measurement errors \
         independently; the naive one treats the two stocks as independent.</p></section>",
    );
}

fn components(h: &mut String, c: &Change) {
    h.push_str("<section id=\"components\"><h2>Components</h2><table><tr><th class=\"l\">component</th><th>trees</th><th>Mg C ha⁻¹, mean [95 %]</th></tr>");
    for k in &c.plot_change.components {
        let _ = write!(
            h,
            "<tr><td class=\"l\">{}</td><td>{}</td><td>{}</td></tr>",
            esc(&k.name),
            k.trees,
            interval(&k.carbon_mg_ha)
        );
    }
    h.push_str("</table></section>");
}

fn coregistration(h: &mut String, r: &Coregistration) {
    let verdict = if r.pass {
        "pass".to_string()
    } else {
        format!(
            "<span class=\"bad\">fail: {}</span>",
            esc(&r.reasons.join("; "))
        )
    };
    let _ = write!(
        h,
        "<section id=\"coregistration\"><h2>Co-registration of the epochs</h2><table>\
         <tr><th class=\"l\">method</th><td>{:?}, {} ties</td></tr>\
         <tr><th class=\"l\">RMS residual (m)</th><td>{:.4}</td></tr>\
         <tr><th class=\"l\">error at the plot's edge (m, jackknife)</th><td>{}</td></tr>\
         <tr><th class=\"l\">similarity check: scale (ppm), RMS (m)</th><td>{}, {}</td></tr>\
         <tr><th class=\"l\">rotation (°), translation (m)</th><td>{:.4}, [{:.3}, {:.3}, {:.3}]</td></tr>\
         <tr><th class=\"l\">QC</th><td>{verdict}</td></tr></table>",
        r.method,
        r.used,
        r.rmse_m,
        num(r.error_at_radius_m, 4),
        num(r.similarity_scale_ppm, 1),
        num(r.similarity_rmse_m, 4),
        r.rotation_deg,
        r.translation_m[0],
        r.translation_m[1],
        r.translation_m[2]
    );
    if !r.monuments.is_empty() {
        h.push_str("<table id=\"monuments\"><tr><th class=\"l\">monument</th><th>dx (mm)</th><th>dy (mm)</th><th>dz (mm)</th><th>moved (mm)</th><th class=\"l\"></th></tr>");
        for m in &r.monuments {
            let _ = write!(
                h,
                "<tr><td class=\"l\">{}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td>{:.1}</td><td class=\"l\">{}</td></tr>",
                esc(&m.id),
                m.dx * 1e3,
                m.dy * 1e3,
                m.dz * 1e3,
                m.d * 1e3,
                if m.moved {
                    "<span class=\"bad\">moved: left out</span>"
                } else {
                    "stable"
                }
            );
        }
        h.push_str("</table>");
    }
    if !r.unpaired.is_empty() {
        let _ = write!(
            h,
            "<p>Measured in one campaign only: {}</p>",
            esc(&r.unpaired.join(", "))
        );
    }
    h.push_str("</section>");
}

fn colour(f: Fate) -> &'static str {
    FATES
        .iter()
        .find(|(g, _)| *g == f)
        .map_or("#888", |(_, c)| c)
}

fn fates(h: &mut String, trees: &[TreeChange]) {
    h.push_str("<section id=\"fates\"><h2>Trees by fate</h2><table><tr>");
    for (f, c) in FATES {
        let _ = write!(h, "<th style=\"color:{c}\">{}</th>", f.as_str());
    }
    h.push_str("</tr><tr>");
    for (f, _) in FATES {
        let n = trees.iter().filter(|t| t.fate == f).count();
        let _ = write!(h, "<td id=\"fate-{}\">{n}</td>", f.as_str());
    }
    h.push_str("</tr></table></section>");
}

/// The trees in the earlier campaign's frame, coloured by fate, a survivor's disc growing with
/// its ΔDBH; every mark's title tells the tree.
fn map(h: &mut String, trees: &[TreeChange]) {
    if trees.is_empty() {
        return;
    }
    let (mut lo, mut hi) = ([f64::MAX; 2], [f64::MIN; 2]);
    for t in trees {
        lo = [lo[0].min(t.x), lo[1].min(t.y)];
        hi = [hi[0].max(t.x), hi[1].max(t.y)];
    }
    let (size, pad) = (520.0, 20.0);
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(1.0);
    let k = (size - 2.0 * pad) / span;
    let _ = write!(
        h,
        "<section id=\"change-map\"><h2>Map</h2><svg id=\"fate-map\" width=\"{size}\" height=\"{size}\" role=\"img\" aria-label=\"trees by fate\"><rect width=\"{size}\" height=\"{size}\" fill=\"#fafafa\"/>"
    );
    for t in trees {
        let (x, y) = (pad + (t.x - lo[0]) * k, size - pad - (t.y - lo[1]) * k);
        let r = 3.0 + t.d_dbh_cm.map_or(0.0, |d| (d.max(0.0) * 2.0).min(9.0));
        let _ = write!(
            h,
            "<circle cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"{r:.1}\" fill=\"{}\" fill-opacity=\"0.8\"><title>{} {}→{}: {}; ΔDBH {} cm</title></circle>",
            colour(t.fate),
            t.fate.as_str(),
            t.from_id.map_or("–".into(), |i| i.to_string()),
            t.to_id.map_or("–".into(), |i| i.to_string()),
            esc(&t.reason),
            num(t.d_dbh_cm, 2)
        );
    }
    let _ = write!(
        h,
        "<text x=\"{pad}\" y=\"{}\">{span:.0} m across; a survivor's disc grows 2 px per cm of ΔDBH</text></svg></section>",
        size - 4.0
    );
}

/// The survivors' ΔDBH in 0.25 cm bins, negative growth included.
fn growth_histogram(h: &mut String, trees: &[TreeChange]) {
    let d: Vec<f64> = trees
        .iter()
        .filter(|t| t.fate == Fate::Survivor)
        .filter_map(|t| t.d_dbh_cm)
        .filter(|v| v.is_finite())
        .collect();
    if d.is_empty() {
        return;
    }
    let width = 0.25;
    let lo = (d.iter().copied().fold(f64::MAX, f64::min) / width).floor() * width;
    let hi = d.iter().copied().fold(f64::MIN, f64::max);
    let n = (((hi - lo) / width).floor() as usize + 1).min(200);
    let mut counts = vec![0usize; n];
    for v in &d {
        counts[(((v - lo) / width) as usize).min(n - 1)] += 1;
    }
    let most = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    let (w, ht, pad) = (420.0, 150.0, 25.0);
    let bw = (w - 2.0 * pad) / n as f64;
    let _ = write!(
        h,
        "<section id=\"growth\"><h2>Diameter growth of the survivors</h2><svg id=\"d-dbh-histogram\" width=\"{w}\" height=\"{ht}\" role=\"img\" aria-label=\"ΔDBH, cm\">"
    );
    for (i, c) in counts.iter().enumerate() {
        let bh = *c as f64 / most * (ht - 2.0 * pad);
        let from = lo + i as f64 * width;
        let _ = write!(
            h,
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"{}\"><title>{from:.2}–{:.2} cm: {c}</title></rect>",
            pad + i as f64 * bw,
            ht - pad - bh,
            (bw - 1.0).max(0.5),
            if from < 0.0 { "#c66" } else { "#7a9" },
            from + width
        );
    }
    let _ = write!(
        h,
        "<text x=\"{pad}\" y=\"{}\">{lo:.2}</text><text x=\"{}\" y=\"{}\" text-anchor=\"end\">{:.2} ΔDBH, cm</text><text x=\"{pad}\" y=\"12\">{} survivors, most {most} per bin</text></svg></section>",
        ht - 8.0,
        w - pad,
        ht - 8.0,
        lo + n as f64 * width,
        d.len()
    );
}

/// The terrain's M3C2: its counts and distances, and the DoD map (cells within the median
/// level of detection grey, the others red where the ground rose and blue where it fell).
fn terrain(h: &mut String, t: &SurfaceChange) {
    let m = &t.metrics;
    let mm = |v: Option<f64>| num(v.map(|v| v * 1000.0), 1);
    let _ = write!(
        h,
        "<section id=\"terrain-change\"><h2>Terrain change (M3C2)</h2><table>\
         <tr><th class=\"l\">core points; measured</th><td>{}; {}</td></tr>\
         <tr><th class=\"l\">significant at 95 % (share)</th><td id=\"terrain-significant\">{} ({})</td></tr>\
         <tr><th class=\"l\">mean distance of the significant (mm)</th><td>{}</td></tr>\
         <tr><th class=\"l\">mean, median distance of all measured (mm)</th><td>{}, {}</td></tr>\
         <tr><th class=\"l\">median level of detection (mm)</th><td>{}</td></tr>\
         <tr><th class=\"l\">co-registration error in it (mm)</th><td>{:.1}</td></tr></table>",
        m.core_points,
        m.measured,
        m.significant,
        num(m.share_significant, 3),
        mm(m.mean_significant_m),
        mm(m.mean_m),
        mm(m.median_m),
        mm(m.median_lod95_m),
        t.registration_error_m * 1000.0
    );
    if let Some(r) = &m.reason {
        let _ = write!(h, "<p class=\"bad\">{}</p>", esc(r));
    }
    dod_map(h, &t.dod, m.median_lod95_m.unwrap_or(0.0));
    h.push_str("</section>");
}

/// Cells of the DoD averaged into at most 80 per side, drawn north up.
fn dod_map(h: &mut String, dod: &Raster, lod: f64) {
    let side = 80;
    let step = dod.nx.max(dod.ny).div_ceil(side).max(1);
    let (nx, ny) = (dod.nx.div_ceil(step), dod.ny.div_ceil(step));
    if nx == 0 || ny == 0 {
        return;
    }
    let mut cells = vec![f64::NAN; nx * ny];
    for (bj, row) in cells.chunks_mut(nx).enumerate() {
        for (bi, cell) in row.iter_mut().enumerate() {
            let vals: Vec<f64> = (bj * step..((bj + 1) * step).min(dod.ny))
                .flat_map(|j| (bi * step..((bi + 1) * step).min(dod.nx)).map(move |i| (i, j)))
                .map(|(i, j)| dod.get(i, j) as f64)
                .filter(|v| v.is_finite())
                .collect();
            if !vals.is_empty() {
                *cell = vals.iter().sum::<f64>() / vals.len() as f64;
            }
        }
    }
    let top = cells
        .iter()
        .filter(|v| v.is_finite())
        .fold(lod.max(1e-3), |a, v| a.max(v.abs()));
    let px = (480.0 / nx.max(ny) as f64).floor().max(1.0);
    let (w, ht) = (nx as f64 * px, ny as f64 * px + 18.0);
    let _ = write!(
        h,
        "<svg id=\"dod-map\" width=\"{w}\" height=\"{ht}\" role=\"img\" aria-label=\"terrain change, m\">"
    );
    for (k, v) in cells.iter().enumerate().filter(|(_, v)| v.is_finite()) {
        let (i, j) = (k % nx, k / nx);
        let fill = if v.abs() <= lod {
            "#ddd".to_string()
        } else {
            let a = (v.abs() / top).clamp(0.15, 1.0);
            let (r, g, b) = if *v > 0.0 {
                (200, 40, 40)
            } else {
                (40, 80, 200)
            };
            format!("rgba({r},{g},{b},{a:.2})")
        };
        let _ = write!(
            h,
            "<rect x=\"{:.0}\" y=\"{:.0}\" width=\"{px}\" height=\"{px}\" fill=\"{fill}\"><title>{:+.1} mm</title></rect>",
            i as f64 * px,
            (ny - 1 - j) as f64 * px,
            v * 1000.0
        );
    }
    let _ = write!(
        h,
        "<text x=\"2\" y=\"{}\">{:.1} m cells; grey within the level of detection ({:.1} mm); red up, blue down, full colour at {:.1} mm</text></svg>",
        ht - 4.0,
        dod.cell as f64 * step as f64,
        lod * 1000.0,
        top * 1000.0
    );
}
