//! Registration on multi-station scenes built from a real TLS cloud (spanner TLS clip): the
//! cloud plus sphere targets is seen from 4 stations (occlusion by view direction, range
//! thinning, 2 mm range noise), each station's view is moved by a known random rigid motion,
//! and the service must recover the motions.
mod common;

use nalgebra::{Rotation3, Vector3};
use rand::rngs::SmallRng;
use rand::{RngExt, SeedableRng};
use tlscarbon::cloud::Cloud;
use tlscarbon::params::RegisterParams;
use tlscarbon::pipeline::register::{self, Registration, RegistrationMode, rigid::Similarity};
use tlscarbon::synth;

const NOISE_M: f64 = 0.002;

struct Scene {
    /// Each station's points in its own (moved) frame.
    scans: Vec<Vec<[f64; 3]>>,
    /// Truth: scan frame → scene frame, per scan.
    to_scene: Vec<Similarity>,
}

fn build(dir: &std::path::Path, stations: usize, seed: u64) -> Scene {
    build_with(dir, stations, seed, true)
}

/// [`build`], with or without the sphere targets.
fn build_with(dir: &std::path::Path, stations: usize, seed: u64, targets: bool) -> Scene {
    let cloud = tlscarbon::io::read_cloud(&dir.join("spanner/TLS_Clip.laz"), 0, u64::MAX).unwrap();
    let terrain: Vec<[f64; 3]> = (0..cloud.len()).map(|i| cloud.world(i)).collect();
    let (lo, hi) = cloud.bounds().unwrap();
    let o = cloud.origin;
    let centre = [
        o[0] + (lo[0] + hi[0]) as f64 / 2.0,
        o[1] + (lo[1] + hi[1]) as f64 / 2.0,
    ];
    let ground = |x: f64, y: f64| {
        let mut z: Vec<f64> = terrain
            .iter()
            .filter(|p| (p[0] - x).hypot(p[1] - y) < 1.5)
            .map(|p| p[2])
            .collect();
        z.sort_by(f64::total_cmp);
        z.get(z.len() / 20).copied().unwrap_or(o[2])
    };
    // Eight spheres on an irregular ring, 1.0–1.8 m above ground.
    let mut rng = SmallRng::seed_from_u64(seed);
    let mut spheres = Vec::new();
    for k in 0..8 {
        let a = k as f64 * std::f64::consts::TAU / 8.0 + rng.random_range(-0.3..0.3);
        let r = rng.random_range(4.0..9.0);
        let (x, y) = (centre[0] + r * a.cos(), centre[1] + r * a.sin());
        let c = [x, y, ground(x, y) + rng.random_range(1.0..1.8)];
        spheres.extend(synth::sphere(c, 0.0725, 0.003));
    }
    let mut scene = terrain.clone();
    if targets {
        scene.extend(spheres);
    }
    let mut scans = Vec::new();
    let mut to_scene = Vec::new();
    for s in 0..stations {
        let a = s as f64 * std::f64::consts::TAU / stations as f64 + 0.4;
        let (x, y) = (centre[0] + 7.0 * a.cos(), centre[1] + 7.0 * a.sin());
        let st = [x, y, ground(x, y) + 1.5];
        let view = synth::station_view(&scene, st, 0.04, NOISE_M, seed + s as u64);
        // Scanner frame: origin at the station, random heading, a small tilt.
        let rot = Rotation3::from_euler_angles(
            rng.random_range(-0.5f64..0.5).to_radians(),
            rng.random_range(-0.5f64..0.5).to_radians(),
            rng.random_range(-180.0f64..180.0).to_radians(),
        );
        let t = Similarity {
            rotation: *rot.matrix(),
            translation: Vector3::from(st)
                + Vector3::new(
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-3.0..3.0),
                    0.0,
                ),
            scale: 1.0,
        };
        scans.push(moved(&view, &register::icp::inverse(&t)));
        to_scene.push(t);
    }
    Scene { scans, to_scene }
}

/// The default parameters with these registration parameters.
fn with(register: RegisterParams) -> tlscarbon::params::Params {
    tlscarbon::params::Params {
        register,
        ..Default::default()
    }
}

/// A turn of `deg` about the vertical, then a horizontal shift (m).
fn turn(deg: f64, dx: f64, dy: f64) -> Similarity {
    Similarity {
        rotation: *Rotation3::from_euler_angles(0.0, 0.0, deg.to_radians()).matrix(),
        translation: Vector3::new(dx, dy, 0.0),
        scale: 1.0,
    }
}

/// The points moved by `t`.
fn moved(pts: &[[f64; 3]], t: &Similarity) -> Vec<[f64; 3]> {
    pts.iter()
        .map(|p| t.apply(&Vector3::from(*p)).into())
        .collect()
}

fn merged(scans: &[Vec<[f64; 3]>]) -> Cloud {
    let mut c = Cloud::from_world(&scans[0], 0);
    for (s, pts) in scans.iter().enumerate().skip(1) {
        c.append(&Cloud::from_world(pts, s as u16));
    }
    c
}

/// Largest displacement between the recovered and the true scan → reference mapping over a
/// 20 m box around the scan (mm), and the rotation difference (degrees).
fn error(found: &[[f64; 4]; 4], truth: &Similarity) -> (f64, f64) {
    let r = nalgebra::Matrix3::from_fn(|i, j| found[i][j]);
    let t = Vector3::new(found[0][3], found[1][3], found[2][3]);
    let mut worst = 0.0f64;
    for c in 0..8 {
        let p = Vector3::new(
            [-10.0, 10.0][c & 1],
            [-10.0, 10.0][(c >> 1) & 1],
            [-2.0, 15.0][c >> 2],
        );
        worst = worst.max((r * p + t - truth.apply(&p)).norm());
    }
    let deg = register::rigid::angle_deg(&(r * truth.rotation.transpose()));
    (worst * 1e3, deg)
}

/// Truth scan → scan 0.
fn truth(s: &Scene, k: usize) -> Similarity {
    register::icp::inverse(&s.to_scene[0]).compose(&s.to_scene[k])
}

#[test]
fn sphere_targets_register_four_stations() {
    let Some(d) = common::data() else { return };
    let s = build(&d, 4, 11);
    let p = RegisterParams {
        mode: RegistrationMode::Targets,
        ..Default::default()
    };
    let (cloud, report) =
        register::run(merged(&s.scans), &Registration::default(), &with(p)).unwrap();
    assert_eq!(cloud.len(), s.scans.iter().map(Vec::len).sum::<usize>());
    for (k, sc) in report.scans.iter().enumerate() {
        let (mm, deg) = error(&sc.matrix, &truth(&s, k));
        eprintln!(
            "scan {k}: {} targets found, {} matched, error {mm:.2} mm {deg:.4}°",
            sc.targets_found, sc.targets_matched
        );
        assert!(sc.targets_matched >= 3);
        assert!(mm < 2.0 && deg < 0.01, "scan {k}: {mm} mm {deg}°");
    }
    let fits: Vec<f64> = report
        .targets
        .iter()
        .filter_map(|t| t.fit.as_ref().map(|f| f.rmse_m))
        .collect();
    let fit_rms = (fits.iter().map(|v| v * v).sum::<f64>() / fits.len() as f64).sqrt();
    let rmse = report.target_rmse_m.unwrap();
    eprintln!(
        "target RMSE {:.2} mm, sphere-fit RMS {:.2} mm (noise {} mm)",
        rmse * 1e3,
        fit_rms * 1e3,
        NOISE_M * 1e3
    );
    // Range noise σ seen along the surface normal: σ·√E[cos²] ≈ 0.7σ for a scanned hemisphere.
    assert!(
        fit_rms > 0.5 * NOISE_M && fit_rms < 1.1 * NOISE_M,
        "{fit_rms}"
    );
    assert!(rmse < NOISE_M && report.pass, "{report:?}");
}

#[test]
fn icp_recovers_a_decimetre_perturbation() {
    let Some(d) = common::data() else { return };
    let s = build(&d, 2, 5);
    // Scans in the true common frame, then scan 1 pushed 0.3 m and 3° off.
    let reference = register::icp::inverse(&s.to_scene[0]);
    let mut scans: Vec<Vec<[f64; 3]>> = s
        .scans
        .iter()
        .enumerate()
        .map(|(k, pts)| moved(pts, &reference.compose(&s.to_scene[k])))
        .collect();
    let push = turn(3.0, 0.3 / 2f64.sqrt(), 0.3 / 2f64.sqrt());
    scans[1] = moved(&scans[1], &push);
    let p = RegisterParams {
        mode: RegistrationMode::Icp,
        ..Default::default()
    };
    let (_, report) = register::run(merged(&scans), &Registration::default(), &with(p)).unwrap();
    let icp = report.scans[1].icp.clone().unwrap();
    let (mm, deg) = error(&report.scans[1].matrix, &register::icp::inverse(&push));
    eprintln!(
        "ICP: {} iterations, {} pairs, RMSE {:.2} mm, error {mm:.2} mm {deg:.4}°",
        icp.iterations,
        icp.pairs,
        icp.rmse_m * 1e3
    );
    assert!(icp.converged);
    assert!(mm < 3.0, "{mm} mm {deg}°");
}

/// A converged ICP can sit in a wrong minimum and must not pass: two stations of the real TLS
/// clip 14 m apart, the second pushed off by 0 (right), 3° + 0.34 m, 30° + 2.2 m and
/// 150° + 8.9 m, registered with mode `icp`. Measured: the right one overlaps the other scan on
/// 53 % of its stem surfaces and passes; the 3° push converges (RMSE 31 mm, 95 pairs) in a
/// wrong minimum with 0 % stem overlap — it passed the QC before this check — and the others
/// do not converge. None of the wrong ones passes.
#[test]
fn a_wrong_icp_minimum_fails_the_qc() {
    let Some(d) = common::data() else { return };
    let cloud = tlscarbon::io::read_cloud(&d.join("spanner/TLS_Clip.laz"), 0, u64::MAX).unwrap();
    let pts: Vec<[f64; 3]> = (0..cloud.len()).map(|i| cloud.world(i)).collect();
    let (lo, hi) = cloud.bounds().unwrap();
    let o = cloud.origin;
    let c = [
        o[0] + (lo[0] + hi[0]) as f64 / 2.0,
        o[1] + (lo[1] + hi[1]) as f64 / 2.0,
    ];
    for (deg, shift) in [(0.0f64, 0.0), (3.0, 0.3), (30.0, 2.0), (150.0, 8.0)] {
        let mut scans = Vec::new();
        for s in 0..2 {
            let a = s as f64 * std::f64::consts::PI + 0.4;
            let st = [
                c[0] + 7.0 * a.cos(),
                c[1] + 7.0 * a.sin(),
                o[2] + lo[2] as f64 + 1.5,
            ];
            scans.push(synth::station_view(&pts, st, 0.04, NOISE_M, 5 + s as u64));
        }
        scans[1] = moved(&scans[1], &turn(deg, shift, shift * 0.5));
        let p = RegisterParams {
            mode: RegistrationMode::Icp,
            allow_fail: true,
            ..Default::default()
        };
        let (_, report) =
            register::run(merged(&scans), &Registration::default(), &with(p)).unwrap();
        let icp = report.scans[1].icp.clone().unwrap();
        eprintln!(
            "pushed {deg}° {shift} m: converged {}, RMSE {:.1} mm, {} pairs, stem overlap {:.3}, pass {} {:?}",
            icp.converged,
            icp.rmse_m * 1e3,
            icp.pairs,
            icp.stem_overlap,
            report.pass,
            report.reasons
        );
        if deg == 0.0 {
            assert!(report.pass && icp.stem_overlap > 0.4, "{report:?}");
        } else {
            assert!(!report.pass, "a {deg}° push passed: {report:?}");
        }
        if icp.converged && deg > 0.0 {
            assert!(report.reasons.iter().any(|r| r.contains("stem surfaces")));
        }
    }
}

/// Largest displacement of the recovered scan → reference mapping from the truth over points
/// 20 m from the scanner (the scan frame's origin) at the ground and 10 m up (mm).
fn error_at_20m(found: &[[f64; 4]; 4], truth: &Similarity) -> f64 {
    let r = nalgebra::Matrix3::from_fn(|i, j| found[i][j]);
    let t = Vector3::new(found[0][3], found[1][3], found[2][3]);
    (0..16)
        .map(|k| {
            let a = k as f64 * std::f64::consts::TAU / 8.0;
            let p = Vector3::new(20.0 * a.cos(), 20.0 * a.sin(), [0.0, 10.0][k / 8]);
            (r * p + t - truth.apply(&p)).norm() * 1e3
        })
        .fold(0.0, f64::max)
}

/// A campaign through the `register` product path (`app::register`, what `tlscarbon register`
/// and the job run): each scan written to LAS, a plot JSON asking for `mode`.
fn register_campaign(
    c: &synth::Campaign,
    register: &str,
) -> Result<register::RegistrationReport, tlscarbon::error::CoreError> {
    register_campaign_with(c, register, "{}")
}

/// [`register_campaign`] with the plot's `registration` (targets, control points, priors).
fn register_campaign_with(
    c: &synth::Campaign,
    register: &str,
    registration: &str,
) -> Result<register::RegistrationReport, tlscarbon::error::CoreError> {
    register_scans(&c.scans, register, registration)
}

/// Registers `scans` (each station's points in its own frame) as the `register` command
/// does: each written to its own LAZ file, the plot JSON naming the parameters.
fn register_scans(
    scans: &[Vec<[f64; 3]>],
    register: &str,
    registration: &str,
) -> Result<register::RegistrationReport, tlscarbon::error::CoreError> {
    let dir = tempfile::tempdir().unwrap();
    let paths: Vec<_> = scans
        .iter()
        .enumerate()
        .map(|(k, pts)| {
            let path = dir.path().join(format!("station_{k}.laz"));
            tlscarbon::io::lasio::write(&path, &Cloud::from_world(pts, 0)).unwrap();
            path
        })
        .collect();
    let meta = common::meta(&format!(
        r#"{{"name":"campaign","crs":"local","sensor":"TLS","registration":{registration},"params":{{"register":{register}}}}}"#
    ));
    let plan = tlscarbon::app::RunPlan::resolve(&meta, None, None)?;
    tlscarbon::app::register(&paths, &plan, u64::MAX).map(|(_, r)| r)
}

/// Truth scan `k` → the report's reference scan.
fn campaign_truth(c: &synth::Campaign, r: &register::RegistrationReport, k: usize) -> Similarity {
    let reference = r.reference_scan as usize;
    register::icp::inverse(&c.to_plot[reference]).compose(&c.to_plot[k])
}

/// Five stations of a 20-tree plot on a 10° slope (half conifers, shrubs), each in its own
/// scanner frame (heading ±180°, tilt ≤ 0.2°), no targets, at the quick 0.12° step of survey
/// scanners (~3 cm spacing at 15 m): mode `auto` ties every scan by its stems and ICP refines.
#[test]
fn a_campaign_without_targets_registers_from_its_stems() {
    let c = synth::campaign(&synth::CampaignSpec {
        plot: synth::WoodPlotSpec {
            seed: 4,
            trees: 20,
            step_deg: 0.12,
            leaves: 300,
            needles: 200,
            ..Default::default()
        },
        spheres: 0,
        ..Default::default()
    });
    let report = register_campaign(&c, r#"{"mode":"auto"}"#).unwrap();
    for (k, s) in report.scans.iter().enumerate() {
        let mm = error_at_20m(&s.matrix, &campaign_truth(&c, &report, k));
        let (_, deg) = error(&s.matrix, &campaign_truth(&c, &report, k));
        eprintln!(
            "scan {k}: {:?}, {} stems found, {} matched, stem RMSE {:?}, ICP {:?}, error at 20 m {mm:.1} mm, {deg:.4}°",
            s.method,
            s.stems_found,
            s.stems_matched,
            s.stem_rmse_m,
            s.icp.as_ref().map(|i| (i.rmse_m, i.stem_overlap))
        );
        if k > 0 {
            assert_eq!(
                s.method,
                register::TieMethod::Stems,
                "scan {k}: {:?}",
                s.reason
            );
            assert!(s.stems_matched >= 4);
        }
        assert!(mm <= 10.0, "scan {k}: {mm} mm at 20 m");
    }
    assert!(report.pass, "{:?}", report.reasons);
}

/// The same campaign in mode `icp` (no coarse step): scans turned by up to 180° cannot be
/// refined into place, and the QC must say so rather than pass a wrong transform.
#[test]
fn an_unaligned_campaign_never_passes_icp_alone() {
    let c = common::small_campaign(5);
    match register_campaign(&c, r#"{"mode":"icp"}"#) {
        Ok(r) => {
            // Only a scan that really landed may pass.
            for (k, s) in r.scans.iter().enumerate() {
                let mm = error_at_20m(&s.matrix, &campaign_truth(&c, &r, k));
                eprintln!("scan {k}: error {mm:.0} mm, pass {}", r.pass);
                assert!(mm < 50.0, "a wrong transform passed: scan {k} {mm} mm off");
            }
        }
        Err(e) => {
            eprintln!("refused: {e}");
            assert!(e.to_string().contains("registration QC failed"), "{e}");
        }
    }
}

/// Two outer stations of a 16-tree plot, opposite each other and 14 m apart, each scan cut at
/// 14 m range: few stems seen by both. Either both are tied correctly, or the second is
/// refused with its reason — never a wrong transform that passes. Measured: 5 of the second
/// scan's 10 stems matched, transform 2.7 mm off at 20 m, but the scans see opposite sides of
/// the common stems (18 % of its stem surfaces meet the other's) and the QC refuses it; at
/// 10.5 m no stem is common and the tie is refused. In mode `auto` the surface descriptors
/// try the scans the stems do not tie, under the same rule.
#[test]
fn poor_overlap_is_either_right_or_refused() {
    for (range, mode) in [(14.0, "stems"), (10.5, "auto")] {
        poor_overlap(range, mode);
    }
}

fn poor_overlap(max_range_m: f64, mode: &str) {
    let c = synth::campaign(&synth::CampaignSpec {
        plot: synth::WoodPlotSpec {
            seed: 6,
            trees: 16,
            step_deg: 0.12,
            leaves: 300,
            needles: 200,
            ..Default::default()
        },
        spheres: 0,
        keep: vec![1, 3],
        max_range_m,
        ..Default::default()
    });
    // The QC's verdict is kept (allow_fail) so the test sees what a failed tie would print.
    match register_campaign(&c, &format!(r#"{{"mode":"{mode}","allow_fail":true}}"#)) {
        Ok(r) => {
            let k = 1 - r.reference_scan as usize;
            let s = &r.scans[k];
            let mm = error_at_20m(&s.matrix, &campaign_truth(&c, &r, k));
            eprintln!(
                "{max_range_m} m, {mode}: {:?}: {} of {} stems matched, {} feature pairs, error {mm:.1} mm, pass {} {:?}",
                s.method, s.stems_matched, s.stems_found, s.feature_pairs, r.pass, r.reasons
            );
            assert!(!r.pass || mm <= 10.0, "a wrong transform passed: {mm} mm");
        }
        Err(e) => {
            eprintln!("{max_range_m} m, {mode}: refused: {e}");
            assert!(e.to_string().contains("common stems"), "{e}");
        }
    }
}

/// Real geometry without targets: the spanner TLS clip seen from 4 stations, each in its own
/// frame (heading ±180°, tilt ≤ 0.5°, 3 m off), registered by the `register` command in mode
/// `auto`. A single station's own stem map holds 3–6 of the clip's 7 big stems (DBH
/// 0.3–0.8 m, arcs seen from one side), at most 3 common to two stations: too few to tie.
/// The surface descriptors tie every scan instead, ICP confirming: measured 0.15–0.22 mm at
/// 20 m from the scanner.
#[test]
fn the_real_tls_clip_without_targets_is_tied_by_its_surfaces() {
    let Some(d) = common::data() else { return };
    let s = build_with(&d, 4, 11, false);
    let report = register_scans(&s.scans, r#"{"mode":"auto"}"#, "{}").unwrap();
    let reference = register::icp::inverse(&s.to_scene[report.reference_scan as usize]);
    for (k, sc) in report.scans.iter().enumerate() {
        let mm = error_at_20m(&sc.matrix, &reference.compose(&s.to_scene[k]));
        eprintln!(
            "scan {k}: {:?} {:?}, {} stems found, {} matched, {} feature pairs, error {mm:.2} mm",
            sc.method, sc.reason, sc.stems_found, sc.stems_matched, sc.feature_pairs
        );
        assert_ne!(sc.method, register::TieMethod::Untied, "{:?}", sc.reason);
        assert!(mm <= 10.0, "scan {k}: {mm} mm");
    }
    assert!(report.pass, "{:?}", report.reasons);
}

/// Station priors as a crew notes them (GNSS position within 2 m, compass within 5°) restrict
/// the stem search and are checked: right priors leave the result as without them; a compass
/// read 90° off is not obeyed — the scan is tied by its stems outside the prior and the QC
/// names the disagreement instead of passing.
#[test]
fn field_priors_restrict_the_search_and_a_wrong_one_is_reported() {
    let c = common::small_campaign(9);
    let priors = |off_deg: f64| {
        let rows: Vec<String> = c
            .to_plot
            .iter()
            .enumerate()
            .map(|(k, t)| {
                let yaw = t.rotation[(1, 0)].atan2(t.rotation[(0, 0)]).to_degrees();
                let wrong = if k == 2 { off_deg } else { 0.0 };
                format!(
                    r#"{{"scan":{k},"x":{},"y":{},"yaw_deg":{}}}"#,
                    t.translation.x + 1.5,
                    t.translation.y - 1.2,
                    yaw + 4.0 + wrong
                )
            })
            .collect();
        format!(r#"{{"stations":[{}]}}"#, rows.join(","))
    };
    let r = register_campaign_with(&c, r#"{"mode":"auto"}"#, &priors(0.0)).unwrap();
    for (k, s) in r.scans.iter().enumerate() {
        let mm = error_at_20m(&s.matrix, &campaign_truth(&c, &r, k));
        eprintln!("right priors: scan {k} {:?}, error {mm:.1} mm", s.method);
        assert!(mm <= 10.0, "scan {k}: {mm} mm");
    }
    assert!(r.pass, "{:?}", r.reasons);
    let r =
        register_campaign_with(&c, r#"{"mode":"auto","allow_fail":true}"#, &priors(90.0)).unwrap();
    eprintln!("a wrong compass: pass {} {:?}", r.pass, r.reasons);
    assert!(!r.pass);
    assert!(
        r.reasons
            .iter()
            .any(|m| m.contains("scan 2") && m.contains("field prior")),
        "{:?}",
        r.reasons
    );
}

/// Five stations of a 20-tree plot with six 7.25 cm spheres (2–25 m from the stations), each
/// scan in its own frame, mode `auto`: at both the 0.04° and the quick 0.12° step every scan is
/// tied by its targets, spheres 20 m out included (their expected hits follow from range and
/// the scan's angular density).
#[test]
fn a_campaign_with_spheres_registers_by_its_targets_at_both_steps() {
    for step in [0.04, 0.12] {
        let c = synth::campaign(&synth::CampaignSpec {
            plot: synth::WoodPlotSpec {
                seed: 4,
                trees: 20,
                step_deg: step,
                leaves: 300,
                needles: 200,
                ..Default::default()
            },
            spheres: 6,
            ..Default::default()
        });
        let report = register_campaign(&c, r#"{"mode":"auto"}"#).unwrap();
        tied_by_targets(&c, &report, &format!("{step}°"), &|_| Vector3::zeros());
    }
}

/// Asserts that every scan of `report` but the reference was tied by its targets, within 5 mm
/// at 20 m, the QC passing, and that a target 20 m or more from its scanner tied scans. Scan
/// `k` of the campaign was delivered shifted by `offset(k)`.
fn tied_by_targets(
    c: &synth::Campaign,
    report: &register::RegistrationReport,
    label: &str,
    offset: &dyn Fn(usize) -> Vector3<f64>,
) {
    let reference = report.reference_scan as usize;
    for (k, s) in report.scans.iter().enumerate() {
        // The found transform between the unshifted frames: undo the offsets on either side.
        let mut m = s.matrix;
        let r = nalgebra::Matrix3::from_fn(|i, j| m[i][j]);
        let t = Vector3::new(m[0][3], m[1][3], m[2][3]) + r * offset(k) - offset(reference);
        (0..3).for_each(|i| m[i][3] = t[i]);
        let mm = error_at_20m(&m, &campaign_truth(c, report, k));
        eprintln!(
            "{label}: scan {k}: {:?}, {} targets found, {} matched, {} stems matched, error at 20 m {mm:.1} mm",
            s.method, s.targets_found, s.targets_matched, s.stems_matched
        );
        if k != reference {
            assert_eq!(s.method, register::TieMethod::Targets, "{label}: scan {k}");
        }
        assert!(mm <= 5.0, "{label}: scan {k}: {mm} mm at 20 m");
    }
    assert!(report.pass, "{:?}", report.reasons);
    // Far targets count: a 0.12° scan puts a dozen points on a sphere at 20 m.
    let far = report
        .targets
        .iter()
        .filter_map(|t| t.fit.as_ref()?.range_m)
        .fold(0.0, f64::max);
    eprintln!("{label}: farthest target tying scans {far:.1} m from its scanner");
    assert!(far >= 20.0, "{label}: farthest tie {far} m");
}

/// Targets and surfaces are independent cues, and the QC compares them: five stations at the
/// quick 0.12° step, target centres given by the scanner software. Given right, every scan is
/// tied by its targets and passes; with one station's centres measured to the top of the
/// spheres (7 cm high, a field-sheet slip), targets alone would tie it 7 cm off with no
/// residual to show it (all its centres move together) — ICP pulls it back onto the surfaces,
/// and the QC names the disagreement instead of passing.
#[test]
fn targets_that_disagree_with_the_surfaces_fail_the_qc() {
    let c = synth::campaign(&synth::CampaignSpec {
        plot: synth::WoodPlotSpec {
            seed: 6,
            trees: 20,
            step_deg: 0.12,
            ..Default::default()
        },
        spheres: 6,
        ..Default::default()
    });
    let given = |slip: f64| {
        let targets: Vec<String> = (0..c.scans.len())
            .flat_map(|k| {
                let to_scan = register::icp::inverse(&c.to_plot[k]);
                c.spheres.iter().map(move |q| {
                    let v = to_scan.apply(&nalgebra::Vector3::from(*q));
                    let dz = if k == 2 { slip } else { 0.0 };
                    format!(r#"{{"scan":{k},"x":{},"y":{},"z":{}}}"#, v.x, v.y, v.z + dz)
                })
            })
            .collect();
        format!(r#"{{"targets":[{}]}}"#, targets.join(","))
    };
    let right = register_campaign_with(&c, r#"{"mode":"auto"}"#, &given(0.0)).unwrap();
    for (k, s) in right.scans.iter().enumerate() {
        let mm = error_at_20m(&s.matrix, &campaign_truth(&c, &right, k));
        let after = s.target_final_m.unwrap_or(f64::NAN) * 1e3;
        eprintln!(
            "right: scan {k}: {:?}, targets off by {after:.1} mm after ICP, error at 20 m {mm:.1} mm",
            s.method
        );
        assert!(
            mm <= 5.0 && after <= 5.0,
            "scan {k}: {mm} mm, targets {after} mm"
        );
    }
    assert!(right.pass, "{:?}", right.reasons);
    let e = register_campaign_with(&c, r#"{"mode":"auto"}"#, &given(0.07))
        .unwrap_err()
        .to_string();
    eprintln!("slipped: {e}");
    assert!(
        e.contains("scan 2: its targets sit")
            && e.contains("the targets and the surfaces disagree"),
        "{e}"
    );
}

/// Scans delivered in a project frame (each station's points shifted by its own UTM-sized
/// offset, so the frame's origin is nowhere near the scanner): the detector places the scanner
/// over the densest ground column and still counts far spheres by their expected hits. Five
/// stations at the quick 0.12° step: every scan tied by its targets, spheres 20 m out
/// included, ≤ 5 mm at 20 m.
#[test]
fn spheres_of_scans_in_a_project_frame_count_at_survey_resolution() {
    let c = synth::campaign(&synth::CampaignSpec {
        plot: synth::WoodPlotSpec {
            seed: 4,
            trees: 20,
            step_deg: 0.12,
            ..Default::default()
        },
        spheres: 6,
        ..Default::default()
    });
    let offset = |k: usize| {
        Vector3::new(
            512_300.0 + 41.0 * k as f64,
            4_100_700.0 - 17.0 * k as f64,
            250.0,
        )
    };
    let scans: Vec<Vec<[f64; 3]>> = c
        .scans
        .iter()
        .enumerate()
        .map(|(k, pts)| {
            pts.iter()
                .map(|q| (Vector3::from(*q) + offset(k)).into())
                .collect()
        })
        .collect();
    let report = register_scans(&scans, r#"{"mode":"auto"}"#, "{}").unwrap();
    tied_by_targets(&c, &report, "project frame", &offset);
}
