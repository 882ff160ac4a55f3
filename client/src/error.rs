//! The one error type of `lmoe-client`.

use std::time::Duration;

use lmoe_schema::{Status, WireError};

/// Transport errors, each with the operation that failed.
#[derive(Debug, thiserror::Error)]
pub enum ClientError {
    /// An iceoryx2 call failed; `op` says which (creating a node, opening a service, ...).
    #[error("{op}: {detail}")]
    Ipc { op: String, detail: String },
    /// A message broke the wire contract.
    #[error("{what}: {source}")]
    Wire {
        what: &'static str,
        #[source]
        source: WireError,
    },
    /// No response within the deadline (the server may be busy, stopped or dead).
    #[error("{what}: no response within {after:?}")]
    Timeout { what: &'static str, after: Duration },
    /// No server is connected to the service.
    #[error("{what}: no policy server is running in namespace '{namespace}'")]
    NoServer { what: &'static str, namespace: String },
    /// The service exists with other message types: its server speaks another protocol
    /// version (every version changes a type's size).
    #[error(
        "{what}: the server in namespace '{namespace}' speaks another protocol version than this client's {} ({detail})",
        lmoe_schema::PROTOCOL_VERSION
    )]
    OtherProtocol { what: String, namespace: String, detail: String },
    /// The server went away (stopped, or killed and cleaned up) before answering.
    #[error("{what}: the policy server in namespace '{namespace}' went away before answering")]
    ServerGone { what: &'static str, namespace: String },
    /// The server answered with an error status.
    #[error("server answered {}: {message}", status.name())]
    Rejected { status: Status, message: String },
    /// A frame does not fit the publisher's buffer.
    #[error("frame of {got} bytes is larger than the camera's buffer of {max} bytes")]
    FrameTooLarge { got: usize, max: usize },
}

pub type Result<T, E = ClientError> = std::result::Result<T, E>;

impl ClientError {
    pub(crate) fn ipc(op: impl Into<String>, e: impl std::fmt::Debug) -> Self {
        Self::Ipc { op: op.into(), detail: format!("{e:?}") }
    }
}

/// Attach an operation to an iceoryx2 result.
pub(crate) trait IpcContext<T> {
    fn ipc(self, op: &str) -> Result<T>;
}

impl<T, E: std::fmt::Debug> IpcContext<T> for std::result::Result<T, E> {
    fn ipc(self, op: &str) -> Result<T> {
        self.map_err(|e| ClientError::ipc(op, e))
    }
}
