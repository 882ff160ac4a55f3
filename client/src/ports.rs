//! Nodes and services of a namespace. The policy server creates every service with the
//! contract's settings (`lmoe_schema::services`); every other peer opens them, asking for
//! no settings, and gets [`ClientError::NoServer`] until they exist.

use iceoryx2::port::listener::Listener;
use iceoryx2::port::notifier::Notifier;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use lmoe_schema::services as svc;
use lmoe_schema::{
    ActRequest, ActRequestRtc, ActionChunk, ActionChunkRtc, ControlRequest, ControlResponse, FrameHeader, ServiceNames,
};

use std::fmt::Debug;

use crate::error::{ClientError, IpcContext, Result};

pub type FrameService = publish_subscribe::PortFactory<ipc::Service, [u8], FrameHeader>;
pub type ActService = request_response::PortFactory<ipc::Service, ActRequest, (), ActionChunk, ()>;
pub type ActRtcService = request_response::PortFactory<ipc::Service, ActRequestRtc, (), ActionChunkRtc, ()>;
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
    /// Dead nodes the process's janitor had removed at this peer's last look.
    cleaned_seen: std::cell::Cell<u64>,
}

impl Peer {
    /// Create a node named `role` (for `iox2 node list` and dead-node reports).
    pub fn new(namespace: &str, role: &str) -> Result<Self> {
        let names = ServiceNames::new(namespace).map_err(|source| ClientError::Wire { what: "namespace", source })?;
        let name = NodeName::new(&format!("{namespace}:{role}")).ipc("node name")?;
        let node = NodeBuilder::new()
            .name(&name)
            // No implicit dead-node clean-up (it can hang in iceoryx2 0.10): see `janitor`.
            .config(crate::janitor::node_config())
            .signal_handling_mode(SignalHandlingMode::Disabled)
            .create::<ipc::Service>()
            .ipc("creating iceoryx2 node")?;
        Ok(Self { node, names, namespace: namespace.to_string(), cleaned_seen: std::cell::Cell::new(0) })
    }

    fn service_name(&self, s: &str) -> Result<ServiceName> {
        ServiceName::new(s).ipc("service name")
    }

    fn builder(&self, name: &str) -> Result<iceoryx2::service::builder::Builder<ipc::Service>> {
        Ok(self.node.service_builder(&self.service_name(name)?))
    }

    /// The default camera's frame stream (`[u8]` payloads under a `FrameHeader`), opened
    /// as a client: no settings are requested, only the types must match.
    pub fn frames(&self) -> Result<FrameService> {
        self.camera_frames("")
    }

    /// The frame stream of `camera` (`NS/frames/<camera>`; `""`: the default one), opened as
    /// a client. A camera the server does not follow has no stream: `NoServer`.
    pub fn camera_frames(&self, camera: &str) -> Result<FrameService> {
        let name = self.names.camera_frames(camera).map_err(|source| ClientError::Wire { what: "camera", source })?;
        let b = self.builder(&name)?.publish_subscribe::<[u8]>().user_header::<FrameHeader>();
        b.open().map_err(|e| open_error(&name, &self.namespace, e))
    }

    /// Create (or adopt) the frame stream of `camera` with the contract's settings, as the
    /// server does for each camera it follows; differing settings go to `differences`.
    pub fn create_camera_frames(&self, camera: &str, differences: &mut Vec<String>) -> Result<FrameService> {
        let name = self.names.camera_frames(camera).map_err(|source| ClientError::Wire { what: "camera", source })?;
        create_or_adopt(
            &name,
            || {
                Ok(self
                    .builder(&name)?
                    .publish_subscribe::<[u8]>()
                    .user_header::<FrameHeader>()
                    .enable_safe_overflow(true)
                    .subscriber_max_buffer_size(svc::FRAME_SUBSCRIBER_BUFFER)
                    .subscriber_max_borrowed_samples(svc::FRAME_SUBSCRIBER_BORROWED)
                    .history_size(svc::FRAME_HISTORY)
                    .max_subscribers(svc::FRAME_MAX_SUBSCRIBERS)
                    .max_publishers(svc::FRAME_MAX_PUBLISHERS)
                    .max_nodes(svc::MAX_NODES)
                    .create())
            },
            || self.camera_frames(camera),
            |s: &FrameService| {
                let c = s.static_config();
                vec![
                    ("safe overflow", c.has_safe_overflow() as usize, 1),
                    ("subscriber_max_buffer_size", c.subscriber_max_buffer_size(), svc::FRAME_SUBSCRIBER_BUFFER),
                    (
                        "subscriber_max_borrowed_samples",
                        c.subscriber_max_borrowed_samples(),
                        svc::FRAME_SUBSCRIBER_BORROWED,
                    ),
                    ("history_size", c.history_size(), svc::FRAME_HISTORY),
                    ("max_subscribers", c.max_subscribers(), svc::FRAME_MAX_SUBSCRIBERS),
                    ("max_publishers", c.max_publishers(), svc::FRAME_MAX_PUBLISHERS),
                    ("max_nodes", c.max_nodes(), svc::MAX_NODES),
                ]
            },
            differences,
        )
    }

    pub fn act(&self) -> Result<ActService> {
        self.open_act(&self.names.act)
    }

    /// `NS/act_rtc`: act requests with real-time chunking's prefix.
    pub fn act_rtc(&self) -> Result<ActRtcService> {
        self.open_act(&self.names.act_rtc)
    }

    fn open_act<Req: Debug + ZeroCopySend, Resp: Debug + ZeroCopySend>(
        &self,
        name: &str,
    ) -> Result<request_response::PortFactory<ipc::Service, Req, (), Resp, ()>> {
        let b = self.builder(name)?.request_response::<Req, Resp>();
        b.open().map_err(|e| open_error(name, &self.namespace, e))
    }

    /// Create (or adopt) an act-like service with the contract's `NS/act` settings.
    fn create_act<Req: Debug + ZeroCopySend, Resp: Debug + ZeroCopySend>(
        &self,
        name: &str,
        differences: &mut Vec<String>,
    ) -> Result<request_response::PortFactory<ipc::Service, Req, (), Resp, ()>> {
        create_or_adopt(
            name,
            || {
                Ok(self
                    .builder(name)?
                    .request_response::<Req, Resp>()
                    .max_clients(svc::ACT_MAX_CLIENTS)
                    .max_servers(svc::MAX_SERVERS)
                    .max_active_requests_per_client(svc::ACT_MAX_ACTIVE_PER_CLIENT)
                    .max_nodes(svc::MAX_NODES)
                    .create())
            },
            || self.open_act(name),
            |s: &request_response::PortFactory<ipc::Service, Req, (), Resp, ()>| {
                let c = s.static_config();
                vec![
                    ("max_clients", c.max_clients(), svc::ACT_MAX_CLIENTS),
                    ("max_servers", c.max_servers(), svc::MAX_SERVERS),
                    (
                        "max_active_requests_per_client",
                        c.max_active_requests_per_client(),
                        svc::ACT_MAX_ACTIVE_PER_CLIENT,
                    ),
                    ("max_nodes", c.max_nodes(), svc::MAX_NODES),
                ]
            },
            differences,
        )
    }

    pub fn control(&self) -> Result<ControlService> {
        let b = self.builder(&self.names.control)?.request_response::<ControlRequest, ControlResponse>();
        b.open().map_err(|e| open_error(&self.names.control, &self.namespace, e))
    }

    fn event(&self, name: &str) -> Result<EventService> {
        self.builder(name)?.event().open().map_err(|e| open_error(name, &self.namespace, e))
    }

    /// The server's wake-up event, opened as a client.
    pub fn server_wake(&self) -> Result<EventService> {
        self.event(&self.names.server_wake)
    }

    /// The clients' wake-up event (responses are ready), opened as a client.
    pub fn client_wake(&self) -> Result<EventService> {
        self.event(&self.names.client_wake)
    }

    /// Create every service of the namespace with the contract's settings, as the policy
    /// server does; a service that already exists (a restarted server's clients keep it, or
    /// a third party created it) is adopted, and each setting that differs from the contract
    /// is described in `Created::differences`.
    pub fn create_services(&self) -> Result<Created> {
        let mut differences = Vec::new();
        let n = &self.names;
        let frames = self.create_camera_frames("", &mut differences)?;
        let act = self.create_act(&n.act, &mut differences)?;
        let act_rtc = self.create_act(&n.act_rtc, &mut differences)?;
        let control = create_or_adopt(
            &n.control,
            || {
                Ok(self
                    .builder(&n.control)?
                    .request_response::<ControlRequest, ControlResponse>()
                    .max_clients(svc::CONTROL_MAX_CLIENTS)
                    .max_servers(svc::MAX_SERVERS)
                    .max_active_requests_per_client(svc::CONTROL_MAX_ACTIVE_PER_CLIENT)
                    .max_response_buffer_size(svc::CONTROL_RESPONSE_BUFFER)
                    .max_nodes(svc::MAX_NODES)
                    .create())
            },
            || self.control(),
            |s: &ControlService| {
                let c = s.static_config();
                vec![
                    ("max_clients", c.max_clients(), svc::CONTROL_MAX_CLIENTS),
                    ("max_servers", c.max_servers(), svc::MAX_SERVERS),
                    (
                        "max_active_requests_per_client",
                        c.max_active_requests_per_client(),
                        svc::CONTROL_MAX_ACTIVE_PER_CLIENT,
                    ),
                    ("max_response_buffer_size", c.max_response_buffer_size(), svc::CONTROL_RESPONSE_BUFFER),
                    ("max_nodes", c.max_nodes(), svc::MAX_NODES),
                ]
            },
            &mut differences,
        )?;
        let event = |name: &str, differences: &mut Vec<String>| {
            create_or_adopt(
                name,
                || {
                    Ok(self
                        .builder(name)?
                        .event()
                        .event_id_max_value(svc::WAKE_MAX_EVENT_ID)
                        .max_nodes(svc::MAX_NODES)
                        .max_listeners(svc::MAX_NODES)
                        .max_notifiers(svc::MAX_NODES)
                        .create())
                },
                || self.event(name),
                |s: &EventService| {
                    let c = s.static_config();
                    vec![
                        ("event_id_max_value", c.event_id_max_value(), svc::WAKE_MAX_EVENT_ID),
                        ("max_listeners", c.max_listeners(), svc::MAX_NODES),
                        ("max_notifiers", c.max_notifiers(), svc::MAX_NODES),
                        ("max_nodes", c.max_nodes(), svc::MAX_NODES),
                    ]
                },
                differences,
            )
        };
        let server_wake = event(&n.server_wake, &mut differences)?;
        let client_wake = event(&n.client_wake, &mut differences)?;
        Ok(Created { frames, act, act_rtc, control, server_wake, client_wake, differences })
    }

    /// Ask this process's janitor thread to remove the resources of dead nodes (processes
    /// killed without clean-up); never blocks. Returns how many it removed since this peer's
    /// last call. Scans take at most 5% of the process's time however many nodes the machine
    /// holds (see [`crate::janitor`]).
    pub fn cleanup_dead_nodes(&self) -> u64 {
        crate::janitor::request();
        let total = crate::janitor::cleaned();
        total - self.cleaned_seen.replace(total)
    }

    /// Like [`cleanup_dead_nodes`](Self::cleanup_dead_nodes), waiting up to `timeout` for a
    /// scan to finish (a server at start-up, before it creates its ports). Returns how many
    /// were removed, or `None` when no scan finished in time.
    pub fn cleanup_dead_nodes_now(&self, timeout: std::time::Duration) -> Option<u64> {
        let finished = crate::janitor::request_and_wait(timeout);
        let total = crate::janitor::cleaned();
        let n = total - self.cleaned_seen.replace(total);
        finished.then_some(n)
    }

    /// Dead nodes the last scan could not remove. iceoryx2 0.10 cannot remove a node whose
    /// process was killed while creating it; the remedy is to stop every iceoryx2 process of
    /// the user and delete `/tmp/iceoryx2` and `/dev/shm/iox2_*`.
    pub fn unremovable_dead_nodes(&self) -> u64 {
        crate::janitor::unremovable()
    }
}

/// The services of a namespace as its server created or adopted them.
pub struct Created {
    pub frames: FrameService,
    pub act: ActService,
    pub act_rtc: ActRtcService,
    pub control: ControlService,
    pub server_wake: EventService,
    pub client_wake: EventService,
    /// One line per setting of an adopted service that differs from the contract.
    pub differences: Vec<String>,
}

/// Why opening a service failed: absent means no server has created it yet.
fn open_error(service: &str, namespace: &str, e: impl std::fmt::Debug) -> ClientError {
    let detail = format!("{e:?}");
    if detail == "DoesNotExist" {
        ClientError::NoServer { what: "connecting", namespace: namespace.to_string() }
    } else if detail.contains("Incompatible") {
        ClientError::OtherProtocol { what: format!("opening {service}"), namespace: namespace.to_string(), detail }
    } else {
        ClientError::Ipc { op: format!("opening {service}"), detail }
    }
}

/// Create a service; when it exists already, open it and list how its settings differ from
/// the contract's. A creation under way elsewhere is waited for (up to 2 s).
fn create_or_adopt<S, E: std::fmt::Debug>(
    name: &str,
    create: impl Fn() -> Result<std::result::Result<S, E>>,
    open: impl Fn() -> Result<S>,
    settings: impl Fn(&S) -> Vec<(&'static str, usize, usize)>,
    differences: &mut Vec<String>,
) -> Result<S> {
    let end = std::time::Instant::now() + std::time::Duration::from_secs(2);
    loop {
        let e = match create()? {
            Ok(s) => return Ok(s),
            Err(e) => e,
        };
        let detail = format!("{e:?}");
        let retry = || std::thread::sleep(std::time::Duration::from_millis(20));
        if detail == "AlreadyExists" {
            match open() {
                Ok(s) => {
                    for (key, got, want) in settings(&s) {
                        if got != want {
                            differences.push(format!(
                                "{name}: {key} is {got}, the contract says {want} (created by another process)"
                            ));
                        }
                    }
                    return Ok(s);
                }
                // Removed between our create and open (its last owner left): create again.
                Err(ClientError::NoServer { .. }) if std::time::Instant::now() < end => retry(),
                Err(e) => return Err(e),
            }
        } else if detail == "IsBeingCreatedByAnotherInstance" && std::time::Instant::now() < end {
            retry();
        } else {
            return Err(ClientError::Ipc { op: format!("creating {name}"), detail });
        }
    }
}

/// Create a port; when that fails (a dead peer's port can hold the last slot of a service
/// until dead nodes are cleaned up), wait up to 2 s for a clean-up and try once more.
pub(crate) fn create_port<T, E: std::fmt::Debug>(
    peer: &Peer,
    what: &str,
    create: impl Fn() -> std::result::Result<T, E>,
) -> Result<T> {
    match create() {
        Ok(p) => Ok(p),
        Err(_) => {
            peer.cleanup_dead_nodes_now(std::time::Duration::from_secs(2));
            create().ipc(what)
        }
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
        let notifier = create_port(peer, &format!("creating the {what} notifier"), || sw.notifier_builder().create())?;
        let listener = create_port(peer, &format!("creating the {what} listener"), || cw.listener_builder().create())?;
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
