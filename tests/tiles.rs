//! Big plots in buffered tiles (`params.tiles`), through the product path (`app::process` of
//! a LAS file, as `process` and the workers run it): a generated plot processed whole and read
//! tile by tile at two tile sizes must give the same trees, models and stock.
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

/// The hard cases of a tile's edge: a 40 m plot on a 20° slope with a dense understory,
/// suppressed trees under big crowns, below-ground and air noise and mixed pixels, processed
/// whole and in tiles of 15 m and 22 m (stems on core edges and in buffers, crowns across
/// buffer edges). Every figure a stage derives from its cloud comes from the plot's survey, so
/// a tile is scaled as the whole plot is: the same trees, DBH within 1 mm, heights within
/// 1 cm, the same models and biomass routes, the stock within 0.1 %.
#[test]
fn the_tile_size_does_not_change_the_answer() {
    let scene = generate(&SceneSpec {
        seed: 5,
        size: 40.0,
        trees: 45,
        slope_deg: 20.0,
        shrubs: 100,
        suppressed_share: 0.3,
        low_noise_share: 0.005,
        air_noise_share: 0.002,
        mixed_pixel_share: 0.02,
        crown_points: 6000,
        stem_spacing: 0.02,
        ground_spacing: 0.06,
        ..Default::default()
    });
    let cloud = Cloud::from_world(&scene.points, 0);
    let dir = tempfile::tempdir().unwrap();
    let scan = dir.path().join("plot.las");
    tlscarbon::io::lasio::write(&scan, &cloud).unwrap();
    let whole = run(&scan, "{}");
    eprintln!("{} points, {} trees whole", cloud.len(), whole.trees.len());
    assert!(
        whole.trees.len() >= 45,
        "{} trees found whole",
        whole.trees.len()
    );
    let survey = &whole.summary.survey;
    eprintln!("survey: {survey:?}");
    assert!(
        survey.blocks >= 30 && survey.slice_spacing_m.is_some(),
        "{survey:?}"
    );
    for size in [15.0, 22.0] {
        let tiled = run(&scan, &format!(r#"{{"tiles":{{"size_m":{size}}}}}"#));
        // Read tile by tile, each its core, buffer and the survey's blocks only.
        let reads: Vec<usize> = tiled
            .summary
            .stages
            .iter()
            .filter(|s| s.name == "read")
            .map(|s| s.points_out)
            .collect();
        assert!(reads.len() >= 4, "{size} m tiles: {reads:?}");
        assert!(reads.iter().all(|n| *n < cloud.len() * 9 / 10), "{reads:?}");
        assert_eq!(&tiled.summary.survey, survey, "{size} m tiles");
        same_answer(&whole, &tiled, size);
    }
}

/// `tiled` gives the trees, models, routes and stock of `whole`, within a 1 mm DBH, a 1 cm
/// height and 0.1 % of the stock; its terrain covers the plot like the whole one.
fn same_answer(whole: &Output, tiled: &Output, size: f64) {
    assert_eq!(
        whole.trees.len(),
        tiled.trees.len(),
        "{size} m tiles: tree count"
    );
    let (mut dbh, mut height, mut volume) = (0.0f64, 0.0f64, 0.0f64);
    for (a, b) in whole.trees.iter().zip(&tiled.trees) {
        // Both number trees by position: the same id is the same tree, its fitted centre
        // within the scatter of a stem fit (a tile's cloth settles on its own extent, so the
        // terrain under a stem may differ by a fraction of a millimetre).
        let apart = (a.x - b.x).hypot(a.y - b.y);
        assert!(
            apart < 5e-3,
            "{size} m tiles: tree {} moved {apart} m",
            a.tree_id
        );
        let d = |u: Option<f64>, v: Option<f64>| match (u, v) {
            (Some(u), Some(v)) => (u - v).abs(),
            (None, None) => 0.0,
            _ => f64::INFINITY,
        };
        dbh = dbh.max(d(a.dbh_cm, b.dbh_cm));
        height = height.max(d(a.height_m, b.height_m));
        volume = volume.max(d(a.volume_m3, b.volume_m3) / a.volume_m3.unwrap_or(1.0).max(1e-9));
        assert_eq!(
            a.qsm_status, b.qsm_status,
            "{size} m tiles: tree {}",
            a.tree_id
        );
        assert_eq!(
            a.carbon.biomass_route, b.carbon.biomass_route,
            "{size} m tiles: tree {}",
            a.tree_id
        );
    }
    let stock = |o: &Output| {
        o.summary
            .carbon
            .as_ref()
            .map_or(f64::NAN, |c| c.carbon_mg_ha.mean)
    };
    eprintln!(
        "{size} m tiles: worst DBH {:.3} mm, height {:.3} cm, volume {:.4} %; stock {:.3} vs {:.3} Mg C/ha",
        dbh * 10.0,
        height * 100.0,
        volume * 100.0,
        stock(whole),
        stock(tiled)
    );
    assert!(dbh <= 0.1, "{size} m tiles: DBH {dbh} cm");
    assert!(height <= 0.01, "{size} m tiles: height {height} m");
    assert!(volume <= 0.01, "{size} m tiles: volume {volume}");
    assert!(
        (stock(whole) - stock(tiled)).abs() <= 0.001 * stock(whole),
        "{size} m tiles: {} vs {}",
        stock(whole),
        stock(tiled)
    );
    let holes = |o: &Output| o.dtm.data.iter().filter(|v| v.is_nan()).count();
    assert!(holes(tiled) <= holes(whole), "{size} m tiles: DTM holes");
    let ids: std::collections::BTreeSet<u32> = tiled.trees.iter().map(|t| t.tree_id).collect();
    assert_eq!(ids.len(), tiled.trees.len(), "tree ids unique");
    assert!(tiled.curves.iter().all(|c| ids.contains(&c.tree_id)));
}

/// The same comparison on real clouds of `../shared/data`, read from their files whole and
/// tile by tile: the TreeLS pine plot (10 × 10 m) at 6 m tiles, and the sparse TLS clip of
/// the spanner data (24 × 29 m, 400 k points, 4 ground points per m² under dense shrubs) at
/// 8 m tiles (nine tiles, each reading most of the plot): there a tile found a stem the
/// whole plot does not, on its buffer's terrain 8.7 m too high, and a tile's terrain QC
/// failed near its window's side. Its ground and its eight trees are the same whole and
/// tiled, and the terrain QC passes on every core.
#[test]
fn real_plots_give_the_same_answer_whole_and_in_tiles() {
    let Some(d) = common::data() else { return };
    for (file, size) in [("treels/pine_plot.laz", 6.0), ("spanner/TLS_Clip.laz", 8.0)] {
        let scan = d.join(file);
        let whole = run(&scan, "{}");
        let tiled = run(&scan, &format!(r#"{{"tiles":{{"size_m":{size}}}}}"#));
        let reads = tiled.summary.stages.iter().filter(|s| s.name == "read");
        assert!(reads.count() >= 4, "{file}: not tiled");
        eprintln!("{file}: {} trees whole", whole.trees.len());
        assert!(!whole.trees.is_empty(), "{file}: no trees");
        assert_eq!(
            whole.dtm.data.len(),
            tiled.dtm.data.len(),
            "{file}: DTM grid"
        );
        let dtm = whole
            .dtm
            .data
            .iter()
            .zip(&tiled.dtm.data)
            .filter(|(a, b)| a.is_finite() && b.is_finite())
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max);
        assert!(dtm <= 1e-3, "{file}: DTM differs by {dtm} m");
        let (a, b) = (&whole.summary.dtm, &tiled.summary.dtm);
        assert!(a.pass && b.pass, "{file}: DTM QC {a:?} / {b:?}");
        assert_eq!(a.ground_points, b.ground_points, "{file}: ground points");
        same_answer(&whole, &tiled, size);
    }
}
