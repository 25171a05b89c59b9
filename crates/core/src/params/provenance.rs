//! What produced a result: the resolved parameters, their SHA-256 and the software version.
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::Params;

/// The software version recorded with every result.
pub const VERSION: &str = env!("CARGO_PKG_VERSION");

/// What produced a result: enough to reproduce it.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[cfg_attr(feature = "openapi", derive(utoipa::ToSchema))]
pub struct Provenance {
    pub software: String,
    pub version: String,
    /// SHA-256 of the canonical JSON of `params`.
    pub params_sha256: String,
    pub params: Params,
}

impl Provenance {
    pub fn new(params: &Params) -> Provenance {
        // Params holds plain numbers, strings and maps with string keys: serialising cannot fail.
        let json = serde_json::to_vec(params)
            .unwrap_or_else(|e| format!("unserialisable params: {e}").into_bytes());
        Provenance {
            software: "tlscarbon".into(),
            version: VERSION.into(),
            params_sha256: hex::encode(Sha256::digest(&json)),
            params: params.clone(),
        }
    }
}
