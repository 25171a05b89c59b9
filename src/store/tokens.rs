//! Bearer tokens: their roles, creation (only a secret's hash is stored), authentication and
//! revocation.
use std::str::FromStr;

use serde::Serialize;
use sha2::{Digest, Sha256};
use sqlx::{FromRow, Row};
use utoipa::ToSchema;

use super::{Pool, Store, new_id};
use crate::error::{Error, Result};

/// A token as listed (never its secret).
#[derive(Clone, Debug, FromRow, Serialize, ToSchema)]
pub struct TokenRow {
    pub id: String,
    pub role: String,
    pub label: Option<String>,
    pub created_at: String,
    pub expires_at: Option<String>,
    pub revoked_at: Option<String>,
    pub last_used_at: Option<String>,
}

/// Who a valid bearer token is.
#[derive(Clone, Debug)]
pub struct Auth {
    pub token_id: String,
    pub role: Role,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord, Serialize, ToSchema)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    Read,
    Submit,
    Admin,
}

impl FromStr for Role {
    type Err = Error;
    fn from_str(s: &str) -> Result<Role> {
        match s {
            "read" => Ok(Role::Read),
            "submit" => Ok(Role::Submit),
            "admin" => Ok(Role::Admin),
            _ => Err(Error::invalid(format!(
                "unknown role {s:?} (read, submit, admin)"
            ))),
        }
    }
}

impl Role {
    /// The stored name.
    pub fn as_str(&self) -> &'static str {
        match self {
            Role::Read => "read",
            Role::Submit => "submit",
            Role::Admin => "admin",
        }
    }
}

pub(crate) fn hash_token(token: &str) -> String {
    hex::encode(Sha256::digest(token.as_bytes()))
}

impl Store {
    /// Creates a token for `role`, valid until `expires_at` if given; returns its id and the
    /// secret (only the secret's hash is stored).
    pub async fn create_token(
        &self,
        role: Role,
        label: Option<&str>,
        expires_at: Option<&str>,
    ) -> Result<(String, String)> {
        on!(self, p => {
        let secret = format!(
            "tc_{}{}",
            uuid::Uuid::new_v4().simple(),
            uuid::Uuid::new_v4().simple()
        );
        let id = new_id();
        sqlx::query(
            "INSERT INTO tokens (id, hash, role, label, expires_at) VALUES ($1, $2, $3, $4, $5)",
        )
        .bind(&id)
        .bind(hash_token(&secret))
        .bind(role.as_str())
        .bind(label)
        .bind(expires_at)
        .execute(p)
        .await?;
        Ok((id, secret))
        })
    }

    /// The token behind a secret, if it exists, is not revoked and has not expired. Its
    /// last-used time is refreshed at most once a minute (reads must not turn into writes).
    pub async fn authenticate(&self, secret: &str) -> Result<Option<Auth>> {
        on!(self, p => {
        let row = sqlx::query(
            "SELECT id, role, last_used_at < strftime('%Y-%m-%dT%H:%M:%fZ', 'now', '-60 seconds') OR last_used_at IS NULL FROM tokens \
             WHERE hash = $1 AND revoked_at IS NULL AND (expires_at IS NULL OR expires_at > strftime('%Y-%m-%dT%H:%M:%fZ', 'now'))",
        )
        .bind(hash_token(secret))
        .fetch_optional(p)
        .await?;
        let Some(row) = row else { return Ok(None) };
        let (id, role, stale): (String, String, bool) = (row.get(0), row.get(1), row.get(2));
        if stale {
            // Best effort: a full disk must not lock every reader out.
            if let Err(e) = sqlx::query("UPDATE tokens SET last_used_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = $1").bind(&id).execute(p).await {
                tracing::warn!(error = %e, "could not record a token's last use");
            }
        }
        Ok(role.parse().ok().map(|role| Auth { token_id: id, role }))
        })
    }

    /// Every token, oldest first (without secrets).
    pub async fn tokens(&self) -> Result<Vec<TokenRow>> {
        on!(self, p => {
        Ok(sqlx::query_as::<_, TokenRow>("SELECT id, role, label, created_at, expires_at, revoked_at, last_used_at FROM tokens ORDER BY created_at, id").fetch_all(p).await?)
        })
    }

    /// Revokes a token at once; `false` when there is no such live token.
    pub async fn revoke_token(&self, id: &str) -> Result<bool> {
        on!(self, p => {
        let r = sqlx::query("UPDATE tokens SET revoked_at = strftime('%Y-%m-%dT%H:%M:%fZ', 'now') WHERE id = $1 AND revoked_at IS NULL").bind(id).execute(p).await?;
        Ok(r.rows_affected() == 1)
        })
    }
}

#[cfg(test)]
mod tests {
    use super::super::tests::stores;
    use super::super::{expiry_from, timestamp};
    use super::*;

    #[tokio::test]
    async fn a_token_authenticates_until_revoked() {
        for f in stores().await {
            let s = &f.store;
            let (id, secret) = s
                .create_token(Role::Submit, Some("field crew"), None)
                .await
                .unwrap();
            assert!(secret.starts_with("tc_") && secret.len() == 67);
            let auth = s
                .authenticate(&secret)
                .await
                .unwrap()
                .expect("a live token");
            assert_eq!(
                (auth.token_id.as_str(), auth.role),
                (id.as_str(), Role::Submit),
                "{}",
                s.backend()
            );
            assert!(s.authenticate("tc_wrong").await.unwrap().is_none());
            let listed = s.tokens().await.unwrap();
            assert_eq!(listed.len(), 1);
            assert_eq!(
                (listed[0].role.as_str(), listed[0].label.as_deref()),
                ("submit", Some("field crew"))
            );
            assert!(
                listed[0].last_used_at.is_some(),
                "{}: use recorded",
                s.backend()
            );
            assert!(s.revoke_token(&id).await.unwrap());
            assert!(
                !s.revoke_token(&id).await.unwrap(),
                "{}: revoked once",
                s.backend()
            );
            assert!(s.authenticate(&secret).await.unwrap().is_none());
            assert!(s.tokens().await.unwrap()[0].revoked_at.is_some());
        }
    }

    #[tokio::test]
    async fn an_expired_token_is_refused() {
        for f in stores().await {
            let s = &f.store;
            let past = timestamp(std::time::SystemTime::now() - std::time::Duration::from_secs(60));
            let (_, old) = s
                .create_token(Role::Admin, None, Some(&past))
                .await
                .unwrap();
            assert!(
                s.authenticate(&old).await.unwrap().is_none(),
                "{}",
                s.backend()
            );
            let later = expiry_from("1d").unwrap();
            let (_, live) = s
                .create_token(Role::Read, None, Some(&later))
                .await
                .unwrap();
            assert_eq!(
                s.authenticate(&live).await.unwrap().unwrap().role,
                Role::Read,
                "{}",
                s.backend()
            );
        }
    }

    #[test]
    fn roles_parse_their_names_in_order() {
        for r in [Role::Read, Role::Submit, Role::Admin] {
            assert_eq!(r.as_str().parse::<Role>().unwrap(), r);
        }
        assert!("root".parse::<Role>().is_err());
        assert!(Role::Read < Role::Submit && Role::Submit < Role::Admin);
        assert_eq!(hash_token("a").len(), 64);
        assert_ne!(hash_token("a"), hash_token("b"));
    }
}
