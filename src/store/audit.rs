//! The audit trail: who did what, newest first.
use serde::Serialize;
use sqlx::FromRow;
use utoipa::ToSchema;

use super::{Pool, Store};
use crate::error::Result;

/// One audit entry.
#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct AuditRow {
    pub id: i64,
    pub at: String,
    pub token_id: Option<String>,
    pub action: String,
    pub target: String,
    pub detail: Option<String>,
}

impl Store {
    /// Records who did what.
    pub async fn audit(
        &self,
        token_id: Option<&str>,
        action: &str,
        target: &str,
        detail: Option<&str>,
    ) -> Result<()> {
        on!(self, p => {
        sqlx::query("INSERT INTO audit (token_id, action, target, detail) VALUES ($1, $2, $3, $4)")
            .bind(token_id)
            .bind(action)
            .bind(target)
            .bind(detail)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    /// The audit trail, newest first.
    pub async fn audit_log(&self, limit: i64, offset: i64) -> Result<Vec<AuditRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, AuditRow>("SELECT id, at, token_id, action, target, detail FROM audit ORDER BY id DESC LIMIT $1 OFFSET $2").bind(limit).bind(offset).fetch_all(p).await?)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::stores;

    #[tokio::test]
    async fn the_trail_pages_newest_first() {
        for f in stores().await {
            let s = &f.store;
            for k in 0..5 {
                let detail = format!("n={k}");
                s.audit(
                    Some("tok"),
                    "plot.create",
                    &format!("plot-{k}"),
                    Some(&detail),
                )
                .await
                .unwrap();
            }
            s.audit(None, "token.revoke", "t", None).await.unwrap();
            let all = s.audit_log(10, 0).await.unwrap();
            assert_eq!(all.len(), 6, "{}", s.backend());
            assert_eq!(
                (all[0].action.as_str(), all[0].token_id.as_deref()),
                ("token.revoke", None)
            );
            let page: Vec<_> = s
                .audit_log(2, 1)
                .await
                .unwrap()
                .into_iter()
                .map(|a| a.target)
                .collect();
            assert_eq!(page, ["plot-4", "plot-3"], "{}", s.backend());
            assert_eq!(all[1].detail.as_deref(), Some("n=4"));
        }
    }
}
