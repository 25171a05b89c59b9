//! Crowns seen from above, through `pipeline::run` as a user's UAV or airborne plot runs: a
//! generated landscape (`synth::landscape`: density and site height varying over 3 ha,
//! conifers and broadleaves, suppressed trees under other crowns) flown at UAV and at airborne
//! density, its detected crowns matched to the known trees; the real airborne clouds of
//! ../shared/data/lidr, whole and tiled.
#[macro_use]
mod common;

use tlscarbon::cloud::Cloud;
use tlscarbon::pipeline::crowns::Crown;
use tlscarbon::synth::landscape::{LandTree, Landscape, LandscapeSpec, airborne, landscape};

/// The point-based growing's F-score bars (trees over 15 m), set from what it measured.
const LI_UAV: f64 = 0.8;
const LI_ALS: f64 = 0.75;

fn land() -> Landscape {
    landscape(&LandscapeSpec::default())
}

/// The crowns `pipeline::run` finds in `points`, a plot of `sensor`.
fn crowns(points: &[[f64; 3]], sensor: &str, params: &str) -> Vec<Crown> {
    let cloud = Cloud::from_world(points, 0);
    let meta = common::meta(&format!(
        r#"{{"name":"land","crs":"local","sensor":"{sensor}","params":{params}}}"#
    ));
    common::run(&cloud, &meta).crowns
}

/// One-to-one pairs (a, b) of `na` and `nb` items, nearest first, among those `apart` gives a
/// distance (none: they cannot pair).
fn one_to_one(
    na: usize,
    nb: usize,
    apart: impl Fn(usize, usize) -> Option<f64>,
) -> Vec<(usize, usize)> {
    let mut pairs: Vec<(f64, usize, usize)> = (0..na)
        .flat_map(|a| (0..nb).map(move |b| (a, b)))
        .filter_map(|(a, b)| Some((apart(a, b)?, a, b)))
        .collect();
    pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (mut ta, mut tb) = (vec![false; na], vec![false; nb]);
    let mut out = Vec::new();
    for (_, a, b) in pairs {
        if !ta[a] && !tb[b] {
            (ta[a], tb[b]) = (true, true);
            out.push((a, b));
        }
    }
    out
}

/// Detected crowns matched to trees (after Eysn et al. 2015: the apex within the tree's crown
/// radius of its stem in plan, taken between 1 and 3 m, and within 3 m in height): (tree,
/// crown) index pairs.
fn matches(trees: &[LandTree], found: &[Crown]) -> Vec<(usize, usize)> {
    one_to_one(trees.len(), found.len(), |k, c| {
        let (t, f) = (&trees[k], &found[c]);
        let d = (t.x - f.x).hypot(t.y - f.y);
        (d <= t.crown_radius_m.clamp(1.0, 3.0) && (t.height_m - f.height_m).abs() <= 3.0)
            .then_some(d)
    })
}

/// Recall by height class, and precision and F-score over trees and crowns above 15 m.
fn score(land: &Landscape, found: &[Crown], what: &str) -> f64 {
    // Trees whose stem lies 5 m or more inside the area: a crown at the side is cut.
    let inner = |x: f64, y: f64| {
        x > 5.0 && y > 5.0 && x < land.spec.width_m - 5.0 && y < land.spec.depth_m - 5.0
    };
    let keep: Vec<usize> = (0..land.trees.len())
        .filter(|k| inner(land.trees[*k].x, land.trees[*k].y))
        .collect();
    let seen: Vec<bool> = keep.iter().map(|k| land.top_seen(*k)).collect();
    let trees: Vec<LandTree> = keep.iter().map(|k| land.trees[*k].clone()).collect();
    let found: Vec<Crown> = found.iter().filter(|c| inner(c.x, c.y)).cloned().collect();
    let m = matches(&trees, &found);
    let tall = |h: f64| h > 15.0;
    for (lo, hi) in [
        (2.0, 10.0),
        (10.0, 15.0),
        (15.0, 20.0),
        (20.0, 25.0),
        (25.0, 40.0),
    ] {
        let of: Vec<usize> = (0..trees.len())
            .filter(|k| trees[*k].height_m >= lo && trees[*k].height_m < hi)
            .collect();
        let hit = m.iter().filter(|(k, _)| of.contains(k)).count();
        let sup = of.iter().filter(|k| trees[**k].suppressed).count();
        let hidden = of.iter().filter(|k| !seen[**k]).count();
        let hit_seen = m.iter().filter(|(k, _)| of.contains(k) && seen[*k]).count();
        eprintln!(
            "{what}: {lo}-{hi} m: {hit} of {} trees found ({:.0} %; {sup} suppressed, {hidden} with their top under another crown; of the others {:.0} % found)",
            of.len(),
            100.0 * hit as f64 / of.len().max(1) as f64,
            100.0 * hit_seen as f64 / (of.len() - hidden).max(1) as f64,
        );
    }
    let t_tall = trees.iter().filter(|t| tall(t.height_m)).count();
    let c_tall = found.iter().filter(|c| tall(c.height_m)).count();
    let m_t = m.iter().filter(|(k, _)| tall(trees[*k].height_m)).count();
    let m_c = m.iter().filter(|(_, c)| tall(found[*c].height_m)).count();
    let (r, p) = (m_t as f64 / t_tall as f64, m_c as f64 / c_tall as f64);
    let f = 2.0 * r * p / (r + p);
    eprintln!(
        "{what}: over 15 m: {t_tall} trees, {c_tall} crowns; recall {r:.3}, precision {p:.3}, F {f:.3}"
    );
    f
}

#[test]
fn crowns_are_found_at_uav_and_at_airborne_density() {
    let land = land();
    eprintln!(
        "{} trees on {} ha",
        land.trees.len(),
        land.spec.width_m * land.spec.depth_m / 1e4
    );
    let uav = airborne(&land, 100.0, 0.03, 7);
    let f = score(&land, &crowns(&uav, "ULS", "{}"), "UAV 100 pulses/m²");
    let als = airborne(&land, 8.0, 0.1, 8);
    let g = score(&land, &crowns(&als, "ALS", "{}"), "ALS 8 pulses/m²");
    assert!(f >= 0.8 && g >= 0.7, "F {f:.3} (UAV), {g:.3} (ALS)");
}

/// Each labelled tree's highest point (x, y, z) in a cloud whose only extra-bytes field is
/// lidR's `treeID` (a double; NaN or out of range for none).
fn labelled_apices(path: &std::path::Path) -> Vec<[f64; 3]> {
    use las::Reader;
    let mut r = Reader::from_path(path).unwrap();
    let mut top: std::collections::HashMap<i64, [f64; 3]> = Default::default();
    for p in r.read_all().unwrap().points() {
        let p = p.unwrap();
        let id = f64::from_le_bytes(p.extra_bytes[..8].try_into().unwrap());
        if !(id.is_finite() && id > 0.0 && id < 1e9) {
            continue;
        }
        let e = top.entry(id as i64).or_insert([p.x, p.y, f64::MIN]);
        if p.z > e[2] {
            *e = [p.x, p.y, p.z];
        }
    }
    top.into_values().collect()
}

/// Li et al. (2012)'s point-based growing on the same flights, as a user picks it.
#[test]
fn point_based_growing_finds_the_crowns_too() {
    let land = land();
    let li = r#"{"crowns":{"method":"li2012"}}"#;
    let uav = airborne(&land, 100.0, 0.03, 7);
    let f = score(&land, &crowns(&uav, "ULS", li), "li2012, UAV 100 pulses/m²");
    let als = airborne(&land, 8.0, 0.1, 8);
    let g = score(&land, &crowns(&als, "ALS", li), "li2012, ALS 8 pulses/m²");
    assert!(f >= LI_UAV && g >= LI_ALS, "F {f:.3} (UAV), {g:.3} (ALS)");
}

#[test]
fn mixed_conifer_crowns_agree_with_its_published_segmentation() {
    let Some(data) = common::data() else { return };
    let path = data.join("lidr/MixedConifer.laz");
    let labels = labelled_apices(&path);
    let meta = common::meta(r#"{"name":"mc","crs":"EPSG:26912","sensor":"ALS"}"#);
    let out = common::process(&[path], &meta);
    // Its grid metrics on 20 m cells of EPSG:26912: a conifer stand's, whole cells on its
    // multiples of 20 m.
    let cells = &out.grid.cells;
    let tall = cells.iter().filter(|c| c.metrics.p95_m > 10.0).count();
    eprintln!(
        "MixedConifer: {} grid cells, {tall} with p95 over 10 m; first {:?}",
        cells.len(),
        cells.first()
    );
    assert!(
        cells.len() >= 20 && tall * 2 >= cells.len(),
        "{} cells",
        cells.len()
    );
    assert!(
        cells
            .iter()
            .all(|c| ((c.x - 10.0) / 20.0).fract() == 0.0 && c.metrics.cover <= 1.0)
    );
    let found = out.crowns;
    // Apex against the label's highest point: within 2 m in plan and in elevation.
    let m = one_to_one(labels.len(), found.len(), |k, c| {
        let (t, f) = (&labels[k], &found[c]);
        let d = (t[0] - f.x).hypot(t[1] - f.y);
        (d <= 2.0 && (t[2] - f.z).abs() <= 2.0).then_some(d)
    })
    .len();
    let (r, p) = (
        m as f64 / labels.len() as f64,
        m as f64 / found.len() as f64,
    );
    eprintln!(
        "MixedConifer: {} labelled trees, {} crowns, {m} matched: recall {r:.3}, precision {p:.3}",
        labels.len(),
        found.len()
    );
    // The labels' method is not documented (SOURCE.md): agreement with a peer, not truth.
    let f = 2.0 * r * p / (r + p);
    assert!(
        f >= 0.8 && r >= 0.75 && p >= 0.75,
        "recall {r:.3}, precision {p:.3}"
    );
}

#[test]
fn megaplot_crowns_are_the_same_whole_and_in_tiles() {
    let Some(data) = common::data() else { return };
    let path = data.join("lidr/Megaplot.laz");
    let run = |params: &str| {
        let meta = common::meta(&format!(
            r#"{{"name":"mega","crs":"local","sensor":"ALS","params":{params}}}"#
        ));
        common::process(std::slice::from_ref(&path), &meta)
    };
    let whole = run("{}");
    let tiled = run(r#"{"tiles":{"size_m":80}}"#);
    let (a, b) = (&whole.crowns, &tiled.crowns);
    let area: f64 = a.iter().map(|c| c.area_m2).sum();
    eprintln!(
        "Megaplot: {} crowns whole, {} in 80 m tiles; {:.0} m² of crowns; stage {:?}",
        a.len(),
        b.len(),
        area,
        whole
            .summary
            .stages
            .iter()
            .find(|s| s.name == "crowns")
            .map(|s| &s.metrics)
    );
    assert!(a.len() > 100, "{} crowns", a.len());
    assert_eq!(a.len(), b.len());
    // Same crowns: ids, apices and heights. A tile's buffer reads the points near its side
    // through its own clean stage, so a big crown across a tile edge may differ by a few
    // cells: at most 1 % of the crowns, by at most 2 % of their area.
    let mut differ = 0;
    for (c, d) in a.iter().zip(b) {
        assert_eq!(c.crown_id, d.crown_id);
        assert!(
            (c.x - d.x).abs() < 1e-3 && (c.y - d.y).abs() < 1e-3,
            "{c:?}\n{d:?}"
        );
        assert!((c.height_m - d.height_m).abs() < 1e-3, "{c:?}\n{d:?}");
        if c.area_m2 != d.area_m2 {
            differ += 1;
            assert!(
                (c.area_m2 - d.area_m2).abs() <= 0.02 * c.area_m2,
                "{c:?}\n{d:?}"
            );
        }
    }
    eprintln!("Megaplot: {differ} crowns differ in area between whole and tiled");
    // The same grid cells. As with the crowns, a tile cleans the points near its side among
    // its own buffer's, so a cell there may keep a return more or fewer: within 1 % of its
    // returns, 5 cm of its heights and 0.5 % of cover.
    let (g, h) = (&whole.grid.cells, &tiled.grid.cells);
    assert!(
        g.len() > 50 && g.len() == h.len(),
        "{} cells whole, {} tiled",
        g.len(),
        h.len()
    );
    let (mut worst, mut cells_differ) = (0.0f64, 0);
    for (c, d) in g.iter().zip(h) {
        assert!(c.x == d.x && c.y == d.y, "{c:?}\n{d:?}");
        let (m, n) = (&c.metrics, &d.metrics);
        cells_differ += usize::from(m != n);
        worst = worst
            .max((m.mean_m - n.mean_m).abs())
            .max((m.p95_m - n.p95_m).abs());
        assert!(
            m.returns.abs_diff(n.returns) * 100 <= m.returns
                && (m.mean_m - n.mean_m).abs() < 0.05
                && (m.p95_m - n.p95_m).abs() < 0.05
                && (m.cover - n.cover).abs() < 5e-3,
            "{c:?}\n{d:?}"
        );
    }
    assert!(
        cells_differ * 10 <= g.len(),
        "{cells_differ} of {} cells differ",
        g.len()
    );
    eprintln!(
        "Megaplot: {} grid cells whole and tiled, {cells_differ} differ, largest height difference {worst:.4} m",
        g.len()
    );
    assert!(
        differ * 100 <= a.len(),
        "{differ} of {} crowns differ",
        a.len()
    );
}

on_both_backends! {
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_service_serves_an_airborne_plots_crowns() {
        use common::server::*;
        use reqwest::StatusCode;
        let Some(data) = common::data() else { return };
        let e = env();
        let server = Server::start(e.dir.path(), &[]);
        let plot = create_plot_with(
            &e,
            &server,
            &serde_json::json!({"name": "mc", "crs": "EPSG:26912", "sensor": "ALS"}),
        )
        .await;
        let bytes = std::fs::read(data.join("lidr/MixedConifer.laz")).unwrap();
        let (st, _) = upload(&e, &server, &plot, bytes).await;
        assert_eq!(st, StatusCode::CREATED);
        let job = submit(&e, &server, &plot).await;
        let j = wait_done(&e, &server, &job, std::time::Duration::from_secs(300)).await;
        assert_eq!(j["state"], "succeeded", "{j}");
        let route = "/v1/plots/{id}/crowns";
        let all = conforms(&e, &server, route, &format!("/v1/plots/{plot}/crowns")).await;
        let n = all["crowns"].as_array().unwrap().len();
        assert!(n > 150, "{n} crowns");
        assert_eq!(all["total"], n);
        let page = get_json(&e, &server, &format!("/v1/plots/{plot}/crowns?offset=10&limit=5")).await;
        assert_eq!(page["crowns"].as_array().unwrap().len(), 5);
        assert_eq!(page["crowns"][0]["crown_id"], all["crowns"][10]["crown_id"]);
        let g = get_json(&e, &server, &format!("/v1/plots/{plot}/crowns?format=geojson")).await;
        let f = &g["features"][0];
        assert_eq!(f["geometry"]["type"], "Polygon", "{f}");
        let ring = f["geometry"]["coordinates"][0].as_array().unwrap();
        // WGS 84: the stand lies in Arizona (UTM 12N).
        let lon = ring[0][0].as_f64().unwrap();
        assert!((-115.0..-108.0).contains(&lon), "{lon}");
        assert_eq!(ring.first(), ring.last());
        let r = e
            .http
            .get(server.url(&format!("/v1/plots/{plot}/crowns?format=shp")))
            .bearer_auth(&e.reader)
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), StatusCode::UNPROCESSABLE_ENTITY);
        server.kill();
    }
}
