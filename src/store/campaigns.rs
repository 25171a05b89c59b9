//! Campaigns of a plot: each a label and a date, the monuments measured in it, and one of them
//! the plot's reference frame. Scans, jobs and runs carry their campaign's label.
use serde::Serialize;
use sqlx::FromRow;
use utoipa::ToSchema;

use super::{Pool, Store};
use crate::change::Monument;
use crate::error::{Error, Result};

/// The label of the campaign a plot's scans go to when no campaign is named and the plot has
/// none yet (every plot that existed before campaigns is this one campaign).
pub const DEFAULT_CAMPAIGN: &str = "default";

/// One campaign of a plot.
#[derive(Clone, Debug, Serialize, ToSchema)]
pub struct CampaignRow {
    /// Its label (`2027-06`).
    pub label: String,
    /// Its date (ISO), `null` when unknown.
    pub date: Option<String>,
    /// Whether it is the plot's reference frame (the `from` of a change by default).
    pub reference: bool,
    /// Monuments measured in it (its frame, m).
    pub monuments: Vec<Monument>,
    /// Scans uploaded to it.
    pub scans: i64,
    /// Its runs.
    pub runs: i64,
    /// When it was created (UTC, ISO 8601).
    pub created_at: String,
}

#[derive(FromRow)]
struct Raw {
    label: String,
    date: Option<String>,
    reference: i64,
    monuments_json: String,
    scans: i64,
    runs: i64,
    created_at: String,
}

impl TryFrom<Raw> for CampaignRow {
    type Error = Error;
    fn try_from(r: Raw) -> Result<CampaignRow> {
        Ok(CampaignRow {
            label: r.label,
            date: r.date,
            reference: r.reference == 1,
            monuments: serde_json::from_str(&r.monuments_json)?,
            scans: r.scans,
            runs: r.runs,
            created_at: r.created_at,
        })
    }
}

/// The campaigns of plot `$1` with their scan and run counts.
macro_rules! select {
    () => {
        "SELECT c.label, c.date, c.reference, c.monuments_json, c.created_at, \
         (SELECT COUNT(*) FROM scans s WHERE s.plot_id = c.plot_id AND s.campaign = c.label) AS scans, \
         (SELECT COUNT(*) FROM runs r WHERE r.plot_id = c.plot_id AND r.campaign = c.label) AS runs \
         FROM campaigns c WHERE c.plot_id = $1"
    };
}

impl Store {
    /// The plot's campaigns, by date (undated last), then creation.
    pub async fn campaigns(&self, plot_id: &str) -> Result<Vec<CampaignRow>> {
        let sql = concat!(
            select!(),
            " ORDER BY c.date IS NULL, c.date, c.created_at, c.label"
        );
        on!(self, p => {
        let rows = sqlx::query_as::<_, Raw>(sql).bind(plot_id).fetch_all(p).await?;
        rows.into_iter().map(CampaignRow::try_from).collect()
        })
    }

    /// One campaign of the plot, if it exists.
    pub async fn campaign(&self, plot_id: &str, label: &str) -> Result<Option<CampaignRow>> {
        let sql = concat!(select!(), " AND c.label = $2");
        on!(self, p => {
        let row = sqlx::query_as::<_, Raw>(sql).bind(plot_id).bind(label).fetch_optional(p).await?;
        row.map(CampaignRow::try_from).transpose()
        })
    }

    /// The label of the plot's reference campaign, if it has one.
    pub async fn reference_campaign(&self, plot_id: &str) -> Result<Option<String>> {
        on!(self, p => {
        Ok(sqlx::query_scalar("SELECT label FROM campaigns WHERE plot_id = $1 AND reference = 1")
            .bind(plot_id)
            .fetch_optional(p)
            .await?)
        })
    }

    /// The campaign `label` of the plot, created when missing (dated `date`); the plot's first
    /// campaign becomes its reference.
    pub async fn ensure_campaign(
        &self,
        plot_id: &str,
        label: &str,
        date: Option<&str>,
    ) -> Result<CampaignRow> {
        if let Some(c) = self.campaign(plot_id, label).await? {
            return Ok(c);
        }
        // Two first uploads at once both ask to be the reference: the unique index lets one
        // through, and the other is created as a plain campaign.
        for sql in [
            "INSERT INTO campaigns (plot_id, label, date, reference) VALUES ($1, $2, $3, CASE WHEN EXISTS (SELECT 1 FROM campaigns WHERE plot_id = $1) THEN 0 ELSE 1 END) ON CONFLICT DO NOTHING",
            "INSERT INTO campaigns (plot_id, label, date, reference) VALUES ($1, $2, $3, 0) ON CONFLICT DO NOTHING",
        ] {
            on!(self, p => {
                sqlx::query(sql).bind(plot_id).bind(label).bind(date).execute(p).await?;
            });
            if let Some(c) = self.campaign(plot_id, label).await? {
                return Ok(c);
            }
        }
        Err(Error::internal("campaign vanished after insert"))
    }

    /// Sets a campaign's date, monuments, or makes it the plot's reference (the others stop
    /// being it), in one transaction; `None` leaves a field as it is.
    pub async fn update_campaign(
        &self,
        plot_id: &str,
        label: &str,
        date: Option<&str>,
        monuments: Option<&[Monument]>,
        reference: bool,
    ) -> Result<()> {
        let monuments = monuments.map(serde_json::to_string).transpose()?;
        on!(self, p => {
        let mut tx = p.begin().await?;
        sqlx::query("UPDATE campaigns SET date = COALESCE($3, date), monuments_json = COALESCE($4, monuments_json) WHERE plot_id = $1 AND label = $2")
            .bind(plot_id)
            .bind(label)
            .bind(date)
            .bind(&monuments)
            .execute(&mut *tx)
            .await?;
        if reference {
            sqlx::query("UPDATE campaigns SET reference = 0 WHERE plot_id = $1 AND label <> $2")
                .bind(plot_id)
                .bind(label)
                .execute(&mut *tx)
                .await?;
            sqlx::query("UPDATE campaigns SET reference = 1 WHERE plot_id = $1 AND label = $2")
                .bind(plot_id)
                .bind(label)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(())
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{stores, tick, tls_plot};
    use crate::store::Store;

    /// A database made before campaigns, with a plot, its scan, job and run, migrated: the
    /// plot has one campaign, `default`, its reference, holding all of them.
    #[tokio::test]
    async fn a_plot_from_before_campaigns_is_one_campaign_with_everything() {
        let dir = tempfile::tempdir().unwrap();
        let old = dir.path().join("migrations");
        std::fs::create_dir(&old).unwrap();
        let here = concat!(env!("CARGO_MANIFEST_DIR"), "/migrations");
        for f in std::fs::read_dir(here).unwrap().flatten() {
            let name = f.file_name().to_string_lossy().into_owned();
            if name.ends_with(".sql") && name.as_str() < "20261224000000" {
                std::fs::copy(f.path(), old.join(&name)).unwrap();
            }
        }
        let url = format!(
            "sqlite://{}?mode=rwc",
            dir.path().join("db.sqlite").display()
        );
        let pool = sqlx::SqlitePool::connect(&url).await.unwrap();
        sqlx::migrate::Migrator::new(old.as_path())
            .await
            .unwrap()
            .run(&pool)
            .await
            .unwrap();
        for sql in [
            "INSERT INTO plots (id, name, crs, sensor, kind, meta_json) VALUES ('p1', 'old', 'local', 'TLS', 'plot', '{\"name\":\"old\",\"crs\":\"local\",\"sensor\":\"TLS\"}')",
            "INSERT INTO scans (id, plot_id, sha256, path, bytes, point_count, info_json) VALUES ('s1', 'p1', 'ab', '/x.laz', 10, 5, '{}')",
            "INSERT INTO jobs (id, plot_id, state) VALUES ('j1', 'p1', 'succeeded')",
            "INSERT INTO runs (job_id, plot_id, version, params_sha256, summary_json, trees, status) VALUES ('j1', 'p1', 'v', 'h', '{}', 3, 'ok')",
        ] {
            sqlx::query(sql).execute(&pool).await.unwrap();
        }
        pool.close().await;
        let s = Store::open(&url).await.unwrap();
        let c = s.campaigns("p1").await.unwrap();
        assert_eq!(c.len(), 1);
        assert_eq!(
            (c[0].label.as_str(), c[0].reference, c[0].scans, c[0].runs),
            ("default", true, 1, 1)
        );
        assert_eq!(s.scans("p1", Some("default")).await.unwrap().len(), 1);
        assert_eq!(s.job("j1").await.unwrap().unwrap().campaign, "default");
        assert_eq!(s.runs("p1").await.unwrap()[0].campaign, "default");
    }

    #[tokio::test]
    async fn the_first_campaign_is_the_reference_and_a_move_keeps_one() {
        for f in stores().await {
            let s = &f.store;
            let plot = tls_plot(s, "p").await;
            let a = s
                .ensure_campaign(&plot.id, "2022-06", Some("2022-06"))
                .await
                .unwrap();
            tick().await;
            let b = s.ensure_campaign(&plot.id, "2027-06", None).await.unwrap();
            assert!(a.reference && !b.reference);
            let again = s.ensure_campaign(&plot.id, "2022-06", None).await.unwrap();
            assert_eq!(again.date.as_deref(), Some("2022-06"));
            s.update_campaign(&plot.id, "2027-06", Some("2027-06-15"), None, true)
                .await
                .unwrap();
            let all = s.campaigns(&plot.id).await.unwrap();
            assert_eq!(all.iter().filter(|c| c.reference).count(), 1);
            assert_eq!(all[1].date.as_deref(), Some("2027-06-15"));
            let reference = s.reference_campaign(&plot.id).await.unwrap();
            assert_eq!(reference.as_deref(), Some("2027-06"));
        }
    }
}
