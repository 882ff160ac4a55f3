"""A Python camera and robot for the Rust policy server, on the official iceoryx2 package,
written from docs/wire.md alone (and the ctypes mirror of the
layouts, the wire module of the Python package: client/python/src/lmoe/wire.py, loaded
here by path so this peer needs nothing of the package but that file).

Opens the server's services (never creates them), learns proprio_dim from a status request,
publishes one frame (raw packed RGB8 bytes from a file) and sends act requests; prints one
JSON object for the status and one per answer. Last, one real-time chunking request on
NS/act_rtc: the first chunk's rows 2.. (shifted by 0.25) as the prefix, delay 2, printed with
what the server says it inpainted.

usage: peer.py NAMESPACE RAW_RGB WIDTH HEIGHT INSTRUCTION PROPRIO_CSV SEED N
"""

import ctypes
import importlib.util
import json
import pathlib
import sys
import time

import iceoryx2 as iox2

_wire = pathlib.Path(__file__).resolve().parents[2] / "client" / "python" / "src" / "lmoe" / "wire.py"
_spec = importlib.util.spec_from_file_location("lmoe_wire", _wire)
w = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(w)


def main():
    ns, raw_path, width, height, instruction, proprio_csv, seed, n = sys.argv[1:9]
    width, height, seed, n = int(width), int(height), int(seed), int(n)
    proprio = [float(v) for v in proprio_csv.split(",")]
    pixels = pathlib.Path(raw_path).read_bytes()
    assert len(pixels) == width * height * 3

    iox2.set_log_level(iox2.LogLevel.Error)
    names = w.service_names(ns)
    node = (iox2.NodeBuilder.new()
            .signal_handling_mode(iox2.SignalHandlingMode.Disabled)
            .create(iox2.ServiceType.Ipc))

    def svc(name):
        return node.service_builder(iox2.ServiceName.new(names[name]))

    frames = (svc("frames").publish_subscribe(iox2.Slice[ctypes.c_uint8])
              .user_header(w.FrameHeader).open())
    publisher = frames.publisher_builder().initial_max_slice_len(len(pixels)).create()
    wake = svc("server_wake").event().open().notifier_builder().create()
    woken = svc("client_wake").event().open().listener_builder().create()
    act = svc("act").request_response(w.ActRequest, w.ActionChunk).open()
    client = act.client_builder().create()
    control = svc("control").request_response(w.ControlRequest, w.ControlResponse).open()
    ctl = control.client_builder().create()

    def wait_for(pending, what):
        """Wait for a response; clean up dead nodes meanwhile so a dead server is noticed."""
        deadline = time.monotonic() + 60
        while True:
            resp = pending.receive()
            if resp is not None:
                return resp
            if time.monotonic() > deadline:
                raise SystemExit(f"{what}: no response within 60 s")
            node.try_cleanup_dead_nodes()
            if not pending.is_connected and not pending.has_response:
                raise SystemExit(f"{what}: the server went away")
            woken.timed_wait(iox2.Duration.from_millis(100))

    # What to send: the live checkpoint's shapes, from a status request.
    st = w.ControlRequest()
    st.protocol = w.PROTOCOL_VERSION
    st.op = w.OP_STATUS
    st.request_id = 1
    pending = ctl.send_copy(st)
    wake.notify_with_custom_event_id(iox2.EventId.new(w.WAKE_CONTROL))
    status = wait_for(pending, "status").payload().contents
    print(json.dumps({"status": w.STATUS.get(status.status, str(status.status)),
                      "proprio_dim": status.live_proprio_dim, "action_dim": status.live_action_dim,
                      "horizon": status.live_horizon}), flush=True)
    if len(proprio) != status.live_proprio_dim:
        raise SystemExit(f"the policy wants {status.live_proprio_dim} proprio values, got {len(proprio)}")

    # Camera: write the pixels straight into the loaned slice, stamp the header, send.
    sample = publisher.loan_slice_uninit(len(pixels))
    ctypes.memmove(sample.payload().as_ptr(), pixels, len(pixels))
    h = sample.user_header().contents
    h.protocol = w.PROTOCOL_VERSION
    h.format = w.PIXEL_RGB8
    h.sequence = 1
    h.capture_ns = w.monotonic_ns()
    h.width, h.height, h.stride = width, height, width * 3
    h.publish_ns = w.monotonic_ns()
    sample.assume_init().send()
    wake.notify_with_custom_event_id(iox2.EventId.new(w.WAKE_FRAME))

    first_rows = None

    def plain(i):
        req = w.ActRequest()
        req.protocol = w.PROTOCOL_VERSION
        req.request_id = 1000 + i
        req.frame_selector = w.FRAME_AT_LEAST
        req.min_frame_sequence = 1
        req.max_frame_age_ns = 600_000_000_000
        req.has_noise_seed = 1
        req.noise_seed = seed + i
        req.proprio_len = len(proprio)
        for j, v in enumerate(proprio):
            req.proprio[j] = v
        text = instruction.encode("utf-8")
        req.instruction_len = len(text)
        ctypes.memmove(req.instruction, text, len(text))
        return req

    for i in range(n):
        req = plain(i)
        req.sent_ns = w.monotonic_ns()
        pending = client.send_copy(req)
        wake.notify_with_custom_event_id(iox2.EventId.new(w.WAKE_ACT))
        c = wait_for(pending, f"request {req.request_id}").payload().contents
        if first_rows is None:
            first_rows = c.action_rows()
        print(json.dumps({
            "request_id": c.request_id,
            "status": w.STATUS.get(c.status, str(c.status)),
            "error": c.error_text(),
            "frame_sequence": c.frame_sequence,
            "checkpoint_version": c.checkpoint_version,
            "experts": list(c.experts[: c.n_steps]),
            "actions": c.action_rows(),
        }), flush=True)

    # Real-time chunking: NS/act_rtc, an ActRequest and the prefix.
    act_rtc = svc("act_rtc").request_response(w.ActRequestRtc, w.ActionChunkRtc).open()
    rtc_client = act_rtc.client_builder().create()
    r = w.ActRequestRtc()
    r.request = plain(n)
    prefix = [[v + 0.25 for v in row] for row in first_rows[2:]]
    dim = len(prefix[0])
    for i, row in enumerate(prefix):
        for j, v in enumerate(row):
            r.prefix[i * dim + j] = v
    r.prefix_rows, r.prefix_dim, r.delay = len(prefix), dim, 2
    r.request.sent_ns = w.monotonic_ns()
    pending = rtc_client.send_copy(r)
    wake.notify_with_custom_event_id(iox2.EventId.new(w.WAKE_ACT))
    out = wait_for(pending, "rtc request").payload().contents
    c = out.chunk
    print(json.dumps({
        "request_id": c.request_id,
        "status": w.STATUS.get(c.status, str(c.status)),
        "error": c.error_text(),
        "rtc": {"offset": out.rtc.offset, "delay": out.rtc.delay, "prefix_rows": out.rtc.prefix_rows},
        "prefix": prefix,
        "actions": c.action_rows(),
    }), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
