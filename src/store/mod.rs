//! Persistence in SQLite (the embedded default, WAL mode) or PostgreSQL (the shared store of a
//! deployment with many API nodes and workers), through sqlx's runtime API. Every query is
//! written once, with `$N` placeholders that both drivers take, and run by [`on!`] on whichever
//! pool the store holds. Every write that accepts data commits before the caller answers, so
//! nothing acknowledged is lost on a crash.
use std::str::FromStr;
use std::time::Duration;

use sqlx::postgres::{PgPool, PgPoolOptions};
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

pub mod blobs;

use crate::error::{Error, Result};

/// The database: the only module that holds SQL.
#[derive(Clone)]
pub struct Store {
    pool: Pool,
}

#[derive(Clone)]
enum Pool {
    Sqlite(SqlitePool),
    Postgres(PgPool),
}

/// Runs `$body` with `$p` bound to the store's pool, once per driver: the same SQL, bound and
/// decoded by each (a type one driver cannot take fails to compile, not at run time).
macro_rules! on {
    ($store:expr, $p:ident => $body:block) => {
        match &$store.pool {
            Pool::Sqlite($p) => $body,
            Pool::Postgres($p) => $body,
        }
    };
}

/// The job `$1` as claimed by attempt `$2` of worker `$3`: every write after a claim is
/// fenced by it, so a worker whose job was taken over (even if the job was then handed back
/// and claimed again with the same attempt count) changes nothing.
macro_rules! held {
    () => {
        "id = $1 AND state = 'running' AND attempts = $2 AND COALESCE(worker, '') = COALESCE($3, '')"
    };
}

mod areas;
mod audit;
mod campaigns;
mod clock;
mod jobs;
mod plots;
mod runs;
mod scans;
mod tables;
mod tiles;
mod tokens;
mod uploads;

pub use areas::{AreaOutcome, AreaRow, AreaRunRow};
pub use audit::AuditRow;
pub use campaigns::{CampaignRow, DEFAULT_CAMPAIGN};
pub use clock::expiry_from;
pub(crate) use clock::timestamp;
pub use jobs::{Beat, Claim, JobRow, JobState};
pub use plots::{PlotFilter, PlotRow};
pub use runs::{RunResult, RunRow, RunSurfaces, StageRow};
pub use scans::ScanRow;
pub use tiles::{TileClaim, TileRow};
pub use tokens::{Auth, Role, TokenRow};
pub use uploads::UploadRow;

pub(crate) fn new_id() -> String {
    uuid::Uuid::new_v4().to_string()
}

impl Store {
    /// Opens (and migrates) the database at `url`: `postgres://…` or `postgresql://…` for
    /// PostgreSQL, anything else is an SQLite URL.
    pub async fn open(url: &str) -> Result<Store> {
        if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            return Store::open_postgres(url).await;
        }
        let opts = SqliteConnectOptions::from_str(url)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(Duration::from_secs(10))
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(8)
            .connect_with(opts)
            .await?;
        sqlx::migrate!("./migrations")
            .run(&pool)
            .await
            .map_err(|e| Error::Db(e.into()))?;
        Ok(Store {
            pool: Pool::Sqlite(pool),
        })
    }

    /// PostgreSQL: its own migrations (the same schema in its types, `migrations/postgres`),
    /// which sqlx serialises across processes starting at once with an advisory lock.
    async fn open_postgres(url: &str) -> Result<Store> {
        let pool = PgPoolOptions::new()
            .max_connections(8)
            .acquire_timeout(Duration::from_secs(30))
            .connect(url)
            .await?;
        sqlx::migrate!("./migrations/postgres")
            .run(&pool)
            .await
            .map_err(|e| Error::Db(e.into()))?;
        Ok(Store {
            pool: Pool::Postgres(pool),
        })
    }

    /// `sqlite` or `postgres`.
    pub fn backend(&self) -> &'static str {
        match self.pool {
            Pool::Sqlite(_) => "sqlite",
            Pool::Postgres(_) => "postgres",
        }
    }

    /// Liveness of the database (a trivial query).
    pub async fn ping(&self) -> Result<()> {
        on!(self, p => { sqlx::query("SELECT 1").execute(p).await?; });
        Ok(())
    }

    /// SQLite's own consistency check: `ok`, or what is broken. PostgreSQL checks its pages
    /// itself (checksums, WAL replay), so there a reachable server is `ok`.
    pub async fn integrity_check(&self) -> Result<String> {
        match &self.pool {
            Pool::Sqlite(p) => {
                let rows: Vec<String> = sqlx::query_scalar("PRAGMA integrity_check")
                    .fetch_all(p)
                    .await?;
                Ok(rows.join("; "))
            }
            Pool::Postgres(_) => self.ping().await.map(|()| "ok".into()),
        }
    }

    /// Closes the pool (checkpoints SQLite's WAL).
    pub async fn close(&self) {
        on!(self, p => { p.close().await });
    }
}

#[cfg(test)]
mod tests {
    //! Fresh stores on both backends, for the aggregates' tests.
    use super::{PlotRow, Store};
    use crate::plot::PlotMeta;

    /// A test's store, and the SQLite directory it lives in (removed when dropped).
    pub(super) struct Fresh {
        /// The store, migrated and empty.
        pub store: Store,
        _dir: Option<tempfile::TempDir>,
    }

    /// An empty store on SQLite (a temp directory) and one on PostgreSQL: a new database on
    /// the server `TLSCARBON_TEST_POSTGRES` names, as the HTTP tests make them. Without that
    /// variable the PostgreSQL half is skipped, loudly; under `CI` that is a failure.
    pub(super) async fn stores() -> Vec<Fresh> {
        let dir = tempfile::tempdir().expect("a temp directory");
        let url = format!("sqlite://{}", dir.path().join("db.sqlite").display());
        let sqlite = Store::open(&url).await.expect("SQLite store");
        let mut out = vec![Fresh {
            store: sqlite,
            _dir: Some(dir),
        }];
        match postgres().await {
            Some(store) => out.push(Fresh { store, _dir: None }),
            None => {
                assert!(
                    std::env::var("CI").is_err(),
                    "CI runs the store's tests on PostgreSQL too: set TLSCARBON_TEST_POSTGRES"
                );
                eprintln!("!!! SKIPPED on PostgreSQL: TLSCARBON_TEST_POSTGRES is not set !!!");
            }
        }
        out
    }

    /// A store in a new database of the test server, if one is configured.
    async fn postgres() -> Option<Store> {
        use sqlx::Connection;
        let admin = std::env::var("TLSCARBON_TEST_POSTGRES").ok()?;
        let name = format!("t_{}", uuid::Uuid::new_v4().simple());
        let mut c = sqlx::PgConnection::connect(&admin)
            .await
            .expect("the test PostgreSQL server answers");
        sqlx::raw_sql(sqlx::AssertSqlSafe(format!("CREATE DATABASE {name}")))
            .execute(&mut c)
            .await
            .expect("creating a test database");
        c.close().await.expect("closing the admin connection");
        let (base, _) = admin
            .rsplit_once('/')
            .expect("a database URL ends in /DBNAME");
        Some(
            Store::open(&format!("{base}/{name}"))
                .await
                .expect("PostgreSQL store"),
        )
    }

    /// A plot from its metadata JSON.
    pub(super) async fn plot(s: &Store, json: &str) -> PlotRow {
        let meta = PlotMeta::from_json(json.as_bytes()).expect("plot metadata");
        s.insert_plot(&meta).await.expect("plot stored")
    }

    /// Lets the clock move on: rows made one after the other in the same millisecond share a
    /// creation time, and the lists order ties by a random id, so tests of order wait a tick.
    pub(super) async fn tick() {
        tokio::time::sleep(std::time::Duration::from_millis(3)).await;
    }

    /// A plain TLS plot named `name`.
    pub(super) async fn tls_plot(s: &Store, name: &str) -> PlotRow {
        plot(
            s,
            &format!(r#"{{"name":"{name}","crs":"local","sensor":"TLS"}}"#),
        )
        .await
    }
}
