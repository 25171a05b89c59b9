//! The defects of real scans, on synthetic plots with exact truth, through the product path
//! (`pipeline::run` with a plot JSON, and the `process` command): below-ground multipath and
//! air noise, mixed pixels, suppressed trees under dominant crowns, and a sparse airborne
//! cloud on steep terrain that cannot yield stems.
mod common;

use tlscarbon::cloud::Cloud;
use tlscarbon::pipeline::{Flag, Output, PlotStatus};
use tlscarbon::synth::{Scene, SceneSpec, generate};

fn run(scene: &Scene, sensor: &str) -> Output {
    let meta = common::meta(&format!(
        r#"{{"name":"synthetic","crs":"local","sensor":"{sensor}"}}"#
    ));
    common::run(&Cloud::from_world(&scene.points, 0), &meta)
}

/// DTM RMSE against the true terrain over the cells at least `margin` inside the plot.
fn dtm_rmse(scene: &Scene, out: &Output, margin: f64) -> f64 {
    let (d, o) = (&out.dtm, out.summary.origin);
    let mut e = Vec::new();
    for j in 0..d.ny {
        for i in 0..d.nx {
            let (x, y) = d.center(i, j);
            let (wx, wy) = (x as f64 + o[0], y as f64 + o[1]);
            let size = scene.spec.size;
            if wx >= margin && wy >= margin && wx <= size - margin && wy <= size - margin {
                e.push(d.get(i, j) as f64 + o[2] - scene.ground(wx, wy));
            }
        }
    }
    (e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64).sqrt()
}

fn noisy_spec(noise: bool) -> SceneSpec {
    let share = |v: f64| if noise { v } else { 0.0 };
    SceneSpec {
        seed: 21,
        size: 40.0,
        trees: 30,
        slope_deg: 8.0,
        low_noise_share: share(0.01),
        low_cluster_share: share(0.002),
        air_noise_share: share(0.005),
        mixed_pixel_share: share(0.01),
        ..Default::default()
    }
}

#[test]
fn below_ground_and_air_noise_change_nothing() {
    let noisy = generate(&noisy_spec(true));
    let clean = generate(&noisy_spec(false));
    let out = run(&noisy, "TLS");
    let v = common::validation(&noisy, &out);
    let dtm = dtm_rmse(&noisy, &out, 1.0);
    let noise = out
        .summary
        .stages
        .iter()
        .find(|s| s.name == "clean")
        .map(|s| s.metrics["noise"].clone())
        .unwrap();
    eprintln!(
        "noisy plot ({} pts, {} added as noise): detected {} truth {} matched {} P {:.3} R {:.3} DBH RMSE {:.2} cm, DTM RMSE {:.3} m; noise removed {noise}",
        noisy.points.len(),
        noisy.points.len() - clean.points.len(),
        v.detected,
        v.reference,
        v.matched,
        v.precision,
        v.recall,
        v.dbh.rmse,
        dtm
    );
    // The issue's bar: 5 cm (3.6 cm measured).
    assert!(dtm <= 0.05, "DTM RMSE {dtm} m");
    assert!(
        v.recall >= 0.95 && v.precision >= 0.95,
        "P {} R {}",
        v.precision,
        v.recall
    );
    assert!(v.dbh.rmse <= 1.5, "DBH RMSE {} cm", v.dbh.rmse);
    assert!(
        noise["low_noise"].as_u64().unwrap() > 0 && noise["high_noise"].as_u64().unwrap() > 0,
        "{noise}"
    );
    assert_eq!(out.summary.status, PlotStatus::Ok);
    assert!(out.summary.dtm.pass, "{:?}", out.summary.dtm);
    assert!(
        out.noise.class.iter().all(|c| *c == 7 || *c == 18),
        "noise points are classified 7 or 18"
    );

    // The same plot without the noise: the same trees, the same diameters.
    let base = run(&clean, "TLS");
    assert_eq!(
        base.trees.len(),
        out.trees.len(),
        "tree count with and without noise"
    );
    for t in &base.trees {
        let m = out
            .trees
            .iter()
            .min_by(|a, b| {
                (a.x - t.x)
                    .hypot(a.y - t.y)
                    .total_cmp(&(b.x - t.x).hypot(b.y - t.y))
            })
            .unwrap();
        let (d0, d1) = (t.dbh_cm.unwrap(), m.dbh_cm.unwrap());
        assert!(
            (m.x - t.x).hypot(m.y - t.y) < 0.05 && (d0 - d1).abs() < 0.5,
            "tree {} at {:.2},{:.2}: DBH {d0} without noise, {d1} with",
            t.tree_id,
            t.x,
            t.y
        );
    }
}

#[test]
fn suppressed_trees_get_their_own_height() {
    let scene = generate(&SceneSpec {
        seed: 22,
        size: 30.0,
        trees: 20,
        suppressed_share: 0.6,
        slope_deg: 5.0,
        ..Default::default()
    });
    let suppressed = scene.trees.iter().filter(|t| t.overtopped).count();
    assert!(
        suppressed * 3 >= scene.trees.len(),
        "{suppressed} of {} under another crown",
        scene.trees.len()
    );
    let meta = common::meta(r#"{"name":"suppressed","crs":"local","sensor":"TLS"}"#);
    let out = common::run(&Cloud::from_world(&scene.points, 0), &meta);
    let v = common::validation(&scene, &out);
    let err = |under: bool| -> Vec<f64> {
        v.pairs
            .iter()
            .filter(|p| scene.trees[p.reference.parse::<usize>().unwrap()].overtopped == under)
            .filter_map(|p| p.height_error_m)
            .collect()
    };
    let stats = |e: &[f64]| {
        (
            (e.iter().map(|v| v * v).sum::<f64>() / e.len() as f64).sqrt(),
            e.iter().sum::<f64>() / e.len() as f64,
        )
    };
    let (all, dom, sup) = (
        v.pairs
            .iter()
            .filter_map(|p| p.height_error_m)
            .collect::<Vec<_>>(),
        err(false),
        err(true),
    );
    let ((rmse, bias), (dr, db), (sr, sb)) = (stats(&all), stats(&dom), stats(&sup));
    let chm = out
        .trees
        .iter()
        .filter(|t| t.flags.contains(&Flag::HeightFromChm))
        .count();
    let occluded = out
        .trees
        .iter()
        .filter(|t| t.flags.contains(&Flag::TopOccluded))
        .count();
    eprintln!(
        "heights over {} matched trees: RMSE {rmse:.2} m bias {bias:+.2} m; dominant ({}) RMSE {dr:.2} bias {db:+.2}; suppressed ({}) RMSE {sr:.2} bias {sb:+.2}; {chm} from the CHM, {occluded} top_occluded; recall {:.3}",
        all.len(),
        dom.len(),
        sup.len(),
        v.recall
    );
    assert!(
        sup.len() * 4 >= suppressed * 3,
        "only {} of {suppressed} suppressed trees matched",
        sup.len()
    );
    assert!(rmse <= 1.0 && bias.abs() <= 0.3, "RMSE {rmse} bias {bias}");
    assert!(sr <= 1.0, "suppressed RMSE {sr}");
}

#[test]
fn airborne_steep_plot_has_terrain_and_says_it_has_no_stems() {
    let scene = generate(&common::airborne_spec(60.0, 40));
    let out = run(&scene, "ALS");
    let dtm = dtm_rmse(&scene, &out, 3.0);
    let s = &out.summary;
    eprintln!(
        "airborne 35° plot: {} pts, DTM RMSE {dtm:.3} m, status {:?}: {:?}; dtm QC {:?}",
        scene.points.len(),
        s.status,
        s.reason,
        s.dtm
    );
    // 0.330 m measured at 35° with 1 m bumps (0.305 m with one angle for candidates above
    // and below the facets); held at 0.35 m.
    assert!(dtm <= 0.35, "DTM RMSE {dtm} m");
    assert_eq!(s.status, PlotStatus::NoMeasurableStems);
    assert!(
        s.reason.as_deref().is_some_and(|r| r.contains("pts/m²")),
        "{:?}",
        s.reason
    );
    assert!(s.carbon.is_none(), "no stock for a plot without stems");
    let json = serde_json::to_value(s).unwrap();
    assert!(
        json["carbon"].is_null() && json["status"] == "no_measurable_stems",
        "{json}"
    );
}

#[test]
fn process_exits_non_zero_and_writes_null_stock_for_an_unmeasurable_plot() {
    let dir = tempfile::tempdir().unwrap();
    let las = common::server::las_of(
        &common::airborne_spec(60.0, 40),
        &dir.path().join("als.las"),
    );
    let plot = dir.path().join("plot.json");
    std::fs::write(&plot, r#"{"name":"als","crs":"local","sensor":"ALS"}"#).unwrap();
    let out = dir.path().join("out");
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .arg("process")
        .arg("--plot")
        .arg(&plot)
        .arg("--out")
        .arg(&out)
        .arg(&las)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&r.stdout);
    assert_eq!(
        r.status.code(),
        Some(3),
        "{stdout} {}",
        String::from_utf8_lossy(&r.stderr)
    );
    assert!(
        stdout.contains("no_measurable_stems") && stdout.contains("pts/m²"),
        "{stdout}"
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("plot.json")).unwrap()).unwrap();
    assert!(summary["carbon"].is_null(), "{summary}");
    assert_eq!(summary["status"], "no_measurable_stems");
    // For scripts: `--json` prints that summary as one line, `--quiet` leaves only warnings on
    // stderr; the exit code says the same.
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .args(["--quiet", "process", "--json", "--plot"])
        .arg(&plot)
        .arg("--out")
        .arg(&out)
        .arg(&las)
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(3));
    let line: serde_json::Value = serde_json::from_slice(&r.stdout).unwrap();
    assert_eq!(line["status"], "no_measurable_stems");
    assert_eq!(line["trees"], summary["trees"]);
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!err.contains("INFO"), "{err}");
}

/// What `process --tree-clouds` writes reads back as the ecosystem expects (las crate): LAS 1.4
/// point format 7 (the input has colours) with the plot's CRS as WKT; each tree's file holds
/// high-vegetation points whose `treeID` extra-bytes dimension is the tree's id;
/// `classified.laz` the whole cleaned plot with classes, tree ids and heights above ground;
/// `noise.laz` the removed points as classes 7 and 18; every file keeps the input's intensity,
/// GPS time and colour of each point (coded from its position, so they can be checked).
#[test]
fn process_writes_las14_clouds_with_crs_classes_and_tree_ids() {
    use las::Reader;
    let dir = tempfile::tempdir().unwrap();
    let scene = generate(&SceneSpec {
        seed: 23,
        size: 12.0,
        trees: 4,
        low_noise_share: 0.01,
        air_noise_share: 0.005,
        ..Default::default()
    });
    let shifted: Vec<[f64; 3]> = scene
        .points
        .iter()
        .map(|p| [p[0] + 500_000.0, p[1] + 5_000_000.0, p[2] + 200.0])
        .collect();
    let las_path = dir.path().join("utm.las");
    let mut input = Cloud::from_world(&shifted, 0);
    input.attrs = tlscarbon::cloud::Attrs {
        intensity: scene.points.iter().map(|p| intensity_of(p[2])).collect(),
        gps_time: scene.points.iter().map(|p| time_of(p[0])).collect(),
        rgb: scene.points.iter().map(|p| [red_of(p[1]), 7, 9]).collect(),
    };
    tlscarbon::io::lasio::write(&las_path, &input).unwrap();
    // Each point's attributes as the input gave them, within what a 1 cm voxel's merge moves.
    let carried = |p: &las::Point| {
        let (x, y, z) = (p.x - 500_000.0, p.y - 5_000_000.0, p.z - 200.0);
        let c = p.color.expect("colour kept");
        (p.intensity as i32 - intensity_of(z) as i32).abs() <= 30
            && (p.gps_time.expect("time kept") - time_of(x)).abs() <= 0.03
            && (c.red as i32 - red_of(y) as i32).abs() <= 30
            && (c.green, c.blue) == (7, 9)
    };
    let plot = dir.path().join("plot.json");
    std::fs::write(&plot, r#"{"name":"utm","crs":"EPSG:32632","sensor":"TLS"}"#).unwrap();
    let out = dir.path().join("out");
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .args(["process", "--tree-clouds", "--plot"])
        .arg(&plot)
        .arg("--out")
        .arg(&out)
        .arg(&las_path)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let trees = std::fs::read_to_string(out.join("trees.csv")).unwrap();
    let n_trees = trees.lines().count() - 1;
    assert!(n_trees >= 3, "{trees}");
    // The report beside them: one stem-map marker per tree, and the input's SHA-256.
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    let map = &html[html.find("id=\"stem-map\"").unwrap()..];
    let map = &map[..map.find("</svg>").unwrap()];
    assert_eq!(map.matches("data-tree-id=").count(), n_trees);
    let sha = tlscarbon::io::input_file(&las_path).unwrap().sha256;
    assert!(sha.len() == 64 && html.contains(&sha));
    for id in 1..=n_trees as u32 {
        let mut rd = Reader::from_path(out.join(format!("trees/tree_{id}.laz"))).unwrap();
        let h = rd.header().clone();
        assert_eq!((h.version().major, h.version().minor), (1, 4));
        assert_eq!(h.point_format().to_u8().unwrap(), 7);
        let wkt = String::from_utf8_lossy(h.get_wkt_crs_bytes().unwrap()).to_string();
        assert!(wkt.contains("UTM zone 32N"), "{wkt}");
        let eb = h
            .vlrs()
            .iter()
            .find(|v| v.user_id == "LASF_Spec" && v.record_id == 4)
            .unwrap();
        assert_eq!(&eb.data[4..10], b"treeID");
        // The tree model's wood/leaf label as a second dimension (QSM on by default).
        assert_eq!(&eb.data[196..200], b"Wood");
        let (mut n, mut wood) = (0, 0);
        for p in rd.read_all().unwrap().points() {
            let p = p.unwrap();
            assert_eq!(u8::from(p.classification), 5);
            assert_eq!(
                u32::from_le_bytes(p.extra_bytes[..4].try_into().unwrap()),
                id
            );
            assert!(p.extra_bytes[4] <= 1);
            assert!(carried(&p), "tree {id}: attributes lost: {p:?}");
            wood += p.extra_bytes[4] as usize;
            n += 1;
        }
        assert!(n > 100, "tree {id}: {n} points");
        assert!(wood > 0, "tree {id}: no wood points");
    }
    // The classified plot: ground, vegetation and the trees' points with their ids, and the
    // height above ground as a second extra-bytes dimension.
    let mut rd = Reader::from_path(out.join("classified.laz")).unwrap();
    let eb = rd
        .header()
        .vlrs()
        .iter()
        .find(|v| v.user_id == "LASF_Spec" && v.record_id == 4)
        .unwrap()
        .clone();
    assert_eq!(&eb.data[196..213], b"HeightAboveGround");
    assert_eq!(&eb.data[388..392], b"Wood");
    let pd = rd.read_all().unwrap();
    let (mut ground, mut in_trees) = (0, vec![0usize; n_trees + 1]);
    for p in pd.points() {
        let p = p.unwrap();
        let tree = u32::from_le_bytes(p.extra_bytes[..4].try_into().unwrap()) as usize;
        let hag = f32::from_le_bytes(p.extra_bytes[4..8].try_into().unwrap());
        assert!(carried(&p), "classified.laz: attributes lost: {p:?}");
        assert!(p.extra_bytes[8] == 0 || tree > 0, "wood outside the trees");
        match u8::from(p.classification) {
            2 => {
                ground += 1;
                assert!(hag.abs() <= 0.25, "ground at {hag} m");
            }
            5 if tree > 0 => in_trees[tree] += 1,
            3..=5 => assert_eq!(tree, 0),
            c => panic!("class {c} in classified.laz"),
        }
    }
    assert!(ground > 1000, "{ground} ground points");
    assert!(in_trees[1..].iter().all(|n| *n > 100), "{in_trees:?}");
    let mut rd = Reader::from_path(out.join("noise.laz")).unwrap();
    let noise = rd.read_all().unwrap();
    assert!(noise.points().all(|p| carried(&p.unwrap())), "noise.laz");
    let classes: Vec<u8> = noise.classification().collect();
    assert!(
        classes.contains(&7) && classes.contains(&18),
        "noise classes"
    );
    assert!(classes.iter().all(|c| *c == 7 || *c == 18));
}

/// Intensity coded from the height (1 per mm above the scene's floor, which is above −10 m).
fn intensity_of(z: f64) -> u16 {
    ((z + 10.0) * 1000.0).clamp(0.0, 65535.0) as u16
}

/// GPS time coded from x (s).
fn time_of(x: f64) -> f64 {
    3.0e8 + x
}

/// Red coded from y (1 per mm; the scene is 12 m wide).
fn red_of(y: f64) -> u16 {
    ((y + 20.0) * 1000.0).clamp(0.0, 65535.0) as u16
}

/// The command line's edges: a single tree's stock is printed in kg (it has no area to give a
/// stock per hectare, which printed NaN), a log written to a file carries no colour codes,
/// a reader that closes the pipe early (`openapi | head`) is no crash, and a scan processed
/// without a plot file keeps the CRS its header declares (the outputs said `local`).
#[test]
fn the_command_line_prints_a_single_tree_survives_a_closed_pipe_and_keeps_a_scans_crs() {
    let Some(data) = common::data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let plot = dir.path().join("pine.json");
    std::fs::write(
        &plot,
        r#"{"name":"pine","crs":"local","sensor":"TLS","kind":"single_tree"}"#,
    )
    .unwrap();
    let out = dir.path().join("out");
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .args(["process", "--plot"])
        .arg(&plot)
        .arg("--out")
        .arg(&out)
        .arg(data.join("treels/pine.laz"))
        .env_remove("RUST_LOG")
        .output()
        .unwrap();
    let (stdout, stderr) = (
        String::from_utf8_lossy(&r.stdout),
        String::from_utf8_lossy(&r.stderr),
    );
    assert!(r.status.success(), "{stderr}");
    assert!(
        stdout.contains(" kg C [") && !stdout.contains("NaN"),
        "{stdout}"
    );
    assert!(
        stderr.contains("INFO") && !stderr.contains('\u{1b}'),
        "{stderr}"
    );
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("plot.json")).unwrap()).unwrap();
    let kg = summary["carbon"]["carbon_kg"]["mean"].as_f64().unwrap();
    let csv = std::fs::read_to_string(out.join("trees.csv")).unwrap();
    let head: Vec<&str> = csv.lines().next().unwrap().split(',').collect();
    let col = head.iter().position(|h| *h == "carbon_kg").unwrap();
    let tree: f64 = csv
        .lines()
        .nth(1)
        .unwrap()
        .split(',')
        .nth(col)
        .unwrap()
        .parse()
        .unwrap();
    // The Monte Carlo mean of the one tree against its point value (+ roots: none by default).
    assert!(
        (kg - tree).abs() <= 0.05 * tree,
        "plot {kg} kg C, tree {tree} kg C"
    );

    let mut child = std::process::Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .arg("openapi")
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .unwrap();
    // The document is larger than a pipe's buffer: the write meets the closed end.
    drop(child.stdout.take());
    let r = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&r.stderr);
    assert!(
        r.status.success() && !stderr.contains("panicked"),
        "{stderr}"
    );

    // lidR's MixedConifer declares EPSG:26912 (an airborne clip: terrain, no stems).
    let out = dir.path().join("als");
    let r = std::process::Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
        .args(["--quiet", "process", "--out"])
        .arg(&out)
        .arg(data.join("lidr/MixedConifer.laz"))
        .output()
        .unwrap();
    assert!(out.join("dtm.tif").exists(), "{r:?}");
    let summary: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("plot.json")).unwrap()).unwrap();
    assert_eq!(summary["crs"], "EPSG:26912", "{summary}");
    // The GeoTIFF's ProjectedCSTypeGeoKey (3072) entry: the code, stored in the directory.
    let key: Vec<u8> = [3072u16, 0, 1, 26912]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let tif = std::fs::read(out.join("dtm.tif")).unwrap();
    assert!(
        tif.windows(key.len()).any(|w| w == key),
        "no EPSG:26912 key in dtm.tif"
    );
}
