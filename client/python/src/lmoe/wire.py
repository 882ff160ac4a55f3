"""The lmoe wire contract: a ctypes mirror of the Rust crate lmoe-schema.

Use these classes as iceoryx2 payload and header types (each has the `type_name()`
staticmethod the iceoryx2 Python package asks for). The struct classes are generated from
the Rust definitions (lmoe_schema::layout, between the two marked lines below); the
constants are checked against them by tests/tests/wire_mirrors.rs. Run this module
(`python -m lmoe.wire`, or the file) to print the layout table.
"""

import ctypes
import time

PROTOCOL_VERSION = 5
MAX_PROPRIO = 32
# The largest |value| of proprio the server accepts (robot units); beyond it: bad_proprio.
PROPRIO_ABS_MAX = 1e6
MAX_INSTRUCTION = 512
MAX_HORIZON = 64
MAX_ACTION_DIM = 16
MAX_ACTIONS = MAX_HORIZON * MAX_ACTION_DIM
MAX_DDIM_STEPS = 32
MAX_EXPERTS = 16
MAX_ERROR = 256
MAX_PATH = 1024
MAX_RECORD_TEXT = 192
MAX_HISTORY = 16
MAX_CAMERAS = 4
MAX_CAMERA_NAME = 32
MAX_HEADS_NAME = 32
MAX_HEAD_SETS = 8
# Largest frame side the server accepts.
MAX_FRAME_SIDE = 16384

PIXEL_RGB8 = 1
PIXEL_BGR8 = 2
FRAME_LATEST = 0
FRAME_AT_LEAST = 1
PRECISION_F32 = 0
PRECISION_BF16 = 1
PRECISION_INT8 = 2
PRECISION = {PRECISION_F32: "f32", PRECISION_BF16: "bf16", PRECISION_INT8: "int8"}
OP_STATUS = 1
OP_SWAP = 2

STATUS = {
    0: "ok", 1: "accepted", 10: "no_frame", 11: "stale_frame", 12: "bad_frame",
    20: "bad_proprio", 21: "bad_instruction", 22: "bad_request", 23: "protocol_mismatch",
    30: "model_failure", 40: "unknown_operation", 41: "bad_checkpoint",
    42: "path_not_allowed", 43: "swap_busy", 50: "shutting_down", 51: "internal",
    52: "unreachable",
}

WAKE_FRAME = 1
WAKE_ACT = 2
WAKE_CONTROL = 3
WAKE_MAX_EVENT_ID = 8

# The server creates every service with these settings; other peers only open them.
FRAME_SUBSCRIBER_BUFFER = 2
FRAME_SUBSCRIBER_BORROWED = 2
FRAME_MAX_SUBSCRIBERS = 4
FRAME_MAX_PUBLISHERS = 2
FRAME_HISTORY = 0
ACT_MAX_CLIENTS = 16
MAX_SERVERS = 1
ACT_MAX_ACTIVE_PER_CLIENT = 4
CONTROL_MAX_CLIENTS = 8
CONTROL_MAX_ACTIVE_PER_CLIENT = 2
CONTROL_RESPONSE_BUFFER = 4
MAX_NODES = 32
FUTURE_TOLERANCE_NS = 1_000_000


def service_names(namespace="lmoe"):
    """The service names of a namespace, as the Rust ServiceNames gives them."""
    return {
        "frames": f"{namespace}/frames",
        "server_wake": f"{namespace}/server_wake",
        "act": f"{namespace}/act",
        "act_rtc": f"{namespace}/act_rtc",
        "control": f"{namespace}/control",
        "client_wake": f"{namespace}/client_wake",
    }


def camera_frames(namespace="lmoe", camera=""):
    """The frame stream of a camera, as the Rust ServiceNames::camera_frames gives it:
    NS/frames for the default camera (""), NS/frames/<camera> for a named one."""
    if camera == "":
        return f"{namespace}/frames"
    check_camera(camera)
    return f"{namespace}/frames/{camera}"


def check_camera(camera):
    """Raise ValueError unless `camera` is 1 to MAX_CAMERA_NAME characters of [A-Za-z0-9_-]."""
    ok = 0 < len(camera) <= MAX_CAMERA_NAME and all(c.isascii() and (c.isalnum() or c in "_-") for c in camera)
    if not ok:
        raise ValueError(f"camera '{camera}': 1 to {MAX_CAMERA_NAME} characters of letters, digits, '_' and '-'")


def check_heads(heads):
    """Raise ValueError unless `heads` is 1 to MAX_HEADS_NAME characters of [A-Za-z0-9_-]."""
    ok = 0 < len(heads) <= MAX_HEADS_NAME and all(c.isascii() and (c.isalnum() or c in "_-") for c in heads)
    if not ok:
        raise ValueError(f"heads '{heads}': 1 to {MAX_HEADS_NAME} characters of letters, digits, '_' and '-'")


def monotonic_ns():
    """CLOCK_MONOTONIC in ns, the clock of every timestamp on the wire."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC)


class _ActionChunkMethods:
    """What an ActionChunk offers beyond its fields."""

    def cameras(self):
        """[(camera name, frame sequence)], the chunk's own camera first."""
        n = min(self.n_cameras, MAX_CAMERAS)
        return [
            (bytes(self.camera_names[i][: min(self.camera_name_lens[i], MAX_CAMERA_NAME)]).decode("utf-8", "replace"),
             self.camera_sequences[i])
            for i in range(n)
        ]

    def error_text(self) -> str:
        return bytes(self.error[: min(self.error_len, MAX_ERROR)]).decode("utf-8", "replace")

    def action_rows(self):
        d = self.action_dim
        return [list(self.actions[r * d:(r + 1) * d]) for r in range(self.horizon)]


# Methods a generated class takes, by its name. The fields' meanings are docs/wire.md's, and
# the C header's comments.
_METHODS = {"ActionChunk": (_ActionChunkMethods,)}

# --- generated from lmoe_schema::layout::all(): `LMOE_BLESS=1 cargo test -p lmoe-schema python_mirror` rewrites it ---

class FrameHeader(ctypes.Structure, *_METHODS.get("FrameHeader", ())):
    _fields_ = [
        ("protocol", ctypes.c_uint32),
        ("format", ctypes.c_uint32),
        ("sequence", ctypes.c_uint64),
        ("capture_ns", ctypes.c_uint64),
        ("publish_ns", ctypes.c_uint64),
        ("width", ctypes.c_uint32),
        ("height", ctypes.c_uint32),
        ("stride", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::FrameHeader"


class ActRequest(ctypes.Structure, *_METHODS.get("ActRequest", ())):
    _fields_ = [
        ("protocol", ctypes.c_uint32),
        ("frame_selector", ctypes.c_uint32),
        ("request_id", ctypes.c_uint64),
        ("sent_ns", ctypes.c_uint64),
        ("min_frame_sequence", ctypes.c_uint64),
        ("max_frame_age_ns", ctypes.c_uint64),
        ("noise_seed", ctypes.c_uint64),
        ("has_noise_seed", ctypes.c_uint32),
        ("proprio_len", ctypes.c_uint32),
        ("instruction_len", ctypes.c_uint32),
        ("camera_len", ctypes.c_uint32),
        ("proprio", ctypes.c_float * 32),
        ("instruction", ctypes.c_uint8 * 512),
        ("camera", ctypes.c_uint8 * 32),
        ("action_period_ns", ctypes.c_uint64),
        ("heads_len", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
        ("heads", ctypes.c_uint8 * 32),
        ("deadline_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::ActRequest"


class StageStamps(ctypes.Structure, *_METHODS.get("StageStamps", ())):
    _fields_ = [
        ("capture_ns", ctypes.c_uint64),
        ("publish_ns", ctypes.c_uint64),
        ("request_sent_ns", ctypes.c_uint64),
        ("server_received_ns", ctypes.c_uint64),
        ("preprocess_done_ns", ctypes.c_uint64),
        ("vision_done_ns", ctypes.c_uint64),
        ("lcvr_done_ns", ctypes.c_uint64),
        ("denoise_done_ns", ctypes.c_uint64),
        ("response_sent_ns", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::StageStamps"


class ActionChunk(ctypes.Structure, *_METHODS.get("ActionChunk", ())):
    _fields_ = [
        ("protocol", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("request_id", ctypes.c_uint64),
        ("frame_sequence", ctypes.c_uint64),
        ("checkpoint_version", ctypes.c_uint64),
        ("checkpoint_hash", ctypes.c_uint64),
        ("stamps", StageStamps),
        ("horizon", ctypes.c_uint32),
        ("action_dim", ctypes.c_uint32),
        ("n_action_steps", ctypes.c_uint32),
        ("n_steps", ctypes.c_uint32),
        ("n_experts", ctypes.c_uint32),
        ("error_len", ctypes.c_uint32),
        ("experts", ctypes.c_uint32 * 32),
        ("timesteps", ctypes.c_uint32 * 32),
        ("gate", (ctypes.c_float * 16) * 32),
        ("actions", ctypes.c_float * 1024),
        ("error", ctypes.c_uint8 * 256),
        ("n_cameras", ctypes.c_uint32),
        ("backbone_precision", ctypes.c_uint32),
        ("camera_sequences", ctypes.c_uint64 * 4),
        ("camera_name_lens", ctypes.c_uint32 * 4),
        ("camera_names", (ctypes.c_uint8 * 32) * 4),
        ("action_period_ns", ctypes.c_uint64),
        ("heads_len", ctypes.c_uint32),
        ("deadline_missed", ctypes.c_uint32),
        ("heads_precision", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
        ("heads", ctypes.c_uint8 * 32),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::ActionChunk"


class ActRequestRtc(ctypes.Structure, *_METHODS.get("ActRequestRtc", ())):
    _fields_ = [
        ("request", ActRequest),
        ("prefix_start_ns", ctypes.c_uint64),
        ("delay", ctypes.c_uint32),
        ("execution_horizon", ctypes.c_uint32),
        ("prefix_rows", ctypes.c_uint32),
        ("prefix_dim", ctypes.c_uint32),
        ("prefix", ctypes.c_float * 1024),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::ActRequestRtc"


class RtcInfo(ctypes.Structure, *_METHODS.get("RtcInfo", ())):
    _fields_ = [
        ("offset", ctypes.c_uint32),
        ("delay", ctypes.c_uint32),
        ("prefix_rows", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::RtcInfo"


class ActionChunkRtc(ctypes.Structure, *_METHODS.get("ActionChunkRtc", ())):
    _fields_ = [
        ("chunk", ActionChunk),
        ("rtc", RtcInfo),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::ActionChunkRtc"


class ControlRequest(ctypes.Structure, *_METHODS.get("ControlRequest", ())):
    _fields_ = [
        ("protocol", ctypes.c_uint32),
        ("op", ctypes.c_uint32),
        ("request_id", ctypes.c_uint64),
        ("path_len", ctypes.c_uint32),
        ("heads_len", ctypes.c_uint32),
        ("path", ctypes.c_uint8 * 1024),
        ("heads", ctypes.c_uint8 * 32),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::ControlRequest"


class LoadRecord(ctypes.Structure, *_METHODS.get("LoadRecord", ())):
    _fields_ = [
        ("ticket", ctypes.c_uint64),
        ("version", ctypes.c_uint64),
        ("hash", ctypes.c_uint64),
        ("requested_ns", ctypes.c_uint64),
        ("finished_ns", ctypes.c_uint64),
        ("status", ctypes.c_uint32),
        ("source_len", ctypes.c_uint32),
        ("reason_len", ctypes.c_uint32),
        ("heads_len", ctypes.c_uint32),
        ("source", ctypes.c_uint8 * 192),
        ("reason", ctypes.c_uint8 * 192),
        ("heads", ctypes.c_uint8 * 32),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::LoadRecord"


class Counters(ctypes.Structure, *_METHODS.get("Counters", ())):
    _fields_ = [
        ("uptime_ns", ctypes.c_uint64),
        ("frames_received", ctypes.c_uint64),
        ("bad_frames", ctypes.c_uint64),
        ("requests", ctypes.c_uint64),
        ("responses_ok", ctypes.c_uint64),
        ("responses_error", ctypes.c_uint64),
        ("swaps_ok", ctypes.c_uint64),
        ("swaps_failed", ctypes.c_uint64),
        ("control_requests", ctypes.c_uint64),
        ("dead_nodes_cleaned", ctypes.c_uint64),
        ("heap_live_bytes", ctypes.c_uint64),
        ("requests_abandoned", ctypes.c_uint64),
        ("requests_waiting", ctypes.c_uint64),
        ("ipc_errors", ctypes.c_uint64),
        ("budget_waits", ctypes.c_uint64),
        ("dead_nodes_unremovable", ctypes.c_uint64),
        ("dead_node_scan_running_ms", ctypes.c_uint64),
        ("deadline_requests", ctypes.c_uint64),
        ("deadline_misses", ctypes.c_uint64),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::Counters"


class HeadSetInfo(ctypes.Structure, *_METHODS.get("HeadSetInfo", ())):
    _fields_ = [
        ("version", ctypes.c_uint64),
        ("hash", ctypes.c_uint64),
        ("requests", ctypes.c_uint64),
        ("deadline_misses", ctypes.c_uint64),
        ("proprio_dim", ctypes.c_uint32),
        ("action_dim", ctypes.c_uint32),
        ("horizon", ctypes.c_uint32),
        ("action_steps", ctypes.c_uint32),
        ("name_len", ctypes.c_uint32),
        ("source_len", ctypes.c_uint32),
        ("precision", ctypes.c_uint32),
        ("_reserved", ctypes.c_uint32),
        ("name", ctypes.c_uint8 * 32),
        ("source", ctypes.c_uint8 * 192),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::HeadSetInfo"


class ControlResponse(ctypes.Structure, *_METHODS.get("ControlResponse", ())):
    _fields_ = [
        ("protocol", ctypes.c_uint32),
        ("status", ctypes.c_uint32),
        ("request_id", ctypes.c_uint64),
        ("ticket", ctypes.c_uint64),
        ("live_version", ctypes.c_uint64),
        ("live_hash", ctypes.c_uint64),
        ("counters", Counters),
        ("final_response", ctypes.c_uint32),
        ("message_len", ctypes.c_uint32),
        ("live_source_len", ctypes.c_uint32),
        ("n_history", ctypes.c_uint32),
        ("live_proprio_dim", ctypes.c_uint32),
        ("live_action_dim", ctypes.c_uint32),
        ("live_horizon", ctypes.c_uint32),
        ("live_action_steps", ctypes.c_uint32),
        ("message", ctypes.c_uint8 * 256),
        ("live_source", ctypes.c_uint8 * 192),
        ("history", LoadRecord * 16),
        ("n_head_sets", ctypes.c_uint32),
        ("backbone_precision", ctypes.c_uint32),
        ("head_sets", HeadSetInfo * 8),
    ]

    @staticmethod
    def type_name() -> str:
        return "lmoe::ControlResponse"


ALL = [FrameHeader, ActRequest, StageStamps, ActionChunk, ActRequestRtc, RtcInfo, ActionChunkRtc, ControlRequest, LoadRecord, Counters, HeadSetInfo, ControlResponse]

# --- end of the generated layouts ---


def render_layout() -> str:
    """The layout table in the format of lmoe_schema::layout::render()."""
    out = []
    for t in ALL:
        out.append(f"TYPE {t.__name__} {t.type_name()} {ctypes.sizeof(t)} {ctypes.alignment(t)}")
        for name, _ in t._fields_:
            f = getattr(t, name)
            out.append(f"FIELD {t.__name__} {name} {f.offset} {f.size}")
    return "\n".join(out) + "\n"


if __name__ == "__main__":
    print(render_layout(), end="")
