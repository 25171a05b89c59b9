//! Tables uploaded beside a plot's scans: its field inventory and its wood densities (CSV, one
//! of each per plot, replaced by a new upload).
use super::{Pool, Store};
use crate::error::Result;

impl Store {
    /// Stores (or replaces) the plot's field inventory.
    pub async fn put_inventory(&self, plot_id: &str, csv: &str, trees: i64) -> Result<()> {
        on!(self, p => {
        sqlx::query("INSERT INTO inventories (plot_id, csv, trees) VALUES ($1, $2, $3) ON CONFLICT (plot_id) DO UPDATE SET csv = excluded.csv, trees = excluded.trees, uploaded_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')")
            .bind(plot_id)
            .bind(csv)
            .bind(trees)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    /// Stores (or replaces) the plot's wood-density table.
    pub async fn put_wood_density(
        &self,
        plot_id: &str,
        csv: &str,
        sha: &str,
        taxa: i64,
    ) -> Result<()> {
        on!(self, p => {
        sqlx::query("INSERT INTO plot_wood_density (plot_id, csv, sha256, taxa) VALUES ($1, $2, $3, $4) ON CONFLICT (plot_id) DO UPDATE SET csv = excluded.csv, sha256 = excluded.sha256, taxa = excluded.taxa, uploaded_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now')")
            .bind(plot_id)
            .bind(csv)
            .bind(sha)
            .bind(taxa)
            .execute(p)
            .await?;
        Ok(())
        })
    }

    /// The plot's wood-density table, if one was uploaded.
    pub async fn wood_density(&self, plot_id: &str) -> Result<Option<String>> {
        on!(self, p => {
        Ok(
            sqlx::query_scalar("SELECT csv FROM plot_wood_density WHERE plot_id = $1")
                .bind(plot_id)
                .fetch_optional(p)
                .await?,
        )
        })
    }

    /// The plot's field inventory, if one was uploaded.
    pub async fn inventory(&self, plot_id: &str) -> Result<Option<String>> {
        on!(self, p => {
        Ok(
            sqlx::query_scalar("SELECT csv FROM inventories WHERE plot_id = $1")
                .bind(plot_id)
                .fetch_optional(p)
                .await?,
        )
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::{stores, tls_plot};

    #[tokio::test]
    async fn a_new_table_replaces_the_old() {
        for f in stores().await {
            let s = &f.store;
            let (a, b) = (tls_plot(s, "a").await, tls_plot(s, "b").await);
            assert!(s.inventory(&a.id).await.unwrap().is_none());
            assert!(s.wood_density(&a.id).await.unwrap().is_none());
            s.put_inventory(&a.id, "tree,dbh\n1,30\n", 1).await.unwrap();
            s.put_inventory(&a.id, "tree,dbh\n1,31\n2,20\n", 2)
                .await
                .unwrap();
            assert_eq!(
                s.inventory(&a.id).await.unwrap().as_deref(),
                Some("tree,dbh\n1,31\n2,20\n"),
                "{}",
                s.backend()
            );
            s.put_wood_density(&a.id, "taxon,wd\nPinus,0.4\n", "s1", 1)
                .await
                .unwrap();
            s.put_wood_density(&a.id, "taxon,wd\nPicea,0.38\n", "s2", 1)
                .await
                .unwrap();
            assert_eq!(
                s.wood_density(&a.id).await.unwrap().as_deref(),
                Some("taxon,wd\nPicea,0.38\n")
            );
            assert!(
                s.inventory(&b.id).await.unwrap().is_none(),
                "{}: per plot",
                s.backend()
            );
            assert!(s.put_inventory("no-such-plot", "x", 0).await.is_err());
        }
    }
}
