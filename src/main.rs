use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use tlscarbon::io;
use tlscarbon::pipeline::{self, Hooks};
use tlscarbon::plot::PlotMeta;

#[derive(Parser)]
#[command(name = "tlscarbon", version, about = "Forest laser scans to per-tree and per-plot carbon")]
struct Cli {
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the pipeline offline on one or more scans of a plot.
    Process {
        scans: Vec<PathBuf>,
        /// Plot metadata JSON (name, crs, sensor, …); defaults to a local TLS plot.
        #[arg(long)]
        plot: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        /// Wood density table (GWDD-style CSV).
        #[arg(long, env = "TLSCARBON_WOOD_DENSITY")]
        wood_density: Option<PathBuf>,
    },
    /// Match a trees.csv to a reference inventory and print detection and DBH metrics.
    Validate {
        trees: PathBuf,
        #[arg(long)]
        reference: PathBuf,
        #[arg(long, default_value_t = 0.5)]
        max_distance_m: f64,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().cmd {
        Cmd::Process { scans, plot, out, wood_density } => process(&scans, plot, &out, wood_density),
        Cmd::Validate { trees, reference, max_distance_m } => validate(&trees, &reference, max_distance_m),
    }
}

fn load_plot(path: Option<PathBuf>) -> Result<PlotMeta> {
    let bytes = match path {
        Some(p) => std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?,
        None => br#"{"name":"plot","crs":"local","sensor":"TLS"}"#.to_vec(),
    };
    Ok(PlotMeta::from_json(&bytes)?)
}

fn process(scans: &[PathBuf], plot: Option<PathBuf>, out: &PathBuf, wd: Option<PathBuf>) -> Result<()> {
    let meta = load_plot(plot)?;
    let params = meta.resolved_params()?;
    let wood = io::tables::find_wood_density(wd.as_deref(), None)?;
    let t = std::time::Instant::now();
    let cloud = io::read_scans(scans)?;
    let secs = t.elapsed().as_secs_f64();
    tracing::info!(points = cloud.len(), seconds = secs, points_per_s = cloud.len() as f64 / secs, "read");
    let cancel = AtomicBool::new(false);
    let hooks = Hooks { progress: &|_, _| {}, cancel: &cancel };
    let output = pipeline::run(&cloud, &meta, &params, &wood, &hooks)?;
    io::outputs::write_dir(out, &output)?;
    let s = &output.summary;
    println!(
        "{} trees ({} inside), basal area {:.2} m2/ha, carbon {:.2} Mg C/ha [{:.2}, {:.2}] -> {}",
        s.trees,
        s.trees_inside,
        s.basal_area_m2_ha.unwrap_or(f64::NAN),
        s.carbon.carbon_mg_ha.mean,
        s.carbon.carbon_mg_ha.p2_5,
        s.carbon.carbon_mg_ha.p97_5,
        out.display()
    );
    Ok(())
}

fn validate(trees: &PathBuf, reference: &PathBuf, max_distance_m: f64) -> Result<()> {
    let det = io::tables::inventory(&std::fs::read(trees)?)?;
    let refs = io::tables::inventory(&std::fs::read(reference)?)?;
    let p = tlscarbon::params::MatchParams { max_distance_m, ..Default::default() };
    let v = pipeline::validate::compare(&det, &refs, &p);
    println!("detected {} reference {} matched {}", v.detected, v.reference, v.matched);
    println!("precision {:.3} recall {:.3} F1 {:.3}", v.precision, v.recall, v.f1);
    println!("DBH bias {:.2} cm MAE {:.2} cm RMSE {:.2} cm (n={})", v.dbh.bias, v.dbh.mae, v.dbh.rmse, v.dbh.n);
    println!("DBH |err|<{} cm: bias {:.2} MAE {:.2} RMSE {:.2} (n={})", p.gross_error_cm, v.dbh_without_gross.bias, v.dbh_without_gross.mae, v.dbh_without_gross.rmse, v.dbh_without_gross.n);
    println!("height bias {:.2} m RMSE {:.2} m (n={})", v.height.bias, v.height.rmse, v.height.n);
    Ok(())
}
