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
    scene.extend(spheres);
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
    let (cloud, report) = register::run(merged(&s.scans), &Registration::default(), &p).unwrap();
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
    let (_, report) = register::run(merged(&scans), &Registration::default(), &p).unwrap();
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
        let (_, report) = register::run(merged(&scans), &Registration::default(), &p).unwrap();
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
