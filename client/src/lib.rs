//! lmoe's transport over iceoryx2 shared memory. It moves frames, requests and action
//! chunks between processes and knows nothing of tensors or models.
//!
//! - [`CameraPublisher`]: a camera driver fills a loaned shared-memory frame in place.
//! - [`PolicyClient`]: a robot driver asks for action chunks with a deadline.
//! - [`ControlClient`]: swap checkpoints and read the server's status.
//! - [`server::ServerPorts`]: the policy server's side of all of it.
//!
//! Peers find each other by namespace ([`Peer::new`]); only processes of the same Unix
//! user can connect (iceoryx2 creates its shared memory owner-only).

pub mod camera;
pub mod clock;
pub mod control;
pub mod error;
pub mod exec;
pub mod janitor;
pub mod policy;
pub mod ports;
pub mod server;
pub mod wait;

pub use camera::{CameraPublisher, FrameGeometry, FrameLoan, Published};
pub use clock::monotonic_ns;
pub use control::{ControlClient, SwapOutcome};
pub use error::{ClientError, Result};
pub use policy::{ActQuery, PolicyClient, Reply, RtcQuery};
pub use ports::Peer;
pub use wait::WaitMode;
