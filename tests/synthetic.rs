//! The pipeline against synthetic plots with exact truth (tlscarbon::synth).
mod common;

use tlscarbon::cloud::Cloud;
use tlscarbon::pipeline::Output;
use tlscarbon::pipeline::flag::Flag;
use tlscarbon::pipeline::height_model::HeightSource;
use tlscarbon::synth::{Scene, SceneSpec, generate};

fn run(scene: &Scene) -> Output {
    common::run(
        &Cloud::from_world(&scene.points, 0),
        &common::meta(r#"{"name":"synthetic","crs":"local","sensor":"TLS"}"#),
    )
}

fn dtm_rmse(scene: &Scene, out: &Output) -> f64 {
    let o = out.summary.origin;
    let mut sse = 0.0;
    let mut n = 0;
    let d = &out.dtm;
    for j in 0..d.ny {
        for i in 0..d.nx {
            let (x, y) = d.center(i, j);
            let (wx, wy) = (x as f64 + o[0], y as f64 + o[1]);
            // Inside the scanned area, away from its border.
            if wx < 1.0 || wy < 1.0 || wx > scene.spec.size - 1.0 || wy > scene.spec.size - 1.0 {
                continue;
            }
            sse += (d.get(i, j) as f64 + o[2] - scene.ground(wx, wy)).powi(2);
            n += 1;
        }
    }
    (sse / n as f64).sqrt()
}

fn check(spec: SceneSpec) {
    let scene = generate(&spec);
    let out = run(&scene);
    let v = common::validation(&scene, &out);
    let dtm = dtm_rmse(&scene, &out);
    eprintln!(
        "slope {}° single_scan {}: {} pts, detected {} truth {} matched {} P {:.3} R {:.3} DBH bias {:.2} RMSE {:.2} cm, height RMSE {:.2} m, DTM RMSE {:.3} m",
        spec.slope_deg,
        spec.single_scan,
        scene.points.len(),
        v.detected,
        v.reference,
        v.matched,
        v.precision,
        v.recall,
        v.dbh.bias,
        v.dbh.rmse,
        v.height.rmse,
        dtm
    );
    assert!(v.recall >= 0.95, "recall {}", v.recall);
    assert!(v.precision >= 0.95, "precision {}", v.precision);
    assert!(v.dbh.rmse <= 1.5, "DBH RMSE {} cm", v.dbh.rmse);
    assert!(dtm <= 0.05, "DTM RMSE {dtm} m");
    // A top hidden under a neighbour's crown is out of reach of any canopy model; of the
    // others, most must be within 1 m.
    let visible: Vec<f64> = v
        .pairs
        .iter()
        .filter(|p| !scene.trees[p.reference.parse::<usize>().unwrap()].overtopped)
        .filter_map(|p| p.height_error_m)
        .collect();
    let within = visible.iter().filter(|e| e.abs() <= 1.0).count() as f64 / visible.len() as f64;
    eprintln!(
        "height: {:.0} % of {} trees with a visible top within 1 m",
        within * 100.0,
        visible.len()
    );
    assert!(within >= 0.8, "only {within} of visible tops within 1 m");
}

#[test]
fn flat_multi_scan_plot() {
    check(SceneSpec {
        seed: 11,
        slope_deg: 0.0,
        ..Default::default()
    });
}

#[test]
fn sloped_30_degrees_single_scan() {
    check(SceneSpec {
        seed: 12,
        slope_deg: 30.0,
        single_scan: true,
        ..Default::default()
    });
}

#[test]
fn sloped_15_degrees_bumpy_single_scan() {
    check(SceneSpec {
        seed: 13,
        slope_deg: 15.0,
        bumps_m: 0.5,
        single_scan: true,
        ..Default::default()
    });
}

#[test]
fn handheld_noise_and_shrubs_at_stems() {
    check(SceneSpec {
        seed: 14,
        slope_deg: 20.0,
        noise_m: 0.01,
        stem_spacing: 0.02,
        base_shrub_share: 0.5,
        ..Default::default()
    });
}

#[test]
fn forked_stems_count_as_two_trees() {
    check(SceneSpec {
        seed: 15,
        slope_deg: 10.0,
        forked_share: 0.4,
        ..Default::default()
    });
}

/// Suppressed trees under dominant crowns, dense crowns, one station: a tree whose top the
/// scan did not see takes the height of the plot's height–diameter model, and the trees that
/// took it are closer to the truth than their measured heights were.
#[test]
fn unseen_tops_take_the_height_diameter_model() {
    let spec = SceneSpec {
        seed: 21,
        size: 30.0,
        trees: 30,
        suppressed_share: 0.3,
        crown_points: 6000,
        shrubs: 20,
        single_scan: true,
        hd_scatter: Some(0.08),
        ..Default::default()
    };
    let scene = generate(&spec);
    let out = run(&scene);
    let m = out
        .summary
        .height_model
        .as_ref()
        .expect("a plot of 30 trees has a height–diameter model");
    let v = common::validation(&scene, &out);
    let tree = |id: &str| {
        out.trees
            .iter()
            .find(|t| t.tree_id.to_string() == id)
            .expect("a matched tree")
    };
    let (mut before, mut after, mut unflagged) = (Vec::new(), Vec::new(), Vec::new());
    for p in &v.pairs {
        let (t, truth) = (
            tree(&p.detected),
            &scene.trees[p.reference.parse::<usize>().unwrap()],
        );
        let err = t.height_m.map(|h| h - truth.height_m);
        let flagged = t.flags.iter().any(|f| {
            matches!(
                f,
                Flag::TopOccluded | Flag::HeightFromChm | Flag::HeightModelled
            )
        });
        if err.is_some_and(|e| e.abs() > 3.0) && !flagged {
            unflagged.push(format!(
                "tree {} ({:.1} cm, truth {:.1} m): {:+.1} m",
                t.tree_id,
                truth.dbh_cm,
                truth.height_m,
                err.unwrap_or(f64::NAN)
            ));
        }
        if t.height_source == Some(HeightSource::HdModel)
            && let Some(measured) = t.height_measured_m
        {
            before.push(measured - truth.height_m);
            after.push(t.height_m.unwrap() - truth.height_m);
        }
    }
    let rmse = |e: &[f64]| (e.iter().map(|e| e * e).sum::<f64>() / e.len().max(1) as f64).sqrt();
    eprintln!(
        "H–D model: {} of {} trees fitted, sd {:.3}; {} modelled; their RMSE measured {:.2} m -> modelled {:.2} m; all matched height RMSE {:.2} m",
        m.trees,
        m.candidates,
        m.sd_log,
        m.modelled,
        rmse(&before),
        rmse(&after),
        v.height.rmse
    );
    // Not yet asserted (issue 33): tall tops the scan did not reach are short with no flag,
    // and bias the model's curve; a top's "seen" test from the scan geometry is still owed.
    eprintln!("more than 3 m off without a flag: {unflagged:?}");
    assert!(!after.is_empty(), "no tree took the model's height");
    assert!(
        rmse(&after) < rmse(&before),
        "the model made the unseen heights worse"
    );
}
