//! CSV tables: tree lists in and out, stem curves, inventories, wood density.
use std::io::Read;
use std::path::Path;

use sha2::{Digest, Sha256};

use crate::error::{Error, Result};
use crate::pipeline::biomass::{TaxonMean, TreeCarbon, WoodDensity};
use crate::pipeline::grid::{Cell, Metrics};
use crate::pipeline::inventory::Obs;
use crate::pipeline::{CurveRow, TreeRow};

/// Structure columns of `trees.csv`, in order; the carbon columns follow.
pub const TREE_COLUMNS: &[&str] = &[
    "tree_id",
    "x_m",
    "y_m",
    "z_ground_m",
    "dbh_cm",
    "height_m",
    "height_source",
    "height_measured_m",
    "height_sd_m",
    "height_reason",
    "fit_rmse_cm",
    "arc_deg",
    "n_points",
    "flags",
    "lean_deg",
    "lean_azimuth_deg",
    "inside_plot",
    "volume_m3",
    "stem_volume_m3",
    "branch_volume_m3",
    "qsm_cylinders",
    "qsm_dbh_cm",
    "qsm_stem_length_m",
    "qsm_branch_length_m",
    "qsm_top_m",
    "qsm_coverage",
    "qsm_branches_by_order",
    "qsm_status",
    "qsm_reason",
    "branch_stem_ratio",
    "canopy_m",
];

/// Carbon columns, shared by `trees.csv` and the `carbon` command's output.
pub const CARBON_COLUMNS: &[&str] = &[
    "species",
    "wood_density_g_cm3",
    "wd_sd_g_cm3",
    "wd_level",
    "agb_kg",
    "agb_sd_kg",
    "agb_p2_5_kg",
    "agb_p97_5_kg",
    "bgb_kg",
    "carbon_fraction",
    "carbon_kg",
    "carbon_p2_5_kg",
    "carbon_p97_5_kg",
    "biomass_route",
];

fn carbon_fields(c: &TreeCarbon) -> [String; 14] {
    [
        c.species.clone().unwrap_or_default(),
        format!("{:.4}", c.wood_density),
        format!("{:.4}", c.wd_sd),
        c.wd_level.clone(),
        format!("{:.2}", c.agb_kg),
        format!("{:.2}", c.agb_sd),
        format!("{:.2}", c.agb_p2_5),
        format!("{:.2}", c.agb_p97_5),
        format!("{:.2}", c.bgb_kg),
        format!("{:.3}", c.carbon_fraction),
        format!("{:.2}", c.carbon_kg),
        format!("{:.2}", c.carbon_p2_5),
        format!("{:.2}", c.carbon_p97_5),
        c.biomass_route.clone(),
    ]
}

fn opt(v: Option<f64>, digits: usize) -> String {
    v.filter(|v| v.is_finite())
        .map_or(String::new(), |v| format!("{v:.digits$}"))
}

pub(crate) fn tree_record(t: &TreeRow) -> Vec<String> {
    let mut rec = vec![
        t.tree_id.to_string(),
        format!("{:.4}", t.x),
        format!("{:.4}", t.y),
        format!("{:.4}", t.z_ground),
        opt(t.dbh_cm, 2),
        opt(t.height_m, 2),
        t.height_source.map_or("", |s| s.as_str()).to_string(),
        opt(t.height_measured_m, 2),
        opt(t.height_sd_m, 3),
        t.height_reason.clone().unwrap_or_default(),
        opt(t.fit_rmse_cm, 3),
        opt(t.arc_deg, 1),
        t.n_points.to_string(),
        crate::pipeline::Flag::join(&t.flags),
        opt(t.lean_deg, 2),
        opt(t.lean_azimuth_deg, 1),
        t.inside_plot.to_string(),
        opt(t.volume_m3, 5),
        opt(t.stem_volume_m3, 5),
        opt(t.branch_volume_m3, 5),
        t.qsm_cylinders.to_string(),
        opt(t.qsm_dbh_cm, 2),
        opt(t.qsm_stem_length_m, 3),
        opt(t.qsm_branch_length_m, 3),
        opt(t.qsm_top_m, 3),
        opt(t.qsm_coverage, 3),
        t.qsm_branches_by_order
            .iter()
            .map(|n| n.to_string())
            .collect::<Vec<_>>()
            .join("|"),
        t.qsm_status.map_or("", |q| q.as_str()).to_string(),
        t.qsm_reason.clone().unwrap_or_default(),
        opt(t.branch_stem_ratio, 3),
        opt(t.canopy_m, 2),
    ];
    rec.extend(carbon_fields(&t.carbon));
    rec
}

pub fn trees_csv(trees: &[TreeRow]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(TREE_COLUMNS.iter().chain(CARBON_COLUMNS))?;
    for t in trees {
        w.write_record(tree_record(t))?;
    }
    w.into_inner().map_err(|e| Error::Io(e.into_error()))
}

/// The metric columns of a cell, beside [`METRICS`].
pub(crate) fn metric_fields(m: &Metrics) -> [String; 12] {
    let f = |v: f64, d: usize| format!("{v:.d$}");
    [
        m.returns.to_string(),
        f(m.mean_m, 2),
        f(m.max_m, 2),
        f(m.sd_m, 2),
        f(m.p25_m, 2),
        f(m.p50_m, 2),
        f(m.p75_m, 2),
        f(m.p90_m, 2),
        f(m.p95_m, 2),
        f(m.cover, 3),
        f(m.vci, 3),
        f(m.coverage, 3),
    ]
}

/// The grid metrics' column names.
pub(crate) const METRICS: [&str; 12] = [
    "returns", "mean_m", "max_m", "sd_m", "p25_m", "p50_m", "p75_m", "p90_m", "p95_m", "cover",
    "vci", "coverage",
];

pub(crate) fn csv_bytes(w: csv::Writer<Vec<u8>>) -> Result<Vec<u8>> {
    Ok(w.into_inner()
        .map_err(|e| std::io::Error::other(e.to_string()))?)
}

/// grid.csv of a `process` run: one row per cell, its centre (`x_m`, `y_m`) and metrics.
pub fn grid_csv(cells: &[Cell]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record(["x_m", "y_m"].into_iter().chain(METRICS))?;
    for c in cells {
        let head = [format!("{:.2}", c.x), format!("{:.2}", c.y)];
        w.write_record(head.into_iter().chain(metric_fields(&c.metrics)))?;
    }
    csv_bytes(w)
}

/// crowns.csv: one row per crown, its outline as WKT in the plot's CRS (GIS tools read it).
pub fn crowns_csv(crowns: &[crate::pipeline::crowns::Crown]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "crown_id",
        "x",
        "y",
        "z",
        "height_m",
        "area_m2",
        "diameter_m",
        "p25_m",
        "p50_m",
        "p75_m",
        "p95_m",
        "volume_m3",
        "gap_fraction",
        "points",
        "edge",
        "outline_wkt",
    ])?;
    let f = |v: f64, d: usize| format!("{v:.d$}");
    for c in crowns {
        w.write_record([
            c.crown_id.to_string(),
            f(c.x, 3),
            f(c.y, 3),
            f(c.z, 3),
            f(c.height_m, 2),
            f(c.area_m2, 2),
            f(c.diameter_m, 2),
            f(c.p25_m, 2),
            f(c.p50_m, 2),
            f(c.p75_m, 2),
            f(c.p95_m, 2),
            f(c.volume_m3, 1),
            f(c.gap_fraction, 3),
            c.points.to_string(),
            c.edge.to_string(),
            polygon_wkt(&c.outline),
        ])?;
    }
    w.into_inner().map_err(|e| Error::Io(e.into_error()))
}

/// A closed ring as a WKT polygon (empty for fewer than 3 vertices).
fn polygon_wkt(ring: &[[f64; 2]]) -> String {
    if ring.len() < 3 {
        return "POLYGON EMPTY".into();
    }
    let pts: Vec<String> = (ring.iter().chain(ring.first()))
        .map(|p| format!("{:.3} {:.3}", p[0], p[1]))
        .collect();
    format!("POLYGON (({}))", pts.join(", "))
}

/// `|`-joined section flags, as CSV and the database hold them.
pub fn section_flags(flags: &[crate::pipeline::dbh::SectionFlag]) -> String {
    flags
        .iter()
        .map(|f| f.as_str())
        .collect::<Vec<_>>()
        .join("|")
}

pub fn curves_csv(curves: &[CurveRow]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "tree_id",
        "section_height_m",
        "diameter_cm",
        "fit_rmse_cm",
        "arc_deg",
        "n_points",
        "taper_cm",
        "flags",
    ])?;
    for c in curves {
        w.write_record([
            c.tree_id.to_string(),
            format!("{:.2}", c.height_m),
            format!("{:.2}", c.diameter_cm),
            format!("{:.3}", c.fit_rmse_cm),
            format!("{:.1}", c.arc_deg),
            c.n_points.to_string(),
            opt(c.taper_cm, 2),
            section_flags(&c.flags),
        ])?;
    }
    w.into_inner().map_err(|e| Error::Io(e.into_error()))
}

/// Cylinders of tree models, one row each (world coordinates, m).
pub fn qsm_csv(trees: &[crate::pipeline::TreeQsm]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "tree_id",
        "cylinder_id",
        "parent_id",
        "start_x_m",
        "start_y_m",
        "start_z_m",
        "axis_x",
        "axis_y",
        "axis_z",
        "length_m",
        "radius_m",
        "branch",
        "branch_order",
        "fitted",
    ])?;
    for t in trees {
        for c in &t.cylinders {
            let mut rec = vec![
                t.tree_id.to_string(),
                c.id.to_string(),
                c.parent.map_or(String::new(), |p| p.to_string()),
            ];
            rec.extend(c.start.iter().map(|v| format!("{v:.4}")));
            rec.extend(c.axis.iter().map(|v| format!("{v:.5}")));
            rec.extend([
                format!("{:.4}", c.length_m),
                format!("{:.4}", c.radius_m),
                c.branch.to_string(),
                c.order.to_string(),
                c.fitted.to_string(),
            ]);
            w.write_record(rec)?;
        }
    }
    w.into_inner().map_err(|e| Error::Io(e.into_error()))
}

/// A table's text: UTF-8 as it is (a byte-order mark dropped); anything else is read as
/// Windows-1252, the superset of Latin-1 that spreadsheets on Windows save as "CSV", so
/// `référence` and `épicéa` stay themselves instead of becoming replacement characters.
fn decode(bytes: &[u8]) -> std::borrow::Cow<'_, str> {
    match std::str::from_utf8(bytes) {
        Ok(t) => std::borrow::Cow::Borrowed(t.strip_prefix('\u{feff}').unwrap_or(t)),
        Err(_) => {
            encoding_rs::WINDOWS_1252
                .decode_without_bom_handling(bytes)
                .0
        }
    }
}

/// A tree table with loosely named columns (case-insensitive, common aliases).
pub struct Table {
    headers: Vec<String>,
    rows: Vec<Vec<String>>,
}

impl Table {
    pub fn parse(bytes: &[u8]) -> Result<Table> {
        let text = decode(bytes);
        let delim = sniff(&text);
        let mut r = csv::ReaderBuilder::new()
            .delimiter(delim)
            .flexible(true)
            .trim(csv::Trim::All)
            .from_reader(text.as_bytes());
        let headers = r
            .headers()?
            .iter()
            .map(|h| h.trim_matches('"').to_ascii_lowercase())
            .collect();
        let mut rows = Vec::new();
        for rec in r.records() {
            rows.push(rec?.iter().map(str::to_string).collect());
        }
        Ok(Table { headers, rows })
    }

    pub fn col(&self, names: &[&str]) -> Option<usize> {
        names
            .iter()
            .find_map(|n| self.headers.iter().position(|h| h == n))
    }

    pub fn len(&self) -> usize {
        self.rows.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    pub fn get(&self, row: usize, col: Option<usize>) -> Option<&str> {
        col.and_then(|c| self.rows[row].get(c))
            .map(|s| s.trim())
            .filter(|s| !s.is_empty() && *s != "NA")
    }

    pub fn num(&self, row: usize, col: Option<usize>) -> Option<f64> {
        self.get(row, col)?
            .parse()
            .ok()
            .filter(|v: &f64| v.is_finite())
    }
}

fn sniff(text: &str) -> u8 {
    let first = text.lines().next().unwrap_or("");
    [b',', b';', b'\t']
        .into_iter()
        .max_by_key(|d| first.matches(*d as char).count())
        .unwrap_or(b',')
}

pub const ID: &[&str] = &["tree_id", "id", "tree", "treeid"];
pub const X: &[&str] = &["x", "field_xpj", "easting", "x_m"];
pub const Y: &[&str] = &["y", "field_ypj", "northing", "y_m"];
pub const DBH: &[&str] = &["dbh_cm", "dbh", "d", "diameter_cm"];
pub const HEIGHT: &[&str] = &["height_m", "height", "h", "ht"];
pub const SPECIES: &[&str] = &["species", "spp", "latin_binomial", "taxon"];

impl Table {
    /// The value at `row`/`col` as a number within `lo..=hi`: `Ok(None)` when empty or `NA`,
    /// an error naming the row and column when it is not a number or out of range.
    pub(crate) fn checked(
        &self,
        row: usize,
        col: Option<usize>,
        lo: f64,
        hi: f64,
    ) -> Result<Option<f64>> {
        let Some(text) = self.get(row, col) else {
            return Ok(None);
        };
        let name = col.map_or("?", |c| self.headers[c].as_str());
        match text.parse::<f64>() {
            Ok(v) if v.is_finite() && (lo..=hi).contains(&v) => Ok(Some(v)),
            Ok(v) => Err(Error::invalid(format!(
                "row {}: {name} = {v} must be within {lo}..{hi}",
                row + 1
            ))),
            Err(_) => Err(Error::invalid(format!(
                "row {}: {name} = {text:?} is not a number",
                row + 1
            ))),
        }
    }
}

/// Largest coordinate magnitude (m) of any projected CRS.
const MAX_COORD: f64 = 1e9;

/// Reference trees for validation; rows without position are skipped, an empty result is an
/// error, and a value that is not a number or out of its physical range is refused with its
/// row and column (DBH 0–1 500 cm, height 0–150 m).
pub fn inventory(bytes: &[u8]) -> Result<Vec<Obs>> {
    let t = Table::parse(bytes)?;
    let (id, x, y, d, h) = (t.col(ID), t.col(X), t.col(Y), t.col(DBH), t.col(HEIGHT));
    if x.is_none() || y.is_none() {
        return Err(Error::invalid("inventory needs x and y columns"));
    }
    let mut obs = Vec::new();
    for r in 0..t.len() {
        let (Some(xv), Some(yv)) = (
            t.checked(r, x, -MAX_COORD, MAX_COORD)?,
            t.checked(r, y, -MAX_COORD, MAX_COORD)?,
        ) else {
            continue;
        };
        let dbh = t.checked(r, d, 0.0, 1500.0)?;
        if dbh == Some(0.0) {
            return Err(Error::invalid(format!(
                "row {}: a DBH of 0 cm is no tree; leave it empty when unmeasured",
                r + 1
            )));
        }
        obs.push(Obs {
            id: t
                .get(r, id)
                .map_or_else(|| (r + 1).to_string(), str::to_string),
            x: xv,
            y: yv,
            dbh_cm: dbh,
            height_m: t.checked(r, h, 0.0, 150.0)?,
        });
    }
    if obs.is_empty() {
        return Err(Error::invalid("inventory has no rows with numeric x and y"));
    }
    Ok(obs)
}

/// Wood density from GWDD record-level rows (`family,genus,species,wd`) or taxon means
/// (`family,genus,species,wsg` with empty genus/species for higher levels: species rows only
/// are used, genus and family means are recomputed the same way).
pub fn wood_density(path: &Path) -> Result<WoodDensity> {
    let mut bytes = Vec::new();
    std::fs::File::open(path)?.read_to_end(&mut bytes)?;
    wood_density_bytes(&bytes, &path.display().to_string())
}

/// The same from bytes; `name` goes into the table's provenance with the bytes' SHA-256.
pub fn wood_density_bytes(bytes: &[u8], name: &str) -> Result<WoodDensity> {
    let sha = hex::encode(Sha256::digest(bytes));
    let rows = wood_density_records(bytes)?;
    let table = WoodDensity::from_records(rows.into_iter(), format!("{name} sha256:{sha}"));
    if table.is_empty() {
        return Err(Error::invalid(
            "wood density table has no usable rows (genus, species, positive wd)",
        ));
    }
    Ok(table)
}

/// The rows of a wood density table as (family, genus, species epithet, density); leading
/// `#` lines are notes (the bundled table's header), not rows.
pub fn wood_density_records(bytes: &[u8]) -> Result<Vec<(String, String, String, f64)>> {
    let t = Table::parse(without_notes(bytes))?;
    let (f, g, s) = (t.col(&["family"]), t.col(&["genus"]), t.col(&["species"]));
    let wd = t.col(&["wd", "wsg", "wood_density"]);
    if g.is_none() || s.is_none() || wd.is_none() {
        return Err(Error::invalid(
            "wood density table needs genus, species and wd (or wsg) columns",
        ));
    }
    let mut rows = Vec::with_capacity(t.len());
    for r in 0..t.len() {
        // Densities of real woods lie within 0.05–1.6 g cm⁻³ (balsa to lignum vitae).
        let v = t.checked(r, wd, 0.05, 1.6)?;
        let (Some(epithet), Some(genus), Some(v)) = (t.get(r, s), t.get(r, g), v) else {
            continue;
        };
        // Species column may hold the epithet or the full binomial.
        let epithet = epithet.strip_prefix(genus).map_or(epithet, str::trim);
        rows.push((
            t.get(r, f).unwrap_or("").to_string(),
            genus.to_string(),
            epithet.to_string(),
            v,
        ));
    }
    Ok(rows)
}

/// The bytes after the leading lines that start with `#`.
fn without_notes(mut bytes: &[u8]) -> &[u8] {
    while bytes.first() == Some(&b'#') {
        let end = bytes
            .iter()
            .position(|b| *b == b'\n')
            .map_or(bytes.len(), |i| i + 1);
        bytes = &bytes[end..];
    }
    bytes
}

/// The global wood density table built into the binary: GWDD 2009 (Zanne et al.) species,
/// genus and family means, derived from BIOMASS's `wdData` by `tlscarbon wood-density-table`
/// (how, and the licence: the notes at the head of `crates/core/data/gwdd_taxa.csv`).
pub const BUNDLED_WOOD_DENSITY: &str = include_str!("../../data/gwdd_taxa.csv");

/// The bundled table, read as any configured one is (its genus and family rows are
/// recomputed from its species rows: the same means).
pub fn bundled_wood_density() -> Result<WoodDensity> {
    wood_density_bytes(
        BUNDLED_WOOD_DENSITY.as_bytes(),
        "bundled GWDD 2009 (Zanne et al., via BIOMASS wdData)",
    )
}

/// The table at `path`, else the bundled one.
pub fn wood_density_or_bundled(path: Option<&Path>) -> Result<WoodDensity> {
    match path {
        Some(p) => wood_density(p),
        None => bundled_wood_density(),
    }
}

/// Notes at the head of the bundled table (`#` lines), before its rows.
const TAXA_NOTES: &str = include_str!("../../data/gwdd_taxa_notes.txt");

/// The taxon table as CSV (`level,family,genus,species,wd,records,sd`: densities in g cm⁻³
/// to 6 decimals, `records` behind each mean, `sd` of a species' records), headed by the
/// bundled table's notes.
pub fn taxon_means_csv(means: &[TaxonMean]) -> Result<Vec<u8>> {
    let mut out = Vec::new();
    for line in TAXA_NOTES.lines() {
        out.extend_from_slice(format!("# {line}").trim_end().as_bytes());
        out.push(b'\n');
    }
    let mut w = csv::Writer::from_writer(out);
    w.write_record(["level", "family", "genus", "species", "wd", "records", "sd"])?;
    for m in means {
        w.write_record([
            m.level.as_str(),
            &m.family,
            &m.genus,
            &m.species,
            &format!("{:.6}", m.wd),
            &m.records.to_string(),
            &m.sd.map_or(String::new(), |v| format!("{v:.6}")),
        ])?;
    }
    w.into_inner().map_err(|e| Error::Io(e.into_error()))
}

/// A tree table read for the biomass model: the table itself (its columns are kept in the
/// output) and one input per row.
pub struct TreeTable {
    table: Table,
    pub inputs: Vec<crate::pipeline::biomass::TreeInput>,
}

/// Reads any tree table (a field inventory or another tool's output) as biomass inputs; a tree
/// is inside the plot when `geometry` holds its x, y (or when either is unknown).
pub(crate) fn tree_inputs(
    bytes: &[u8],
    geometry: Option<&crate::plot::Geometry>,
) -> Result<TreeTable> {
    use crate::pipeline::biomass::TreeInput;
    let t = Table::parse(bytes)?;
    if t.is_empty() {
        return Err(Error::invalid("the tree table has no rows"));
    }
    let (d, h, sp, wd, x, y) = (
        t.col(DBH),
        t.col(HEIGHT),
        t.col(SPECIES),
        t.col(&["wood_density_g_cm3", "wood_density", "wd", "wsg"]),
        t.col(X),
        t.col(Y),
    );
    // A tlscarbon tree list holds the stem volume and the whole-tree QSM volume apart, with
    // the model's QC: only a stem volume takes the expansion factor, and only an `ok` model's
    // whole volume is used. In any other table `volume_m3` is a stem volume.
    let stem_col = t.col(&["stem_volume_m3"]);
    let (v, whole, status, err) = match stem_col {
        Some(_) => (
            stem_col,
            t.col(&["volume_m3"]),
            t.col(&["qsm_status"]),
            t.col(&["fit_rmse_cm"]),
        ),
        None => (t.col(&["volume_m3", "volume"]), None, None, None),
    };
    let mut inputs: Vec<TreeInput> = Vec::with_capacity(t.len());
    for r in 0..t.len() {
        let (xv, yv) = (
            t.checked(r, x, -MAX_COORD, MAX_COORD)?,
            t.checked(r, y, -MAX_COORD, MAX_COORD)?,
        );
        inputs.push(TreeInput {
            dbh_cm: t.checked(r, d, 0.0, 1500.0)?,
            height_m: t.checked(r, h, 0.0, 150.0)?,
            height_sd_m: None,
            dbh_err_cm: t.checked(r, err, 0.0, 100.0)?,
            volume_m3: t.checked(r, v, 0.0, 2000.0)?,
            whole_volume_m3: t
                .checked(r, whole, 0.0, 2000.0)?
                .filter(|_| t.get(r, status) == Some("ok")),
            species: t.get(r, sp).map(str::to_string),
            wood_density: t.checked(r, wd, 0.05, 1.6)?,
            inside: match (geometry, xv, yv) {
                (Some(g), Some(x), Some(y)) => g.contains(x, y),
                _ => true,
            },
        });
    }
    Ok(TreeTable { table: t, inputs })
}

/// The table's own columns, then the carbon columns and `inside_plot`.
pub(crate) fn carbon_csv(t: &TreeTable, carbon: &[TreeCarbon]) -> Result<Vec<u8>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    let extra: Vec<&str> = CARBON_COLUMNS
        .iter()
        .copied()
        .chain(["inside_plot"])
        .collect();
    let keep: Vec<usize> = (0..t.table.headers.len())
        .filter(|i| !extra.contains(&t.table.headers[*i].as_str()))
        .collect();
    let mut header: Vec<String> = keep.iter().map(|&i| t.table.headers[i].clone()).collect();
    header.extend(extra.iter().map(|s| s.to_string()));
    w.write_record(&header)?;
    for (r, (c, i)) in carbon.iter().zip(&t.inputs).enumerate() {
        let mut rec: Vec<String> = keep
            .iter()
            .map(|&k| t.table.rows[r].get(k).cloned().unwrap_or_default())
            .collect();
        rec.extend(carbon_fields(c));
        rec.push(i.inside.to_string());
        w.write_record(&rec)?;
    }
    w.into_inner().map_err(|e| Error::Io(e.into_error()))
}

/// Target centres from scanner software: `scan,x,y,z` (scan = 0-based file index).
pub fn targets(bytes: &[u8]) -> Result<Vec<crate::pipeline::register::TargetIn>> {
    let t = Table::parse(bytes)?;
    let cols = [
        t.col(&["scan", "scan_id", "station"]),
        t.col(&["x"]),
        t.col(&["y"]),
        t.col(&["z"]),
    ];
    if cols.iter().any(Option::is_none) {
        return Err(Error::invalid("targets table needs columns scan,x,y,z"));
    }
    (0..t.len())
        .map(|r| {
            let v: Vec<f64> = cols
                .iter()
                .map(|c| t.num(r, *c))
                .collect::<Option<_>>()
                .ok_or_else(|| {
                    Error::invalid(format!("targets row {}: non-numeric value", r + 1))
                })?;
            if v[0] < 0.0 || v[0] > u16::MAX as f64 || v[0].fract() != 0.0 {
                return Err(Error::invalid(format!(
                    "targets row {}: scan must be a file index",
                    r + 1
                )));
            }
            Ok(crate::pipeline::register::TargetIn {
                scan: v[0] as u16,
                x: v[1],
                y: v[2],
                z: v[3],
            })
        })
        .collect()
}

/// Ground control: `id,scan_x,scan_y,scan_z,map_x,map_y,map_z[,check]` (check = 1/true holds
/// the point out of the fit).
pub fn gcps(bytes: &[u8]) -> Result<Vec<crate::pipeline::register::rigid::Gcp>> {
    let t = Table::parse(bytes)?;
    let names = ["scan_x", "scan_y", "scan_z", "map_x", "map_y", "map_z"];
    let cols: Vec<Option<usize>> = names.iter().map(|n| t.col(&[n])).collect();
    if cols.iter().any(Option::is_none) {
        return Err(Error::invalid(
            "GCP table needs columns id,scan_x,scan_y,scan_z,map_x,map_y,map_z[,check]",
        ));
    }
    let (id, check) = (t.col(&["id", "name", "point"]), t.col(&["check"]));
    (0..t.len())
        .map(|r| {
            let v: Vec<f64> = cols
                .iter()
                .map(|c| t.num(r, *c))
                .collect::<Option<_>>()
                .ok_or_else(|| {
                    Error::invalid(format!("GCP row {}: non-numeric coordinate", r + 1))
                })?;
            Ok(crate::pipeline::register::rigid::Gcp {
                id: t
                    .get(r, id)
                    .map_or_else(|| (r + 1).to_string(), str::to_string),
                scan: [v[0], v[1], v[2]],
                map: [v[3], v[4], v[5]],
                check: t.get(r, check).is_some_and(|c| {
                    matches!(
                        c.to_ascii_lowercase().as_str(),
                        "1" | "true" | "yes" | "check"
                    )
                }),
            })
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn latin1_and_bom_tables_read_as_written() {
        // "tree_id;espèce;dbh_cm / 1;épicéa;30" as a Windows spreadsheet saves it.
        let mut latin1 = b"tree_id;esp".to_vec();
        latin1.push(0xE8);
        latin1.extend(b"ce;dbh_cm\n1;");
        latin1.extend([0xE9, b'p', b'i', b'c', 0xE9, b'a']);
        latin1.extend(b";30\n");
        let t = Table::parse(&latin1).unwrap();
        assert_eq!(t.get(0, t.col(&["espèce"])), Some("épicéa"));
        assert_eq!(t.num(0, t.col(DBH)), Some(30.0));
        // A UTF-8 byte-order mark does not become part of the first column's name.
        let t = Table::parse("\u{feff}tree_id,dbh_cm\n7,25.5\n".as_bytes()).unwrap();
        assert_eq!(t.get(0, t.col(ID)), Some("7"));
    }

    #[test]
    fn a_tree_table_without_fit_errors_leaves_them_unknown() {
        let field = tree_inputs(b"tree_id,dbh_cm,height_m\n1,30,25\n", None).unwrap();
        assert_eq!(field.inputs[0].dbh_err_cm, None);
        let ours = b"tree_id,dbh_cm,height_m,fit_rmse_cm,stem_volume_m3\n1,30,25,0.4,\n2,31,25,,\n";
        let ours = tree_inputs(ours, None).unwrap();
        assert_eq!(ours.inputs[0].dbh_err_cm, Some(0.4));
        assert_eq!(ours.inputs[1].dbh_err_cm, None);
    }
}
