//! Big plots in buffered tiles (`params.tiles`), through the product path (`app::process` of
//! a LAS file, as `process` and the workers run it): a generated plot processed whole and read
//! tile by tile in 3 × 3 tiles must give the same trees and the same stock.
mod common;

use std::path::PathBuf;

use tlscarbon::cloud::Cloud;
use tlscarbon::pipeline::Output;
use tlscarbon::synth::{SceneSpec, generate};

fn run(scan: &PathBuf, params: &str) -> Output {
    common::process(
        std::slice::from_ref(scan),
        &common::meta(&format!(
            r#"{{"name":"tiled","crs":"local","sensor":"TLS","params":{params}}}"#
        )),
    )
}

/// A 60 m plot on an 8° slope with 60 trees (shrubs, suppressed trees, below-ground and air
/// noise): tiles of 20 m with the default 12 m buffer put stems on every core edge.
#[test]
fn a_tiled_plot_gives_the_same_trees_and_stock_as_the_whole() {
    let scene = generate(&SceneSpec {
        seed: 21,
        size: 60.0,
        trees: 60,
        slope_deg: 8.0,
        shrubs: 20,
        suppressed_share: 0.2,
        low_noise_share: 0.005,
        air_noise_share: 0.002,
        ..Default::default()
    });
    let cloud = Cloud::from_world(&scene.points, 0);
    let dir = tempfile::tempdir().unwrap();
    let scan = dir.path().join("plot.las");
    tlscarbon::io::lasio::write(&scan, &cloud).unwrap();
    let whole = run(&scan, "{}");
    let tiled = run(&scan, r#"{"tiles":{"size_m":20}}"#);
    // Read tile by tile (the air noise stretches the extent past 3 × 3 tiles), each tile its
    // core and buffer only.
    let reads: Vec<usize> = tiled
        .summary
        .stages
        .iter()
        .filter(|s| s.name == "read")
        .map(|s| s.points_out)
        .collect();
    eprintln!("points read per tile: {reads:?}");
    assert!(reads.len() >= 9, "{reads:?}");
    assert!(reads.iter().all(|n| *n < cloud.len() * 3 / 4), "{reads:?}");
    eprintln!(
        "{} points: whole {} trees, tiled {} trees",
        cloud.len(),
        whole.trees.len(),
        tiled.trees.len()
    );
    assert!(
        whole.trees.len() >= 55,
        "{} trees found whole",
        whole.trees.len()
    );
    assert_eq!(whole.trees.len(), tiled.trees.len());
    let (mut worst_xy, mut worst_dbh, mut worst_h) = (0.0f64, 0.0f64, 0.0f64);
    for t in &whole.trees {
        let u = tiled
            .trees
            .iter()
            .min_by(|a, b| {
                let d = |u: &&tlscarbon::pipeline::TreeRow| (u.x - t.x).hypot(u.y - t.y);
                d(a).total_cmp(&d(b))
            })
            .expect("a tree");
        worst_xy = worst_xy.max((u.x - t.x).hypot(u.y - t.y));
        worst_dbh = worst_dbh.max((u.dbh_cm.unwrap_or(0.0) - t.dbh_cm.unwrap_or(0.0)).abs());
        worst_h = worst_h.max((u.height_m.unwrap_or(0.0) - t.height_m.unwrap_or(0.0)).abs());
    }
    let stock = |o: &Output| {
        o.summary
            .carbon
            .as_ref()
            .map_or(f64::NAN, |c| c.carbon_mg_ha.mean)
    };
    eprintln!(
        "worst tree: {:.1} mm apart, DBH {:.2} mm, height {:.2} m; stock {:.3} vs {:.3} Mg C/ha, area {:?} vs {:?} ha",
        worst_xy * 1e3,
        worst_dbh * 10.0,
        worst_h,
        stock(&whole),
        stock(&tiled),
        whole.summary.area_ha,
        tiled.summary.area_ha
    );
    assert!(worst_xy <= 0.01, "{worst_xy} m");
    assert!(worst_dbh <= 0.2, "{worst_dbh} cm");
    // Tree by tree, in id order (both number trees by position): the same tree. Tree models
    // adapt to the point spacing each tile measures, so their volumes may differ slightly.
    let mut worst_volume = 0.0f64;
    for (a, b) in whole.trees.iter().zip(&tiled.trees) {
        assert!(
            (a.x - b.x).hypot(a.y - b.y) < 1e-6,
            "tree {} moved",
            a.tree_id
        );
        if let (Some(u), Some(v)) = (a.volume_m3, b.volume_m3) {
            worst_volume = worst_volume.max((u - v).abs() / u.max(1e-9));
        }
    }
    eprintln!(
        "worst tree-model volume difference {:.2} %",
        worst_volume * 100.0
    );
    // The Monte Carlo draws each tree the same numbers either way; what differs is the tree
    // models' volumes (far inside the stock's uncertainty).
    assert!(
        (stock(&whole) - stock(&tiled)).abs() <= 0.002 * stock(&whole),
        "{} vs {}",
        stock(&whole),
        stock(&tiled)
    );
    // The merged terrain covers the plot like the whole one, without holes at tile edges.
    let holes = |o: &Output| o.dtm.data.iter().filter(|v| v.is_nan()).count();
    eprintln!(
        "DTM {}×{} whole, {}×{} tiled; NaN cells {} vs {}",
        whole.dtm.nx,
        whole.dtm.ny,
        tiled.dtm.nx,
        tiled.dtm.ny,
        holes(&whole),
        holes(&tiled)
    );
    assert!(holes(&tiled) <= holes(&whole));
    let o = whole.summary.origin;
    let (mut sse, mut n) = (0.0f64, 0usize);
    for j in 0..whole.dtm.ny {
        for i in 0..whole.dtm.nx {
            let (x, y) = whole.dtm.center(i, j);
            let (wx, wy) = (x as f64 + o[0], y as f64 + o[1]);
            if wx < 1.0 || wy < 1.0 || wx > 59.0 || wy > 59.0 {
                continue;
            }
            let (a, b) = tiled.dtm.index(x, y);
            sse += (tiled.dtm.get(a, b) as f64 - whole.dtm.get(i, j) as f64).powi(2);
            n += 1;
        }
    }
    let dtm_rms = (sse / n as f64).sqrt();
    eprintln!(
        "DTM tiled vs whole: RMS {:.1} mm over {n} cells",
        dtm_rms * 1e3
    );
    assert!(dtm_rms <= 0.02, "{dtm_rms} m");
    assert_eq!(tiled.summary.dtm.pass, whole.summary.dtm.pass);
    let ids: std::collections::BTreeSet<u32> = tiled.trees.iter().map(|t| t.tree_id).collect();
    assert_eq!(ids.len(), tiled.trees.len(), "tree ids unique");
    assert!(tiled.curves.iter().all(|c| ids.contains(&c.tree_id)));
}
