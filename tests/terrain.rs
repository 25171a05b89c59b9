//! Terrain on real airborne clouds, through the product path: the DTM of `pipeline::run`
//! against a TIN of the file's own ground class (class 2), over the cells inside that class's
//! hull. The issue's bar: RMSE ≤ 0.3 m and ≥ 95 % of cells within 0.5 m.
mod common;

use spade::{DelaunayTriangulation, FloatTriangulation, HasPosition, Point2};
use tlscarbon::cloud::Cloud;
use tlscarbon::io;

struct V {
    p: Point2<f64>,
    z: f64,
}

impl HasPosition for V {
    type Scalar = f64;
    fn position(&self) -> Point2<f64> {
        self.p
    }
}

/// (RMSE, share of cells within 0.5 m, bias, cells compared) of the run's DTM against the TIN
/// of the cloud's class-2 points. Cells within 2 m of a water point (class 9) are left out:
/// there the file's TIN spans a lake from shore to shore and the scan sees the water surface.
fn dtm_against_ground_class(
    cloud: &Cloud,
    out: &tlscarbon::pipeline::Output,
) -> (f64, f64, f64, usize) {
    let verts: Vec<V> = (0..cloud.len())
        .filter(|&i| cloud.class[i] == 2)
        .map(|i| {
            let w = cloud.world(i);
            V {
                p: Point2::new(w[0], w[1]),
                z: w[2],
            }
        })
        .collect();
    let tin = DelaunayTriangulation::<V>::bulk_load_stable(verts).unwrap();
    let water: Vec<[f32; 3]> = (0..cloud.len())
        .filter(|&i| cloud.class[i] == 9)
        .map(|i| [cloud.xyz[i][0], cloud.xyz[i][1], 0.0])
        .collect();
    let water_index = tlscarbon::geometry::Index::new(&water);
    let bary = tin.barycentric();
    let (d, o) = (&out.dtm, out.summary.origin);
    let mut e = Vec::new();
    for j in 0..d.ny {
        for i in 0..d.nx {
            let (x, y) = d.center(i, j);
            let (wx, wy) = (x as f64 + o[0], y as f64 + o[1]);
            let lx = (wx - cloud.origin[0]) as f32;
            let ly = (wy - cloud.origin[1]) as f32;
            if water_index
                .as_ref()
                .is_some_and(|w| w.nearest(&[lx, ly, 0.0]).1 < 4.0)
            {
                continue;
            }
            if let Some(z) = bary.interpolate(|v| v.data().z, Point2::new(wx, wy)) {
                e.push(d.get(i, j) as f64 + o[2] - z);
            }
        }
    }
    let n = e.len() as f64;
    let rmse = (e.iter().map(|v| v * v).sum::<f64>() / n).sqrt();
    let within = e.iter().filter(|v| v.abs() <= 0.5).count() as f64 / n;
    (rmse, within, e.iter().sum::<f64>() / n, e.len())
}

fn check(file: &str, sensor: &str, max_rmse: f64, min_within: f64) {
    let Some(d) = common::data() else { return };
    let cloud = io::read_cloud(&d.join(file), 0, u64::MAX).unwrap();
    // `compute`: the file's own class is the reference here, not the input.
    let params = r#"{"ground":{"source":"compute"}}"#;
    let out = common::run(
        &cloud,
        &common::meta(&format!(
            r#"{{"name":"{file}","crs":"local","sensor":"{sensor}","params":{params}}}"#
        )),
    );
    let (rmse, within, bias, n) = dtm_against_ground_class(&cloud, &out);
    eprintln!(
        "{file}: DTM vs its ground class over {n} cells: RMSE {rmse:.3} m, bias {bias:+.3} m, {:.1} % within 0.5 m; {} trees",
        within * 100.0,
        out.trees.len()
    );
    assert!(rmse <= max_rmse, "{file}: RMSE {rmse}");
    assert!(within >= min_within, "{file}: {within}");
}

#[test]
fn lidr_topography_als() {
    // 0.292 m and 95.1 % measured (0.308 m, 94.3 % before candidates above a flat facet
    // met a stricter angle: the low vegetation along the banks had joined the TIN).
    check("lidr/Topography.laz", "ALS", 0.3, 0.95);
}

#[test]
fn lidr_mixed_conifer_als() {
    check("lidr/MixedConifer.laz", "ALS", 0.3, 0.95);
}

#[test]
fn spanner_als_clip() {
    check("spanner/ALS_Clip.laz", "ALS", 0.3, 0.95);
}

/// `ground.source = auto` (the default) takes a scan's own ground class and reports how far
/// the computed terrain is from it.
#[test]
fn auto_source_uses_the_input_class_and_reports_the_disagreement() {
    let Some(d) = common::data() else { return };
    let cloud = io::read_cloud(&d.join("lidr/MixedConifer.laz"), 0, u64::MAX).unwrap();
    let out = common::run(
        &cloud,
        &common::meta(r#"{"name":"mc","crs":"local","sensor":"ALS"}"#),
    );
    let q = &out.summary.dtm;
    eprintln!("auto: {q:?}");
    assert_eq!(q.source, "input");
    assert!(
        q.input_rmse_m.is_some_and(|r| r < 0.3) && q.input_within_0_5.is_some_and(|w| w > 0.95),
        "{q:?}"
    );
    assert_eq!(
        out.summary.status,
        tlscarbon::pipeline::PlotStatus::NoMeasurableStems
    );
    assert!(out.summary.carbon.is_none());
}

/// `process` of a georeferenced file (lidR's MixedConifer, EPSG:26912 in its GeoTIFF keys):
/// the plot in the same CRS gets rasters that name it (GeoTIFF key 3072, WKT `.prj` beside the
/// ASCII grids); a plot in another CRS is refused, naming both, before anything is computed.
#[test]
fn process_keeps_the_scan_crs_and_refuses_another() {
    let Some(d) = common::data() else { return };
    let dir = tempfile::tempdir().unwrap();
    let process = |crs: &str| {
        let plot = dir.path().join(format!("{}.json", crs.replace(':', "_")));
        std::fs::write(
            &plot,
            format!(r#"{{"name":"mc","crs":"{crs}","sensor":"ALS"}}"#),
        )
        .unwrap();
        let out = dir.path().join(crs.replace(':', "_"));
        let r = std::process::Command::new(env!("CARGO_BIN_EXE_tlscarbon"))
            .args(["process", "--plot"])
            .arg(&plot)
            .arg("--out")
            .arg(&out)
            .arg(d.join("lidr/MixedConifer.laz"))
            .output()
            .unwrap();
        (r, out)
    };
    let (r, out) = process("EPSG:26912");
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(out.join("dtm.tif").exists(), "{err}");
    let prj = std::fs::read_to_string(out.join("dtm.prj")).unwrap();
    assert!(prj.starts_with("PROJCS[\"NAD83 / UTM zone 12N\""), "{prj}");
    let tif = std::fs::read(out.join("dtm.tif")).unwrap();
    let key: Vec<u8> = [3072u16, 0, 1, 26912]
        .iter()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    assert!(
        tif.windows(8).any(|w| w == key.as_slice()),
        "ProjectedCSTypeGeoKey 26912 in dtm.tif"
    );

    let (r, out) = process("EPSG:32612");
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(!r.status.success() && !out.join("dtm.tif").exists());
    assert!(
        err.contains("EPSG:26912")
            && err.contains("EPSG:32612")
            && err.contains("MixedConifer.laz"),
        "{err}"
    );
}
