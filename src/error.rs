//! The service's error: the core's ([`CoreError`]), or the database's. The binary edge converts
//! it to `anyhow`; the API maps it to HTTP (`api::error`).
use thiserror::Error;

pub use tlscarbon_core::error::Error as CoreError;

/// Every failure the service reports: what the core reports, plus the database.
#[derive(Debug, Error)]
pub enum Error {
    /// A failure of the core (input, stage, file, cancellation, full disk, internal).
    #[error(transparent)]
    Core(#[from] CoreError),
    /// The database failed (a full database is [`CoreError::StorageFull`] instead).
    #[error("database: {0}")]
    Db(sqlx::Error),
}

/// The service's result type.
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// A [`CoreError::Invalid`] with this message.
    pub(crate) fn invalid(msg: impl Into<String>) -> Self {
        Error::Core(CoreError::invalid(msg))
    }
    /// A [`CoreError::Internal`] with this message.
    pub(crate) fn internal(msg: impl Into<String>) -> Self {
        Error::Core(CoreError::internal(msg))
    }
    /// A [`CoreError::Stage`] of `stage` with this reason.
    pub fn stage(stage: &'static str, reason: impl Into<String>) -> Self {
        Error::Core(CoreError::stage(stage, reason))
    }
    /// The core error inside, if it is one.
    pub fn core(&self) -> Option<&CoreError> {
        match self {
            Error::Core(e) => Some(e),
            Error::Db(_) => None,
        }
    }
}

/// The errors the core converts with `?` convert here too, through the core's rules (a full
/// disk is `StorageFull`).
macro_rules! through_core {
    ($($t:ty),*) => {$(
        impl From<$t> for Error {
            fn from(e: $t) -> Error {
                Error::Core(CoreError::from(e))
            }
        }
    )*};
}
through_core!(std::io::Error, las::Error, csv::Error, serde_json::Error);

impl From<sqlx::Error> for Error {
    fn from(e: sqlx::Error) -> Error {
        // SQLITE_FULL (13): "database or disk is full"; PostgreSQL's disk_full (53100).
        if let sqlx::Error::Database(d) = &e
            && matches!(d.code().as_deref(), Some("13" | "53100"))
        {
            return Error::Core(CoreError::StorageFull(d.message().to_string()));
        }
        if let sqlx::Error::Io(io) = &e
            && io.kind() == std::io::ErrorKind::StorageFull
        {
            return Error::Core(CoreError::StorageFull(io.to_string()));
        }
        Error::Db(e)
    }
}
