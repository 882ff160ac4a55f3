//! Nodes and services of a namespace, opened with the contract's settings
//! (`lmoe_schema::services`). Every role opens services the same way, so whichever process
//! starts first creates them and the others attach.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use lmoe_schema::services as svc;
use lmoe_schema::{ActRequest, ActionChunk, ControlRequest, ControlResponse, FrameHeader, ServiceNames};

use crate::error::{ClientError, IpcContext, Result};

pub type FrameService = publish_subscribe::PortFactory<ipc::Service, [u8], FrameHeader>;
pub type ActService = request_response::PortFactory<ipc::Service, ActRequest, (), ActionChunk, ()>;
pub type ControlService = request_response::PortFactory<ipc::Service, ControlRequest, (), ControlResponse, ()>;
pub type EventService = event::PortFactory<ipc::Service>;
pub type IpcNode = Node<ipc::Service>;
pub type IpcListener = Listener<ipc::Service>;
pub type IpcNotifier = Notifier<ipc::Service>;

/// A node of this process in a namespace, with the service names resolved.
///
/// Signal handling is left to the application (`SignalHandlingMode::Disabled`), so a
/// Ctrl-C handler of the binary sees the signal, not iceoryx2.
pub struct Peer {
    pub node: IpcNode,
    pub names: ServiceNames,
    pub namespace: String,
}

impl Peer {
    /// Create a node named `role` (for `iox2 node list` and dead-node reports).
    pub fn new(namespace: &str, role: &str) -> Result<Self> {
        let names = ServiceNames::new(namespace).map_err(|source| ClientError::Wire { what: "namespace", source })?;
        let name = NodeName::new(&format!("{namespace}:{role}")).ipc("node name")?;
        let node = NodeBuilder::new()
            .name(&name)
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .ipc("creating iceoryx2 node")?;
        Ok(Self { node, names, namespace: namespace.to_string() })
    }

    fn service_name(&self, s: &str) -> Result<ServiceName> {
        ServiceName::new(s).ipc("service name")
    }

    /// The frame stream: `[u8]` payloads under a `FrameHeader`.
    pub fn frames(&self) -> Result<FrameService> {
        self.node
            .service_builder(&self.service_name(&self.names.frames)?)
            .publish_subscribe::<[u8]>()
            .user_header::<FrameHeader>()
            .enable_safe_overflow(true)
            .subscriber_max_buffer_size(svc::FRAME_SUBSCRIBER_BUFFER)
            .subscriber_max_borrowed_samples(svc::FRAME_SUBSCRIBER_BORROWED)
            .history_size(0)
            .max_subscribers(svc::FRAME_MAX_SUBSCRIBERS)
            .max_publishers(svc::FRAME_MAX_PUBLISHERS)
            .max_nodes(svc::MAX_NODES)
            .open_or_create()
            .ipc("opening the frame service")
    }

    pub fn act(&self) -> Result<ActService> {
        self.node
            .service_builder(&self.service_name(&self.names.act)?)
            .request_response::<ActRequest, ActionChunk>()
            .max_clients(svc::ACT_MAX_CLIENTS)
            .max_servers(1)
            .max_active_requests_per_client(svc::ACT_MAX_ACTIVE_PER_CLIENT)
            .max_nodes(svc::MAX_NODES)
            .open_or_create()
            .ipc("opening the act service")
    }

    pub fn control(&self) -> Result<ControlService> {
        self.node
            .service_builder(&self.service_name(&self.names.control)?)
            .request_response::<ControlRequest, ControlResponse>()
            .max_clients(svc::CONTROL_MAX_CLIENTS)
            .max_servers(1)
            .max_active_requests_per_client(2)
            .max_response_buffer_size(4)
            .max_nodes(svc::MAX_NODES)
            .open_or_create()
            .ipc("opening the control service")
    }

    fn event(&self, name: &str, what: &str) -> Result<EventService> {
        self.node
            .service_builder(&self.service_name(name)?)
            .event()
            .event_id_max_value(svc::WAKE_MAX_EVENT_ID)
            .max_nodes(svc::MAX_NODES)
            .max_listeners(svc::MAX_NODES)
            .max_notifiers(svc::MAX_NODES)
            .open_or_create()
            .ipc(what)
    }

    /// The server's wake-up event.
    pub fn server_wake(&self) -> Result<EventService> {
        self.event(&self.names.server_wake, "opening the server wake-up event")
    }

    /// The clients' wake-up event (responses are ready).
    pub fn client_wake(&self) -> Result<EventService> {
        self.event(&self.names.client_wake, "opening the client wake-up event")
    }

    /// Remove the resources of dead nodes (processes killed without clean-up). Returns how
    /// many were removed.
    pub fn cleanup_dead_nodes(&self) -> u64 {
        self.node.try_cleanup_dead_nodes().cleanups
    }
}

/// A client's two wake-up events: it notifies the server with `id` on one and sleeps on
/// the other until the server answers (request-response ports cannot join a WaitSet).
pub(crate) struct ClientWakeups {
    _services: (EventService, EventService),
    id: usize,
    notifier: IpcNotifier,
    /// Woken by the server after it answers any client.
    pub(crate) listener: IpcListener,
}

impl ClientWakeups {
    /// `what` names the client in errors ("act", "control").
    pub(crate) fn open(peer: &Peer, what: &str, id: usize) -> Result<Self> {
        let sw = peer.server_wake()?;
        let cw = peer.client_wake()?;
        let notifier = sw.notifier_builder().create().ipc(&format!("creating the {what} notifier"))?;
        let listener = cw.listener_builder().create().ipc(&format!("creating the {what} listener"))?;
        Ok(Self { _services: (sw, cw), id, notifier, listener })
    }

    /// Wake the server.
    pub(crate) fn wake_server(&self) -> Result<()> {
        notify(&self.notifier, self.id)
    }
}

/// Notify `id` on an event (with no listener yet, nobody is woken: not an error).
pub(crate) fn notify(n: &IpcNotifier, id: usize) -> Result<()> {
    n.notify_with_custom_event_id(EventId::new(id)).map(|_| ()).ipc("notifying")
}
