"""lmoe: Python clients of the lmoe policy server over iceoryx2 shared memory.

Pure Python on the official `iceoryx2` wheel (same version as the server's crate) and numpy.

    import numpy as np
    import lmoe

    camera = lmoe.CameraPublisher("lmoe")
    camera.publish(np.zeros((480, 640, 3), np.uint8))
    chunk = lmoe.PolicyClient("lmoe").act(np.zeros(7), "pick up the red block")
    print(chunk.actions.shape, chunk.checkpoint_version)

The wire layouts are in `lmoe.wire` (a ctypes mirror of the Rust crate lmoe-schema, checked
against it by the project's tests).
"""

from . import wire
from .adapter import AdapterStats, LmoePolicy
from .client import (
    BadInput,
    CameraPublisher,
    Chunk,
    ControlClient,
    HeadSet,
    LmoeError,
    LoadRecord,
    NoServer,
    Peer,
    PolicyClient,
    Published,
    Rejected,
    Rtc,
    RtcResult,
    ServerGone,
    ServerStatus,
    SwapResult,
    Timeout,
)

__all__ = [
    "AdapterStats", "BadInput", "CameraPublisher", "Chunk", "ControlClient", "HeadSet", "LmoeError",
    "LmoePolicy", "LoadRecord", "NoServer", "Peer", "PolicyClient", "Published", "Rejected",
    "Rtc", "RtcResult", "ServerGone", "ServerStatus", "SwapResult", "Timeout", "wire",
]
__version__ = "0.1.0"
