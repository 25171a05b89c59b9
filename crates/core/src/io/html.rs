//! The plot report: one self-contained HTML file (inline SVG figures, PNG rasters as data URLs,
//! no script, no network) that an auditor reads to check a run: the stock and its uncertainty,
//! the stem map, each flagged tree's cross-section and stem curve, the terrain and canopy,
//! the registration and inventory QC, and what reproduces the number.
use std::fmt::Write as _;

use base64::Engine as _;
use serde::{Deserialize, Serialize};

use crate::geometry::raster::Raster;
use crate::pipeline::inventory::{Obs, Validation};
use crate::pipeline::qsm::Cylinder;
use crate::pipeline::{
    CrossSection, CurveRow, Flag, InputFile, Output, PlotSummary, TreeQsm, TreeRow,
};

/// What the report needs beyond the stored tables: kept with a run so the service can render
/// its report later.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Figures {
    /// Breast-height cross-sections.
    pub sections: Vec<CrossSection>,
    /// The plot outline (world m).
    pub boundary: Vec<[f64; 2]>,
    /// Input scans with their hashes.
    pub inputs: Vec<InputFile>,
    /// DTM hillshade as PNG (base64).
    pub hillshade_png: String,
    /// CHM as PNG (base64), on the DTM's grid.
    pub chm_png: String,
    /// Their extent (world m: x0, y0, x1, y1).
    pub extent: [f64; 4],
    /// The CHM's highest value (m), for its colour scale.
    pub chm_max_m: f64,
}

impl Figures {
    /// The figures of a run's output.
    pub fn of(out: &Output) -> Figures {
        let o = out.summary.origin;
        let d = &out.dtm;
        let extent = [
            o[0] + d.x0 as f64,
            o[1] + d.y0 as f64,
            o[0] + d.x0 as f64 + d.nx as f64 * d.cell as f64,
            o[1] + d.y0 as f64 + d.ny as f64 * d.cell as f64,
        ];
        let chm_max = out
            .chm
            .data
            .iter()
            .copied()
            .filter(|v| v.is_finite())
            .fold(0.0f32, f32::max) as f64;
        Figures {
            sections: out.sections.clone(),
            boundary: out.boundary.clone(),
            inputs: out.inputs.clone(),
            hillshade_png: png_base64(&hillshade(d), d.nx, d.ny),
            chm_png: png_base64(&ramp(&out.chm, chm_max.max(1.0)), out.chm.nx, out.chm.ny),
            extent,
            chm_max_m: chm_max,
        }
    }
}

/// Grey hillshade (sun from the north-west at 45°), NaN cells transparent; RGBA rows top first.
fn hillshade(r: &Raster) -> Vec<u8> {
    let (az, alt) = (315f64.to_radians(), 45f64.to_radians());
    let c = r.cell as f64;
    let at = |i: isize, j: isize| -> Option<f64> {
        let (i, j) = (i.clamp(0, r.nx as isize - 1), j.clamp(0, r.ny as isize - 1));
        let v = r.get(i as usize, j as usize);
        v.is_finite().then_some(v as f64)
    };
    rgba_rows(r, |i, j| {
        let z = at(i as isize, j as isize)?;
        let (i, j) = (i as isize, j as isize);
        let dx = (at(i + 1, j).unwrap_or(z) - at(i - 1, j).unwrap_or(z)) / (2.0 * c);
        let dy = (at(i, j + 1).unwrap_or(z) - at(i, j - 1).unwrap_or(z)) / (2.0 * c);
        let slope = dx.hypot(dy).atan();
        let aspect = dy.atan2(-dx);
        let shade = alt.sin() * slope.cos()
            + alt.cos() * slope.sin() * (az - std::f64::consts::FRAC_PI_2 - aspect).cos();
        let g = (255.0 * shade.clamp(0.0, 1.0)) as u8;
        Some([g, g, g])
    })
}

/// CHM as a green ramp from 0 to `max` m.
fn ramp(r: &Raster, max: f64) -> Vec<u8> {
    rgba_rows(r, |i, j| {
        let v = r.get(i, j);
        if !v.is_finite() {
            return None;
        }
        let t = (v as f64 / max).clamp(0.0, 1.0);
        Some([
            (240.0 - 220.0 * t) as u8,
            (245.0 - 120.0 * t) as u8,
            (220.0 - 200.0 * t) as u8,
        ])
    })
}

/// RGBA pixels of a raster, north (last row) first.
fn rgba_rows(r: &Raster, colour: impl Fn(usize, usize) -> Option<[u8; 3]>) -> Vec<u8> {
    let mut px = Vec::with_capacity(r.nx * r.ny * 4);
    for j in (0..r.ny).rev() {
        for i in 0..r.nx {
            match colour(i, j) {
                Some([a, b, c]) => px.extend([a, b, c, 255]),
                None => px.extend([0, 0, 0, 0]),
            }
        }
    }
    px
}

fn png_base64(rgba: &[u8], w: usize, h: usize) -> String {
    let mut bytes = Vec::new();
    let mut enc = png::Encoder::new(&mut bytes, w.max(1) as u32, h.max(1) as u32);
    enc.set_color(png::ColorType::Rgba);
    enc.set_depth(png::BitDepth::Eight);
    let written = enc
        .write_header()
        .and_then(|mut wr| wr.write_image_data(rgba));
    if written.is_err() || w == 0 || h == 0 {
        return String::new();
    }
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// What a report shows.
pub struct Report<'a> {
    /// The plot summary: status, stock, QC, provenance.
    pub summary: &'a PlotSummary,
    /// One row per tree.
    pub trees: &'a [TreeRow],
    /// Stem-curve sections.
    pub curves: &'a [CurveRow],
    /// Cross-sections, rasters, outline, inputs.
    pub figures: &'a Figures,
    /// Cylinder models of the trees whose cards are shown (others may be left out).
    pub qsm: &'a [TreeQsm],
    /// Against the plot's field inventory, when it has one.
    pub inventory: Option<Inventory<'a>>,
    /// Cards for every tree, not only the flagged ones.
    pub all_trees: bool,
}

/// A run's trees matched to the plot's field inventory.
#[derive(Clone, Copy)]
pub struct Inventory<'a> {
    /// Detection and agreement metrics, and the matched pairs.
    pub validation: &'a Validation,
    /// The inventory's trees (positions in the plot's CRS).
    pub reference: &'a [Obs],
}

/// The report as one HTML document.
pub fn html(r: &Report) -> String {
    let s = r.summary;
    let mut h = String::with_capacity(64 * 1024);
    let _ = write!(
        h,
        "<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>Plot report: {name}</title><style>{STYLE}</style></head><body><h1>Plot report: {name}</h1>",
        name = esc(&s.plot)
    );
    stock(&mut h, s);
    stem_map(&mut h, r);
    histograms(&mut h, r.trees);
    height_model(&mut h, s.height_model.as_ref(), r.trees);
    if let Some(f) = &s.fusion {
        fusion(&mut h, f);
    }
    rasters(&mut h, r.figures);
    tree_cards(&mut h, r);
    if let Some(reg) = &s.registration {
        registration(&mut h, reg);
    }
    if let Some(inv) = r.inventory {
        validation(&mut h, inv);
    }
    provenance(&mut h, r);
    h.push_str("</body></html>");
    h
}

pub(crate) const STYLE: &str = "body{font-family:system-ui,sans-serif;max-width:1100px;margin:1em auto;padding:0 1em;color:#222}table{border-collapse:collapse;margin:.5em 0}td,th{border:1px solid #ccc;padding:2px 6px;text-align:right}th{background:#f3f3f3}td.l,th.l{text-align:left}.card{display:inline-block;vertical-align:top;border:1px solid #ddd;margin:4px;padding:4px}.bad{color:#b00}svg text{font-size:11px}pre{white-space:pre-wrap;background:#f7f7f7;padding:.5em}";

/// HTML-escaped text.
pub(crate) fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

pub(crate) fn num(v: Option<f64>, digits: usize) -> String {
    v.filter(|v| v.is_finite())
        .map_or("–".into(), |v| format!("{v:.digits$}"))
}

fn stock(h: &mut String, s: &PlotSummary) {
    h.push_str("<section id=\"stock\"><h2>Stock</h2>");
    let _ = write!(
        h,
        "<p>Status <b id=\"status\">{}</b>{}; {} trees ({} inside the plot), area {} ha ({}), basal area {} m² ha⁻¹, {} stems ha⁻¹.</p>",
        s.status.as_str(),
        s.reason.as_ref().map_or(String::new(), |r| format!(
            ": <span class=\"bad\">{}</span>",
            esc(r)
        )),
        s.trees,
        s.trees_inside,
        num(s.area_ha, 4),
        esc(&s.area_source),
        num(s.basal_area_m2_ha, 2),
        num(s.stems_ha, 0),
    );
    let Some(c) = &s.carbon else {
        h.push_str("<p class=\"bad\">No stock: the plot could not be measured.</p></section>");
        return;
    };
    h.push_str("<table><tr><th class=\"l\"></th><th>mean</th><th>2.5 %</th><th>97.5 %</th><th>SD</th></tr>");
    for (name, id, i) in [
        ("AGB, Mg ha⁻¹", "agb", &c.agb_mg_ha),
        ("Carbon, Mg C ha⁻¹", "carbon", &c.carbon_mg_ha),
        ("CO₂e, Mg ha⁻¹", "co2e", &c.co2e_mg_ha),
    ] {
        let _ = write!(
            h,
            "<tr><td class=\"l\">{name}</td><td id=\"{id}-mean\">{:.2}</td><td>{:.2}</td><td>{:.2}</td><td>{:.2}</td></tr>",
            i.mean, i.p2_5, i.p97_5, i.sd
        );
    }
    let _ = write!(
        h,
        "</table><p>{} trees counted, {} without biomass; routes {}; {} Monte Carlo draws (seed {}).</p><p id=\"wood-density\">Wood density: {} (trees counted per level; <code>default</code> is <code>biomass.default_wood_density</code>, flagged <code>wd_default</code>). Table: {}.</p>",
        c.trees_counted,
        c.trees_without_biomass,
        esc(&format!("{:?}", c.routes)),
        c.draws,
        c.seed,
        esc(&c.wood_density_line()),
        esc(&c.wood_density_source)
    );
    mc_histogram(h, c);
    if !c.uncertainty.is_empty() {
        h.push_str("<h3>Error sources (each drawn alone)</h3><table><tr><th class=\"l\">source</th><th>carbon SD, Mg C ha⁻¹</th><th>share of variance</th><th class=\"l\"></th></tr>");
        for u in &c.uncertainty {
            let _ = write!(
                h,
                "<tr><td class=\"l\">{}</td><td>{:.3}</td><td>{:.1} %</td><td class=\"l\"><svg width=\"200\" height=\"10\"><rect width=\"{:.1}\" height=\"10\" fill=\"#4a7\"/></svg></td></tr>",
                esc(&u.source),
                u.carbon_sd_mg_ha,
                100.0 * u.share,
                200.0 * u.share
            );
        }
        h.push_str("</table>");
    }
    h.push_str("</section>");
}

fn mc_histogram(h: &mut String, c: &crate::pipeline::biomass::PlotCarbon) {
    let hist = &c.carbon_histogram;
    let top = hist.counts.iter().copied().max().unwrap_or(0).max(1) as f64;
    if hist.counts.is_empty() || hist.hi <= hist.lo {
        return;
    }
    let (w, ht, pad) = (520.0, 160.0, 30.0);
    let x = |v: f64| pad + (v - hist.lo) / (hist.hi - hist.lo) * (w - 2.0 * pad);
    let bw = (w - 2.0 * pad) / hist.counts.len() as f64;
    let _ = write!(
        h,
        "<h3>Monte Carlo distribution of the carbon stock</h3><svg id=\"mc\" width=\"{w}\" height=\"{ht}\" role=\"img\" aria-label=\"carbon draws histogram\">"
    );
    for (k, n) in hist.counts.iter().enumerate() {
        let bh = *n as f64 / top * (ht - 2.0 * pad);
        let _ = write!(
            h,
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"#8ab\"/>",
            pad + k as f64 * bw,
            ht - pad - bh,
            bw - 0.5
        );
    }
    let i = &c.carbon_mg_ha;
    for (v, label) in [(i.p2_5, "2.5 %"), (i.mean, "mean"), (i.p97_5, "97.5 %")] {
        let _ = write!(
            h,
            "<line x1=\"{0:.1}\" x2=\"{0:.1}\" y1=\"{1}\" y2=\"{2}\" stroke=\"#c33\"/><text x=\"{0:.1}\" y=\"{3}\" text-anchor=\"middle\">{label} {v:.2}</text>",
            x(v),
            pad - 4.0,
            ht - pad,
            pad - 8.0
        );
    }
    let _ = write!(
        h,
        "<text x=\"{pad}\" y=\"{}\">{:.2}</text><text x=\"{}\" y=\"{}\" text-anchor=\"end\">{:.2} Mg C ha⁻¹</text></svg>",
        ht - 10.0,
        hist.lo,
        w - pad,
        ht - 10.0,
        hist.hi
    );
}

/// Plan view: trees as circles scaled by DBH (inside the plot green, flagged orange,
/// outside grey), trees without a DBH as crosses, the outline and the scanner stations.
fn stem_map(h: &mut String, r: &Report) {
    let f = r.figures;
    let (lo, hi) = extent(r);
    if !lo[0].is_finite() {
        h.push_str("<section id=\"map\"><h2>Stem map</h2><p>No trees.</p></section>");
        return;
    }
    let span = (hi[0] - lo[0]).max(hi[1] - lo[1]).max(5.0) + 4.0;
    let size = 640.0;
    let k = size / span;
    let (x0, y1) = (lo[0] - 2.0, lo[1] - 2.0 + span);
    let px = |x: f64| (x - x0) * k;
    let py = |y: f64| (y1 - y) * k;
    let _ = write!(
        h,
        "<section id=\"map\"><h2>Stem map</h2><svg id=\"stem-map\" width=\"{size}\" height=\"{size}\" viewBox=\"0 0 {size} {size}\" role=\"img\" aria-label=\"stem map\" style=\"border:1px solid #ccc\">"
    );
    if !f.boundary.is_empty() {
        let pts: Vec<String> = f
            .boundary
            .iter()
            .map(|p| format!("{:.1},{:.1}", px(p[0]), py(p[1])))
            .collect();
        let _ = write!(
            h,
            "<polygon points=\"{}\" fill=\"none\" stroke=\"#555\" stroke-dasharray=\"4 3\"/>",
            pts.join(" ")
        );
    }
    stations(h, r, (lo, hi), &px, &py);
    for t in r.trees {
        tree_mark(h, t, k, &px, &py);
    }
    if let Some(inv) = r.inventory {
        inventory_marks(h, inv, r.trees, &px, &py);
    }
    scale_bar(h, k, size);
    h.push_str("</svg><p>Circles 5 × the stem's radius: green clean, orange flagged, grey outside the plot; crosses: no diameter at breast height; triangles: scanner stations. With an inventory: a line joins each tree to the field tree it matched, a dashed ring marks a tree the field did not record (committed), a blue plus a field tree the scan missed (omitted).</p></section>");
}

/// The map's extent (world m): trees, outline and field trees; infinite without any.
fn extent(r: &Report) -> ([f64; 2], [f64; 2]) {
    let mut lo = [f64::INFINITY; 2];
    let mut hi = [f64::NEG_INFINITY; 2];
    let mut grow = |x: f64, y: f64| {
        lo = [lo[0].min(x), lo[1].min(y)];
        hi = [hi[0].max(x), hi[1].max(y)];
    };
    for t in r.trees {
        grow(t.x, t.y);
    }
    for p in &r.figures.boundary {
        grow(p[0], p[1]);
    }
    let reference = r.inventory.map_or(&[][..], |i| i.reference);
    for o in reference {
        grow(o.x, o.y);
    }
    (lo, hi)
}

/// The scanner stations within 50 m of the map's extent, as triangles.
fn stations(
    h: &mut String,
    r: &Report,
    (lo, hi): ([f64; 2], [f64; 2]),
    px: &dyn Fn(f64) -> f64,
    py: &dyn Fn(f64) -> f64,
) {
    let Some(reg) = &r.summary.registration else {
        return;
    };
    let o = r.summary.origin;
    for s in &reg.scans {
        // The scanner sits at its scan frame's origin: the transform's translation.
        let (x, y) = (s.matrix[0][3] + o[0], s.matrix[1][3] + o[1]);
        if (lo[0] - 50.0..hi[0] + 50.0).contains(&x) && (lo[1] - 50.0..hi[1] + 50.0).contains(&y) {
            let _ = write!(
                h,
                "<path class=\"station\" d=\"M{:.1} {:.1} l6 10 h-12 z\" fill=\"#36c\"><title>scan {}</title></path>",
                px(x),
                py(y) - 6.0,
                s.scan
            );
        }
    }
}

/// One tree on the map (`k` pixels a metre): a circle by its DBH, or a cross without one.
fn tree_mark(
    h: &mut String,
    t: &TreeRow,
    k: f64,
    px: &dyn Fn(f64) -> f64,
    py: &dyn Fn(f64) -> f64,
) {
    let (cx, cy) = (px(t.x), py(t.y));
    let title = format!(
        "tree {}: DBH {} cm, height {} m{}",
        t.tree_id,
        num(t.dbh_cm, 1),
        num(t.height_m, 1),
        if t.flags.is_empty() {
            String::new()
        } else {
            format!(", flags {}", crate::pipeline::Flag::join(&t.flags))
        }
    );
    let colour = if !t.inside_plot {
        "#999"
    } else if t.flags.is_empty() {
        "#2a8"
    } else {
        "#e80"
    };
    match t.dbh_cm {
        Some(d) => {
            // Drawn at 5 × the stem's radius so that small stems stay visible.
            let rad = (d / 200.0 * 5.0 * k).max(2.5);
            let _ = write!(
                h,
                "<g class=\"tree\" data-tree-id=\"{id}\"><circle cx=\"{cx:.1}\" cy=\"{cy:.1}\" r=\"{rad:.1}\" fill=\"{colour}\" fill-opacity=\"0.6\" stroke=\"{colour}\"/><text x=\"{:.1}\" y=\"{:.1}\">{id}</text><title>{}</title></g>",
                cx + rad + 1.0,
                cy + 4.0,
                esc(&title),
                id = t.tree_id
            );
        }
        None => {
            let _ = write!(
                h,
                "<g class=\"tree unmeasured\" data-tree-id=\"{id}\"><path d=\"M{:.1} {:.1} l8 8 m0 -8 l-8 8\" stroke=\"#c33\" stroke-width=\"2\"/><title>{}</title></g>",
                cx - 4.0,
                cy - 4.0,
                esc(&title),
                id = t.tree_id
            );
        }
    }
}

/// The inventory on the stem map: matched pairs joined, committed trees ringed, omitted field
/// trees as plus signs (`data-ref-id`).
fn inventory_marks(
    h: &mut String,
    inv: Inventory,
    trees: &[TreeRow],
    px: &dyn Fn(f64) -> f64,
    py: &dyn Fn(f64) -> f64,
) {
    let matched_ref = |id: &str| inv.validation.pairs.iter().any(|p| p.reference == id);
    for t in trees {
        let id = t.tree_id.to_string();
        match inv.validation.pairs.iter().find(|p| p.detected == id) {
            Some(p) => {
                if let Some(o) = inv.reference.iter().find(|o| o.id == p.reference) {
                    let _ = write!(
                        h,
                        "<line class=\"matched\" x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"#36c\"/>",
                        px(t.x),
                        py(t.y),
                        px(o.x),
                        py(o.y)
                    );
                }
            }
            None => {
                let _ = write!(
                    h,
                    "<circle class=\"committed\" cx=\"{:.1}\" cy=\"{:.1}\" r=\"9\" fill=\"none\" stroke=\"#c33\" stroke-dasharray=\"3 2\"/>",
                    px(t.x),
                    py(t.y)
                );
            }
        }
    }
    for o in inv.reference.iter().filter(|o| !matched_ref(&o.id)) {
        let _ = write!(
            h,
            "<g class=\"omitted\" data-ref-id=\"{}\"><path d=\"M{:.1} {:.1} h10 m-5 -5 v10\" stroke=\"#36c\" stroke-width=\"2\"/><title>field tree {} missed by the scan</title></g>",
            esc(&o.id),
            px(o.x) - 5.0,
            py(o.y),
            esc(&o.id)
        );
    }
}

/// A 5 or 10 m bar in the lower left of an SVG drawn at `k` pixels per metre.
fn scale_bar(h: &mut String, k: f64, size: f64) {
    let m = if 10.0 * k < size / 3.0 { 10.0 } else { 5.0 };
    let _ = write!(
        h,
        "<g class=\"scale\"><rect x=\"10\" y=\"{:.1}\" width=\"{:.1}\" height=\"4\" fill=\"#000\"/><text x=\"10\" y=\"{:.1}\">{m} m</text></g>",
        size - 14.0,
        m * k,
        size - 18.0
    );
}

fn histograms(h: &mut String, trees: &[TreeRow]) {
    h.push_str("<section id=\"distributions\"><h2>Diameters and heights</h2>");
    let dbh: Vec<f64> = trees.iter().filter_map(|t| t.dbh_cm).collect();
    let ht: Vec<f64> = trees.iter().filter_map(|t| t.height_m).collect();
    bars(h, "dbh-histogram", &dbh, 5.0, "DBH, cm");
    bars(h, "height-histogram", &ht, 2.0, "height, m");
    h.push_str("</section>");
}

/// What the aerial scan's tops did, and its QC.
fn fusion(h: &mut String, f: &crate::pipeline::fusion::FusionReport) {
    let verdict = match &f.reason {
        None => "pass".to_string(),
        Some(r) => format!("<span class=\"bad\">fail, not used: {}</span>", esc(r)),
    };
    let _ = write!(
        h,
        "<section id=\"fusion\"><h2>Aerial tops</h2><table>\
         <tr><th class=\"l\">aerial points; crown apices</th><td>{}; {}</td></tr>\
         <tr><th class=\"l\">TLS trees under an apex; heights taken from it</th><td>{}; {}</td></tr>\
         <tr><th class=\"l\">median apex − TLS top seen (m); agreeing within fusion.agree_m</th><td>{}; {}</td></tr>\
         <tr><th class=\"l\">median stem-to-apex distance (m)</th><td>{}</td></tr>\
         <tr><th class=\"l\">QC</th><td id=\"fusion-qc\">{verdict}</td></tr></table>",
        f.points,
        f.apices,
        f.linked,
        f.heights_from_aerial,
        num(f.median_difference_m, 2),
        f.agreeing,
        num(f.median_offset_m, 2)
    );
    if let Some(c) = &f.coregistration {
        coregistration(h, c);
    }
    h.push_str("</section>");
}

/// The TLS put into the aerial frame: the motion, its errors, the residuals and the QC.
fn coregistration(h: &mut String, c: &crate::pipeline::fusion::CoregReport) {
    let f3 = |v: Option<[f64; 3]>| {
        v.map_or("–".to_string(), |v| {
            format!("{:.3}, {:.3}, {:.3}", v[0], v[1], v[2])
        })
    };
    let motion = c.motion.map_or("–".to_string(), |m| {
        format!(
            "heading {:.2}°{} ± {}°; shift (E, N, up) {} ± {} m",
            m.heading_deg,
            if m.mirrored { " mirrored" } else { "" },
            num(c.heading_sd_deg, 2),
            f3(c.shift_m),
            f3(c.shift_sd_m)
        )
    });
    let applied = match (c.pass, c.moved) {
        (true, true) => "pass: the TLS was moved into the aerial frame".to_string(),
        (true, false) => format!(
            "pass: the frames agree (largest move {} m, within the fit's error): not moved",
            num(c.largest_move_m, 2)
        ),
        _ => format!(
            "<span class=\"bad\">fail: {}</span>",
            esc(c.reason.as_deref().unwrap_or(""))
        ),
    };
    let runner = c.runner_up.map_or("–".to_string(), |(hd, mir, k)| {
        format!("{hd:.0}°{} at {k:.2}", if mir { " mirrored" } else { "" })
    });
    let _ = write!(
        h,
        "<h3>Co-registration to the aerial cloud</h3><table>         <tr><th class=\"l\">motion</th><td id=\"coreg-motion\">{motion}</td></tr>         <tr><th class=\"l\">canopy correlation over cells; runner-up; ambiguity</th><td>{} over {}; {runner}; {}</td></tr>         <tr><th class=\"l\">apex pairs (TLS, aerial apices); plan RMS (m)</th><td>{} ({}, {}); {}</td></tr>         <tr><th class=\"l\">ground cells; height RMS (m)</th><td>{}; {}</td></tr>         <tr><th class=\"l\">QC</th><td id=\"coreg-qc\">{applied}</td></tr></table>",
        num(c.correlation, 3),
        c.cells,
        num(c.ambiguity, 2),
        c.apex_pairs,
        c.tls_apices,
        c.aerial_apices,
        num(c.apex_rmse_m, 2),
        c.ground_cells,
        num(c.ground_rmse_m, 3)
    );
}

/// Where the heights came from, and the plot's height–diameter curve with the trees it was
/// fitted on (grey) and the trees that took its height (orange, each at its measured height
/// with a line to the model's).
fn height_model(
    h: &mut String,
    m: Option<&crate::pipeline::height_model::HdModel>,
    trees: &[TreeRow],
) {
    use crate::pipeline::height_model::HeightSource;
    let count = |s: HeightSource| trees.iter().filter(|t| t.height_source == Some(s)).count();
    let none = trees.iter().filter(|t| t.height_m.is_none()).count();
    let _ = write!(
        h,
        "<section id=\"height-model\"><h2>Heights</h2><p>Height sources: <b id=\"height-tls\">{}</b> from the scan, <b id=\"height-uav\">{}</b> from the aerial scan's crown apices, <b id=\"height-hd\">{}</b> from the height–diameter model, {none} without a height.</p>",
        count(HeightSource::Tls),
        count(HeightSource::Uav),
        count(HeightSource::HdModel)
    );
    let Some(m) = m else {
        h.push_str("<p>No height–diameter model: too few trees with a DBH and a top the scan saw.</p></section>");
        return;
    };
    let _ = write!(
        h,
        "<p>Näslund model H = 1.3 + D² / ({:.3} + {:.4}·D)², fitted on {} of {} well-measured trees (DBH {:.1}–{:.1} cm); residual SD {:.1} % of the height, RMSE {:.2} m.</p>",
        m.a,
        m.b,
        m.trees,
        m.candidates,
        m.dbh_range_cm[0],
        m.dbh_range_cm[1],
        100.0 * m.sd_log,
        m.rmse_m
    );
    if !m.used {
        h.push_str("<p class=\"bad\">Not used: the heights do not follow one curve (residual SD above <code>height_model.max_sd_log</code>); every height is the scan's.</p>");
    }
    let modelled: Vec<(f64, f64, f64)> = trees
        .iter()
        .filter(|t| t.height_source == Some(HeightSource::HdModel))
        .filter_map(|t| {
            Some((
                t.dbh_cm?,
                t.height_m?,
                t.height_measured_m.unwrap_or(f64::NAN),
            ))
        })
        .collect();
    let dmax = m
        .points
        .iter()
        .map(|p| p[0])
        .chain(modelled.iter().map(|p| p.0))
        .fold(10.0, f64::max)
        * 1.05;
    let hmax = m
        .points
        .iter()
        .map(|p| p[1])
        .chain(modelled.iter().flat_map(|p| [p.1, p.2]))
        .filter(|v| v.is_finite())
        .fold(5.0, f64::max)
        * 1.05;
    let (w, ht, pad) = (420.0, 260.0, 30.0);
    let px = |d: f64| pad + d / dmax * (w - 2.0 * pad);
    let py = |v: f64| ht - pad - v / hmax * (ht - 2.0 * pad);
    let _ = write!(
        h,
        "<svg id=\"hd-curve\" width=\"{w}\" height=\"{ht}\" role=\"img\" aria-label=\"height against DBH\">"
    );
    for p in &m.points {
        let _ = write!(
            h,
            "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"2.5\" fill=\"#999\"/>",
            px(p[0]),
            py(p[1])
        );
    }
    let path: Vec<String> = (0..=40)
        .map(|k| {
            let d = m.dbh_range_cm[0] + (m.dbh_range_cm[1] - m.dbh_range_cm[0]) * k as f64 / 40.0;
            format!("{:.1},{:.1}", px(d), py(m.height(d)))
        })
        .collect();
    let _ = write!(
        h,
        "<polyline points=\"{}\" fill=\"none\" stroke=\"#27c\" stroke-width=\"2\"/>",
        path.join(" ")
    );
    for (d, model, measured) in &modelled {
        if measured.is_finite() {
            let _ = write!(
                h,
                "<line x1=\"{0:.1}\" y1=\"{1:.1}\" x2=\"{0:.1}\" y2=\"{2:.1}\" stroke=\"#e80\"/>",
                px(*d),
                py(*measured),
                py(*model)
            );
        }
        let _ = write!(
            h,
            "<circle class=\"modelled\" cx=\"{:.1}\" cy=\"{:.1}\" r=\"3\" fill=\"#e80\"><title>DBH {d:.1} cm: model {model:.1} m, measured {} m</title></circle>",
            px(*d),
            py(*model),
            num(Some(*measured), 1)
        );
    }
    let _ = write!(
        h,
        "<text x=\"{pad}\" y=\"12\">height, m (top {hmax:.0})</text><text x=\"{}\" y=\"{}\" text-anchor=\"end\">DBH, cm ({dmax:.0})</text></svg></section>",
        w - pad,
        ht - 8.0
    );
}

/// A histogram of `v` in bins of `width`.
fn bars(h: &mut String, id: &str, v: &[f64], width: f64, label: &str) {
    if v.is_empty() {
        return;
    }
    let top = v.iter().copied().fold(0.0, f64::max);
    let n = ((top / width).floor() as usize + 1).min(100);
    let mut counts = vec![0usize; n];
    for x in v {
        counts[((x / width) as usize).min(n - 1)] += 1;
    }
    let most = counts.iter().copied().max().unwrap_or(1).max(1) as f64;
    let (w, ht, pad) = (420.0, 150.0, 25.0);
    let bw = (w - 2.0 * pad) / n as f64;
    let _ = write!(
        h,
        "<svg id=\"{id}\" width=\"{w}\" height=\"{ht}\" role=\"img\" aria-label=\"{label}\">"
    );
    for (k, c) in counts.iter().enumerate() {
        let bh = *c as f64 / most * (ht - 2.0 * pad);
        let _ = write!(
            h,
            "<rect x=\"{:.1}\" y=\"{:.1}\" width=\"{:.1}\" height=\"{bh:.1}\" fill=\"#7a9\"><title>{:.0}–{:.0}: {c}</title></rect>",
            pad + k as f64 * bw,
            ht - pad - bh,
            (bw - 1.0).max(0.5),
            k as f64 * width,
            (k + 1) as f64 * width
        );
    }
    let _ = write!(
        h,
        "<text x=\"{pad}\" y=\"{}\">0</text><text x=\"{}\" y=\"{}\" text-anchor=\"end\">{:.0} {label}</text><text x=\"{pad}\" y=\"12\">{} trees, most {most} per bin</text></svg>",
        ht - 8.0,
        w - pad,
        ht - 8.0,
        n as f64 * width,
        v.len()
    );
}

fn rasters(h: &mut String, f: &Figures) {
    if f.hillshade_png.is_empty() {
        return;
    }
    let [x0, y0, x1, y1] = f.extent;
    let (w, ht) = ((x1 - x0).max(1e-9), (y1 - y0).max(1e-9));
    let px = 360.0;
    let k = px / w.max(ht);
    h.push_str("<section id=\"rasters\"><h2>Terrain and canopy</h2>");
    for (name, png, note) in [
        ("DTM hillshade", &f.hillshade_png, String::new()),
        (
            "Canopy height",
            &f.chm_png,
            format!(" (light 0 m to dark {:.1} m)", f.chm_max_m),
        ),
    ] {
        let _ = write!(
            h,
            "<figure class=\"card\"><svg width=\"{:.0}\" height=\"{:.0}\" role=\"img\" aria-label=\"{name}\"><image width=\"{:.1}\" height=\"{:.1}\" href=\"data:image/png;base64,{png}\" style=\"image-rendering:pixelated\"/>",
            w * k,
            ht * k + 24.0,
            w * k,
            ht * k
        );
        scale_bar(h, k, ht * k + 24.0);
        let _ = write!(h, "</svg><figcaption>{name}{note}</figcaption></figure>");
    }
    h.push_str("</section>");
}

fn tree_cards(h: &mut String, r: &Report) {
    let shown: Vec<&TreeRow> = r
        .trees
        .iter()
        // A default wood density is the species' lack, not the tree's geometry: it is counted
        // in the stock section, and alone it earns no card.
        .filter(|t| r.all_trees || t.flags.iter().any(|f| *f != Flag::WdDefault))
        .collect();
    let _ = write!(
        h,
        "<section id=\"trees\"><h2>{} ({})</h2>",
        if r.all_trees {
            "Trees"
        } else {
            "Flagged trees"
        },
        shown.len()
    );
    for t in shown {
        let _ = write!(
            h,
            "<div class=\"card tree-card\" data-tree-id=\"{}\"><b>Tree {}</b> DBH {} cm, height {} m, RMSE {} cm, arc {}°, {} points{}<br>",
            t.tree_id,
            t.tree_id,
            num(t.dbh_cm, 1),
            num(t.height_m, 1),
            num(t.fit_rmse_cm, 2),
            num(t.arc_deg, 0),
            t.n_points,
            if t.flags.is_empty() {
                String::new()
            } else {
                format!(
                    " — <span class=\"bad\">{}</span>",
                    crate::pipeline::Flag::join(&t.flags)
                )
            }
        );
        if let Some(s) = r.figures.sections.iter().find(|s| s.tree_id == t.tree_id) {
            cross_section(h, s);
        }
        let curve: Vec<&CurveRow> = r.curves.iter().filter(|c| c.tree_id == t.tree_id).collect();
        stem_curve(h, &curve);
        if let Some(q) = r.qsm.iter().find(|q| q.tree_id == t.tree_id) {
            silhouette(h, &q.cylinders);
        }
        h.push_str("</div>");
    }
    h.push_str("</section>");
}

/// The breast-height band's points, the fitted circle, and its ±3 × RMSE band.
fn cross_section(h: &mut String, s: &CrossSection) {
    let reach = s
        .points
        .iter()
        .map(|p| (p[0] as f64).hypot(p[1] as f64))
        .fold(s.radius_m * 1.3, f64::max)
        .min(s.radius_m * 2.5);
    let size = 220.0;
    let k = size / (2.0 * reach);
    let c = size / 2.0;
    let _ = write!(
        h,
        "<svg class=\"cross-section\" width=\"{size}\" height=\"{size}\" role=\"img\" aria-label=\"cross-section at breast height\"><circle cx=\"{c}\" cy=\"{c}\" r=\"{:.1}\" fill=\"none\" stroke=\"#fc9\" stroke-width=\"{:.1}\"/><circle cx=\"{c}\" cy=\"{c}\" r=\"{:.1}\" fill=\"none\" stroke=\"#c33\"/>",
        s.radius_m * k,
        (6.0 * s.rmse_m * k).max(1.0),
        s.radius_m * k
    );
    for p in &s.points {
        let _ = write!(
            h,
            "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"1.2\" fill=\"#234\"/>",
            c + p[0] as f64 * k,
            c - p[1] as f64 * k
        );
    }
    let _ = write!(
        h,
        "<text x=\"4\" y=\"12\">Ø {:.1} cm, arc {:.0}°, {} pts</text></svg>",
        200.0 * s.radius_m,
        s.arc_deg,
        s.points.len()
    );
}

/// Section diameters against height, with the taper fitted through them.
fn stem_curve(h: &mut String, curve: &[&CurveRow]) {
    if curve.is_empty() {
        return;
    }
    let top = curve.iter().map(|c| c.height_m).fold(1.0, f64::max);
    let widest = curve.iter().map(|c| c.diameter_cm).fold(1.0, f64::max);
    let (w, ht, pad) = (160.0, 220.0, 20.0);
    let x = |d: f64| pad + d / widest * (w - 2.0 * pad);
    let y = |z: f64| ht - pad - z / top * (ht - 2.0 * pad);
    let _ = write!(
        h,
        "<svg class=\"stem-curve\" width=\"{w}\" height=\"{ht}\" role=\"img\" aria-label=\"stem curve\">"
    );
    let taper: Vec<String> = curve
        .iter()
        .filter_map(|c| {
            c.taper_cm
                .map(|t| format!("{:.1},{:.1}", x(t), y(c.height_m)))
        })
        .collect();
    if taper.len() > 1 {
        let _ = write!(
            h,
            "<polyline points=\"{}\" fill=\"none\" stroke=\"#c33\"/>",
            taper.join(" ")
        );
    }
    for c in curve {
        let _ = write!(
            h,
            "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"2\" fill=\"{}\"/>",
            x(c.diameter_cm),
            y(c.height_m),
            if c.flags.is_empty() { "#234" } else { "#e80" }
        );
    }
    let _ = write!(
        h,
        "<text x=\"2\" y=\"12\">stem curve, {top:.1} m</text><text x=\"{}\" y=\"{}\" text-anchor=\"end\">{widest:.0} cm</text></svg>",
        w - 2.0,
        ht - 4.0
    );
}

/// The cylinder model seen from the south (x across, z up): stem dark, branches lighter.
fn silhouette(h: &mut String, cylinders: &[Cylinder]) {
    let ends = |c: &Cylinder| {
        let e = [
            c.start[0] + c.axis[0] * c.length_m,
            c.start[2] + c.axis[2] * c.length_m,
        ];
        ([c.start[0], c.start[2]], e)
    };
    let (mut lo, mut hi) = ([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]);
    for c in cylinders {
        let (a, b) = ends(c);
        for p in [a, b] {
            lo = [lo[0].min(p[0] - c.radius_m), lo[1].min(p[1])];
            hi = [hi[0].max(p[0] + c.radius_m), hi[1].max(p[1])];
        }
    }
    if !lo[0].is_finite() {
        return;
    }
    let (w, ht) = (160.0, 220.0);
    let k = ((w - 10.0) / (hi[0] - lo[0]).max(0.1)).min((ht - 20.0) / (hi[1] - lo[1]).max(0.1));
    let px = |x: f64| 5.0 + (x - lo[0]) * k;
    let py = |z: f64| ht - 5.0 - (z - lo[1]) * k;
    let _ = write!(
        h,
        "<svg class=\"qsm\" width=\"{w}\" height=\"{ht}\" role=\"img\" aria-label=\"cylinder model, side view\">"
    );
    for c in cylinders {
        let (a, b) = ends(c);
        let _ = write!(
            h,
            "<line x1=\"{:.1}\" y1=\"{:.1}\" x2=\"{:.1}\" y2=\"{:.1}\" stroke=\"{}\" stroke-width=\"{:.1}\" stroke-linecap=\"round\"/>",
            px(a[0]),
            py(a[1]),
            px(b[0]),
            py(b[1]),
            if c.order == 0 { "#6b4a2b" } else { "#b8916a" },
            (2.0 * c.radius_m * k).max(0.6)
        );
    }
    let _ = write!(
        h,
        "<text x=\"2\" y=\"12\">QSM, {} cylinders, {:.1} m</text></svg>",
        cylinders.len(),
        hi[1] - lo[1]
    );
}

fn registration(h: &mut String, reg: &crate::pipeline::register::RegistrationReport) {
    let _ = write!(
        h,
        "<section id=\"registration\"><h2>Registration</h2><p>Mode {}, QC <b>{}</b>{}</p><table><tr><th>scan</th><th class=\"l\">tied by</th><th>targets found / matched</th><th>stems found / matched</th><th>target RMSE, mm</th><th>ICP RMSE, mm</th><th>stem overlap</th><th class=\"l\">note</th></tr>",
        esc(&format!("{:?}", reg.mode)),
        if reg.pass { "pass" } else { "fail" },
        if reg.reasons.is_empty() {
            String::new()
        } else {
            format!(
                ": <span class=\"bad\">{}</span>",
                esc(&reg.reasons.join("; "))
            )
        }
    );
    for s in &reg.scans {
        let _ = write!(
            h,
            "<tr><td>{}</td><td class=\"l\">{}</td><td>{} / {}</td><td>{} / {}</td><td>{}</td><td>{}</td><td>{}</td><td class=\"l\">{}</td></tr>",
            s.scan,
            esc(&format!("{:?}", s.method)),
            s.targets_found,
            s.targets_matched,
            s.stems_found,
            s.stems_matched,
            num(s.target_rmse_m.map(|v| v * 1e3), 1),
            num(s.icp.as_ref().map(|i| i.rmse_m * 1e3), 1),
            num(s.icp.as_ref().map(|i| i.stem_overlap), 2),
            esc(s.reason.as_deref().unwrap_or(""))
        );
    }
    h.push_str("</table>");
    for w in &reg.warnings {
        let _ = write!(h, "<p class=\"bad warning\">{}</p>", esc(w));
    }
    h.push_str("</section>");
}

fn validation(h: &mut String, inv: Inventory) {
    let v = inv.validation;
    let _ = write!(
        h,
        "<section id=\"validation\"><h2>Against the field inventory</h2><table><tr><th>detected</th><th>reference</th><th>matched</th><th>precision</th><th>recall</th><th>F1</th><th>DBH bias, cm</th><th>DBH RMSE, cm</th><th>height bias, m</th><th>height RMSE, m</th></tr><tr><td>{}</td><td>{}</td><td>{}</td><td>{:.3}</td><td>{:.3}</td><td>{:.3}</td><td>{}</td><td>{}</td><td>{}</td><td>{}</td></tr></table>",
        v.detected,
        v.reference,
        v.matched,
        v.precision,
        v.recall,
        v.f1,
        num(Some(v.dbh.bias), 2),
        num(Some(v.dbh.rmse), 2),
        num(Some(v.height.bias), 2),
        num(Some(v.height.rmse), 2)
    );
    // Field DBH and TLS DBH (= field + error) of each matched pair with both.
    let pairs: Vec<(f64, f64)> = v
        .pairs
        .iter()
        .filter_map(|p| {
            let r = inv.reference.iter().find(|o| o.id == p.reference)?.dbh_cm?;
            Some((r, r + p.dbh_error_cm?))
        })
        .collect();
    if !pairs.is_empty() {
        let top = pairs.iter().map(|p| p.0.max(p.1)).fold(10.0, f64::max) * 1.05;
        let (size, pad) = (300.0, 30.0);
        let s = |v: f64| pad + v / top * (size - 2.0 * pad);
        let _ = write!(
            h,
            "<svg id=\"dbh-scatter\" width=\"{size}\" height=\"{size}\" role=\"img\" aria-label=\"TLS against field DBH\"><line x1=\"{pad}\" y1=\"{0:.1}\" x2=\"{1:.1}\" y2=\"{pad}\" stroke=\"#999\"/>",
            size - pad,
            size - pad
        );
        for (r, d) in &pairs {
            let _ = write!(
                h,
                "<circle cx=\"{:.1}\" cy=\"{:.1}\" r=\"3\" fill=\"#36c\"/>",
                s(*r),
                size - s(*d)
            );
        }
        let _ = write!(
            h,
            "<text x=\"{pad}\" y=\"{}\">field DBH (cm) →, TLS DBH ↑, 1:1 line; up to {top:.0} cm</text></svg>",
            size - 8.0
        );
    }
    h.push_str("</section>");
}

fn provenance(h: &mut String, r: &Report) {
    let p = &r.summary.provenance;
    let _ = write!(
        h,
        "<section id=\"provenance\"><h2>Reproduce this number</h2><p>tlscarbon <b id=\"version\">{}</b>, parameters SHA-256 <code id=\"params-sha256\">{}</code>, CRS {}.</p>",
        esc(&p.version),
        esc(&p.params_sha256),
        esc(&r.summary.crs)
    );
    if !r.figures.inputs.is_empty() {
        h.push_str(
            "<table><tr><th class=\"l\">input</th><th>bytes</th><th class=\"l\">SHA-256</th></tr>",
        );
        for i in &r.figures.inputs {
            let _ = write!(
                h,
                "<tr><td class=\"l\">{}</td><td>{}</td><td class=\"l\"><code>{}</code></td></tr>",
                esc(&i.name),
                i.bytes,
                esc(&i.sha256)
            );
        }
        h.push_str("</table>");
    }
    let params = serde_json::to_string_pretty(&p.params).unwrap_or_default();
    let _ = write!(
        h,
        "<details><summary>Parameters</summary><pre>{}</pre></details></section>",
        esc(&params)
    );
}
