//! Why a request is refused: the status a client sees and the text beside it.

use lmoe_model::ModelError;
use lmoe_schema::{Status, WireError};

/// A refusal: the response's status and its message.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Refusal {
    pub status: Status,
    pub message: String,
}

impl Refusal {
    pub fn new(status: Status, message: impl Into<String>) -> Self {
        Self { status, message: message.into() }
    }
}

/// A model error as a client sees it: bad input is the client's, a non-finite output the
/// model's, anything else the server's.
impl From<ModelError> for Refusal {
    fn from(e: ModelError) -> Self {
        let status = match &e {
            ModelError::Instruction(_) => Status::BadInstruction,
            ModelError::Proprio(_) => Status::BadProprio,
            ModelError::Frame(_) => Status::BadFrame,
            ModelError::Noise(_) | ModelError::Prefix(_) => Status::BadRequest,
            ModelError::NonFinite(_) => Status::ModelFailure,
            _ => Status::Internal,
        };
        Self::new(status, e.to_string())
    }
}

/// A request that fails its wire checks.
impl From<WireError> for Refusal {
    fn from(e: WireError) -> Self {
        Self::new(e.status(), e.to_string())
    }
}

impl std::fmt::Display for Refusal {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.status.name(), self.message)
    }
}
