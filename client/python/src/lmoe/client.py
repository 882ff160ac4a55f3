"""Camera, robot and control clients of an lmoe policy server, on the official iceoryx2 wheel.

The same behaviour as the Rust crate lmoe-client: services are opened (never created) on
first use, so a client may start before the server; a request that gets no answer within
its timeout raises `Timeout`; a server killed while a request waits is noticed within about
200 ms (`ServerGone`); the next request finds a restarted server without a new client.
"""

from __future__ import annotations

import ctypes
import dataclasses
import os
import time
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Sequence, Tuple, Union

import iceoryx2 as iox2
import numpy as np

from . import wire as w

#: How often a waiting client removes dead nodes, so a killed server is noticed (iceoryx2
#: reports a dead peer's connection as alive until someone cleans up). As the Rust client.
DEAD_SERVER_CHECK_S = 0.2

STAGES = tuple(name for name, _ in w.StageStamps._fields_)
COUNTERS = tuple(name for name, _ in w.Counters._fields_)


class LmoeError(Exception):
    """Every error this package raises."""


class NoServer(LmoeError):
    """No policy server is running in the namespace (yet)."""


class ServerGone(LmoeError):
    """The server went away (stopped, or killed and cleaned up) before answering."""


class Timeout(LmoeError):
    """No answer within the timeout (the server may be busy, stopped or dead)."""


class BadInput(LmoeError, ValueError):
    """An argument does not fit the wire contract (too many proprio values, ...)."""


class Rejected(LmoeError):
    """The server answered with an error status."""

    def __init__(self, status: str, message: str):
        super().__init__(f"server answered {status}: {message}")
        self.status = status
        self.message = message


@dataclass(frozen=True)
class Chunk:
    """An answered act request, copied out of shared memory."""

    request_id: int
    #: Status name ("ok", "no_frame", "bad_proprio", ... as `lmoe_schema::Status`).
    status: str
    error: str
    #: [horizon, action_dim] float32, in robot units; empty unless the status is "ok".
    actions: np.ndarray
    #: Rows the policy means to be executed before the next chunk (the checkpoint's).
    n_action_steps: int
    frame_sequence: int
    checkpoint_version: int
    checkpoint_hash: int
    #: The expert chosen at each DDIM step, the step's timestep and the gate's weights.
    experts: np.ndarray
    timesteps: np.ndarray
    gate: np.ndarray
    #: CLOCK_MONOTONIC ns of every stage (capture_ns ... response_sent_ns).
    stamps: Dict[str, int]
    #: CLOCK_MONOTONIC ns when this client took the response.
    received_ns: int
    #: What the server inpainted, for a request sent with `rtc=`; None for a plain one.
    rtc: Optional["RtcResult"] = None
    #: Every camera stream the server follows and its frame sequence when the chunk's
    #: frame was taken, the chunk's own camera first ("" is the default stream).
    cameras: Tuple[Tuple[str, int], ...] = ()
    #: The request's action period, echoed (ns per row; row i is meant for the i-th tick
    #: after the frame's capture); 0: not said.
    action_period_ns: int = 0
    #: The head set that computed the chunk (the request's, or the server's default).
    heads: str = ""
    #: Whether the server sent the chunk after the request's `deadline_ns`.
    deadline_missed: bool = False
    #: The backbone's arithmetic: "f32" (exact), or the opt-in "bf16" or "int8".
    backbone_precision: str = "f32"
    #: The policy heads' arithmetic, the same names.
    heads_precision: str = "f32"

    @property
    def ok(self) -> bool:
        return self.status == "ok"


@dataclass(frozen=True)
class Rtc:
    """Real-time chunking's inputs: the request goes to NS/act_rtc instead of NS/act.

    `prefix`: the previous chunk's rows not yet executed, [rows, action_dim] in robot units;
    `delay`: how many of them run before the new chunk can arrive (held exactly);
    `execution_horizon`: rows a chunk runs before the next request; the overlap is
    horizon - execution_horizon rows, the delay's held and the rest blended (None: the delay's
    rows alone, held, none blended); `action_period` (s) with `prefix_start_ns` (CLOCK_MONOTONIC ns of the tick the
    prefix's row 0 is meant for) let the server place the prefix by the ticks between the
    frame's capture and that tick; without them it starts at the chunk's row 0.
    """

    prefix: np.ndarray
    delay: int
    execution_horizon: Optional[int] = None
    action_period: Optional[float] = None
    prefix_start_ns: Optional[int] = None


@dataclass(frozen=True)
class RtcResult:
    """What the server did with an `Rtc` request (`lmoe::RtcInfo`)."""

    #: The action period the rows are meant for (ns; the request's), 0: not said.
    action_period_ns: int
    #: The chunk's row of the prefix's row 0; rows before it are free.
    offset: int
    #: Rows held to the prefix, from `offset`.
    delay: int
    #: Prefix rows used (held or blended), from `offset`.
    prefix_rows: int


@dataclass(frozen=True)
class LoadRecord:
    ticket: int
    version: int
    hash: int
    requested_ns: int
    finished_ns: int
    status: str
    source: str
    reason: str
    #: The head set the load was for.
    heads: str = ""


@dataclass(frozen=True)
class HeadSet:
    """One head set the server serves (`lmoe serve --checkpoint NAME=FILE`)."""

    name: str
    version: int
    hash: int
    source: str
    proprio_dim: int
    action_dim: int
    horizon: int
    action_steps: int
    requests: int
    deadline_misses: int
    #: Its heads' arithmetic: "f32" (exact), or the opt-in "bf16" or "int8".
    precision: str = "f32"


@dataclass(frozen=True)
class ServerStatus:
    """The answer to a status request: the live checkpoint, its shapes and the counters."""

    status: str
    live_version: int
    live_hash: int
    live_source: str
    proprio_dim: int
    action_dim: int
    horizon: int
    action_steps: int
    counters: Dict[str, int]
    history: List[LoadRecord] = field(default_factory=list)
    #: Every head set served, the default first.
    head_sets: List[HeadSet] = field(default_factory=list)
    #: The backbone's arithmetic: "f32" (exact), or the opt-in "bf16" or "int8".
    backbone_precision: str = "f32"


@dataclass(frozen=True)
class SwapResult:
    """A swap's final answer (or the acceptance, when not waited for)."""

    status: str
    ticket: int
    live_version: int
    live_hash: int
    message: str


@dataclass(frozen=True)
class Published:
    sequence: int
    capture_ns: int
    publish_ns: int


def _text(buf, n: int, cap: int) -> str:
    return bytes(buf[: min(n, cap)]).decode("utf-8", "replace")


def _set_name(msg, field: str, name: str, check) -> None:
    """Write a camera or head-set `name` (checked by `check`) into `msg.<field>` and its
    `<field>_len`; an empty name leaves both zero (the default)."""
    if not name:
        return
    try:
        check(name)
    except ValueError as e:
        raise BadInput(str(e)) from None
    raw = name.encode("ascii")
    setattr(msg, f"{field}_len", len(raw))
    ctypes.memmove(getattr(msg, field), raw, len(raw))


def _status_name(code: int) -> str:
    return w.STATUS.get(code, f"unknown({code})")


class Peer:
    """An iceoryx2 node of this process in a namespace, shared by the clients built on it.

    Signal handling is left to the application, and iceoryx2's implicit dead-node clean-ups
    are off (as in the Rust peers): the clients clean up explicitly while they wait.
    """

    def __init__(self, namespace: str = "lmoe", role: str = "python"):
        iox2.set_log_level(iox2.LogLevel.Error)
        cfg = iox2.config.default()
        cfg.global_cfg.node.cleanup_dead_nodes_on_creation = False
        cfg.global_cfg.node.cleanup_dead_nodes_on_destruction = False
        cfg.global_cfg.service.cleanup_dead_nodes_on_open = False
        self.namespace = namespace
        self.names = w.service_names(namespace)
        try:
            name = iox2.NodeName.new(f"{namespace}:{role}")
        except Exception as e:
            raise BadInput(f"namespace '{namespace}': {e}") from e
        self.node = (iox2.NodeBuilder.new().name(name).config(cfg)
                     .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
                     .create(iox2.ServiceType.Ipc))
        self._last_cleanup = 0.0

    def service(self, key: str):
        return self.node.service_builder(iox2.ServiceName.new(self.names[key]))

    def cleanup_dead_nodes(self, force: bool = False) -> None:
        """Remove dead nodes' resources, at most every DEAD_SERVER_CHECK_S unless forced."""
        now = time.monotonic()
        if force or now - self._last_cleanup >= DEAD_SERVER_CHECK_S:
            self._last_cleanup = now
            try:
                self.node.try_cleanup_dead_nodes()
            except Exception:  # permissions: another user's dead node; nothing to do here
                pass

    def _open(self, what: str, opener):
        try:
            return opener()
        except Exception as e:
            if "Incompatible" in str(e):
                # The service exists with other message types: a server of another protocol
                # version (every version changes a type's size).
                raise LmoeError(f"{what}: the server in namespace '{self.namespace}' speaks another protocol "
                                f"version than this package's {w.PROTOCOL_VERSION} ({e}); use the lmoe "
                                f"package of the server's build") from e
            raise NoServer(f"{what}: no policy server is running in namespace '{self.namespace}' "
                           f"({type(e).__name__})") from e


class _Wakeups:
    """The server's wake-up notifier and the clients' wake-up listener."""

    def __init__(self, peer: Peer, what: str):
        self.notifier = peer._open(what, lambda: peer.service("server_wake").event().open()
                                   .notifier_builder().create())
        self.listener = peer._open(what, lambda: peer.service("client_wake").event().open()
                                   .listener_builder().create())

    def wake_server(self, event_id: int) -> None:
        self.notifier.notify_with_custom_event_id(iox2.EventId.new(event_id))

    def nap(self, seconds: float) -> None:
        self.listener.timed_wait(iox2.Duration.from_secs_f64(max(seconds, 50e-6)))


def _wait(peer: Peer, wakeups: _Wakeups, pending, what: str, timeout: float):
    """The response to `pending`, or Timeout / ServerGone."""
    end = time.monotonic() + timeout
    while True:
        # Connection state first: a server answers, then lets go of the request.
        connected = pending.is_connected
        resp = pending.receive()
        if resp is not None:
            return resp
        if not connected:
            raise ServerGone(f"{what}: the policy server in namespace '{peer.namespace}' went away "
                             "before answering")
        now = time.monotonic()
        if now >= end:
            peer.cleanup_dead_nodes(force=True)
            raise Timeout(f"{what}: no response within {timeout:g} s")
        peer.cleanup_dead_nodes()
        wakeups.nap(min(end - now, DEAD_SERVER_CHECK_S))


class PolicyClient:
    """Ask the policy server for action chunks.

    `act` sends and waits; `send` and `poll` never block, for control loops. Request ids
    start from the clock, so a restarted robot never reuses one.
    """

    def __init__(self, namespace: str = "lmoe", *, peer: Optional[Peer] = None):
        self.peer = peer or Peer(namespace, "robot")
        self._conn = None
        self._rtc_conn = None
        self._next_id = time.monotonic_ns()
        self._pending: Dict[int, object] = {}
        self._sent: Dict[int, float] = {}
        self._rtc_ids: set = set()

    def _connect(self):
        if self._conn is None:
            p = self.peer
            service = p._open("act", lambda: p.service("act")
                              .request_response(w.ActRequest, w.ActionChunk).open())
            client = service.client_builder().create()
            self._conn = (service, client, _Wakeups(p, "act"))
        return self._conn

    def _connect_rtc(self):
        """NS/act_rtc, opened on the first real-time chunking request."""
        _, _, wakeups = self._connect()
        if self._rtc_conn is None:
            p = self.peer
            service = p._open("act_rtc", lambda: p.service("act_rtc")
                              .request_response(w.ActRequestRtc, w.ActionChunkRtc).open())
            self._rtc_conn = (service, service.client_builder().create())
        return self._rtc_conn[1], wakeups

    @property
    def outstanding(self) -> int:
        """Requests sent and not yet answered, timed out or failed."""
        return len(self._pending)

    def send(self, proprio: Sequence[float], instruction: str, *, noise_seed: Optional[int] = None,
             min_frame_sequence: Optional[int] = None, max_frame_age: Optional[float] = None,
             rtc: Optional[Rtc] = None, camera: str = "", action_period: Optional[float] = None,
             heads: str = "", deadline_ns: Optional[int] = None) -> int:
        """Send a request without waiting; returns its id.

        `min_frame_sequence`: use a frame at least this new (waiting for it); default: the
        latest. `max_frame_age` (s): refuse older frames; default: the server's bound.
        `camera`: the named camera whose frames the model sees (one the server follows,
        `lmoe serve --cameras`); default: the default stream. `action_period` (s): your
        control period, echoed in the chunk's `action_period_ns` (an `rtc`'s own
        `action_period`, when given, is the one sent).
        `rtc`: real-time chunking's prefix (see `Rtc`); the chunk's `rtc` says what was held.
        `heads`: the head set to compute with (`lmoe serve --checkpoint NAME=FILE`); default:
        the server's default one. `deadline_ns`: CLOCK_MONOTONIC ns by which you need the chunk
        (when your queued actions run out); the server orders each round of requests by it
        and the chunk's `deadline_missed` says whether it came late.
        """
        req = w.ActRequest()
        req.protocol = w.PROTOCOL_VERSION
        p = np.asarray(proprio, dtype=np.float32).reshape(-1)
        if p.size > w.MAX_PROPRIO:
            raise BadInput(f"proprio: {p.size} values, at most {w.MAX_PROPRIO} fit a request")
        req.proprio_len = p.size
        ctypes.memmove(req.proprio, p.ctypes.data, p.nbytes)
        text = instruction.encode("utf-8")
        if len(text) > w.MAX_INSTRUCTION:
            raise BadInput(f"instruction: {len(text)} bytes of UTF-8, at most {w.MAX_INSTRUCTION}")
        req.instruction_len = len(text)
        ctypes.memmove(req.instruction, text, len(text))
        _set_name(req, "camera", camera, w.check_camera)
        _set_name(req, "heads", heads, w.check_heads)
        if deadline_ns is not None:
            if not 0 < int(deadline_ns) < 2 ** 64:
                raise BadInput(f"deadline_ns: {deadline_ns}, want a CLOCK_MONOTONIC time in ns")
            req.deadline_ns = int(deadline_ns)
        if action_period is not None:
            if not action_period > 0:
                raise BadInput(f"action_period: {action_period} s, want a positive period")
            req.action_period_ns = int(action_period * 1e9)
        if min_frame_sequence is not None:
            req.frame_selector = w.FRAME_AT_LEAST
            req.min_frame_sequence = int(min_frame_sequence)
        if max_frame_age is not None:
            req.max_frame_age_ns = int(max_frame_age * 1e9)
        if noise_seed is not None:
            req.has_noise_seed = 1
            req.noise_seed = int(noise_seed) & 0xFFFF_FFFF_FFFF_FFFF
        if rtc is None:
            return self.send_raw(req)
        full = w.ActRequestRtc()
        full.request = req
        prefix = np.ascontiguousarray(rtc.prefix, dtype=np.float32)
        if prefix.ndim != 2:
            raise BadInput(f"rtc prefix: rows of action values ([rows, dim]), not shape {prefix.shape}")
        rows, dim = prefix.shape
        if dim > w.MAX_ACTION_DIM or rows > w.MAX_HORIZON:
            raise BadInput(f"rtc prefix: {rows} rows of {dim}; at most {w.MAX_HORIZON} rows of "
                           f"{w.MAX_ACTION_DIM} fit a request")
        if not np.isfinite(prefix).all():
            row = int(np.argwhere(~np.isfinite(prefix))[0][0])
            raise BadInput(f"rtc prefix: row {row} holds a non-finite value")
        if not 0 <= rtc.delay <= rows:
            raise BadInput(f"rtc delay: {rtc.delay} is not within the prefix's {rows} rows")
        horizon = rtc.execution_horizon or 0
        if not 0 <= horizon <= w.MAX_HORIZON:
            raise BadInput(f"rtc execution_horizon: {horizon}, at most {w.MAX_HORIZON}")
        ctypes.memmove(full.prefix, prefix.ctypes.data, prefix.nbytes)
        full.prefix_rows, full.prefix_dim = rows, dim
        full.delay, full.execution_horizon = rtc.delay, horizon
        if rtc.action_period:
            full.request.action_period_ns = int(rtc.action_period * 1e9)
        full.prefix_start_ns = int(rtc.prefix_start_ns or 0)
        return self.send_raw_rtc(full)

    def send_raw_rtc(self, req: w.ActRequestRtc) -> int:
        """Send a real-time chunking request as given (ids and stamps as `send_raw`)."""
        client, wakeups = self._connect_rtc()
        if req.request.request_id == 0:
            self._next_id += 1
            req.request.request_id = self._next_id
        req.request.sent_ns = w.monotonic_ns()
        rid = self._sent_on(client.send_copy(req), req.request.request_id, wakeups)
        self._rtc_ids.add(rid)
        return rid

    def send_raw(self, req: w.ActRequest) -> int:
        """Send a request as given (a `request_id` of 0 is replaced; `sent_ns` is stamped)."""
        _, client, wakeups = self._connect()
        if req.request_id == 0:
            self._next_id += 1
            req.request_id = self._next_id
        req.sent_ns = w.monotonic_ns()
        return self._sent_on(client.send_copy(req), req.request_id, wakeups)

    def _sent_on(self, pending, request_id: int, wakeups: _Wakeups) -> int:
        if pending.number_of_server_connections == 0:
            self.peer.cleanup_dead_nodes(force=True)
            raise NoServer(f"act request: no policy server is running in namespace "
                           f"'{self.peer.namespace}'")
        wakeups.wake_server(w.WAKE_ACT)
        self._pending[request_id] = pending
        self._sent[request_id] = time.monotonic()
        return request_id

    def _taken(self, request_id: int, resp) -> Chunk:
        c = resp.payload().contents
        if request_id in self._rtc_ids:
            r = c.rtc
            chunk = _chunk(c.chunk)
            if r.delay > r.prefix_rows or (chunk.ok and r.offset + r.prefix_rows > chunk.actions.shape[0]):
                raise LmoeError(f"rtc info breaks the wire contract: {r.delay} held of {r.prefix_rows} "
                                f"rows from row {r.offset}")
            info = RtcResult(action_period_ns=c.chunk.action_period_ns, offset=r.offset, delay=r.delay,
                             prefix_rows=r.prefix_rows)
            return dataclasses.replace(chunk, rtc=info)
        return _chunk(c)

    def poll(self, request_id: int, deadline: Optional[float] = None) -> Optional[Chunk]:
        """The answer to `request_id` if it has arrived, else None; never blocks.

        Raises ServerGone when the server let go of the request without answering, and
        Timeout when it was sent more than `deadline` seconds ago (it is then forgotten)."""
        pending = self._pending.get(request_id)
        if pending is None:
            raise LmoeError(f"request {request_id} is not outstanding")
        _, _, wakeups = self._connect()
        wakeups.listener.try_wait()
        connected = pending.is_connected
        resp = pending.receive()
        if resp is not None:
            out = self._taken(request_id, resp)
            self._forget(request_id)
            return out
        if not connected:
            self._forget(request_id)
            raise ServerGone(f"act request: the policy server in namespace '{self.peer.namespace}' "
                             "went away before answering")
        age = time.monotonic() - self._sent[request_id]
        if deadline is not None and age > deadline:
            self._forget(request_id)
            self.peer.cleanup_dead_nodes(force=True)
            raise Timeout(f"act request {request_id}: no response within {deadline:g} s")
        if age >= DEAD_SERVER_CHECK_S:
            self.peer.cleanup_dead_nodes()
        return None

    def wait(self, request_id: int, timeout: float = 5.0) -> Chunk:
        """Wait for the answer to `request_id`, at most `timeout` seconds."""
        pending = self._pending.get(request_id)
        if pending is None:
            raise LmoeError(f"request {request_id} is not outstanding")
        _, _, wakeups = self._connect()
        try:
            resp = _wait(self.peer, wakeups, pending, f"act request {request_id}", timeout)
            return self._taken(request_id, resp)
        finally:
            self._forget(request_id)

    def cancel(self, request_id: int) -> None:
        """Stop waiting for `request_id` (its answer, if any, is dropped)."""
        self._forget(request_id)

    def _forget(self, request_id: int) -> None:
        self._pending.pop(request_id, None)
        self._sent.pop(request_id, None)
        self._rtc_ids.discard(request_id)

    def act(self, proprio: Sequence[float], instruction: str, *, timeout: float = 5.0,
            check: bool = True, **kw) -> Chunk:
        """Send a request and wait for its chunk. With `check`, a non-ok answer raises
        Rejected; otherwise it is returned with its status and error text."""
        chunk = self.wait(self.send(proprio, instruction, **kw), timeout)
        if check and not chunk.ok:
            raise Rejected(chunk.status, chunk.error)
        return chunk


def _chunk(c: w.ActionChunk) -> Chunk:
    received = w.monotonic_ns()
    status = _status_name(c.status)
    if c.horizon > w.MAX_HORIZON or c.action_dim > w.MAX_ACTION_DIM or c.n_steps > w.MAX_DDIM_STEPS \
            or c.n_experts > w.MAX_EXPERTS or c.horizon * c.action_dim > w.MAX_ACTIONS \
            or c.n_cameras > w.MAX_CAMERAS:
        raise LmoeError(f"action chunk breaks the wire contract: horizon {c.horizon}, action_dim "
                        f"{c.action_dim}, n_steps {c.n_steps}, n_experts {c.n_experts}, "
                        f"n_cameras {c.n_cameras}")
    n = c.horizon * c.action_dim
    actions = np.ctypeslib.as_array(c.actions)[:n].astype(np.float32).reshape(c.horizon, c.action_dim)
    if status == "ok" and not np.isfinite(actions).all():
        raise LmoeError("action chunk with status ok holds non-finite values")
    gate = np.ctypeslib.as_array(c.gate)[: c.n_steps, : c.n_experts].astype(np.float32)
    return Chunk(
        request_id=c.request_id, status=status, error=c.error_text(), actions=actions,
        n_action_steps=c.n_action_steps, frame_sequence=c.frame_sequence,
        checkpoint_version=c.checkpoint_version, checkpoint_hash=c.checkpoint_hash,
        experts=np.array(c.experts[: c.n_steps], dtype=np.uint32),
        timesteps=np.array(c.timesteps[: c.n_steps], dtype=np.uint32), gate=gate,
        stamps={s: getattr(c.stamps, s) for s in STAGES}, received_ns=received,
        cameras=tuple(c.cameras()), action_period_ns=c.action_period_ns,
        heads=_text(c.heads, c.heads_len, w.MAX_HEADS_NAME), deadline_missed=c.deadline_missed == 1,
        backbone_precision=_precision(c.backbone_precision), heads_precision=_precision(c.heads_precision))


def _precision(code: int) -> str:
    return w.PRECISION.get(code, f"unknown({code})")


class CameraPublisher:
    """Publish camera frames: the pixels are written straight into the loaned shared-memory
    slice (one copy, from your array), the header stamped, the server woken."""

    def __init__(self, namespace: str = "lmoe", max_bytes: int = 640 * 480 * 3, *,
                 peer: Optional[Peer] = None, camera: str = ""):
        """`camera`: publish as this named camera, on NS/frames/<camera> (a stream the
        server follows, `lmoe serve --cameras`); default: the default stream NS/frames."""
        self.peer = peer or Peer(namespace, "camera")
        p = self.peer
        try:
            stream = w.camera_frames(p.namespace, camera)
        except ValueError as e:
            raise BadInput(str(e)) from None
        service = p._open("frames", lambda: p.node.service_builder(iox2.ServiceName.new(stream))
                          .publish_subscribe(iox2.Slice[ctypes.c_uint8])
                          .user_header(w.FrameHeader).open())
        self._publisher = (service.publisher_builder().initial_max_slice_len(max_bytes)
                           .allocation_strategy(iox2.AllocationStrategy.Static)
                           .max_loaned_samples(1).create())
        self._service = service
        self._wake = p._open("frames", lambda: p.service("server_wake").event().open()
                             .notifier_builder().create())
        self.max_bytes = max_bytes
        self.sequence = 0

    def publish(self, frame: np.ndarray, *, capture_ns: Optional[int] = None,
                format: str = "rgb") -> Published:
        """Publish an [height, width, 3] uint8 frame (RGB, or BGR with format="bgr");
        `capture_ns` (CLOCK_MONOTONIC) defaults to now."""
        frame = np.asarray(frame)
        if frame.dtype != np.uint8 or frame.ndim != 3 or frame.shape[2] != 3:
            raise BadInput(f"frame: want an [height, width, 3] uint8 array, got {frame.dtype} "
                           f"{list(frame.shape)}")
        fmt = {"rgb": w.PIXEL_RGB8, "bgr": w.PIXEL_BGR8}.get(format)
        if fmt is None:
            raise BadInput(f"frame format '{format}': want 'rgb' or 'bgr'")
        h, wd, _ = frame.shape
        n = h * wd * 3
        if n > self.max_bytes:
            raise BadInput(f"frame of {n} bytes is larger than the camera's buffer of "
                           f"{self.max_bytes} bytes")
        capture = w.monotonic_ns() if capture_ns is None else int(capture_ns)
        sample = self._publisher.loan_slice_uninit(n)
        dst = np.ctypeslib.as_array((ctypes.c_uint8 * n).from_address(sample.payload_ptr))
        np.copyto(dst.reshape(h, wd, 3), frame)
        self.sequence += 1
        hd = sample.user_header().contents
        hd.protocol = w.PROTOCOL_VERSION
        hd.format = fmt
        hd.sequence = self.sequence
        hd.capture_ns = capture
        hd.width, hd.height, hd.stride = wd, h, wd * 3
        hd.publish_ns = w.monotonic_ns()
        publish_ns = hd.publish_ns
        sample.assume_init().send()
        self._wake.notify_with_custom_event_id(iox2.EventId.new(w.WAKE_FRAME))
        return Published(self.sequence, capture, publish_ns)


class ControlClient:
    """The server's control service: status and live checkpoint swaps."""

    def __init__(self, namespace: str = "lmoe", *, peer: Optional[Peer] = None):
        self.peer = peer or Peer(namespace, "control")
        self._conn = None

    def _connect(self):
        if self._conn is None:
            p = self.peer
            service = p._open("control", lambda: p.service("control")
                              .request_response(w.ControlRequest, w.ControlResponse).open())
            self._conn = (service, service.client_builder().create(), _Wakeups(p, "control"))
        return self._conn

    def _call(self, op: int, path: str, want: int, timeout: float, heads: str = "") -> List[w.ControlResponse]:
        _, client, wakeups = self._connect()
        req = w.ControlRequest()
        req.protocol = w.PROTOCOL_VERSION
        req.op = op
        req.request_id = w.monotonic_ns()
        raw = path.encode("utf-8")
        if len(raw) > w.MAX_PATH:
            raise BadInput(f"path: {len(raw)} bytes, at most {w.MAX_PATH}")
        req.path_len = len(raw)
        ctypes.memmove(req.path, raw, len(raw))
        _set_name(req, "heads", heads, w.check_heads)
        pending = client.send_copy(req)
        if pending.number_of_server_connections == 0:
            self.peer.cleanup_dead_nodes(force=True)
            raise NoServer(f"control request: no policy server is running in namespace "
                           f"'{self.peer.namespace}'")
        wakeups.wake_server(w.WAKE_CONTROL)
        end = time.monotonic() + timeout
        out: List[w.ControlResponse] = []
        while len(out) < want:
            left = end - time.monotonic()
            if left <= 0:
                raise Timeout(f"control request: no response within {timeout:g} s")
            r = _wait(self.peer, wakeups, pending, "control request", left)
            resp = w.ControlResponse.from_buffer_copy(r.payload().contents)
            out.append(resp)
            if resp.final_response == 1:
                break
        return out

    def status(self, timeout: float = 5.0) -> ServerStatus:
        """The live checkpoint, its shapes, the load history and the counters."""
        r = self._call(w.OP_STATUS, "", 1, timeout)[0]
        hist = [LoadRecord(h.ticket, h.version, h.hash, h.requested_ns, h.finished_ns,
                           _status_name(h.status), _text(h.source, h.source_len, w.MAX_RECORD_TEXT),
                           _text(h.reason, h.reason_len, w.MAX_RECORD_TEXT),
                           _text(h.heads, h.heads_len, w.MAX_HEADS_NAME))
                for h in r.history[: min(r.n_history, w.MAX_HISTORY)]]
        sets = [HeadSet(_text(h.name, h.name_len, w.MAX_HEADS_NAME), h.version, h.hash,
                        _text(h.source, h.source_len, w.MAX_RECORD_TEXT), h.proprio_dim, h.action_dim,
                        h.horizon, h.action_steps, h.requests, h.deadline_misses, _precision(h.precision))
                for h in r.head_sets[: min(r.n_head_sets, w.MAX_HEAD_SETS)]]
        return ServerStatus(
            status=_status_name(r.status), live_version=r.live_version, live_hash=r.live_hash,
            live_source=_text(r.live_source, r.live_source_len, w.MAX_RECORD_TEXT),
            proprio_dim=r.live_proprio_dim, action_dim=r.live_action_dim, horizon=r.live_horizon,
            action_steps=r.live_action_steps,
            counters={c: getattr(r.counters, c) for c in COUNTERS}, history=hist, head_sets=sets,
            backbone_precision=_precision(r.backbone_precision))

    def swap(self, path: Union[str, "os.PathLike[str]"], *, wait: bool = True,
             timeout: float = 60.0, heads: str = "") -> SwapResult:
        """Ask the server to load `path` and switch the head set `heads` (default: the
        server's default one) to it; the other head sets keep serving. With `wait`, return
        the load's final answer; a refusal or a failed load raises Rejected."""
        rs = self._call(w.OP_SWAP, str(path), 2 if wait else 1, timeout, heads)
        first, last = rs[0], rs[-1]
        if _status_name(first.status) != "accepted":
            raise Rejected(_status_name(first.status), _text(first.message, first.message_len, w.MAX_ERROR))
        if wait and len(rs) < 2:
            raise Timeout(f"swap: no final answer within {timeout:g} s")
        if wait and _status_name(last.status) != "ok":
            raise Rejected(_status_name(last.status), _text(last.message, last.message_len, w.MAX_ERROR))
        return SwapResult(_status_name(last.status), last.ticket, last.live_version, last.live_hash,
                          _text(last.message, last.message_len, w.MAX_ERROR))

