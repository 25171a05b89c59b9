//! Scans of a plot: one row per distinct file (by SHA-256), where it lives and what its
//! header said.
use serde::Serialize;
use sqlx::FromRow;
use utoipa::ToSchema;

use super::{Pool, Store, new_id};
use crate::error::{Error, Result};

#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct ScanRow {
    pub id: String,
    pub plot_id: String,
    pub sha256: String,
    #[serde(skip)]
    pub path: String,
    pub bytes: i64,
    pub point_count: i64,
    #[schema(value_type = Object)]
    #[sqlx(json)]
    pub info_json: serde_json::Value,
    pub created_at: String,
    /// The campaign it was uploaded to.
    pub campaign: String,
}

impl Store {
    /// Records a scan of `campaign`; returns the existing row (and `false`) when these bytes
    /// were seen before (in whichever campaign: the caller checks).
    // One argument per column of the row's INSERT.
    #[allow(clippy::too_many_arguments)]
    pub async fn insert_scan(
        &self,
        plot_id: &str,
        campaign: &str,
        sha: &str,
        path: &str,
        bytes: i64,
        points: i64,
        info: &serde_json::Value,
    ) -> Result<(ScanRow, bool)> {
        on!(self, p => {
        let done = sqlx::query("INSERT INTO scans (id, plot_id, sha256, path, bytes, point_count, info_json, campaign) VALUES ($1, $2, $3, $4, $5, $6, $7, $8) ON CONFLICT (plot_id, sha256) DO NOTHING")
            .bind(new_id())
            .bind(plot_id)
            .bind(sha)
            .bind(path)
            .bind(bytes)
            .bind(points)
            .bind(sqlx::types::Json(info))
            .bind(campaign)
            .execute(p)
            .await?;
        let row = self
            .scan_by_sha(plot_id, sha)
            .await?
            .ok_or_else(|| Error::internal("scan vanished after insert"))?;
        Ok((row, done.rows_affected() == 1))
        })
    }

    /// The plot's scan with these bytes, if any.
    pub async fn scan_by_sha(&self, plot_id: &str, sha: &str) -> Result<Option<ScanRow>> {
        on!(self, p => {
        Ok(
            sqlx::query_as::<_, ScanRow>("SELECT * FROM scans WHERE plot_id = $1 AND sha256 = $2")
                .bind(plot_id)
                .bind(sha)
                .fetch_optional(p)
                .await?,
        )
        })
    }

    /// The plot's scans, oldest first: of one campaign, or of all.
    pub async fn scans(&self, plot_id: &str, campaign: Option<&str>) -> Result<Vec<ScanRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, ScanRow>(
            "SELECT * FROM scans WHERE plot_id = $1 AND ($2 IS NULL OR campaign = $2) ORDER BY created_at, id",
        )
        .bind(plot_id)
        .bind(campaign)
        .fetch_all(p)
        .await?)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{stores, tick, tls_plot};

    #[tokio::test]
    async fn the_same_bytes_are_one_scan_per_plot() {
        for f in stores().await {
            let s = &f.store;
            let (a, b) = (tls_plot(s, "a").await, tls_plot(s, "b").await);
            let info = serde_json::json!({"format": "laz", "bounds": [1.5, 2.5]});
            let (first, new) = s
                .insert_scan(&a.id, "default", "aa11", "/d/1.laz", 100, 10, &info)
                .await
                .unwrap();
            assert!(new, "{}", s.backend());
            assert_eq!(
                (first.bytes, first.point_count, &first.info_json),
                (100, 10, &info)
            );
            // Seen before: the first row comes back, unchanged.
            let (again, new) = s
                .insert_scan(&a.id, "default", "aa11", "/d/2.laz", 200, 20, &info)
                .await
                .unwrap();
            assert!(!new, "{}", s.backend());
            assert_eq!(
                (again.id.as_str(), again.path.as_str()),
                (first.id.as_str(), "/d/1.laz")
            );
            let (other, new) = s
                .insert_scan(&b.id, "default", "aa11", "/d/3.laz", 100, 10, &info)
                .await
                .unwrap();
            assert!(
                new && other.id != first.id,
                "{}: another plot may hold the same file",
                s.backend()
            );
            tick().await;
            s.insert_scan(&a.id, "default", "bb22", "/d/4.laz", 50, 5, &info)
                .await
                .unwrap();
            let shas: Vec<_> = s
                .scans(&a.id, None)
                .await
                .unwrap()
                .into_iter()
                .map(|r| r.sha256)
                .collect();
            assert_eq!(shas, ["aa11", "bb22"], "{}", s.backend());
            assert!(s.scan_by_sha(&b.id, "bb22").await.unwrap().is_none());
            assert!(
                s.insert_scan("no-such-plot", "default", "cc", "/d/5", 1, 1, &info)
                    .await
                    .is_err()
            );
        }
    }
}
