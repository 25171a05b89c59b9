use std::path::PathBuf;
use std::sync::atomic::AtomicBool;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};

use tlscarbon::api::AppState;
use tlscarbon::config::{Config, ServeArgs};
use tlscarbon::io;
use tlscarbon::jobs::Jobs;
use tlscarbon::store::{Role, Store};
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
        #[command(flatten)]
        control: Control,
        /// Also write each segmented tree's points to DIR/trees/tree_<id>.laz.
        #[arg(long)]
        tree_clouds: bool,
    },
    /// Register scans only: QC report and the merged cloud (scan id in point_source_id).
    Register {
        scans: Vec<PathBuf>,
        /// Plot metadata JSON; its `registration` says how (default: targets, then ICP).
        #[arg(long)]
        plot: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[command(flatten)]
        control: Control,
    },
    /// Run the HTTP service.
    Serve(ServeArgs),
    /// API tokens.
    Token {
        #[command(subcommand)]
        cmd: TokenCmd,
    },
    /// Print the OpenAPI document.
    Openapi,
    /// Print every pipeline parameter with its default value (JSON).
    Params,
    /// Biomass and carbon of any tree table (field inventory or another tool's output).
    Carbon {
        trees: PathBuf,
        #[arg(long)]
        plot: Option<PathBuf>,
        #[arg(long)]
        out: PathBuf,
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long)]
        draws: Option<usize>,
        #[arg(long, env = "TLSCARBON_WOOD_DENSITY")]
        wood_density: Option<PathBuf>,
    },
    /// Benchmarks: `bench pipeline --points N` or `bench upload --mb N`.
    Bench {
        #[command(subcommand)]
        what: BenchCmd,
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

/// Target and control-point files that complete a plot's `registration`.
#[derive(clap::Args)]
struct Control {
    /// Target centres from the scanner software, CSV `scan,x,y,z` (scan = 0-based file index).
    #[arg(long)]
    targets: Option<PathBuf>,
    /// Ground control / check points, CSV `id,scan_x,scan_y,scan_z,map_x,map_y,map_z,check`.
    #[arg(long)]
    gcps: Option<PathBuf>,
}

impl Control {
    fn apply(&self, meta: &mut PlotMeta) -> Result<()> {
        if let Some(p) = &self.targets {
            meta.registration.targets = io::tables::targets(&std::fs::read(p).with_context(|| format!("reading {}", p.display()))?)?;
        }
        if let Some(p) = &self.gcps {
            meta.registration.gcps = io::tables::gcps(&std::fs::read(p).with_context(|| format!("reading {}", p.display()))?)?;
        }
        Ok(())
    }
}

#[derive(Subcommand)]
enum BenchCmd {
    /// Points/s and peak RSS per stage on a generated plot (written to LAZ and read back).
    Pipeline {
        #[arg(long, default_value_t = 10_000_000)]
        points: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Upload throughput and server RSS while streaming a generated LAS of this many MiB.
    Upload {
        #[arg(long, default_value_t = 2048)]
        mb: u64,
    },
    /// ICP refinement of two generated scans of N points each, 0.3 m / 3° apart.
    Icp {
        #[arg(long, default_value_t = 5_000_000)]
        points: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// QSM time and memory: one tree of N points, and a 20-tree plot with the QSM off and on.
    Qsm {
        #[arg(long, default_value_t = 1_000_000)]
        points: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
    /// Monte Carlo carbon uncertainty: time for N draws over a plot of M trees.
    Carbon {
        #[arg(long, default_value_t = 1000)]
        trees: usize,
        #[arg(long, default_value_t = 10_000)]
        draws: usize,
        #[arg(long, default_value_t = 2)]
        threads: usize,
    },
}

#[derive(Subcommand)]
enum TokenCmd {
    /// Create a token; it is printed once, as the last word on stdout.
    Create {
        #[arg(long)]
        role: String,
        #[arg(long, env = "TLSCARBON_DATA_DIR", default_value = "data")]
        data_dir: PathBuf,
        #[arg(long, env = "TLSCARBON_DATABASE_URL")]
        database_url: Option<String>,
        #[arg(long)]
        label: Option<String>,
    },
}

fn main() -> Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    match Cli::parse().cmd {
        Cmd::Process { scans, plot, out, wood_density, control, tree_clouds } => process(&scans, plot, &out, wood_density, &control, tree_clouds),
        Cmd::Register { scans, plot, out, control } => register(&scans, plot, &out, &control),
        Cmd::Validate { trees, reference, max_distance_m } => validate(&trees, &reference, max_distance_m),
        Cmd::Serve(args) => runtime()?.block_on(serve(args)),
        Cmd::Token { cmd: TokenCmd::Create { role, data_dir, database_url, label } } => runtime()?.block_on(async {
            let role: Role = role.parse()?;
            std::fs::create_dir_all(&data_dir)?;
            let url = database_url.unwrap_or_else(|| tlscarbon::config::default_db(&data_dir));
            let store = Store::open(&url).await?;
            let token = store.create_token(role, label.as_deref()).await?;
            println!("created {} token: {token}", role.as_str());
            Ok(())
        }),
        Cmd::Params => {
            println!("{}", serde_json::to_string_pretty(&tlscarbon::params::Params::default())?);
            Ok(())
        }
        Cmd::Openapi => {
            println!("{}", tlscarbon::api::openapi_json());
            Ok(())
        }
        Cmd::Carbon { trees, plot, out, seed, draws, wood_density } => carbon(&trees, plot, &out, seed, draws, wood_density),
        Cmd::Bench { what } => {
            let dir = tempfile::tempdir()?;
            match what {
                BenchCmd::Pipeline { points, threads } => tlscarbon::bench::pipeline(points, threads, dir.path())?,
                BenchCmd::Upload { mb } => tlscarbon::bench::upload(mb, dir.path())?,
                BenchCmd::Carbon { trees, draws, threads } => tlscarbon::bench::carbon(trees, draws, threads)?,
                BenchCmd::Icp { points, threads } => tlscarbon::bench::icp(points, threads)?,
                BenchCmd::Qsm { points, threads } => tlscarbon::bench::qsm(points, threads)?,
            }
            Ok(())
        }
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread().enable_all().build()?)
}

async fn serve(args: ServeArgs) -> Result<()> {
    let cfg = Config::resolve(&args)?;
    std::fs::create_dir_all(cfg.uploads_dir()).with_context(|| format!("creating {}", cfg.data_dir.display()))?;
    std::fs::create_dir_all(cfg.scans_dir())?;
    let store = Store::open(&cfg.database_url).await.with_context(|| format!("opening {}", cfg.database_url))?;
    let wood = io::tables::find_wood_density(cfg.wood_density.as_deref(), Some(&cfg.data_dir))?;
    tracing::info!(source = %wood.source, "wood density table");
    let jobs = Jobs::start(store.clone(), cfg.threads, cfg.workers, wood).await?;
    let listener = tokio::net::TcpListener::bind(&cfg.bind).await.with_context(|| format!("binding {}", cfg.bind))?;
    let addr = listener.local_addr()?;
    tracing::info!(%addr, data_dir = %cfg.data_dir.display(), workers = cfg.workers, threads = cfg.threads, "tlscarbon serving");
    println!("listening on http://{addr}");
    let app = tlscarbon::api::router(AppState { store, jobs, config: std::sync::Arc::new(cfg) });
    axum::serve(listener, app).with_graceful_shutdown(shutdown()).await?;
    Ok(())
}

async fn shutdown() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
    tracing::info!("shutting down; running jobs are re-queued at next start");
}

fn load_plot(path: Option<PathBuf>) -> Result<PlotMeta> {
    let bytes = match path {
        Some(p) => std::fs::read(&p).with_context(|| format!("reading {}", p.display()))?,
        None => br#"{"name":"plot","crs":"local","sensor":"TLS"}"#.to_vec(),
    };
    Ok(PlotMeta::from_json(&bytes)?)
}

fn register(scans: &[PathBuf], plot: Option<PathBuf>, out: &PathBuf, control: &Control) -> Result<()> {
    let mut meta = load_plot(plot)?;
    control.apply(&mut meta)?;
    if meta.registration.is_noop() {
        meta.registration.mode = tlscarbon::pipeline::register::RegistrationMode::TargetsIcp;
    }
    let params = meta.resolved_params(None)?;
    let cloud = io::read_scans(scans)?;
    let (merged, report) = tlscarbon::pipeline::register::run(cloud, &meta.registration, &params.register)?;
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("registration.json"), serde_json::to_vec_pretty(&report)?)?;
    io::lasio::write(&out.join("registered.laz"), &merged)?;
    for s in &report.scans {
        let icp = s.icp.as_ref().map_or(String::new(), |i| format!(", ICP {} it RMSE {:.1} mm", i.iterations, i.rmse_m * 1e3));
        println!("scan {}: {} targets ({} tied), rotation {:.3} deg, target RMSE {}{icp}", s.scan, s.targets_found, s.targets_matched, s.rotation_deg, s.target_rmse_m.map_or("-".into(), |v| format!("{:.1} mm", v * 1e3)));
    }
    if let Some(g) = &report.georef {
        println!("georeference {}: control RMSE {:.1} mm (n={}), check RMSE x {:.1} y {:.1} z {:.1} mm (n={}), rejected {:?}", g.model, g.control.xyz * 1e3, g.control.n, g.check.x * 1e3, g.check.y * 1e3, g.check.z * 1e3, g.check.n, g.rejected);
    }
    println!("QC {} -> {}", if report.pass { "pass" } else { "FAIL" }, out.display());
    Ok(())
}

fn process(scans: &[PathBuf], plot: Option<PathBuf>, out: &PathBuf, wd: Option<PathBuf>, control: &Control, tree_clouds: bool) -> Result<()> {
    let mut meta = load_plot(plot)?;
    control.apply(&mut meta)?;
    let mut params = meta.resolved_params(None)?;
    params.qsm.export_points |= tree_clouds;
    let wood = io::tables::find_wood_density(wd.as_deref(), None)?;
    let cancel = AtomicBool::new(false);
    let hooks = Hooks { progress: &|_, _| {}, cancel: &cancel };
    let output = tlscarbon::jobs::execute(scans, &meta, &params, &wood, &hooks)?;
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

fn carbon(trees: &PathBuf, plot: Option<PathBuf>, out: &PathBuf, seed: Option<u64>, draws: Option<usize>, wd: Option<PathBuf>) -> Result<()> {
    let meta = load_plot(plot)?;
    let mut params = meta.resolved_params(None)?;
    if let Some(s) = seed {
        params.biomass.seed = s;
    }
    if let Some(d) = draws {
        params.biomass.draws = d;
    }
    params.check()?;
    let wood = io::tables::find_wood_density(wd.as_deref(), None)?;
    let bytes = std::fs::read(trees).with_context(|| format!("reading {}", trees.display()))?;
    let (csv, summary) = tlscarbon::io::tables::carbon_table(&bytes, &meta, &params, &wood)?;
    std::fs::create_dir_all(out)?;
    std::fs::write(out.join("trees.csv"), csv)?;
    std::fs::write(out.join("plot.json"), serde_json::to_vec_pretty(&summary)?)?;
    let c = &summary.carbon_mg_ha;
    println!("{} trees, carbon {:.2} Mg C/ha [{:.2}, {:.2}] -> {}", summary.trees_counted, c.mean, c.p2_5, c.p97_5, out.display());
    Ok(())
}
