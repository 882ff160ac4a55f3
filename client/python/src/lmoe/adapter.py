"""A LeRobot-style policy over an lmoe server: `select_action(observation)` once per tick.

It keeps a queue of actions from the latest chunk and asks for the next chunk early, without
blocking the tick, with the alignment rule of lmoe's robots (the Rust robot and the C
example `client/ffi/examples/robot.c`):

- a chunk's row 0 belongs to the tick whose observation its request carried;
- when it arrives, the ticks consumed since then (`d`) are counted and execution starts at
  row `d`; a chunk that arrives after its last row (`d >= horizon`) is dropped and counted;
- a new request goes out when at most `request_at` rows are left (default: half of the
  checkpoint's `n_action_steps`), so the next chunk is usually there before the queue runs dry.

Only when the queue is empty does `select_action` block, until the outstanding chunk comes
(or `timeout`): a synchronous LeRobot loop then behaves as it does with a local policy.

With `rtc=True` (real-time chunking), each request carries the rows still queued (row 0 is
the request's tick) and the last chunk's `d` as the delay; the server holds that many rows of
the new chunk to them (and, with an execution horizon, blends the rest of the overlap), so the
arm runs the same rows whichever chunk it is on, and the plan does not jump at the switch.

With `forecast=f` the request carries `f(state, rows)` instead of the state: the state the arm
will have after `rows`, the queued rows expected to run before the answer lands (as many as
the ticks the last answer took). `f` is the robot's own model (for an arm that reaches each commanded
position within a tick, the last row). The chunk's row 0 is then meant for the tick after
those rows; an early chunk waits for it behind the queued rows, a late one starts at row `d`
as before. On lmoe's simulated benchmark this keeps most of the zero-delay success at 4 and 6
ticks of delay, where alignment alone and RTC lose two thirds of it (docs/execution.md, "Delay benchmark").
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Deque, List, Mapping, Optional

import numpy as np

from .client import CameraPublisher, Chunk, LmoeError, PolicyClient, Rejected, Rtc, ServerGone, Timeout


@dataclass
class AdapterStats:
    chunks: int = 0
    #: Chunks that arrived after their last row and were not executed.
    dropped: int = 0
    #: `d` of every executed chunk, in arrival order (with a forecast, negative for a chunk
    #: that came before its row 0's tick and waited).
    delays: List[int] = field(default_factory=list)
    #: Ticks at which select_action had to wait for a chunk.
    blocked_ticks: int = 0
    #: Requests lost to a timeout or a vanished server while the queue still had rows.
    lost_requests: int = 0
    #: With rtc: chunks that came back with rows held to the queued ones.
    inpainted: int = 0


def _array(v: Any) -> np.ndarray:
    """A numpy array from a numpy array, a list or a torch tensor (without importing torch)."""
    if hasattr(v, "detach"):
        v = v.detach().cpu().numpy()
    return np.asarray(v)


class LmoePolicy:
    """`select_action(observation) -> action` over a chunk queue, as LeRobot policies offer.

    observation: `"observation.state"` (proprio, with or without a batch dimension of 1),
    optionally `"task"` (the instruction; else the one given here) and, when a `camera` is
    given, the image under `image_key` ([H, W, 3] uint8, or LeRobot's [3, H, W] float in
    0..1): it is published with each request, and the request waits for that very frame.
    Returns one action row (float32 numpy array, robot units).
    """

    def __init__(self, client: PolicyClient, instruction: Optional[str] = None, *,
                 camera: Optional[CameraPublisher] = None,
                 image_key: str = "observation.images.front", request_at: Optional[int] = None,
                 timeout: float = 5.0, noise_seed: Optional[int] = None,
                 max_frame_age: Optional[float] = None, rtc: bool = False,
                 forecast: Optional[Callable[[np.ndarray, np.ndarray], Any]] = None):
        if rtc and forecast is not None:
            raise LmoeError("rtc and forecast are two ways to start a chunk: give one")
        self.client = client
        self.instruction = instruction
        self.camera = camera
        self.image_key = image_key
        self.request_at = request_at
        self.timeout = timeout
        self.noise_seed = noise_seed
        self.max_frame_age = max_frame_age
        self.rtc = rtc
        self.forecast = forecast
        self.reset()

    def reset(self) -> None:
        """Forget the queue and any outstanding request (a new episode)."""
        if getattr(self, "_outstanding", None) is not None:
            self.client.cancel(self._outstanding)
        self._queue: Deque[np.ndarray] = deque()
        self._outstanding: Optional[int] = None
        self._request_tick = 0
        self._sent_tick = 0
        #: Ticks between the last answered request and its answer (the forecast's lead).
        self._round_trip = 0
        self._tick = 0
        self._sent = 0
        self.last_chunk: Optional[Chunk] = None
        #: With rtc: the rows the outstanding (or last answered) request carried.
        self.last_prefix: Optional[np.ndarray] = None
        self.stats = AdapterStats()

    @property
    def tick(self) -> int:
        """Calls of select_action so far (control ticks)."""
        return self._tick

    def _send(self, observation: Mapping[str, Any]) -> None:
        instruction = observation.get("task", self.instruction)
        if isinstance(instruction, (list, tuple)):
            instruction = instruction[0]
        if not isinstance(instruction, str):
            raise LmoeError("no instruction: pass one to LmoePolicy or as observation['task']")
        state = _array(observation["observation.state"]).astype(np.float32).reshape(-1)
        lead = 0
        if self.forecast is not None:
            lead = min(self._round_trip, len(self._queue))
            width = len(self._queue[0]) if self._queue else 0
            rows = np.array(list(self._queue)[:lead], np.float32).reshape(lead, width)
            state = _array(self.forecast(state, rows)).astype(np.float32).reshape(-1)
        frame = None
        if self.camera is not None:
            frame = self._publish(observation)
        seed = None if self.noise_seed is None else self.noise_seed + self._sent
        extra = {}
        if self.rtc and self._queue:
            self.last_prefix = np.stack(list(self._queue))
            d = self.stats.delays[-1] if self.stats.delays else 0
            extra["rtc"] = Rtc(self.last_prefix, delay=min(d, len(self._queue)))
        self._outstanding = self.client.send(state, instruction, noise_seed=seed,
                                             min_frame_sequence=frame,
                                             max_frame_age=self.max_frame_age, **extra)
        self._sent_tick = self._tick
        self._request_tick = self._tick + lead
        self._sent += 1

    def _publish(self, observation: Mapping[str, Any]) -> int:
        img = _array(observation[self.image_key])
        if img.ndim == 4 and img.shape[0] == 1:
            img = img[0]
        if img.ndim == 3 and img.shape[0] == 3 and img.shape[2] != 3:  # LeRobot's CHW float
            img = np.transpose(img, (1, 2, 0))
        if img.dtype != np.uint8:
            img = np.clip(np.rint(img * 255.0), 0, 255).astype(np.uint8)
        assert self.camera is not None
        return self.camera.publish(np.ascontiguousarray(img)).sequence

    def _take(self, chunk: Chunk) -> None:
        """Replace the queue with `chunk` from row d (or drop it when it is too late)."""
        self._outstanding = None
        if not chunk.ok:
            raise Rejected(chunk.status, chunk.error)
        self.stats.chunks += 1
        d = self._tick - self._request_tick
        self._round_trip = self._tick - self._sent_tick
        if d >= chunk.actions.shape[0]:
            self.stats.dropped += 1
            return
        self.stats.delays.append(d)
        if chunk.rtc is not None and chunk.rtc.delay > 0:
            self.stats.inpainted += 1
        self.last_chunk = chunk
        if d < 0:  # meant for a later tick: the queued rows until then run first
            self._queue = deque(list(self._queue)[:-d] + list(chunk.actions))
        else:
            self._queue = deque(chunk.actions[d:])

    def _threshold(self) -> int:
        if self.request_at is not None:
            return self.request_at
        steps = self.last_chunk.n_action_steps if self.last_chunk is not None else 0
        return steps // 2

    def select_action(self, observation: Mapping[str, Any]) -> np.ndarray:
        # Collect a chunk that has come.
        if self._outstanding is not None:
            try:
                chunk = self.client.poll(self._outstanding, deadline=self.timeout)
            except (ServerGone, Timeout):
                self._outstanding = None
                self.stats.lost_requests += 1
                if not self._queue:
                    raise
                chunk = None
            if chunk is not None:
                self._take(chunk)
        # Ask early for the next one.
        if self._outstanding is None and len(self._queue) <= self._threshold():
            self._send(observation)
        # Only an empty queue waits.
        if not self._queue:
            self.stats.blocked_ticks += 1
        while not self._queue:
            if self._outstanding is None:
                self._send(observation)
            try:
                chunk = self.client.wait(self._outstanding, self.timeout)
            except (Timeout, ServerGone):
                self._outstanding = None
                raise
            self._take(chunk)
        self._tick += 1
        return self._queue.popleft()
