//! Library error type. The binary edge converts these to `anyhow`; the API maps them to HTTP.
use thiserror::Error;

#[derive(Debug, Error)]
pub enum Error {
    #[error("point cloud format: {0}")]
    Format(String),
    #[error("invalid input: {0}")]
    Invalid(String),
    #[error("pipeline stage {stage}: {reason}")]
    Stage { stage: &'static str, reason: String },
    #[error("cancelled")]
    Cancelled,
    #[error("io: {0}")]
    Io(#[from] std::io::Error),
    #[error("las: {0}")]
    Las(#[from] las::Error),
    #[error("csv: {0}")]
    Csv(#[from] csv::Error),
    #[error("json: {0}")]
    Json(#[from] serde_json::Error),
    #[error("database: {0}")]
    Db(#[from] sqlx::Error),
}

pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    pub fn invalid(msg: impl Into<String>) -> Self {
        Error::Invalid(msg.into())
    }
    pub fn stage(stage: &'static str, reason: impl Into<String>) -> Self {
        Error::Stage { stage, reason: reason.into() }
    }
}
