//! Bearer tokens with roles: read < submit < admin.
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum::http::StatusCode;

use super::error::ApiError;
use super::AppState;
use crate::store::Role;

pub struct Caller(pub Role);

impl Caller {
    pub fn need(&self, role: Role) -> Result<(), ApiError> {
        if self.0 >= role {
            Ok(())
        } else {
            Err(ApiError::new(StatusCode::FORBIDDEN, "forbidden", format!("this needs the {} role; the token has {}", role.as_str(), self.0.as_str())))
        }
    }
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Caller, ApiError> {
        let unauthorized = |m: &str| ApiError::new(StatusCode::UNAUTHORIZED, "unauthorized", m);
        let header = parts.headers.get(axum::http::header::AUTHORIZATION).ok_or_else(|| unauthorized("missing bearer token"))?;
        let token = header.to_str().ok().and_then(|h| h.strip_prefix("Bearer ")).map(str::trim).ok_or_else(|| unauthorized("Authorization must be `Bearer <token>`"))?;
        match state.store.role_of(token).await? {
            Some(role) => Ok(Caller(role)),
            None => Err(unauthorized("unknown token")),
        }
    }
}
