//! The pipeline on the real clouds of ../shared/data, against the references their sources
//! publish (see each folder's SOURCE.md).
mod common;

use std::path::Path;

use common::{data, meta, run};
use tlscarbon::cloud::Cloud;
use tlscarbon::io;

/// Field diameters of the TreeLS pine: (height in the cloud's z frame, diameter cm).
fn pine_field(dir: &Path) -> Vec<(f64, f64)> {
    let text = std::fs::read_to_string(dir.join("treels/pine_field_diameters.txt")).unwrap();
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split_whitespace().collect();
            (f[2].parse().unwrap(), f[1].parse::<f64>().unwrap() * 100.0)
        })
        .collect()
}

fn interp(curve: &[(f64, f64)], h: f64) -> f64 {
    if h <= curve[0].0 {
        return curve[0].1;
    }
    for w in curve.windows(2) {
        if h <= w[1].0 {
            let t = (h - w[0].0) / (w[1].0 - w[0].0);
            return w[0].1 + t * (w[1].1 - w[0].1);
        }
    }
    curve[curve.len() - 1].1
}

#[test]
fn treels_pine_dbh_and_stem_curve_match_the_caliper() {
    let Some(d) = data() else { return };
    let cloud = io::read_cloud(&d.join("treels/pine.laz"), 0, u64::MAX).unwrap();
    assert_eq!(cloud.len(), 73_851);
    let out = run(
        &cloud,
        &meta(r#"{"name":"pine","crs":"local","sensor":"TLS","kind":"single_tree"}"#),
    );
    assert_eq!(out.trees.len(), 1, "one tree expected");
    let t = &out.trees[0];
    let dbh = t.dbh_cm.unwrap();
    eprintln!(
        "pine DBH {dbh:.2} cm (caliper 25.30), ground z {:.3}, height {:?}",
        t.z_ground, t.height_m
    );
    assert!((dbh - 25.30).abs() <= 1.0, "DBH {dbh}");
    // Field heights are in the cloud's z frame; the curve is above the fitted ground.
    let curve: Vec<(f64, f64)> = out
        .curves
        .iter()
        .map(|c| (c.height_m + t.z_ground, c.diameter_cm))
        .collect();
    let field = pine_field(&d);
    assert_eq!(field.len(), 18);
    let errs: Vec<f64> = field
        .iter()
        .map(|&(h, dm)| interp(&curve, h) - dm)
        .collect();
    let rmse = (errs.iter().map(|e| e * e).sum::<f64>() / errs.len() as f64).sqrt();
    eprintln!(
        "pine stem curve vs 18 field diameters: RMSE {rmse:.2} cm, bias {:.2} cm",
        errs.iter().sum::<f64>() / 18.0
    );
    assert!(rmse <= 1.5, "stem curve RMSE {rmse} cm");
    assert!(
        curve.last().unwrap().0 >= 15.0,
        "curve should reach the highest field diameter at 15 m"
    );
}

/// Reference stem positions of the 3D Forest sample: per labelled tree (point_source_id 1–26),
/// the densest 0.2 m cell of its lowest 3 m, refined to the median of its points within 0.4 m.
fn forest_refs(path: &Path) -> Vec<(f64, f64)> {
    let mut r = las::Reader::from_path(path).unwrap();
    let pd = r.read_all().unwrap();
    let pts: Vec<(f64, f64, f64, u16)> = pd
        .x()
        .zip(pd.y())
        .zip(pd.z())
        .zip(pd.point_source_id())
        .map(|(((x, y), z), s)| (x, y, z, s))
        .collect();
    (1..=26u16)
        .map(|id| {
            let mine: Vec<&(f64, f64, f64, u16)> = pts.iter().filter(|p| p.3 == id).collect();
            let mut z: Vec<f64> = mine.iter().map(|p| p.2).collect();
            z.sort_by(|a, b| a.total_cmp(b));
            let z0 = z[z.len() / 100];
            let low: Vec<(f64, f64)> = mine
                .iter()
                .filter(|p| p.2 < z0 + 3.0)
                .map(|p| (p.0, p.1))
                .collect();
            let mut cells = std::collections::BTreeMap::new();
            for p in &low {
                *cells
                    .entry(((p.0 / 0.2).floor() as i64, (p.1 / 0.2).floor() as i64))
                    .or_insert(0) += 1;
            }
            let (&(cx, cy), _) = cells
                .iter()
                .max_by_key(|(k, n)| (**n, std::cmp::Reverse(**k)))
                .unwrap();
            let (px, py) = ((cx as f64 + 0.5) * 0.2, (cy as f64 + 0.5) * 0.2);
            let near: Vec<&(f64, f64)> = low
                .iter()
                .filter(|p| (p.0 - px).hypot(p.1 - py) < 0.4)
                .collect();
            let med = |mut v: Vec<f64>| {
                v.sort_by(|a, b| a.total_cmp(b));
                v[v.len() / 2]
            };
            (
                med(near.iter().map(|p| p.0).collect()),
                med(near.iter().map(|p| p.1).collect()),
            )
        })
        .collect()
}

#[test]
fn forest_3d_stems_match_the_26_segmented_trees() {
    let Some(d) = data() else { return };
    let path = d.join("3dforest_classic/3dforest_labelled.laz");
    let cloud = io::read_cloud(&path, 0, u64::MAX).unwrap();
    let out = run(
        &cloud,
        &meta(r#"{"name":"3dforest","crs":"local","sensor":"TLS"}"#),
    );
    let refs = forest_refs(&path);
    let det: Vec<tlscarbon::pipeline::inventory::Obs> = out
        .trees
        .iter()
        .map(|t| tlscarbon::pipeline::inventory::Obs {
            id: t.tree_id.to_string(),
            x: t.x,
            y: t.y,
            dbh_cm: t.dbh_cm,
            height_m: t.height_m,
        })
        .collect();
    let reference: Vec<_> = refs
        .iter()
        .enumerate()
        .map(|(i, r)| tlscarbon::pipeline::inventory::Obs {
            id: (i + 1).to_string(),
            x: r.0,
            y: r.1,
            dbh_cm: None,
            height_m: None,
        })
        .collect();
    let v = tlscarbon::pipeline::inventory::compare(&det, &reference, &Default::default());
    eprintln!(
        "3dforest: detected {} of 26 segments, matched {} within 0.5 m: precision {:.2} recall {:.2}",
        v.detected, v.matched, v.precision, v.recall
    );
    // Measured with this version: 24 stems, 21 of 26 segments matched: precision 0.88, recall
    // 0.81 (0.87 / 0.77 before leaning candidates were sectioned along their lean). The five
    // missed trees lean 15–45° or are broken into small pieces by occlusion; of the three
    // unmatched stems two stand on points the source put in no tree ("rest" or unlabelled).
    assert!(v.recall >= 0.8, "recall {}", v.recall);
    assert!(v.precision >= 0.85, "precision {}", v.precision);
}

#[test]
fn every_shared_scan_runs() {
    let Some(d) = data() else { return };
    let files = [
        ("treels/pine_plot.laz", "TLS"),
        ("spanner/TLS_Clip.laz", "TLS"),
        ("spanner/MLS_Clip.laz", "HMLS"),
        ("spanner/ALS_Clip.laz", "ALS"),
        ("lidr/MixedConifer.laz", "ALS"),
        ("lidr/Topography.laz", "ALS"),
        ("lidr/Megaplot.laz", "ALS"),
        ("lidr/dbh.laz", "HMLS"),
        ("rtwig/cloud.txt", "TLS"),
    ];
    for (f, sensor) in files {
        let cloud = io::read_cloud(&d.join(f), 0, u64::MAX).unwrap();
        let out = run(
            &cloud,
            &meta(&format!(
                r#"{{"name":"{f}","crs":"local","sensor":"{sensor}"}}"#
            )),
        );
        eprintln!("{f}: {} points -> {} trees", cloud.len(), out.trees.len());
        for t in &out.trees {
            let dbh = t.dbh_cm.unwrap();
            assert!((4.0..=160.0).contains(&dbh), "{f}: implausible DBH {dbh}");
            assert!(
                t.height_m.unwrap() >= 1.3,
                "{f}: tree lower than breast height"
            );
        }
        if f.contains("MLS") || f.contains("TLS") || f.contains("pine_plot") {
            assert!(!out.trees.is_empty(), "{f}: no trees");
        }
    }
}

fn transformed(cloud: &Cloud, f: impl Fn([f64; 3]) -> [f64; 3], reverse: bool) -> Cloud {
    let mut pts: Vec<[f64; 3]> = (0..cloud.len()).map(|i| f(cloud.world(i))).collect();
    if reverse {
        pts.reverse();
    }
    Cloud::from_world(&pts, 0)
}

/// Pairs each base tree with the nearest tree of `other` (2 mm position tolerance).
fn drift(
    base: &[tlscarbon::pipeline::TreeRow],
    other: &[tlscarbon::pipeline::TreeRow],
    back: [f64; 3],
) -> (usize, Vec<f64>) {
    let mut missing = 0;
    let mut dbh = Vec::new();
    for a in base {
        let near = other
            .iter()
            .map(|b| ((a.x - (b.x - back[0])).hypot(a.y - (b.y - back[1])), b))
            .min_by(|x, y| x.0.total_cmp(&y.0));
        match near {
            Some((d, b)) if d <= 0.002 => dbh.push((a.dbh_cm.unwrap() - b.dbh_cm.unwrap()).abs()),
            _ => missing += 1,
        }
    }
    (missing, dbh)
}

#[test]
fn results_survive_translation_rerounding_and_reordering() {
    let Some(d) = data() else { return };
    let cloud = io::read_cloud(&d.join("treels/pine_plot.laz"), 0, u64::MAX).unwrap();
    let m = meta(r#"{"name":"p","crs":"local","sensor":"TLS"}"#);
    let base = run(&cloud, &m);
    assert!(base.trees.len() >= 5);
    let shift = [612_345.0, 5_432_100.0, 250.0];
    let moved = run(
        &transformed(
            &cloud,
            |p| [p[0] + shift[0], p[1] + shift[1], p[2] + shift[2]],
            false,
        ),
        &m,
    );
    let reordered = run(&transformed(&cloud, |p| p, true), &m);
    for (what, out, back) in [
        ("translated by kilometres", &moved, shift),
        ("reordered", &reordered, [0.0; 3]),
    ] {
        assert_eq!(out.trees.len(), base.trees.len(), "{what}: tree count");
        let (missing, dd) = drift(&base.trees, &out.trees, back);
        assert_eq!(missing, 0, "{what}: trees moved more than 2 mm");
        assert!(dd.iter().all(|d| *d <= 0.2), "{what}: DBH changed {dd:?}");
    }
    // Re-rounding to 1 mm moves every point by up to 0.5 mm, so voxel centroids and
    // neighbourhoods change. Measured: the same 12 stems, within 2 mm, DBH within 1.2 mm.
    let rounded = run(
        &transformed(&cloud, |p| p.map(|v| (v * 1000.0).round() / 1000.0), false),
        &m,
    );
    let (missing, dd) = drift(&base.trees, &rounded.trees, [0.0; 3]);
    eprintln!(
        "re-rounded: {} vs {} trees, {missing} base trees lost, DBH changes {dd:?} cm",
        rounded.trees.len(),
        base.trees.len()
    );
    assert_eq!(missing, 0, "re-rounding lost or moved a tree");
    assert!(
        dd.iter().all(|d| *d <= 0.2),
        "re-rounding changed DBH {dd:?}"
    );
    assert_eq!(
        rounded.trees.len(),
        base.trees.len(),
        "re-rounding added a tree"
    );
    let again = run(&cloud, &m);
    assert_eq!(
        format!("{:?}", again.trees),
        format!("{:?}", base.trees),
        "same input, same output"
    );
}

#[test]
fn rtwig_small_tree_dbh_agrees_with_its_treeqsm() {
    let Some(d) = data() else { return };
    let cloud = io::read_cloud(&d.join("rtwig/cloud.txt"), 0, u64::MAX).unwrap();
    let out = run(
        &cloud,
        &meta(r#"{"name":"rtwig","crs":"local","sensor":"TLS","kind":"single_tree"}"#),
    );
    assert_eq!(out.trees.len(), 1);
    let t = &out.trees[0];
    // TreeQSM's DBHqsm for this cloud is 0.0735 m (an algorithm's output, not a caliper).
    eprintln!(
        "rtwig DBH {:?} cm (TreeQSM 7.35), height {:?} m",
        t.dbh_cm, t.height_m
    );
    assert!((t.dbh_cm.unwrap() - 7.35).abs() <= 1.0);
    assert!(
        (t.height_m.unwrap() - 3.7).abs() <= 0.2,
        "the cloud spans 3.7 m"
    );
}
