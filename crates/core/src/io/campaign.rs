//! A finished run's directory read back as one campaign of a change (`change::Epoch`):
//! plot.json, trees.csv, stem_curves.csv, dsm.asc and dtm.asc, stable.laz (classified.laz of
//! an older run), and the crew's monument file.
use std::path::{Path, PathBuf};

use super::tables::Table;
use crate::change::{Epoch, EpochTree, Monument};
use crate::cloud::Cloud;
use crate::error::{Error, Result};
use crate::geometry::raster::Raster;
use crate::pipeline::output::{CurveRow, PlotSummary, TreeRow};

/// Reads the `process` output in `dir` as one campaign — named by the run's campaign, else by
/// the directory — with the monuments of the CSV `monuments` (`id,x,y,z`, that campaign's
/// frame) when given, and its ground and lower stems (stable.laz, else classified.laz; at most
/// `cloud_points`) when `cloud_points` is given and the run wrote them. A missing or unreadable file is an error
/// naming it.
pub fn read_epoch(
    dir: &Path,
    monuments: Option<&Path>,
    cloud_points: Option<u64>,
) -> Result<Epoch> {
    let label = dir.file_name().map_or_else(
        || dir.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    );
    let label = label.as_str();
    if !dir.is_dir() {
        return Err(Error::invalid(format!(
            "campaign {label}: {} is not a run directory",
            dir.display()
        )));
    }
    let read = |name: &str| {
        std::fs::read(dir.join(name)).map_err(|e| {
            Error::invalid(format!(
                "campaign {label}: cannot read {}: {e} (is it a `process` output?)",
                dir.join(name).display()
            ))
        })
    };
    let summary: PlotSummary = serde_json::from_slice(&read("plot.json")?)
        .map_err(|e| Error::invalid(format!("campaign {label}: plot.json: {e}")))?;
    let mut trees = trees(&read("trees.csv")?)?;
    for s in curves(&read("stem_curves.csv")?)? {
        if let Some(t) = trees.iter_mut().find(|t| t.row.tree_id == s.tree_id) {
            t.sections.push(s);
        }
    }
    let (stable, classified) = (dir.join("stable.laz"), dir.join("classified.laz"));
    let files = Surfaces {
        cloud: [stable, classified].into_iter().find(|f| f.is_file()),
        dsm: Some(dir.join("dsm.asc")),
        dtm: Some(dir.join("dtm.asc")),
    };
    let (chm, cloud) = files.read(summary.origin, cloud_points, label)?;
    let monuments =
        match monuments {
            Some(p) => read_monuments(&std::fs::read(p).map_err(|e| {
                Error::invalid(format!("monuments of {label}: {}: {e}", p.display()))
            })?)?,
            None => Vec::new(),
        };
    let label = summary
        .campaign
        .as_ref()
        .map_or_else(|| label.to_string(), |c| c.label.clone());
    Ok(Epoch {
        label,
        summary,
        trees,
        monuments,
        chm,
        cloud,
    })
}

/// Where a run's surfaces lie (a run directory's files, or the service's stored copies).
pub struct Surfaces {
    /// Its ground and lower stems (stable.laz; classified.laz of an older run).
    pub cloud: Option<PathBuf>,
    /// Its surface model (dsm.asc).
    pub dsm: Option<PathBuf>,
    /// Its terrain model (dtm.asc).
    pub dtm: Option<PathBuf>,
}

impl Surfaces {
    /// The surface height above the terrain and the cloud (at most `cloud_points`, read only
    /// when given) of campaign `label`, each `None` where its files are missing; an
    /// unreadable file is an error naming it.
    pub fn read(
        &self,
        origin: [f64; 3],
        cloud_points: Option<u64>,
        label: &str,
    ) -> Result<(Option<Raster>, Option<Cloud>)> {
        let chm = match (&self.dsm, &self.dtm) {
            (Some(s), Some(t)) => surface_height(s, t, origin)?,
            _ => None,
        };
        let cloud = match (cloud_points, &self.cloud) {
            // Only what ICP needs: coordinates and classes, not intensity or colour.
            (Some(max), Some(f)) => {
                Some(super::lasio::read(f, 0, max, false).map_err(|e| {
                    Error::invalid(format!("campaign {label}: {}: {e}", f.display()))
                })?)
            }
            _ => None,
        };
        Ok((chm, cloud))
    }
}

/// The height of the surface above the terrain, DSM − DTM (m, cells local to `origin`): the
/// canopy height model keeps stumps that a canopy filter may drop. `None` without the rasters.
fn surface_height(dsm: &Path, dtm: &Path, origin: [f64; 3]) -> Result<Option<Raster>> {
    let (Ok(dsm), Ok(dtm)) = (std::fs::read(dsm), std::fs::read(dtm)) else {
        return Ok(None);
    };
    let (mut dsm, dtm) = (ascii_grid(&dsm, origin)?, ascii_grid(&dtm, origin)?);
    for j in 0..dsm.ny {
        for i in 0..dsm.nx {
            let (x, y) = dsm.center(i, j);
            let (di, dj) = dtm.index(x, y);
            let k = j * dsm.nx + i;
            dsm.data[k] -= dtm.get(di, dj);
        }
    }
    Ok(Some(dsm))
}

/// The tree rows of trees.csv, as far as the change reads them.
fn trees(bytes: &[u8]) -> Result<Vec<EpochTree>> {
    let t = Table::parse(bytes)?;
    let c = |n: &str| t.col(&[n]);
    let need = |n: &str| c(n).ok_or_else(|| Error::invalid(format!("trees.csv has no column {n}")));
    let (id, x, y, z) = (
        need("tree_id")?,
        need("x_m")?,
        need("y_m")?,
        need("z_ground_m")?,
    );
    let text = |r: usize, n: &str| t.get(r, c(n)).map(str::to_string);
    let mut out = Vec::with_capacity(t.len());
    for r in 0..t.len() {
        let mut row = TreeRow {
            tree_id: t.num(r, Some(id)).unwrap_or(0.0) as u32,
            x: t.num(r, Some(x)).unwrap_or(f64::NAN),
            y: t.num(r, Some(y)).unwrap_or(f64::NAN),
            z_ground: t.num(r, Some(z)).unwrap_or(f64::NAN),
            dbh_cm: t.num(r, c("dbh_cm")),
            height_m: t.num(r, c("height_m")),
            fit_rmse_cm: t.num(r, c("fit_rmse_cm")),
            n_points: t.num(r, c("n_points")).unwrap_or(0.0) as usize,
            inside_plot: text(r, "inside_plot").as_deref() == Some("true"),
            volume_m3: t.num(r, c("volume_m3")),
            stem_volume_m3: t.num(r, c("stem_volume_m3")),
            qsm_status: text(r, "qsm_status")
                .and_then(|s| serde_json::from_value(serde_json::Value::String(s)).ok()),
            ..Default::default()
        };
        if !(row.x.is_finite() && row.y.is_finite() && row.z_ground.is_finite()) {
            return Err(Error::invalid(format!(
                "trees.csv row {}: no stem position",
                r + 2
            )));
        }
        row.carbon.species = text(r, "species");
        row.carbon.wood_density = t.num(r, c("wood_density_g_cm3")).unwrap_or(f64::NAN);
        row.carbon.wd_sd = t.num(r, c("wd_sd_g_cm3")).unwrap_or(0.0);
        row.carbon.carbon_fraction = t.num(r, c("carbon_fraction")).unwrap_or(f64::NAN);
        row.carbon.biomass_route = text(r, "biomass_route").unwrap_or_default();
        out.push(EpochTree {
            row,
            sections: Vec::new(),
        });
    }
    Ok(out)
}

/// The sections of stem_curves.csv; a flagged section keeps a flag (which one does not matter
/// to the change: it pairs clean sections only).
fn curves(bytes: &[u8]) -> Result<Vec<CurveRow>> {
    let t = Table::parse(bytes)?;
    let c = |n: &str| t.col(&[n]);
    let flagged = crate::pipeline::dbh::SectionFlag::FewPoints;
    Ok((0..t.len())
        .filter_map(|r| {
            Some(CurveRow {
                tree_id: t.num(r, c("tree_id"))? as u32,
                height_m: t.num(r, c("section_height_m"))?,
                diameter_cm: t.num(r, c("diameter_cm"))?,
                fit_rmse_cm: t.num(r, c("fit_rmse_cm")).unwrap_or(0.0),
                arc_deg: t.num(r, c("arc_deg")).unwrap_or(0.0),
                n_points: t.num(r, c("n_points")).unwrap_or(0.0) as usize,
                taper_cm: t.num(r, c("taper_cm")),
                flags: t
                    .get(r, c("flags"))
                    .map(|_| vec![flagged])
                    .unwrap_or_default(),
            })
        })
        .collect())
}

/// A monument file: `id,x,y,z` per monument.
fn read_monuments(bytes: &[u8]) -> Result<Vec<Monument>> {
    let t = Table::parse(bytes)?;
    let (id, x, y, z) = (t.col(&["id"]), t.col(&["x"]), t.col(&["y"]), t.col(&["z"]));
    (0..t.len())
        .map(|r| {
            let name = t.get(r, id).map(str::to_string);
            match (name, t.num(r, x), t.num(r, y), t.num(r, z)) {
                (Some(id), Some(x), Some(y), Some(z)) => Ok(Monument { id, xyz: [x, y, z] }),
                _ => Err(Error::invalid(format!(
                    "monument file row {}: needs id,x,y,z",
                    r + 2
                ))),
            }
        })
        .collect()
}

/// An ESRI ASCII grid as written by `outputs` (world corner), cells local to `origin`.
fn ascii_grid(bytes: &[u8], origin: [f64; 3]) -> Result<Raster> {
    let text = String::from_utf8_lossy(bytes);
    let mut lines = text.lines();
    let mut head = std::collections::HashMap::new();
    for _ in 0..6 {
        let l = lines.next().unwrap_or("");
        let mut kv = l.split_whitespace();
        if let (Some(k), Some(v)) = (kv.next(), kv.next()) {
            head.insert(k.to_ascii_lowercase(), v.parse::<f64>().unwrap_or(f64::NAN));
        }
    }
    let get = |k: &str| {
        head.get(k)
            .copied()
            .filter(|v| v.is_finite())
            .ok_or_else(|| Error::invalid(format!("chm.asc: no {k}")))
    };
    let (nx, ny) = (get("ncols")? as usize, get("nrows")? as usize);
    let cell = get("cellsize")?;
    let nodata = get("nodata_value").unwrap_or(-9999.0);
    let values: Vec<f32> = lines
        .flat_map(str::split_whitespace)
        .map(|v| {
            v.parse::<f64>()
                .map_or(f32::NAN, |v| if v == nodata { f32::NAN } else { v as f32 })
        })
        .collect();
    if nx == 0 || ny == 0 || Some(values.len()) != nx.checked_mul(ny) || !(cell > 0.0) {
        return Err(Error::invalid("chm.asc: its cells do not match its header"));
    }
    let mut r = Raster::nan(
        (get("xllcorner")? - origin[0]) as f32,
        (get("yllcorner")? - origin[1]) as f32,
        cell as f32,
        nx,
        ny,
    );
    // Rows run north to south in the file.
    for (k, v) in values.into_iter().enumerate() {
        let (i, row) = (k % nx, k / nx);
        r.data[(ny - 1 - row) * nx + i] = v;
    }
    Ok(r)
}

/// Writes a change into `dir` (created): change.json (everything), change_trees.csv (one
/// row per tree), change_trees.geojson (the trees by fate, in the earlier frame) and
/// change.html (the report).
pub fn write_change(dir: &Path, c: &crate::change::Change) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("change.json"), serde_json::to_vec_pretty(c)?)?;
    std::fs::write(dir.join("change_trees.csv"), trees_csv(c)?)?;
    std::fs::write(
        dir.join("change_trees.geojson"),
        serde_json::to_vec(&geojson(c)?)?,
    )?;
    std::fs::write(dir.join("change.html"), super::change_report::html(c))?;
    if let Some(t) = &c.terrain {
        let crs = crate::crs::Crs::parse(&c.crs).map_err(|e| Error::invalid(e.to_string()))?;
        super::m3c2::write_results(dir, "change_m3c2", &t.core, &t.dod, t.origin, &crs)?;
    }
    Ok(())
}

/// change_trees.csv: one row per tree of either campaign, its fate and its change.
pub fn trees_csv(c: &crate::change::Change) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "from_id",
        "to_id",
        "fate",
        "reason",
        "distance_m",
        "x_m",
        "y_m",
        "inside_plot",
        "dbh_from_cm",
        "dbh_to_cm",
        "d_dbh_cm",
        "d_dbh_mdc_cm",
        "sections_paired",
        "height_from_m",
        "height_to_m",
        "d_height_m",
        "d_height_mdc_m",
        "d_stem_volume_m3",
        "d_agb_kg",
        "d_carbon_kg",
        "d_carbon_p2_5_kg",
        "d_carbon_p97_5_kg",
        "flags",
    ])?;
    let opt = |v: Option<f64>, dp: usize| v.map(|v| format!("{v:.dp$}")).unwrap_or_default();
    for t in &c.trees {
        w.write_record([
            t.from_id.map(|i| i.to_string()).unwrap_or_default(),
            t.to_id.map(|i| i.to_string()).unwrap_or_default(),
            t.fate.as_str().to_string(),
            t.reason.clone(),
            opt(t.distance_m, 4),
            format!("{:.4}", t.x),
            format!("{:.4}", t.y),
            t.inside_plot.to_string(),
            opt(t.dbh_from_cm, 2),
            opt(t.dbh_to_cm, 2),
            opt(t.d_dbh_cm, 3),
            opt(t.d_dbh_mdc_cm, 3),
            t.sections_paired.to_string(),
            opt(t.height_from_m, 2),
            opt(t.height_to_m, 2),
            opt(t.d_height_m, 2),
            opt(t.d_height_mdc_m, 2),
            opt(t.d_stem_volume_m3, 5),
            opt(t.d_agb_kg, 2),
            opt(t.d_carbon_kg, 2),
            opt(t.d_carbon_p2_5_kg, 2),
            opt(t.d_carbon_p97_5_kg, 2),
            t.flags.join("|"),
        ])?;
    }
    w.into_inner().map_err(|e| Error::Io(e.into_error()))
}

/// RFC 7946 GeoJSON of the trees by fate: WGS 84 longitude/latitude, every field of the tree's
/// change as properties (`x`, `y` in the plot's CRS, the earlier campaign's frame). A local
/// plot has no place on the Earth: its features have null geometry (RFC 7946 §3.2).
pub fn geojson(c: &crate::change::Change) -> Result<serde_json::Value> {
    let native: Vec<[f64; 2]> = c.trees.iter().map(|t| [t.x, t.y]).collect();
    let lonlat = crate::crs::Crs::parse(&c.crs)?.to_wgs84(&native)?;
    let features: Vec<serde_json::Value> = c
        .trees
        .iter()
        .enumerate()
        .map(|(i, t)| {
            let geometry = lonlat
                .as_ref()
                .map(|ll| serde_json::json!({"type": "Point", "coordinates": ll[i]}));
            serde_json::json!({"type": "Feature", "geometry": geometry, "properties": t})
        })
        .collect();
    Ok(serde_json::json!({"type": "FeatureCollection", "native_crs": c.crs, "features": features}))
}
