//! Resumable uploads (tus): how much of a scan has arrived, where, and until when.
use serde::Serialize;
use sqlx::FromRow;
use utoipa::ToSchema;

use super::{Pool, Store};
use crate::error::{Error, Result};

/// An unfinished (or just finished) resumable upload.
#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct UploadRow {
    pub id: String,
    pub plot_id: String,
    pub length: i64,
    pub received: i64,
    #[serde(skip)]
    pub path: String,
    pub filename: Option<String>,
    #[serde(skip)]
    pub token_id: Option<String>,
    pub created_at: String,
    pub expires_at: String,
    pub scan_id: Option<String>,
    /// The campaign the scan goes to.
    pub campaign: String,
    /// The scan's sensor (`TLS`, `HMLS`, `ULS`, `ALS`), when the upload named it.
    pub sensor: Option<String>,
}

impl Store {
    /// Records a new upload of `length` bytes whose data go to `path`.
    // One argument per column of the row's INSERT.
    #[allow(clippy::too_many_arguments)]
    pub async fn create_upload(
        &self,
        plot_id: &str,
        length: i64,
        path: &str,
        filename: Option<&str>,
        token_id: Option<&str>,
        expires_at: &str,
        campaign: &str,
        sensor: Option<&str>,
    ) -> Result<UploadRow> {
        on!(self, p => {
        let id = uuid::Uuid::new_v4().simple().to_string();
        sqlx::query("INSERT INTO uploads (id, plot_id, length, path, filename, token_id, expires_at, campaign, sensor) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9)")
            .bind(&id)
            .bind(plot_id)
            .bind(length)
            .bind(path)
            .bind(filename)
            .bind(token_id)
            .bind(expires_at)
            .bind(campaign)
            .bind(sensor)
            .execute(p)
            .await?;
        self.upload(&id)
            .await?
            .ok_or_else(|| Error::internal("upload vanished after insert"))
        })
    }

    /// The upload `id`, if it exists.
    pub async fn upload(&self, id: &str) -> Result<Option<UploadRow>> {
        on!(self, p => {
        Ok(
            sqlx::query_as::<_, UploadRow>("SELECT * FROM uploads WHERE id = $1")
                .bind(id)
                .fetch_optional(p)
                .await?,
        )
        })
    }

    /// Bytes durably received.
    pub async fn set_received(&self, id: &str, received: i64) -> Result<()> {
        on!(self, p => {
        sqlx::query("UPDATE uploads SET received = $1 WHERE id = $2")
            .bind(received)
            .bind(id)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    /// Moves the upload's offset from `from` to `to`; `false` when it is no longer `from`
    /// (another API node stored a chunk there meanwhile).
    pub async fn advance_received(&self, id: &str, from: i64, to: i64) -> Result<bool> {
        on!(self, p => {
        let r = sqlx::query("UPDATE uploads SET received = $1 WHERE id = $2 AND received = $3")
            .bind(to)
            .bind(id)
            .bind(from)
            .execute(p)
            .await?;
        Ok(r.rows_affected() == 1)
        })
    }

    /// The upload became this scan.
    pub async fn complete_upload(&self, id: &str, scan_id: &str) -> Result<()> {
        on!(self, p => {
        sqlx::query("UPDATE uploads SET scan_id = $1, received = length WHERE id = $2")
            .bind(scan_id)
            .bind(id)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    /// Forgets the upload.
    pub async fn delete_upload(&self, id: &str) -> Result<()> {
        on!(self, p => {
        sqlx::query("DELETE FROM uploads WHERE id = $1")
            .bind(id)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    /// Uploads past their expiry (finished ones too: their record has served its purpose).
    pub async fn expired_uploads(&self) -> Result<Vec<UploadRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, UploadRow>(
            "SELECT * FROM uploads WHERE expires_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now')",
        )
        .fetch_all(p)
        .await?)
        })
    }

    /// Data files of uploads still in progress.
    pub async fn open_upload_paths(&self) -> Result<Vec<String>> {
        on!(self, p => {
        Ok(
            sqlx::query_scalar("SELECT path FROM uploads WHERE scan_id IS NULL")
                .fetch_all(p)
                .await?,
        )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{stores, tls_plot};
    use super::super::{expiry_from, timestamp};

    #[tokio::test]
    async fn an_upload_advances_only_from_its_offset() {
        for f in stores().await {
            let s = &f.store;
            let plot = tls_plot(s, "up").await;
            let later = expiry_from("1d").unwrap();
            let u = s
                .create_upload(
                    &plot.id,
                    100,
                    "/up/1",
                    Some("a.laz"),
                    Some("tok"),
                    &later,
                    "default",
                    Some("ULS"),
                )
                .await
                .unwrap();
            assert_eq!(
                (u.length, u.received, u.scan_id.as_deref()),
                (100, 0, None),
                "{}",
                s.backend()
            );
            assert!(s.advance_received(&u.id, 0, 40).await.unwrap());
            // Another node stored a chunk at 0 meanwhile: this one is refused.
            assert!(
                !s.advance_received(&u.id, 0, 30).await.unwrap(),
                "{}",
                s.backend()
            );
            assert_eq!(s.upload(&u.id).await.unwrap().unwrap().received, 40);
            s.set_received(&u.id, 60).await.unwrap();
            assert_eq!(s.upload(&u.id).await.unwrap().unwrap().received, 60);
            assert_eq!(s.open_upload_paths().await.unwrap(), ["/up/1"]);
            s.complete_upload(&u.id, "scan-1").await.unwrap();
            let done = s.upload(&u.id).await.unwrap().unwrap();
            assert_eq!(
                (done.received, done.scan_id.as_deref()),
                (100, Some("scan-1")),
                "{}",
                s.backend()
            );
            assert!(s.open_upload_paths().await.unwrap().is_empty());
            s.delete_upload(&u.id).await.unwrap();
            assert!(s.upload(&u.id).await.unwrap().is_none());
        }
    }

    #[tokio::test]
    async fn expired_uploads_are_listed() {
        for f in stores().await {
            let s = &f.store;
            let plot = tls_plot(s, "old").await;
            let past = timestamp(std::time::SystemTime::now() - std::time::Duration::from_secs(60));
            let old = s
                .create_upload(&plot.id, 10, "/up/old", None, None, &past, "default", None)
                .await
                .unwrap();
            let later = expiry_from("1h").unwrap();
            s.create_upload(&plot.id, 10, "/up/new", None, None, &later, "default", None)
                .await
                .unwrap();
            let expired: Vec<_> = s
                .expired_uploads()
                .await
                .unwrap()
                .into_iter()
                .map(|u| u.id)
                .collect();
            assert_eq!(expired, [old.id], "{}", s.backend());
            assert!(
                s.create_upload("no-such-plot", 1, "/x", None, None, &later, "default", None)
                    .await
                    .is_err()
            );
        }
    }
}
