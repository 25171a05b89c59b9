//! TLS fused with a UAV lidar scan of the same plot, through `process --aerial`: a generated
//! plot (dominant trees whose tops one station cannot see through the crowns below them,
//! suppressed trees under dominant crowns) seen from one TLS station (`synth::station_view`:
//! occlusion, density falling with range) and flown over by a UAV (`synth::uav_view`: nadir
//! pulses, first and last returns). Heights against the truth with and without the UAV; a UAV
//! cloud of another place fails the fusion's QC and changes no height.
mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::Value;
use tlscarbon::cloud::Cloud;
use tlscarbon::synth::{Scene, SceneSpec, generate, station_view, uav_view};

const BIN: &str = env!("CARGO_BIN_EXE_tlscarbon");

fn spec() -> SceneSpec {
    SceneSpec {
        seed: 33,
        size: 30.0,
        trees: 25,
        suppressed_share: 0.3,
        crown_points: 8000,
        shrubs: 10,
        hd_scatter: Some(0.08),
        leader_m: 0.5,
        ..Default::default()
    }
}

fn scene() -> Scene {
    generate(&spec())
}

fn las(dir: &Path, name: &str, points: &[[f64; 3]]) -> PathBuf {
    let p = dir.join(name);
    tlscarbon::io::lasio::write(&p, &Cloud::from_world(points, 0)).unwrap();
    p
}

/// `process` of the TLS scan, with the aerial scan when given; its trees and summary.
fn process(dir: &Path, name: &str, tls: &Path, aerial: Option<&Path>) -> (Vec<Value>, Value) {
    process_at(dir, name, tls, aerial, [15.0, 15.0])
}

/// [`process`] of a plot whose centre (in the TLS's frame) is `centre`.
fn process_at(
    dir: &Path,
    name: &str,
    tls: &Path,
    aerial: Option<&Path>,
    centre: [f64; 2],
) -> (Vec<Value>, Value) {
    process_from(dir, name, tls, aerial, centre, &[])
}

/// [`process_at`] of a plot that lists where its scanner stood.
fn process_from(
    dir: &Path,
    name: &str,
    tls: &Path,
    aerial: Option<&Path>,
    centre: [f64; 2],
    stations: &[[f64; 2]],
) -> (Vec<Value>, Value) {
    let meta = serde_json::json!({"name": "fusion", "crs": "local", "sensor": "TLS",
        "geometry": {"center": centre, "radius_m": 14}, "scanner_positions": stations});
    process_plot(dir, name, &meta, &[tls], aerial)
}

/// `process --json` of the `tls` scans (with `--aerial`) for the plot `meta`; its trees.csv
/// rows as objects of strings, and its summary.
fn process_plot(
    dir: &Path,
    name: &str,
    meta: &Value,
    tls: &[&Path],
    aerial: Option<&Path>,
) -> (Vec<Value>, Value) {
    let plot = dir.join(format!("{name}.json"));
    std::fs::write(&plot, meta.to_string()).unwrap();
    let out = dir.join(name);
    let mut c = Command::new(BIN);
    c.args(["--quiet", "process", "--json", "--plot"])
        .arg(&plot)
        .arg("--out")
        .arg(&out)
        .args(tls);
    if let Some(a) = aerial {
        c.arg("--aerial").arg(a);
    }
    let r = c.output().unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let summary: Value = serde_json::from_slice(&r.stdout).unwrap();
    let csv = std::fs::read_to_string(out.join("trees.csv")).unwrap();
    let mut rows = csv.lines();
    let head: Vec<String> = rows
        .next()
        .unwrap()
        .split(',')
        .map(str::to_string)
        .collect();
    let trees = rows
        .map(|l| {
            let obj: serde_json::Map<String, Value> = head
                .iter()
                .zip(l.split(','))
                .map(|(k, v)| (k.clone(), Value::String(v.to_string())))
                .collect();
            Value::Object(obj)
        })
        .collect();
    (trees, summary)
}

/// The trees matched to the truth (within 0.5 m in plan): each row's height error (m) and
/// the row.
fn matched<'a>(scene: &Scene, trees: &'a [Value]) -> Vec<(f64, &'a Value)> {
    let f = |t: &Value, k: &str| t[k].as_str().and_then(|v| v.parse::<f64>().ok());
    trees
        .iter()
        .filter_map(|t| {
            let (x, y, h) = (f(t, "x_m")?, f(t, "y_m")?, f(t, "height_m")?);
            let truth = scene
                .trees
                .iter()
                .find(|r| (r.x - x).hypot(r.y - y) < 0.5)?;
            Some((h - truth.height_m, t))
        })
        .collect()
}

/// Height errors (m) of the matched trees, with their height source.
fn errors(scene: &Scene, trees: &[Value]) -> Vec<(f64, String)> {
    matched(scene, trees)
        .into_iter()
        .map(|(e, t)| (e, t["height_source"].as_str().unwrap_or("").to_string()))
        .collect()
}

/// The trees more than 3 m off the truth whose flags do not say their height is in doubt
/// (its error and flags).
fn unflagged_far(scene: &Scene, trees: &[Value]) -> Vec<String> {
    const DOUBT: [&str; 5] = [
        "top_unseen",
        "top_hidden",
        "top_occluded",
        "height_from_chm",
        "height_modelled",
    ];
    matched(scene, trees)
        .into_iter()
        .filter_map(|(e, t)| {
            let flags = t["flags"].as_str().unwrap_or("");
            (e.abs() > 3.0 && !flags.split('|').any(|f| DOUBT.contains(&f)))
                .then(|| format!("{e:+.1} m ({flags})"))
        })
        .collect()
}

/// The height stage's metrics in a run's summary.
fn height_metrics(summary: &Value) -> Value {
    summary["stages"]
        .as_array()
        .and_then(|s| s.iter().find(|s| s["name"] == "height"))
        .map(|s| s["metrics"].clone())
        .unwrap_or_default()
}

fn rmse_bias(e: &[(f64, String)]) -> (f64, f64) {
    let n = e.len().max(1) as f64;
    (
        (e.iter().map(|v| v.0 * v.0).sum::<f64>() / n).sqrt(),
        e.iter().map(|v| v.0).sum::<f64>() / n,
    )
}

#[test]
fn a_uav_scan_gives_the_tops_one_tls_station_cannot_see() {
    let s = scene();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let station = [15.0, 15.0, s.ground(15.0, 15.0) + 1.5];
    let tls = las(
        d,
        "tls.las",
        &station_view(&s.points, station, 0.04, 0.003, 7),
    );
    let uav_points = uav_view(&s.points, 100.0, 0.03, 8);
    let uav = las(d, "uav.las", &uav_points);

    let (alone, tls_only) = process(d, "tls", &tls, None);
    // One station, its position unknown to the run: placed from the stems' visible arcs,
    // each tree's top tested from it. The tops the TLS misses by metres are flagged.
    let sight = height_metrics(&tls_only);
    let unflagged = unflagged_far(&s, &alone);
    eprintln!("TLS alone: tops in view {sight}; more than 3 m off, unflagged: {unflagged:?}");
    assert_eq!(
        (sight["station_source"].as_str(), sight["stations"].as_u64()),
        (Some("stem_arcs"), Some(1)),
        "{sight}"
    );
    assert!(unflagged.len() <= 1, "{unflagged:?}");
    let (fused, summary) = process(d, "fused", &tls, Some(&uav));
    let f = &summary["fusion"];
    let (ea, ef) = (errors(&s, &alone), errors(&s, &fused));
    let ((ra, ba), (rf, bf)) = (rmse_bias(&ea), rmse_bias(&ef));
    let from_uav = ef.iter().filter(|e| e.1 == "uav").count();
    eprintln!(
        "fusion: {} apices, {} trees linked, {} heights from the UAV, median apex − TLS {:.2} m; height RMSE TLS alone {ra:.2} m (bias {ba:+.2}, {} matched) -> with the UAV {rf:.2} m (bias {bf:+.2}, {} matched)",
        f["apices"],
        f["linked"],
        f["heights_from_aerial"],
        f["median_difference_m"].as_f64().unwrap_or(f64::NAN),
        ea.len(),
        ef.len()
    );
    eprintln!("co-registration: {}", f["coregistration"]);
    assert_eq!(f["pass"], true, "{f}");
    assert!(from_uav >= 10, "{f}");
    assert!(ef.len() >= 25, "{} trees matched", ef.len());
    // The bars: RMSE 0.5 m, bias 0.2 m (measured 0.30 m, −0.14 m: a dominant beside
    // taller crowns has no apex of its own and takes the canopy over its top).
    assert!(rf <= 0.5 && rf <= ra / 5.0, "RMSE {ra} -> {rf}");
    assert!(bf.abs() <= 0.2, "bias {bf} m");
    let far: Vec<String> = ef
        .iter()
        .filter(|e| e.0.abs() > 3.0)
        .map(|e| format!("{:+.1} m ({})", e.0, e.1))
        .collect();
    eprintln!("fused heights more than 3 m off: {far:?}");

    // The UAV of another plot (another stand): the canopies do not correlate, the
    // co-registration's QC fails and says why, and every height is the TLS run's.
    let other_stand = generate(&SceneSpec { seed: 34, ..spec() });
    let other = las(
        d,
        "other.las",
        &uav_view(&other_stand.points, 100.0, 0.03, 8),
    );
    let (kept, summary) = process(d, "other", &tls, Some(&other));
    let f = &summary["fusion"];
    eprintln!("another plot's UAV: {}", f["reason"]);
    assert_eq!(f["pass"], false, "{f}");
    assert!(
        f["reason"].as_str().unwrap().starts_with("co-registration"),
        "{f}"
    );
    let heights = |t: &[Value]| t.iter().map(|t| t["height_m"].clone()).collect::<Vec<_>>();
    assert_eq!(heights(&kept), heights(&alone));

    // The TLS mirrored (x flipped, as a scanner's export with a wrong axis): the canopies
    // match only mirrored, and the QC says so.
    let station_pts = station_view(&s.points, station, 0.04, 0.003, 7);
    let flipped: Vec<[f64; 3]> = station_pts.iter().map(|p| [-p[0], p[1], p[2]]).collect();
    let mirrored = las(d, "mirrored.las", &flipped);
    let (_, summary) = process_at(d, "mirrored", &mirrored, Some(&uav), [-15.0, 15.0]);
    let f = &summary["fusion"];
    assert!(
        f["pass"] == false && f["reason"].as_str().unwrap().contains("mirrored"),
        "{f}"
    );
}

/// The TLS in its scanner's own frame (turned by 137°, 1 km and 300 m away) and the UAV in
/// the scene's: the co-registration finds the motion, moves the TLS into the UAV's frame
/// and the fusion runs there: trees where the truth has them, heights as in one frame.
#[test]
fn a_tls_plot_in_its_own_frame_is_put_into_the_uav_frame() {
    let s = scene();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let station = [15.0, 15.0, s.ground(15.0, 15.0) + 1.5];
    let (sn, cs) = 137f64.to_radians().sin_cos();
    // Scanner frame: the truth turned by −137° about the station, then shifted.
    let to_scanner = |p: &[f64; 3]| {
        let (x, y) = (p[0] - station[0], p[1] - station[1]);
        [
            cs * x + sn * y - 1000.0,
            -sn * x + cs * y + 2500.0,
            p[2] - 300.0,
        ]
    };
    let local: Vec<[f64; 3]> = station_view(&s.points, station, 0.04, 0.003, 7)
        .iter()
        .map(to_scanner)
        .collect();
    let tls = las(d, "tls.las", &local);
    let uav = las(d, "uav.las", &uav_view(&s.points, 100.0, 0.03, 8));
    let centre = to_scanner(&[15.0, 15.0, 0.0]);
    let (fused, summary) = process_at(d, "fused", &tls, Some(&uav), [centre[0], centre[1]]);
    let f = &summary["fusion"];
    let c = &f["coregistration"];
    eprintln!("co-registration of a TLS in its own frame: {c}");
    assert_eq!(
        (c["pass"].clone(), c["moved"].clone()),
        (true.into(), true.into()),
        "{c}"
    );
    let heading = c["motion"]["heading_deg"].as_f64().unwrap();
    assert!((heading - 137.0).abs() < 0.5, "heading {heading}");
    assert!(c["shift_sd_m"][0].as_f64().unwrap() < 0.2, "{c}");
    let e = errors(&s, &fused);
    let (rf, bf) = rmse_bias(&e);
    eprintln!(
        "heights in the UAV's frame: RMSE {rf:.2} m, bias {bf:+.2} m, {} matched",
        e.len()
    );
    // Matched within 0.5 m of the truth: the trees stand where the UAV frame has them.
    assert!(e.len() >= 25, "{} trees matched", e.len());
    // Measured 0.31 m, bias −0.14 m: the two dominants the UAV's apices miss take the
    // canopy over their tops (with the model's heights alone: 0.61 m, −0.25 m).
    assert!(rf <= 0.5 && bf.abs() <= 0.2, "RMSE {rf}, bias {bf}");
}

/// The spanner clips (../shared/data/spanner): the MLS and the ALS share UTM coordinates, so
/// the MLS co-registered to the ALS must come out where it is (within the fit's errors); the
/// TLS clip is in a local frame with no published transform: if its co-registration passes,
/// its trees must stand on the MLS's trees of the patch; if not, the QC must say why.
#[test]
fn the_spanner_clips_co_register_to_their_airborne_scan() {
    let Some(data) = common::data() else { return };
    let sp = data.join("spanner");
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let run = |name: &str, sensor: &str, scan: &str, aerial: Option<&str>| {
        let meta = serde_json::json!({"name": name, "crs": "local", "sensor": sensor});
        let aerial = aerial.map(|a| sp.join(a));
        let (trees, summary) = process_plot(d, name, &meta, &[&sp.join(scan)], aerial.as_deref());
        let f = |t: &Value, k: &str| {
            t[k].as_str()
                .and_then(|v| v.parse().ok())
                .unwrap_or(f64::NAN)
        };
        let xy: Vec<[f64; 3]> = trees
            .iter()
            .map(|t| [f(t, "x_m"), f(t, "y_m"), f(t, "dbh_cm")])
            .collect();
        (summary, xy)
    };
    let (mls, mls_trees) = run("mls", "HMLS", "MLS_Clip.laz", Some("ALS_Clip.laz"));
    let c = &mls["fusion"]["coregistration"];
    eprintln!("MLS -> ALS: {c}");
    assert_eq!(c["pass"], true, "{c}");
    let shift = &c["shift_m"];
    let sd = c["shift_sd_m"][0].as_f64().unwrap();
    let plan = shift[0].as_f64().unwrap().hypot(shift[1].as_f64().unwrap());
    let heading = c["motion"]["heading_deg"].as_f64().unwrap();
    let turn = heading.min(360.0 - heading);
    // One frame: the motion is the identity within 3 standard errors (a few decimetres: the
    // MLS sees the canopy from below), its height shift the two ground models' datum offset.
    assert!(
        plan <= 3.0 * sd * std::f64::consts::SQRT_2 + 0.05,
        "plan shift {plan} m (sd {sd})"
    );
    assert!(turn <= 1.5, "heading {heading}°");
    assert!(shift[2].as_f64().unwrap().abs() <= 0.3, "{c}");

    let (tls, tls_trees) = run("tls", "TLS", "TLS_Clip.laz", Some("ALS_Clip.laz"));
    let c = &tls["fusion"]["coregistration"];
    eprintln!("TLS -> ALS: {c}");
    if c["pass"] == true {
        // Georeferenced: every TLS tree within a metre of an MLS tree, as a stem map.
        let off: Vec<f64> = tls_trees
            .iter()
            .map(|t| {
                mls_trees
                    .iter()
                    .map(|m| (m[0] - t[0]).hypot(m[1] - t[1]))
                    .fold(f64::MAX, f64::min)
            })
            .collect();
        let rmse = (off.iter().map(|v| v * v).sum::<f64>() / off.len().max(1) as f64).sqrt();
        eprintln!(
            "TLS trees against the MLS trees: plan RMSE {rmse:.2} m over {}",
            off.len()
        );
        assert!(rmse <= 1.0, "{off:?}");
    } else {
        assert!(c["reason"].as_str().is_some_and(|r| r.len() > 20), "{c}");
        assert_eq!(tls["fusion"]["pass"], false);
    }
}

/// Through the service: the TLS uploaded as it is, the UAV cloud by a resumable upload whose
/// metadata names its sensor (`sensor ULS`); the job fuses them as `process --aerial` does.
#[tokio::test]
async fn the_service_fuses_a_scan_uploaded_as_uav() {
    use common::server::*;
    use reqwest::StatusCode;
    let s = scene();
    let e = env();
    let server = Server::start(e.dir.path(), &[]);
    let d = e.dir.path();
    let station = [15.0, 15.0, s.ground(15.0, 15.0) + 1.5];
    let tls = std::fs::read(las(
        d,
        "tls.las",
        &station_view(&s.points, station, 0.04, 0.003, 7),
    ))
    .unwrap();
    let uav = std::fs::read(las(d, "uav.las", &uav_view(&s.points, 100.0, 0.03, 8))).unwrap();
    let plot = create_plot_with(
        &e,
        &server,
        &serde_json::json!({"name": "fused", "crs": "local", "sensor": "TLS",
            "geometry": {"center": [15, 15], "radius_m": 14}}),
    )
    .await;
    let (st, _) = upload(&e, &server, &plot, tls).await;
    assert_eq!(st, StatusCode::CREATED);
    use base64::Engine;
    let meta = format!(
        "filename dWF2Lmxhcw==,sensor {}",
        base64::engine::general_purpose::STANDARD.encode("ULS")
    );
    let r = e
        .http
        .post(server.url(&format!("/v1/plots/{plot}/uploads")))
        .bearer_auth(&e.admin)
        .header("Tus-Resumable", "1.0.0")
        .header("Upload-Length", uav.len().to_string())
        .header("Upload-Metadata", meta)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::CREATED);
    let at = r.headers()["location"].to_str().unwrap().to_string();
    let r = e
        .http
        .patch(server.url(&at))
        .bearer_auth(&e.admin)
        .header("Tus-Resumable", "1.0.0")
        .header("Upload-Offset", "0")
        .header("Content-Type", "application/offset+octet-stream")
        .body(uav)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), StatusCode::NO_CONTENT);
    // A sensor nobody knows is refused with its name.
    let r = e
        .http
        .post(server.url(&format!("/v1/plots/{plot}/scans?sensor=RADAR")))
        .bearer_auth(&e.admin)
        .body(vec![0u8; 10])
        .send()
        .await
        .unwrap();
    assert!(r.status().is_client_error(), "{}", r.status());
    let scans: Value = get_json(&e, &server, &format!("/v1/plots/{plot}/scans")).await;
    assert_eq!(scans[1]["info_json"]["sensor"], "ULS", "{scans}");
    let id = submit(&e, &server, &plot).await;
    let j = wait_done(&e, &server, &id, std::time::Duration::from_secs(180)).await;
    assert_eq!(j["state"], "succeeded", "{j}");
    let summary: Value = get_json(&e, &server, &format!("/v1/plots/{plot}/summary")).await;
    let f = &summary["summary"]["fusion"];
    assert_eq!(f["pass"], true, "{f}");
    assert!(f["heights_from_aerial"].as_u64().unwrap() >= 10, "{f}");
    assert_eq!(f["coregistration"]["pass"], true, "{f}");
    server.kill();
}

/// The same plot seen from five stations (the centre and four at 9 m, registered: one cloud)
/// and walked with a handheld scanner (8 positions on a loop at 1.3 m, coarse steps, 1.2 cm
/// noise): with the UAV, heights as on one station.
#[test]
fn the_fusion_holds_for_five_stations_and_a_handheld_walk() {
    let s = scene();
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let at = |x: f64, y: f64, h: f64| [x, y, s.ground(x, y) + h];
    let stations = [
        [15.0, 15.0],
        [6.0, 15.0],
        [24.0, 15.0],
        [15.0, 6.0],
        [15.0, 24.0],
    ];
    let scans: Vec<Vec<[f64; 3]>> = stations
        .iter()
        .enumerate()
        .map(|(k, q)| station_view(&s.points, at(q[0], q[1], 1.5), 0.15, 0.003, 20 + k as u64))
        .collect();
    let five = scans.concat();
    let path: Vec<[f64; 2]> = (0..8)
        .map(|k| {
            let a = k as f64 / 8.0 * std::f64::consts::TAU;
            [15.0 + 8.0 * a.cos(), 15.0 + 8.0 * a.sin()]
        })
        .collect();
    let walk: Vec<[f64; 3]> = path
        .iter()
        .zip(40..)
        .flat_map(|(q, seed)| station_view(&s.points, at(q[0], q[1], 1.3), 0.3, 0.012, seed))
        .collect();
    let uav = las(d, "uav.las", &uav_view(&s.points, 100.0, 0.03, 8));
    // Without the stations: five files of one frame place theirs from their stems; merged
    // into one, and walked, every candidate station is tried.
    let files: Vec<PathBuf> = (0..5)
        .map(|k| las(d, &format!("station{k}.las"), &scans[k]))
        .collect();
    let files: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
    for (name, sensor, scans, placed) in [
        ("files", "TLS", files, ("stem_arcs", 5)),
        (
            "merged",
            "TLS",
            vec![&*las(d, "merged.las", &five)],
            ("anywhere", 74),
        ),
        (
            "walked",
            "HMLS",
            vec![&*las(d, "walked.las", &walk)],
            ("anywhere", 74),
        ),
    ] {
        let meta = serde_json::json!({"name": name, "crs": "local", "sensor": sensor,
            "geometry": {"center": [15.0, 15.0], "radius_m": 14}});
        let (trees, summary) = process_plot(d, name, &meta, &scans, None);
        let sight = height_metrics(&summary);
        let unflagged = unflagged_far(&s, &trees);
        eprintln!(
            "{name}, no stations given: tops in view {sight}; more than 3 m off, unflagged: {unflagged:?}"
        );
        assert_eq!(
            (sight["station_source"].as_str(), sight["stations"].as_u64()),
            (Some(placed.0), Some(placed.1)),
            "{name}: {sight}"
        );
        assert!(unflagged.len() <= 1, "{name}: {unflagged:?}");
    }
    for (name, pts, at) in [("five", five, &stations[..]), ("walk", walk, &path[..])] {
        let tls = las(d, &format!("{name}.las"), &pts);
        let run = |n: &str, a| process_from(d, &format!("{name}-{n}"), &tls, a, [15.0, 15.0], at);
        let (alone, tls_only) = run("alone", None);
        let sight = height_metrics(&tls_only);
        let unflagged = unflagged_far(&s, &alone);
        eprintln!(
            "{name} alone: tops in view {sight}; more than 3 m off, unflagged: {unflagged:?}"
        );
        assert_eq!(
            (sight["station_source"].as_str(), sight["stations"].as_u64()),
            (Some("given"), Some(at.len() as u64)),
            "{name}: {sight}"
        );
        assert!(unflagged.len() <= 1, "{name}: {unflagged:?}");
        let (fused, summary) = run("fused", Some(&uav));
        let ((ra, ba), (rf, bf)) = (
            rmse_bias(&errors(&s, &alone)),
            rmse_bias(&errors(&s, &fused)),
        );
        let f = &summary["fusion"];
        eprintln!(
            "{name}: height RMSE alone {ra:.2} m (bias {ba:+.2}, {}) -> fused {rf:.2} m (bias {bf:+.2}, {}); {} from the UAV; co-registration moved {}",
            errors(&s, &alone).len(),
            errors(&s, &fused).len(),
            f["heights_from_aerial"],
            f["coregistration"]["moved"]
        );
        assert_eq!(f["pass"], true, "{name}: {f}");
        assert!(errors(&s, &fused).len() >= 20, "{name}");
        // The bars, 0.5 m and 0.2 m; measured 0.46 / 0.27 m, bias −0.05 / −0.12.
        assert!(rf <= 0.5 && rf <= ra / 5.0, "{name}: RMSE {ra} -> {rf}");
        assert!(bf.abs() <= 0.2, "{name}: bias {bf}");
    }
}
