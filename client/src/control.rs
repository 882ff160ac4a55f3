//! Control clients: `lmoe swap` and `lmoe status`.

use std::cell::RefCell;
use std::time::{Duration, Instant};

use iceoryx2::port::client::Client;
use iceoryx2::port::listener::ListenerWaitError;
use iceoryx2::prelude::*;
use lmoe_schema::services::WAKE_CONTROL;
use lmoe_schema::{ControlOp, ControlRequest, ControlResponse, Status};

use crate::clock::monotonic_ns;
use crate::error::{ClientError, IpcContext, Result};
use crate::policy::DEAD_SERVER_CHECK;
use crate::ports::{create_port, ClientWakeups, ControlService, Peer};

/// Talks to the server's control service.
pub struct ControlClient<'p> {
    peer: &'p Peer,
    /// Opened on first use: the server creates the services, a client only opens them.
    conn: RefCell<Option<Conn>>,
}

struct Conn {
    _service: ControlService,
    client: Client<ipc::Service, ControlRequest, (), ControlResponse, ()>,
    wakeups: ClientWakeups,
}

/// The answers to one swap.
#[derive(Debug, Clone)]
pub struct SwapOutcome {
    /// `Accepted` with the ticket, or why the swap was refused at once.
    pub first: Box<ControlResponse>,
    /// The final answer when waited for and the swap was accepted.
    pub last: Option<Box<ControlResponse>>,
}

impl<'p> ControlClient<'p> {
    /// A client of the namespace's control service; it connects on first use, once a
    /// server has created the services.
    pub fn new(peer: &'p Peer) -> Result<Self> {
        Ok(Self { peer, conn: RefCell::new(None) })
    }

    fn connected(&self) -> Result<std::cell::Ref<'_, Conn>> {
        if self.conn.borrow().is_none() {
            let service = self.peer.control()?;
            let client = create_port(self.peer, "creating the control client", || service.client_builder().create())?;
            let wakeups = ClientWakeups::open(self.peer, "control", WAKE_CONTROL)?;
            *self.conn.borrow_mut() = Some(Conn { _service: service, client, wakeups });
        }
        Ok(std::cell::Ref::map(self.conn.borrow(), |c| c.as_ref().expect("connected above")))
    }

    /// Send a raw request and collect up to `want` responses (stopping at a final one).
    /// A server that dies meanwhile ends the call with [`ClientError::ServerGone`] within
    /// about 200 ms, not at the timeout.
    pub fn call_raw(&self, req: ControlRequest, want: usize, timeout: Duration) -> Result<Vec<Box<ControlResponse>>> {
        let conn = self.connected()?;
        let pending = conn.client.send_copy(req).ipc("sending a control request")?;
        if pending.number_of_server_connections() == 0 {
            self.peer.cleanup_dead_nodes();
            return Err(ClientError::NoServer { what: "control request", namespace: self.peer.namespace.clone() });
        }
        conn.wakeups.wake_server()?;
        let end = Instant::now() + timeout;
        let mut last_cleanup = Instant::now();
        let mut out = Vec::new();
        loop {
            let connected = pending.is_connected();
            while let Some(r) = pending.receive().ipc("receiving a control response")? {
                let resp = Box::new(*r.payload());
                resp.validate().map_err(|source| ClientError::Wire { what: "control response", source })?;
                let done = resp.final_response == 1;
                out.push(resp);
                if done || out.len() >= want {
                    return Ok(out);
                }
            }
            if !connected {
                return Err(ClientError::ServerGone {
                    what: "control request",
                    namespace: self.peer.namespace.clone(),
                });
            }
            let now = Instant::now();
            if now >= end {
                self.peer.cleanup_dead_nodes();
                return Err(ClientError::Timeout { what: "control request", after: timeout });
            }
            if last_cleanup.elapsed() >= DEAD_SERVER_CHECK {
                last_cleanup = now;
                self.peer.cleanup_dead_nodes();
            }
            match conn.wakeups.listener.timed_wait(|_| {}, (end - now).min(DEAD_SERVER_CHECK)) {
                Ok(_) | Err(ListenerWaitError::InterruptSignal) => {}
                Err(e) => return Err(ClientError::ipc("waiting for control", e)),
            }
        }
    }

    /// Live checkpoint, load history and counters.
    pub fn status(&self, timeout: Duration) -> Result<Box<ControlResponse>> {
        let req = ControlRequest::new(ControlOp::Status, monotonic_ns(), "")
            .map_err(|source| ClientError::Wire { what: "status request", source })?;
        let mut r = self.call_raw(req, 1, timeout)?;
        Ok(r.remove(0))
    }

    /// Ask the server to load `path` and switch its default head set to it. With `wait`,
    /// also wait (up to `timeout` in all) for the load's final answer.
    pub fn swap(&self, path: &str, wait: bool, timeout: Duration) -> Result<SwapOutcome> {
        self.swap_heads("", path, wait, timeout)
    }

    /// [`swap`](Self::swap) for the head set `heads` (`""`: the default one); the other
    /// head sets keep serving throughout.
    pub fn swap_heads(&self, heads: &str, path: &str, wait: bool, timeout: Duration) -> Result<SwapOutcome> {
        let wire = |source| ClientError::Wire { what: "swap request", source };
        let mut req = ControlRequest::new(ControlOp::Swap, monotonic_ns(), path).map_err(wire)?;
        req.set_heads(heads).map_err(wire)?;
        let mut r = self.call_raw(req, if wait { 2 } else { 1 }, timeout)?;
        let first = r.remove(0);
        let last = r.pop();
        if wait && first.status() == Some(Status::Accepted) && last.is_none() {
            return Err(ClientError::Timeout { what: "swap", after: timeout });
        }
        Ok(SwapOutcome { first, last })
    }
}
