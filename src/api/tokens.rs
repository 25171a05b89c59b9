//! Token lifecycle and the audit trail (admin only).
use axum::Json;
use axum::extract::{Path, Query, State};
use axum::http::StatusCode;
use serde::{Deserialize, Serialize};
use utoipa::{IntoParams, ToSchema};

use super::AppState;
use super::auth::Caller;
use super::error::{ApiError, ApiResult};
use crate::store::{AuditRow, Role, TokenRow, expiry_from};

/// A token to create.
#[derive(Deserialize, ToSchema)]
#[serde(deny_unknown_fields)]
pub struct TokenRequest {
    /// `read`, `submit` or `admin`.
    #[schema(value_type = crate::store::Role)]
    pub role: String,
    pub label: Option<String>,
    /// Lifetime (`30d`, `12h`, `90m`) or an expiry date (`2027-01-31`, RFC 3339); none = no expiry.
    #[schema(min_length = 1)]
    pub expires: Option<String>,
}

/// A created token: the secret is shown this once.
#[derive(Serialize, ToSchema)]
pub struct TokenCreated {
    pub id: String,
    pub token: String,
    pub role: String,
    pub expires_at: Option<String>,
}

#[derive(Deserialize, IntoParams)]
pub struct Page {
    pub limit: Option<i64>,
    pub offset: Option<i64>,
}

/// Every token (never a secret), with its last use.
#[utoipa::path(get, path = "/v1/tokens", tag = "admin", responses((status = 200, body = Vec<TokenRow>, description = "tokens (never their secrets)"), (status = 403, description = "needs admin")))]
pub async fn list(State(st): State<AppState>, caller: Caller) -> ApiResult<Json<Vec<TokenRow>>> {
    caller.need(Role::Admin)?;
    Ok(Json(st.store.tokens().await?))
}

/// Creates a token.
#[utoipa::path(post, path = "/v1/tokens", tag = "admin", operation_id = "create_token", request_body = TokenRequest, responses((status = 201, body = TokenCreated, description = "created; the secret is shown this once"), (status = 403, description = "needs admin"), (status = 422, description = "bad role or expiry")))]
pub async fn create(
    State(st): State<AppState>,
    caller: Caller,
    body: axum::body::Bytes,
) -> ApiResult<(StatusCode, Json<TokenCreated>)> {
    caller.need(Role::Admin)?;
    let req: TokenRequest = serde_json::from_slice(&body)
        .map_err(|e| ApiError::unprocessable(format!("token request: {e}")))?;
    let role: Role = req.role.parse()?;
    let expires_at = req.expires.as_deref().map(expiry_from).transpose()?;
    let (id, token) = st
        .store
        .create_token(role, req.label.as_deref(), expires_at.as_deref())
        .await?;
    st.store
        .audit(
            Some(&caller.token_id),
            "token.create",
            &id,
            Some(role.as_str()),
        )
        .await?;
    Ok((
        StatusCode::CREATED,
        Json(TokenCreated {
            id,
            token,
            role: role.as_str().into(),
            expires_at,
        }),
    ))
}

/// Revokes a token at once.
#[utoipa::path(delete, path = "/v1/tokens/{id}", tag = "admin", responses((status = 204, description = "revoked"), (status = 404, description = "no such live token")))]
pub async fn revoke(
    State(st): State<AppState>,
    caller: Caller,
    Path(id): Path<String>,
) -> ApiResult<StatusCode> {
    caller.need(Role::Admin)?;
    if !st.store.revoke_token(&id).await? {
        return Err(ApiError::not_found("live token"));
    }
    st.store
        .audit(Some(&caller.token_id), "token.revoke", &id, None)
        .await?;
    Ok(StatusCode::NO_CONTENT)
}

/// Who did what, newest first.
#[utoipa::path(get, path = "/v1/audit", tag = "admin", params(Page), responses((status = 200, body = Vec<AuditRow>, description = "audit entries, newest first"), (status = 403, description = "needs admin")))]
pub async fn audit(
    State(st): State<AppState>,
    caller: Caller,
    Query(q): Query<Page>,
) -> ApiResult<Json<Vec<AuditRow>>> {
    caller.need(Role::Admin)?;
    Ok(Json(
        st.store
            .audit_log(
                q.limit.unwrap_or(100).clamp(1, 1000),
                q.offset.unwrap_or(0).max(0),
            )
            .await?,
    ))
}
