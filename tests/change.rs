//! Change between campaigns through the CLI: a generated plot grown over five years
//! (`synth::regrowth`, soil deposited on a patch), each campaign through `process` (which
//! keeps the ground and lower stems that ICP and the terrain's M3C2 read), then `change` with
//! and without monuments, and the bad inputs; and the same plot rescanned from three
//! re-occupied stations, each delivered in its own frame.
use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use tlscarbon::cloud::Cloud;
use tlscarbon::pipeline::biomass::{BiomassParams, chave2014};
use tlscarbon::synth::{Regrowth, RegrowthSpec, regrowth};

const BIN: &str = env!("CARGO_BIN_EXE_tlscarbon");

/// The plot: 13 m in radius, 20 trees (one dies, one is felled, two grow in).
fn spec() -> RegrowthSpec {
    RegrowthSpec {
        radius_m: 13.0,
        trees: 20,
        // Monuments measured to 1 mm per axis (a total station on a marking pipe; the source
        // documents' target accuracy is 0.2–2.7 mm in 3-D).
        monument_sd_m: 0.001,
        ..Default::default()
    }
}

fn plot_json(dir: &Path, name: &str, centre: [f64; 2], crs: &str) -> PathBuf {
    let p = dir.join(format!("{name}.json"));
    let j = serde_json::json!({"name": "regrowth", "crs": crs, "sensor": "TLS",
        "geometry": {"center": centre, "radius_m": spec().radius_m},
        "params": {"biomass": {"route": "chave2014"}}});
    std::fs::write(&p, j.to_string()).unwrap();
    p
}

fn process(dir: &Path, name: &str, points: &[[f64; 3]], centre: [f64; 2]) -> PathBuf {
    process_scans(dir, name, &[points.to_vec()], centre)
}

fn monuments(dir: &Path, name: &str, m: &[(String, [f64; 3])]) -> PathBuf {
    let p = dir.join(format!("{name}_monuments.csv"));
    let mut s = String::from("id,x,y,z\n");
    for (id, q) in m {
        s += &format!("{id},{:.5},{:.5},{:.5}\n", q[0], q[1], q[2]);
    }
    std::fs::write(&p, s).unwrap();
    p
}

fn change(
    a: &Path,
    b: &Path,
    out: &Path,
    extra: &[&Path],
) -> (std::process::Output, Option<Value>) {
    let mut c = Command::new(BIN);
    c.arg("change")
        .arg(a)
        .arg(b)
        .arg("--out")
        .arg(out)
        .args(["--years", "5"]);
    match extra {
        [ma, mb] => {
            c.arg("--from-monuments")
                .arg(ma)
                .arg("--to-monuments")
                .arg(mb);
        }
        [params] => {
            c.arg("--params").arg(params);
        }
        [ma, mb, params] => {
            c.arg("--from-monuments")
                .arg(ma)
                .arg("--to-monuments")
                .arg(mb)
                .arg("--params")
                .arg(params);
        }
        _ => {}
    }
    let r = c.output().unwrap();
    let j = std::fs::read(out.join("change.json"))
        .ok()
        .and_then(|b| serde_json::from_slice(&b).ok());
    (r, j)
}

/// `change`, which must succeed: its output and its change.json.
fn changed(a: &Path, b: &Path, out: &Path, extra: &[&Path]) -> (std::process::Output, Value) {
    let (r, c) = change(a, b, out, extra);
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    (r, c.expect("change.json"))
}

/// The largest distance between the change's transform and the truth at four points 20 m
/// from the plot centre (m).
fn error_at_20m(reg: &Value, g: &Regrowth) -> f64 {
    let m: Vec<Vec<f64>> = serde_json::from_value(reg["matrix"].clone()).unwrap();
    let from_to = tlscarbon::pipeline::register::icp::inverse(&g.to_from);
    let mut worst: f64 = 0.0;
    for (x, y) in [(20.0, 0.0), (0.0, 20.0), (-20.0, 0.0), (0.0, -20.0)] {
        let q = nalgebra::Vector3::new(x, y, 0.0);
        let l = from_to.apply(&q);
        let back: Vec<f64> = (0..3)
            .map(|i| m[i][0] * l.x + m[i][1] * l.y + m[i][2] * l.z + m[i][3])
            .collect();
        worst = worst.max((back[0] - x).hypot(back[1] - y).hypot(back[2]));
    }
    worst
}

/// The change's fates and ΔDBH against the truth; returns the ΔDBH RMSE and bias (cm).
fn check_trees(c: &Value, g: &Regrowth) -> (f64, f64) {
    let trees = c["trees"].as_array().unwrap();
    let mut errs = Vec::new();
    let mut wrong = 0;
    for t in &g.trees {
        let near = trees
            .iter()
            .filter(|r| {
                (r["x"].as_f64().unwrap() - t.x).hypot(r["y"].as_f64().unwrap() - t.y) < 0.3
            })
            .collect::<Vec<_>>();
        assert_eq!(near.len(), 1, "tree at ({:.1}, {:.1}): {near:?}", t.x, t.y);
        if near[0]["fate"] != t.fate {
            eprintln!("WRONG FATE {:?}: {}", t, near[0]);
            wrong += 1;
        }
        if t.fate == "survivor" {
            let truth = t.dbh_to_cm.unwrap() - t.dbh_from_cm.unwrap();
            errs.push(near[0]["d_dbh_cm"].as_f64().unwrap() - truth);
        }
    }
    assert_eq!(wrong, 0, "trees with a wrong fate");
    assert_eq!(trees.len(), g.trees.len(), "no extra trees");
    let n = errs.len() as f64;
    let rmse = (errs.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    let bias = errs.iter().sum::<f64>() / n;
    (rmse, bias)
}

/// The true plot carbon change (Mg C ha⁻¹) under the runs' own model: Chave 2014 at the
/// default wood density and carbon fraction, the trees' true DBH and height.
fn true_change(g: &Regrowth) -> f64 {
    let p = BiomassParams::default();
    let agb = |d: Option<f64>, h: Option<f64>| {
        d.zip(h)
            .map_or(0.0, |(d, h)| chave2014(p.default_wood_density, d, h))
    };
    let kg: f64 = g
        .trees
        .iter()
        .map(|t| {
            let later = if t.fate == "survivor" || t.fate == "ingrowth" {
                agb(t.dbh_to_cm, t.height_to_m)
            } else {
                0.0
            };
            later - agb(t.dbh_from_cm, t.height_from_m)
        })
        .sum();
    kg * p.carbon_fraction / 1000.0 / (std::f64::consts::PI * spec().radius_m.powi(2) / 1e4)
}

#[test]
fn a_plot_grown_over_five_years_changes_as_it_grew() {
    let t0 = std::time::Instant::now();
    let mut g = regrowth(&spec());
    let patch = deposit(&mut g);
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let centre_b = tlscarbon::pipeline::register::icp::inverse(&g.to_from)
        .apply(&nalgebra::Vector3::new(0.0, 0.0, 0.0));
    let a = process(d, "y2026", &g.from, [0.0, 0.0]);
    let b = process(d, "y2031", &g.to, [centre_b.x, centre_b.y]);
    let (ma, mb) = (
        monuments(d, "a", &g.monuments_from),
        monuments(d, "b", &g.monuments_to),
    );

    // With monuments: the moved one named and left out, the epochs within 2 mm at 20 m.
    let (r, c) = changed(&a, &b, &d.join("chg"), &[&ma, &mb]);
    let reg = &c["coregistration"];
    // Monuments tie the epochs and name the moved one; ICP on the ground and lower stems,
    // started from their fit, agrees with them within their error and refines them: four
    // monuments within 12 m measured to 1 mm per axis fix a point 20 m out to a few mm only.
    assert_eq!(reg["method"], "monuments_icp", "{reg}");
    assert_eq!(reg["moved"], serde_json::json!([g.moved]), "{reg}");
    assert!(String::from_utf8_lossy(&r.stderr).contains("monument M1 moved"));
    let worst = error_at_20m(reg, &g);
    assert_eq!(c["ok"], true, "{reg}");
    let (rmse, bias) = check_trees(&c, &g);
    eprintln!(
        "monuments + ICP: co-registration {worst:.5} m at 20 m (reported {:.5} m), ICP moved the monuments' fit {:.5} m, ΔDBH RMSE {rmse:.3} cm, bias {bias:+.3} cm",
        reg["error_at_radius_m"], reg["icp"]["correction_m"]
    );
    assert!(rmse <= 0.3, "ΔDBH RMSE {rmse} cm");
    assert!(worst < 0.002, "co-registration off by {worst} m at 20 m");
    let reported = reg["error_at_radius_m"].as_f64().unwrap();
    assert!(
        worst <= 2.0 * reported.max(1e-4),
        "off by {worst} m, reported {reported} m"
    );

    // The monuments alone (ICP off): their fit holds to its own reported error.
    let alone = d.join("monuments_only.json");
    std::fs::write(&alone, r#"{"icp": {"enabled": false}}"#).unwrap();
    let (_, c1) = changed(&a, &b, &d.join("chg_monuments"), &[&ma, &mb, &alone]);
    let reg1 = &c1["coregistration"];
    assert_eq!(reg1["method"], "monuments", "{reg1}");
    assert_eq!(reg1["moved"], serde_json::json!([g.moved]), "{reg1}");
    let (w1, r1) = (
        error_at_20m(reg1, &g),
        reg1["error_at_radius_m"].as_f64().unwrap(),
    );
    eprintln!("monuments alone: {w1:.5} m at 20 m (reported {r1:.5} m)");
    assert!(
        w1 <= 2.0 * r1,
        "monuments off by {w1} m at 20 m, reported {r1} m"
    );
    let report = std::fs::read_to_string(d.join("chg").join("change.html")).unwrap();
    assert!(report.contains("id=\"fate-map\""));
    terrain_change(&c, &d.join("chg"), patch);
    // The plot's change holds the truth, and its interval is at most half the naive one.
    let pc = &c["plot_change"];
    let truth = true_change(&g);
    let (lo, hi) = (
        pc["carbon_mg_ha"]["p2_5"].as_f64().unwrap(),
        pc["carbon_mg_ha"]["p97_5"].as_f64().unwrap(),
    );
    eprintln!(
        "plot ΔC truth {truth:.3}, paired [{lo:.3}, {hi:.3}], naive [{:.3}, {:.3}], ratio {}",
        pc["naive"]["p2_5"], pc["naive"]["p97_5"], pc["width_ratio"]
    );
    assert!(
        lo <= truth && truth <= hi,
        "truth {truth} outside [{lo}, {hi}]"
    );
    assert!(pc["width_ratio"].as_f64().unwrap() <= 0.5, "{pc}");
    assert!(
        d.join("chg/change_trees.csv").is_file() && d.join("chg/change_trees.geojson").is_file()
    );

    // Without monuments: marker-free, the stems' constellation refined by ICP on the ground
    // and lower stems; within 2 mm at 20 m, the same fates and ΔDBH bound.
    let (_, c) = changed(&a, &b, &d.join("chg2"), &[]);
    let reg = &c["coregistration"];
    assert_eq!(reg["method"], "stems_icp", "{reg}");
    assert_eq!(c["ok"], true, "{reg}");
    let icp = &reg["icp"];
    assert_eq!(icp["pass"], true, "{icp}");
    let worst = error_at_20m(reg, &g);
    let (rmse, bias) = check_trees(&c, &g);
    eprintln!(
        "stems + ICP: co-registration {worst:.5} m at 20 m (reported {:.5} m; {} ground + {} stem pairs, RMS {:.4} m), ΔDBH RMSE {rmse:.3} cm, bias {bias:+.3} cm",
        reg["error_at_radius_m"], icp["ground_pairs"], icp["stem_pairs"], icp["rmse_m"]
    );
    assert!(rmse <= 0.3, "ΔDBH RMSE {rmse} cm");
    assert!(worst < 0.002, "co-registration off by {worst} m at 20 m");
    let formal = icp["formal_error_at_radius_m"].as_f64().unwrap();
    assert!(formal > 0.0 && formal <= reg["error_at_radius_m"].as_f64().unwrap());

    // ICP's QC can fail: asked for more stem correspondences than the plot has, it says so
    // and leaves the stems' transform (method `stems`), which still matches every tree.
    let strict = d.join("strict.json");
    std::fs::write(&strict, r#"{"icp": {"min_pairs": 1000000}}"#).unwrap();
    let (r, c) = changed(&a, &b, &d.join("chg3"), &[&strict]);
    let reg = &c["coregistration"];
    assert_eq!(reg["method"], "stems", "{reg}");
    assert_eq!(reg["icp"]["pass"], false, "{reg}");
    let why = reg["icp"]["reasons"].to_string();
    assert!(
        why.contains("stem correspondences, at least 1000000 needed"),
        "{why}"
    );
    assert!(String::from_utf8_lossy(&r.stderr).contains("ICP: "));
    check_trees(&c, &g);

    // Bad input: nonzero exit naming the problem, nothing written.
    let (r, _) = change(&a, &a, &d.join("bad1"), &[]);
    assert!(!r.status.success());
    assert!(String::from_utf8_lossy(&r.stderr).contains("one campaign only"));
    let edited = |name: &str, key: &str, value: &str| {
        let e = d.join(name);
        std::fs::create_dir_all(&e).unwrap();
        for f in ["trees.csv", "stem_curves.csv"] {
            std::fs::copy(b.join(f), e.join(f)).unwrap();
        }
        let mut s: Value =
            serde_json::from_slice(&std::fs::read(b.join("plot.json")).unwrap()).unwrap();
        s[key] = value.into();
        std::fs::write(e.join("plot.json"), s.to_string()).unwrap();
        e
    };
    for (e, needle) in [
        (edited("other", "plot", "another plot"), "different plots"),
        (edited("utm", "crs", "EPSG:32632"), "incompatible CRS"),
        (
            edited("failed", "status", "dtm_failed"),
            "has no measured stock",
        ),
        (d.join("missing"), "not a run directory"),
    ] {
        let (r, _) = change(&a, &e, &d.join("bad2"), &[]);
        let err = String::from_utf8_lossy(&r.stderr);
        assert!(
            !r.status.success() && err.contains(needle),
            "{needle}: {err}"
        );
        assert!(!d.join("bad2").exists());
    }
    eprintln!("took {:.1} s", t0.elapsed().as_secs_f64());
}

/// The later campaign as field crews deliver it: three stations re-occupied with a few cm and
/// degrees of setup error, each scan seen from its station (occlusion, range thinning, range
/// noise) and delivered in the station's own frame, registered within the campaign by
/// `process` (marker-free, into the first station's frame), then co-registered to the earlier
/// campaign with the monuments and ICP: the moved monument named, the epochs within 2 mm at
/// 20 m, every fate right, ΔDBH RMSE ≤ 0.3 cm.
#[test]
fn a_plot_rescanned_from_reoccupied_stations_changes_as_it_grew() {
    use nalgebra::{Rotation3, Vector3};
    use tlscarbon::pipeline::register::icp::inverse;
    let g = regrowth(&spec());
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let from_to = inverse(&g.to_from);
    // The later scene in the earlier frame, to place the stations where the crew stood.
    let later: Vec<[f64; 3]> =
        g.to.iter()
            .map(|p| g.to_from.apply(&Vector3::from(*p)).into())
            .collect();
    let mut scans = Vec::new();
    for (k, (a, set, yaw)) in [
        (0.3f64, [0.02, -0.03], 0.0f64),
        (2.4, [-0.04, 0.01], 37.0),
        (4.5, [0.03, 0.04], -112.0),
    ]
    .into_iter()
    .enumerate()
    {
        let (x, y) = (6.0 * a.cos() + set[0], 6.0 * a.sin() + set[1]);
        let z = 0.08 * x + 0.3 * (0.3 * x).sin() * (0.25 * y).cos() + 1.5;
        let seen = tlscarbon::synth::station_view(&later, [x, y, z], 0.05, 0.002, 40 + k as u64);
        // Station 1 delivers the campaign's frame; the others their own (turned, shifted).
        let own = Rotation3::from_euler_angles(0.002, -0.001, yaw.to_radians());
        let pts: Vec<[f64; 3]> = seen
            .iter()
            .map(|p| {
                let q = from_to.apply(&Vector3::from(*p));
                if k == 0 {
                    q.into()
                } else {
                    (own * (q - Vector3::new(x, y, z)) + Vector3::new(0.0, 0.0, 1.5)).into()
                }
            })
            .collect();
        eprintln!("station {}: {} points", k + 1, pts.len());
        scans.push(pts);
    }
    let centre_b = from_to.apply(&Vector3::new(0.0, 0.0, 0.0));
    let a = process(d, "y2026", &g.from, [0.0, 0.0]);
    let b = process_scans(d, "y2031", &scans, [centre_b.x, centre_b.y]);
    let plot: Value = serde_json::from_slice(&std::fs::read(b.join("plot.json")).unwrap()).unwrap();
    let within = &plot["registration"];
    assert_eq!(
        within["pass"], true,
        "the campaign's own registration: {within}"
    );
    assert_eq!(
        within["scans"].as_array().map(Vec::len),
        Some(3),
        "{within}"
    );
    let (ma, mb) = (
        monuments(d, "a", &g.monuments_from),
        monuments(d, "b", &g.monuments_to),
    );
    let (r, c) = changed(&a, &b, &d.join("chg"), &[&ma, &mb]);
    let reg = &c["coregistration"];
    assert!(String::from_utf8_lossy(&r.stderr).contains(&format!("monument {} moved", g.moved)));
    let worst = error_at_20m(reg, &g);
    let (rmse, bias) = check_trees(&c, &g);
    eprintln!(
        "re-occupied stations: {} co-registration {worst:.5} m at 20 m (reported {:.5} m), ΔDBH RMSE {rmse:.3} cm, bias {bias:+.3} cm",
        reg["method"], reg["error_at_radius_m"]
    );
    assert!(worst < 0.002, "co-registration off by {worst} m at 20 m");
    assert!(rmse <= 0.3, "ΔDBH RMSE {rmse} cm");

    // Without monuments: marker-free between the epochs too.
    let (_, c) = changed(&a, &b, &d.join("chg2"), &[]);
    let reg = &c["coregistration"];
    assert_eq!(reg["method"], "stems_icp", "{reg}");
    let worst = error_at_20m(reg, &g);
    let (rmse, bias) = check_trees(&c, &g);
    eprintln!(
        "re-occupied stations, marker-free: co-registration {worst:.5} m at 20 m, ΔDBH RMSE {rmse:.3} cm, bias {bias:+.3} cm"
    );
    assert!(worst < 0.002, "co-registration off by {worst} m at 20 m");
    assert!(rmse <= 0.3, "ΔDBH RMSE {rmse} cm");
}

/// Soil deposited between the campaigns: the later surface raised by [`DEPOSIT_M`] within
/// [`PATCH_M`] of the plot's point farthest from every tree and monument. The patch's centre
/// (earlier frame).
fn deposit(g: &mut Regrowth) -> [f64; 2] {
    let standing: Vec<[f64; 2]> = g
        .trees
        .iter()
        .map(|t| [t.x, t.y])
        .chain(g.monuments_from.iter().map(|(_, m)| [m[0], m[1]]))
        .collect();
    let reach = spec().radius_m - PATCH_M - 1.0;
    let clearance = |c: [f64; 2]| {
        standing
            .iter()
            .map(|o| (o[0] - c[0]).hypot(o[1] - c[1]))
            .fold(f64::MAX, f64::min)
    };
    let centre = (-20..=20)
        .flat_map(|i| (-20..=20).map(move |j| [i as f64, j as f64]))
        .map(|[i, j]| [i * reach / 20.0, j * reach / 20.0])
        .filter(|c| c[0].hypot(c[1]) <= reach)
        .max_by(|a, b| clearance(*a).total_cmp(&clearance(*b)))
        .unwrap();
    assert!(clearance(centre) > PATCH_M + 1.0, "no room for the patch");
    let at = tlscarbon::pipeline::register::icp::inverse(&g.to_from)
        .apply(&nalgebra::Vector3::new(centre[0], centre[1], 0.0));
    for p in &mut g.to {
        if (p[0] - at.x).hypot(p[1] - at.y) <= PATCH_M {
            p[2] += DEPOSIT_M;
        }
    }
    centre
}

/// Soil deposited on the patch (m).
const DEPOSIT_M: f64 = 0.03;
/// The patch's radius (m).
const PATCH_M: f64 = 1.5;

/// M3C2 on the two runs' kept ground, co-registered: inside the patch every core point is
/// significant and their mean within 1 mm of the deposit; beyond it (the ground did not move)
/// no more than 5 % of the core points are significant; the core points and DoD written.
fn terrain_change(c: &Value, out: &Path, patch: [f64; 2]) {
    let m = &c["terrain"]["metrics"];
    let csv = std::fs::read_to_string(out.join("change_m3c2_core_points.csv")).unwrap();
    let mut rows = csv.lines();
    let head: Vec<&str> = rows.next().unwrap().split(',').collect();
    let col = |n: &str| head.iter().position(|h| *h == n).unwrap();
    let (x, y, d, sig) = (
        col("x_m"),
        col("y_m"),
        col("distance_m"),
        col("significant"),
    );
    let (mut inside, mut outside) = (Vec::new(), Vec::new());
    for r in rows {
        let f: Vec<&str> = r.split(',').collect();
        let Ok(dist) = f[d].parse::<f64>() else {
            continue;
        };
        let off = (f[x].parse::<f64>().unwrap() - patch[0])
            .hypot(f[y].parse::<f64>().unwrap() - patch[1]);
        let significant = matches!(f[sig], "1" | "true");
        if off < PATCH_M - 0.4 {
            inside.push((dist, significant));
        } else if off > PATCH_M + 0.6 {
            outside.push(significant);
        }
    }
    let mean = inside.iter().map(|v| v.0).sum::<f64>() / inside.len() as f64;
    let share = outside.iter().filter(|s| **s).count() as f64 / outside.len() as f64;
    eprintln!(
        "terrain M3C2: {} measured; patch: {} core points, mean {:.2} mm (deposit {:.0} mm), {} significant; elsewhere {} core points, share significant {share:.4}; median LoD {:.2} mm",
        m["measured"],
        inside.len(),
        mean * 1000.0,
        DEPOSIT_M * 1000.0,
        inside.iter().filter(|v| v.1).count(),
        outside.len(),
        m["median_lod95_m"].as_f64().unwrap() * 1000.0
    );
    assert!(
        inside.len() >= 12 && inside.iter().all(|v| v.1),
        "{inside:?}"
    );
    assert!((mean - DEPOSIT_M).abs() < 0.001, "patch mean {mean} m");
    assert!(
        outside.len() > 500 && share <= 0.05,
        "{share} of {}",
        outside.len()
    );
    let report = std::fs::read_to_string(out.join("change.html")).unwrap();
    assert!(report.contains("id=\"dod-map\""));
    assert!(out.join("change_m3c2.laz").is_file() && out.join("change_m3c2_dod.tif").is_file());
}

/// `process` of several scans of one campaign (registered into the first one's frame).
fn process_scans(dir: &Path, name: &str, scans: &[Vec<[f64; 3]>], centre: [f64; 2]) -> PathBuf {
    let files: Vec<PathBuf> = scans
        .iter()
        .enumerate()
        .map(|(k, pts)| {
            let las = dir.join(format!("{name}_s{k}.las"));
            tlscarbon::io::lasio::write(&las, &Cloud::from_world(pts, 0)).unwrap();
            las
        })
        .collect();
    let out = dir.join(name);
    let r = Command::new(BIN)
        .args(["--quiet", "process", "--plot"])
        .arg(plot_json(dir, name, centre, "local"))
        .arg("--out")
        .arg(&out)
        .args(&files)
        .output()
        .unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    out
}
