"""The lmoe Python package against the real Rust server (started here, tiny backbone).

Run by tests/tests/python_package.rs with the package installed by pip into a scratch
directory, and these variables:
  LMOE_BIN        the lmoe binary of the build under test
  LMOE_FRAME_PNG  a 640x480 test frame, LMOE_FRAME_RAW the same pixels as packed RGB8
  LMOE_PACKAGE_DIR  where the installed package must be imported from
"""

import ctypes
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import tempfile
import time
import unittest

import numpy as np

import lmoe
from lmoe.client import Chunk

BIN = os.environ["LMOE_BIN"]
FRAME_PNG = os.environ["LMOE_FRAME_PNG"]
FRAME = np.frombuffer(pathlib.Path(os.environ["LMOE_FRAME_RAW"]).read_bytes(), np.uint8).reshape(480, 640, 3)
INSTR = "stack the green cube on the blue one"
PROPRIO = [0.1, -0.2, 0.3, 0.0, 0.0, 0.5, -1.0]
README = pathlib.Path(__file__).resolve().parents[1] / "README.md"


def namespace(tag):
    return f"lmoe-test/py-{tag}-{os.getpid()}-{time.monotonic_ns() % 1_000_000_000}"


class Server:
    """`lmoe serve --backbone tiny` in its own namespace; killed at exit."""

    def __init__(self, ns, *extra, logs):
        self.ns, self.extra, self.logs = ns, list(extra), logs
        self.proc = None
        self.start()

    def start(self):
        with open(pathlib.Path(self.logs) / f"server-{time.monotonic_ns()}.log", "wb") as log:
            self.proc = subprocess.Popen([BIN, "serve", "--namespace", self.ns, "--backbone", "tiny",
                                          "--max-frame-age", "60000ms", *self.extra],
                                         stdout=log, stderr=subprocess.STDOUT)
        ctl = lmoe.ControlClient(self.ns)
        end = time.monotonic() + 60
        while True:
            try:
                if ctl.status(timeout=2).status == "ok":
                    return
            except lmoe.LmoeError:
                pass
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError(f"server did not come up (exit {self.proc.poll()})")
            time.sleep(0.05)

    def kill(self):
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait()

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.kill()


def infer(seed, checkpoint="default"):
    out = subprocess.run([BIN, "infer", "--backbone", "tiny", "--checkpoint", checkpoint, "--image",
                          FRAME_PNG, "--instruction", INSTR,
                          "--proprio=" + ",".join(str(v) for v in PROPRIO),
                          "--noise-seed", str(seed), "--json"], capture_output=True, check=True)
    return np.array(json.loads(out.stdout)["actions"], dtype=np.float32)


class WithServer(unittest.TestCase):
    extra = ()

    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.ns = namespace(cls.__name__.lower())
        cls.server = Server(cls.ns, *cls.extra, logs=cls.tmp.name)

    @classmethod
    def tearDownClass(cls):
        cls.server.stop()
        cls.tmp.cleanup()


class TheInstalledPackage(unittest.TestCase):
    def test_is_the_one_imported(self):
        want = pathlib.Path(os.environ["LMOE_PACKAGE_DIR"]).resolve()
        self.assertTrue(pathlib.Path(lmoe.__file__).resolve().is_relative_to(want), lmoe.__file__)
        self.assertTrue((pathlib.Path(lmoe.__file__).parent / "py.typed").exists(), "typed package")


class ActCameraStatus(WithServer):
    def test_camera_publish_then_act_equals_infer(self):
        camera = lmoe.CameraPublisher(self.ns)
        frame = camera.publish(FRAME)
        self.assertEqual(frame.sequence, 1)
        policy = lmoe.PolicyClient(self.ns)
        for i in range(3):
            c = policy.act(PROPRIO, INSTR, noise_seed=40 + i, min_frame_sequence=frame.sequence)
            self.assertIsInstance(c, Chunk)
            self.assertEqual(c.status, "ok")
            self.assertEqual(c.frame_sequence, frame.sequence)
            self.assertEqual(c.actions.shape, (8, 7))
            self.assertEqual(c.actions.dtype, np.float32)
            self.assertLess(np.abs(c.actions - infer(40 + i)).max(), 1e-5, f"request {i}")
            # Every stamp is there and in order, ending before this client took the chunk.
            s = [c.stamps[k] for k in lmoe.client.STAGES]
            self.assertEqual(s[0], frame.capture_ns)
            self.assertEqual(s, sorted(s), c.stamps)
            self.assertLessEqual(s[-1], c.received_ns)
            self.assertEqual(len(c.experts), len(c.timesteps))
            self.assertEqual(c.gate.shape[0], len(c.experts))

    def test_status_reports_the_live_checkpoint_and_counters(self):
        st = lmoe.ControlClient(self.ns).status()
        self.assertEqual(st.status, "ok")
        self.assertEqual((st.proprio_dim, st.action_dim, st.horizon, st.action_steps), (7, 7, 8, 4))
        self.assertGreaterEqual(st.live_version, 1)
        self.assertIn("requests", st.counters)
        self.assertGreater(st.counters["uptime_ns"], 0)
        self.assertEqual(st.history[0].status, "ok", st.history)

    def test_bad_input_is_refused_clearly(self):
        camera = lmoe.CameraPublisher(self.ns)
        with self.assertRaisesRegex(lmoe.BadInput, r"\[height, width, 3\] uint8"):
            camera.publish(np.zeros((480, 640), np.uint8))
        with self.assertRaisesRegex(lmoe.BadInput, "larger than the camera's buffer"):
            camera.publish(np.zeros((1080, 1920, 3), np.uint8))
        policy = lmoe.PolicyClient(self.ns)
        with self.assertRaisesRegex(lmoe.BadInput, "at most 32"):
            policy.send(np.zeros(33), INSTR)
        with self.assertRaisesRegex(lmoe.BadInput, "at most 512"):
            policy.send(PROPRIO, "x" * 513)
        camera.publish(FRAME)
        with self.assertRaises(lmoe.Rejected) as e:
            policy.act(PROPRIO[:6], INSTR)
        self.assertEqual(e.exception.status, "bad_proprio")
        with self.assertRaises(lmoe.Rejected) as e:
            policy.act([float("nan")] + PROPRIO[1:], INSTR)
        self.assertEqual(e.exception.status, "bad_proprio")
        # check=False hands the refusal back as a chunk with its status and text.
        c = policy.act(PROPRIO[:6], INSTR, check=False)
        self.assertEqual(c.status, "bad_proprio")
        self.assertIn("7", c.error)


class NamedCameras(WithServer):
    extra = ("--cameras", "wrist")

    def test_a_request_names_its_camera_and_the_chunk_every_streams_sequence(self):
        # Also: a plain request's action period comes back in its chunk.
        default = lmoe.CameraPublisher(self.ns)
        wrist = lmoe.CameraPublisher(self.ns, camera="wrist")
        d = default.publish(FRAME[:, ::-1].copy())  # another picture on the default stream
        for _ in range(3):
            f = wrist.publish(FRAME)
        policy = lmoe.PolicyClient(self.ns)
        c = policy.act(PROPRIO, INSTR, noise_seed=41, camera="wrist", min_frame_sequence=f.sequence)
        self.assertEqual(c.frame_sequence, f.sequence)
        self.assertEqual(c.cameras, (("wrist", f.sequence), ("", d.sequence)))
        self.assertLess(np.abs(c.actions - infer(41)).max(), 1e-5, "the wrist's pixels were used")
        self.assertEqual(c.action_period_ns, 0, "no period sent, none echoed")
        c = policy.act(PROPRIO, INSTR, noise_seed=41, action_period=0.02)
        self.assertEqual(c.cameras, (("", d.sequence), ("wrist", f.sequence)))
        self.assertEqual(c.action_period_ns, 20_000_000, "the chunk says the period its rows are for")
        with self.assertRaises(lmoe.BadInput):
            policy.send(PROPRIO, INSTR, action_period=0)
        self.assertGreater(np.abs(c.actions - infer(41)).max(), 1e-4, "the default stream's picture differs")
        r = policy.act(PROPRIO, INSTR, camera="top", check=False)
        self.assertEqual(r.status, "bad_request")
        self.assertIn("'top' is not followed", r.error)
        with self.assertRaises(lmoe.BadInput):
            policy.send(PROPRIO, INSTR, camera="a/b")
        with self.assertRaises(lmoe.BadInput):
            lmoe.CameraPublisher(self.ns, camera="x" * 33)
        with self.assertRaises(lmoe.NoServer):
            lmoe.CameraPublisher(self.ns, camera="top")


class RealTimeChunking(WithServer):
    def test_an_rtc_request_holds_its_delayed_rows(self):
        camera = lmoe.CameraPublisher(self.ns)
        seq = camera.publish(FRAME).sequence
        policy = lmoe.PolicyClient(self.ns)
        plain = policy.act(PROPRIO, INSTR, noise_seed=5, min_frame_sequence=seq)
        self.assertIsNone(plain.rtc)
        # The leftover of a previous chunk: rows unlike what this observation gives.
        prefix = plain.actions[2:] + 0.3 + 0.01 * np.arange(6 * 7, dtype=np.float32).reshape(6, 7)
        # By default only the delay's rows overlap, held.
        c = policy.act(PROPRIO, INSTR, noise_seed=5, min_frame_sequence=seq, rtc=lmoe.Rtc(prefix, delay=3))
        self.assertEqual(c.rtc, lmoe.RtcResult(action_period_ns=0, offset=0, delay=3, prefix_rows=3))
        np.testing.assert_allclose(c.actions[:3], prefix[:3], atol=1e-4)
        # An execution horizon of 2 makes the overlap 8 - 2 rows: 3 held, the rest blended.
        c = policy.act(PROPRIO, INSTR, noise_seed=5, min_frame_sequence=seq,
                       rtc=lmoe.Rtc(prefix, delay=3, execution_horizon=2))
        self.assertEqual(c.rtc, lmoe.RtcResult(action_period_ns=0, offset=0, delay=3, prefix_rows=6))
        np.testing.assert_allclose(c.actions[:3], prefix[:3], atol=1e-4)
        self.assertGreater(np.abs(c.actions[3] - prefix[3]).max(), 1e-4, "row d is blended, not held")
        self.assertGreater(np.abs(c.actions - plain.actions).max(), 1e-3, "the prefix changed the chunk")
        # With a period and a start two and a half periods after the capture: held from row 2.
        start = c.stamps["capture_ns"] + 2_500_000_000
        s = policy.act(PROPRIO, INSTR, noise_seed=5, min_frame_sequence=seq,
                       rtc=lmoe.Rtc(prefix, delay=2, action_period=1.0, prefix_start_ns=start))
        self.assertEqual((s.rtc.offset, s.rtc.delay, s.rtc.action_period_ns), (2, 2, 1_000_000_000))
        np.testing.assert_allclose(s.actions[2:4], prefix[:2], atol=1e-4)
        # Plain requests are still served on the same client.
        again = policy.act(PROPRIO, INSTR, noise_seed=5, min_frame_sequence=seq)
        np.testing.assert_array_equal(again.actions, plain.actions)

    def test_bad_rtc_input_is_refused_clearly(self):
        camera = lmoe.CameraPublisher(self.ns)
        camera.publish(FRAME)
        policy = lmoe.PolicyClient(self.ns)
        rows = np.zeros((4, 7), np.float32)
        with self.assertRaisesRegex(lmoe.BadInput, "not within the prefix's 4 rows"):
            policy.send(PROPRIO, INSTR, rtc=lmoe.Rtc(rows, delay=5))
        with self.assertRaisesRegex(lmoe.BadInput, r"\[rows, dim\]"):
            policy.send(PROPRIO, INSTR, rtc=lmoe.Rtc(np.zeros(7), delay=0))
        with self.assertRaises(lmoe.Rejected) as e:
            policy.act(PROPRIO, INSTR, rtc=lmoe.Rtc(np.zeros((4, 5), np.float32), delay=1))
        self.assertEqual(e.exception.status, "bad_request")
        bad = rows.copy()
        bad[3, 0] = float("nan")
        with self.assertRaisesRegex(lmoe.BadInput, "row 3 holds a non-finite value"):
            policy.send(PROPRIO, INSTR, rtc=lmoe.Rtc(bad, delay=1))
        # Past the client's check, the server refuses it too (a row it would not even use).
        raw = lmoe.wire.ActRequestRtc()
        raw.request.protocol = lmoe.wire.PROTOCOL_VERSION
        raw.request.instruction_len = len(INSTR)
        raw.request.instruction[:len(INSTR)] = list(INSTR.encode())
        raw.request.proprio_len = len(PROPRIO)
        raw.request.proprio[:len(PROPRIO)] = PROPRIO
        raw.prefix_rows, raw.prefix_dim, raw.delay = 4, 7, 1
        raw.prefix[:28] = [float(v) for v in bad.ravel()]
        chunk = policy.wait(policy.send_raw_rtc(raw))
        self.assertEqual(chunk.status, "bad_request")
        self.assertIn("row 3 holds a non-finite value", chunk.error)


class Swap(WithServer):
    @classmethod
    def setUpClass(cls):
        cls.ckdir = tempfile.TemporaryDirectory()
        subprocess.run([BIN, "make-checkpoint", "--config", "tiny", "--seed", "11", "--out",
                        os.path.join(cls.ckdir.name, "a.safetensors")], check=True, capture_output=True)
        pathlib.Path(cls.ckdir.name, "broken.safetensors").write_bytes(b"not a checkpoint")
        cls.extra = ("--checkpoint-dir", cls.ckdir.name)
        super().setUpClass()

    def test_swap_waits_for_the_load_and_the_next_chunk_uses_it(self):
        ctl = lmoe.ControlClient(self.ns)
        before = ctl.status().live_version
        r = ctl.swap("a.safetensors", wait=True)
        self.assertEqual(r.status, "ok")
        self.assertEqual(r.live_version, before + 1)
        camera = lmoe.CameraPublisher(self.ns)  # kept: a dropped publisher's frames are gone
        camera.publish(FRAME)
        c = lmoe.PolicyClient(self.ns).act(PROPRIO, INSTR, noise_seed=5)
        self.assertEqual(c.checkpoint_version, before + 1)
        self.assertEqual(c.checkpoint_hash, r.live_hash)
        want = infer(5, os.path.join(self.ckdir.name, "a.safetensors"))
        self.assertLess(np.abs(c.actions - want).max(), 1e-5)
        self.assertTrue(ctl.status().live_source.endswith("a.safetensors"))

    def test_a_bad_swap_raises_and_keeps_the_live_checkpoint(self):
        ctl = lmoe.ControlClient(self.ns)
        live = ctl.status().live_hash
        with self.assertRaises(lmoe.Rejected) as e:
            ctl.swap("broken.safetensors", wait=True)
        self.assertEqual(e.exception.status, "bad_checkpoint", e.exception.message)
        with self.assertRaises(lmoe.Rejected) as e:
            ctl.swap("/etc/passwd", wait=True)
        self.assertEqual(e.exception.status, "path_not_allowed")
        self.assertEqual(ctl.status().live_hash, live)


class HeadSets(WithServer):
    """Two head sets on one backbone: requests and swaps name theirs."""

    @classmethod
    def setUpClass(cls):
        cls.ckdir = tempfile.TemporaryDirectory()
        for name, seed in (("a", "11"), ("b", "12")):
            subprocess.run([BIN, "make-checkpoint", "--config", "tiny", "--seed", seed, "--out",
                            os.path.join(cls.ckdir.name, f"{name}.safetensors")], check=True, capture_output=True)
        a, b = (os.path.join(cls.ckdir.name, f"{n}.safetensors") for n in "ab")
        cls.extra = ("--checkpoint", f"arm-a={a}", "--checkpoint", f"arm-b={a}")
        super().setUpClass()

    def test_requests_and_swaps_name_their_head_set_and_deadlines_are_reported(self):
        a, b = (os.path.join(self.ckdir.name, f"{n}.safetensors") for n in "ab")
        ctl = lmoe.ControlClient(self.ns)
        self.assertEqual([(h.name, h.version) for h in ctl.status().head_sets], [("arm-a", 1), ("arm-b", 2)])
        r = ctl.swap(b, wait=True, heads="arm-b")
        self.assertEqual(r.status, "ok")
        camera = lmoe.CameraPublisher(self.ns)
        camera.publish(FRAME)
        client = lmoe.PolicyClient(self.ns)
        ca = client.act(PROPRIO, INSTR, noise_seed=5, heads="arm-a", deadline_ns=lmoe.wire.monotonic_ns() + 60 * 10**9)
        cb = client.act(PROPRIO, INSTR, noise_seed=5, heads="arm-b", deadline_ns=1)
        self.assertEqual((ca.heads, ca.checkpoint_version, ca.deadline_missed), ("arm-a", 1, False))
        self.assertEqual((ca.backbone_precision, ca.heads_precision), ("f32", "f32"))
        self.assertEqual((cb.heads, cb.checkpoint_version, cb.deadline_missed), ("arm-b", 3, True))
        self.assertLess(np.abs(ca.actions - infer(5, a)).max(), 1e-5)
        self.assertLess(np.abs(cb.actions - infer(5, b)).max(), 1e-5)
        st = ctl.status()
        self.assertEqual([(h.name, h.version, h.deadline_misses) for h in st.head_sets],
                         [("arm-a", 1, 0), ("arm-b", 3, 1)])
        self.assertEqual((st.counters["deadline_requests"], st.counters["deadline_misses"]), (2, 1))
        self.assertEqual(st.backbone_precision, "f32")
        self.assertEqual([h.precision for h in st.head_sets], ["f32", "f32"])
        self.assertEqual(st.history[-1].heads, "arm-b")
        c = client.act(PROPRIO, INSTR, heads="arm-c", check=False)
        self.assertEqual(c.status, "bad_request")
        self.assertIn("arm-a, arm-b", c.error)
        with self.assertRaises(lmoe.BadInput):
            client.send(PROPRIO, INSTR, heads="not a name")


class OtherProtocol(unittest.TestCase):
    def test_a_server_of_another_protocol_version_is_named_as_such(self):
        class OldActRequest(ctypes.Structure):  # protocol 3's 744 bytes
            _fields_ = [("bytes", ctypes.c_uint64 * 93)]

            @staticmethod
            def type_name():
                return "lmoe::ActRequest"

        ns = namespace("oldproto")
        peer = lmoe.Peer(ns, "old-server")
        held = peer.service("act").request_response(OldActRequest, lmoe.wire.ActionChunk).create()
        with self.assertRaises(lmoe.LmoeError) as e:
            lmoe.PolicyClient(ns).send(PROPRIO, INSTR)
        self.assertNotIsInstance(e.exception, lmoe.NoServer)
        self.assertIn("another protocol version", str(e.exception))
        del held


class FakeClient:
    """Answers request k after `lags[k]` polls (a wait always answers) with a chunk of
    `horizons[k]` rows whose row r is [k, r]."""

    def __init__(self, lags, horizons=None, steps=4):
        self.lags, self.steps = list(lags), steps
        self.horizons = list(horizons) if horizons else [8] * len(self.lags)
        self.sent = []  # (id, proprio, instruction, min_frame_sequence)
        self.polls = {}

    def send(self, proprio, instruction, noise_seed=None, min_frame_sequence=None, max_frame_age=None):
        rid = len(self.sent) + 1
        self.sent.append((rid, list(proprio), instruction, min_frame_sequence))
        self.polls[rid] = 0
        return rid

    def _chunk(self, rid):
        k = rid - 1
        actions = np.array([[k, r] for r in range(self.horizons[k])], np.float32)
        return Chunk(rid, "ok", "", actions, self.steps, 0, 1, 1, np.zeros(0), np.zeros(0),
                     np.zeros((0, 0)), {}, 0)

    def poll(self, rid, deadline=None):
        self.polls[rid] += 1
        return self._chunk(rid) if self.polls[rid] > self.lags[rid - 1] else None

    def wait(self, rid, timeout=5.0):
        return self._chunk(rid)

    def cancel(self, rid):
        pass


class AdapterAlignment(unittest.TestCase):
    obs = {"observation.state": np.zeros((1, 7), np.float32), "task": "push the red block"}

    def test_starts_at_the_row_of_the_ticks_consumed(self):
        # Tick 0 waits for chunk 0 (empty queue) and executes its row 0. With a request at
        # <= 2 rows left (half of n_action_steps), chunk 1 is asked for at tick 6; it is not
        # there at ticks 7 and 8, so tick 8 (queue empty) waits for it: 2 ticks were consumed
        # since its observation, so it starts at row 2.
        fake = FakeClient(lags=[0, 3, 0, 0, 0, 0])
        p = lmoe.LmoePolicy(fake)
        got = [tuple(p.select_action(self.obs)) for _ in range(12)]
        self.assertEqual(got[:8], [(0, r) for r in range(8)])
        self.assertEqual(got[8:10], [(1, 2), (1, 3)])
        self.assertEqual(p.stats.delays[:2], [0, 2])
        self.assertEqual(p.stats.blocked_ticks, 2)
        self.assertEqual(fake.sent[0][2], "push the red block")
        self.assertEqual(fake.sent[0][1], [0.0] * 7, "a batch dimension of 1 is flattened")

    def test_an_early_chunk_replaces_the_queue_at_row_d(self):
        fake = FakeClient(lags=[0, 2, 0, 0])
        p = lmoe.LmoePolicy(fake, request_at=8)  # ask whenever nothing is outstanding
        got = [tuple(p.select_action(self.obs)) for _ in range(6)]
        # Chunk 1 is asked for at tick 1 and found at tick 4 (third poll): 3 ticks consumed.
        self.assertEqual(got[:5], [(0, 0), (0, 1), (0, 2), (0, 3), (1, 3)])
        self.assertEqual(p.stats.delays[:2], [0, 3])
        self.assertEqual(p.stats.blocked_ticks, 1)

    def test_a_chunk_after_its_last_row_is_dropped(self):
        # Chunk 1 has only 2 rows (a checkpoint with a shorter horizon was swapped in) and
        # arrives 3 ticks after its observation: dropped; chunk 0 goes on, chunk 2 is asked for.
        fake = FakeClient(lags=[0, 2, 0], horizons=[8, 2, 8])
        p = lmoe.LmoePolicy(fake, request_at=8)
        got = [tuple(p.select_action(self.obs)) for _ in range(6)]
        self.assertEqual(p.stats.dropped, 1)
        self.assertEqual(got[4:6], [(0, 4), (2, 1)])
        self.assertEqual(p.stats.delays, [0, 1])

    def test_a_forecast_request_starts_its_chunk_after_the_queued_rows(self):
        # Chunk 1 is asked for at tick 6 (no delay known yet: no rows ahead) and starts at row
        # 2 on tick 8. Chunk 2 is asked for at tick 12 with d = 2: the forecast sees the two
        # queued rows and its row 0 is meant for tick 14; it comes at tick 13, so row 7 of
        # chunk 1 runs first and chunk 2's row 0 on tick 14.
        seen = []

        def f(state, rows):
            seen.append(rows.copy())
            return np.full(7, 10.0 * len(rows) + (rows[-1][1] if len(rows) else -1), np.float32)

        fake = FakeClient(lags=[0, 3, 0, 0, 0])
        p = lmoe.LmoePolicy(fake, forecast=f)
        got = [tuple(p.select_action(self.obs)) for _ in range(16)]
        self.assertEqual(got[12:16], [(1, 6), (1, 7), (2, 0), (2, 1)])
        self.assertEqual(p.stats.delays[:3], [0, 2, -1])
        self.assertEqual(fake.sent[1][1], [-1.0] * 7)
        self.assertEqual(fake.sent[2][1], [27.0] * 7, "two rows ahead, the last row 7 of chunk 1")
        np.testing.assert_array_equal(seen[2], [[1, 6], [1, 7]])
        # The lead is the ticks the last answer took (chunk 2: asked at 12, taken at 13), not
        # its lateness against the forecast (-1): chunk 3's request at tick 20 sees one row.
        got += [tuple(p.select_action(self.obs)) for _ in range(6)]
        np.testing.assert_array_equal(seen[3], [[2, 6]])
        with self.assertRaisesRegex(lmoe.LmoeError, "give one"):
            lmoe.LmoePolicy(fake, rtc=True, forecast=f)

    def test_needs_an_instruction(self):
        p = lmoe.LmoePolicy(FakeClient(lags=[0]))
        with self.assertRaisesRegex(lmoe.LmoeError, "no instruction"):
            p.select_action({"observation.state": np.zeros(7)})


class AdapterOnASlowServer(WithServer):
    # 60 ms of inference at 20 ms ticks: each early request lands a few ticks late.
    extra = ("--test-step-delay", "60ms")

    def test_rows_skip_the_ticks_that_passed(self):
        camera = lmoe.CameraPublisher(self.ns)
        p = lmoe.LmoePolicy(lmoe.PolicyClient(self.ns), INSTR, camera=camera,
                            image_key="observation.images.front", noise_seed=100)
        obs = {"observation.state": np.array(PROPRIO, np.float32),
               "observation.images.front": np.transpose(FRAME, (2, 0, 1)).astype(np.float32) / 255}
        seen = 0
        start = time.monotonic()
        for t in range(80):
            time.sleep(max(0.0, start + 0.02 * t - time.monotonic()))
            a = p.select_action(obs)
            if p.stats.chunks > seen:
                seen = p.stats.chunks
                d = p.stats.delays[-1]
                np.testing.assert_array_equal(a, p.last_chunk.actions[d])
        late = p.stats.delays[1:]
        self.assertGreaterEqual(len(late), 5, p.stats)
        self.assertGreaterEqual(min(late), 2, f"a 60 ms step is at least 2 ticks of 20 ms: {late}")
        # The image went through the camera: the chunk used the frame published with its
        # request (the newest one, unless the next request has gone out with a newer one).
        newest = camera.sequence - (1 if p._outstanding is not None else 0)
        self.assertEqual(p.last_chunk.frame_sequence, newest)


    def test_rtc_holds_the_rows_that_ran_while_the_chunk_was_computed(self):
        camera = lmoe.CameraPublisher(self.ns)
        p = lmoe.LmoePolicy(lmoe.PolicyClient(self.ns), INSTR, camera=camera,
                            image_key="observation.images.front", noise_seed=100, rtc=True)
        obs = {"observation.state": np.array(PROPRIO, np.float32),
               "observation.images.front": FRAME}
        seen, held = 0, 0
        start = time.monotonic()
        for t in range(80):
            time.sleep(max(0.0, start + 0.02 * t - time.monotonic()))
            p.select_action(obs)
            if p.stats.chunks > seen:
                seen = p.stats.chunks
                r = p.last_chunk.rtc
                if r is not None and r.delay > 0:
                    # The chunk's first rows are the queued ones the request carried.
                    held += 1
                    self.assertEqual(r.offset, 0)
                    np.testing.assert_allclose(p.last_chunk.actions[:r.delay], p.last_prefix[:r.delay], atol=1e-4)
        self.assertGreaterEqual(held, 4, p.stats)
        self.assertEqual(p.stats.inpainted, held)


class KilledServer(unittest.TestCase):
    def test_timeout_or_gone_then_the_same_client_reconnects(self):
        with tempfile.TemporaryDirectory() as tmp:
            ns = namespace("killed")
            server = Server(ns, "--test-step-delay", "2s", logs=tmp)
            try:
                camera = lmoe.CameraPublisher(ns)
                camera.publish(FRAME)
                policy = lmoe.PolicyClient(ns)
                rid = policy.send(PROPRIO, INSTR, noise_seed=1)
                time.sleep(0.3)
                server.kill()
                t0 = time.monotonic()
                with self.assertRaises((lmoe.ServerGone, lmoe.Timeout)):
                    policy.wait(rid, timeout=3.0)
                self.assertLess(time.monotonic() - t0, 3.5)
                with self.assertRaises((lmoe.NoServer, lmoe.ServerGone, lmoe.Timeout)):
                    policy.act(PROPRIO, INSTR, timeout=1.0)
                server.extra = []
                server.start()
                camera = lmoe.CameraPublisher(ns)
                camera.publish(FRAME)
                end = time.monotonic() + 30
                while True:
                    try:
                        c = policy.act(PROPRIO, INSTR, noise_seed=9, timeout=5.0)
                        break
                    except (lmoe.NoServer, lmoe.ServerGone, lmoe.Timeout):
                        if time.monotonic() > end:
                            raise
                        time.sleep(0.1)
                self.assertEqual(c.status, "ok")
                self.assertLess(np.abs(c.actions - infer(9)).max(), 1e-5)
            finally:
                server.stop()


class ReadmeExample(WithServer):
    def test_the_readme_example_runs_verbatim(self):
        text = README.read_text()
        blocks = re.findall(r"```python\n(.*?)```", text, re.S)
        self.assertTrue(blocks, "client/python/README.md has a python example")
        env = dict(os.environ, LMOE_NAMESPACE=self.ns)
        out = subprocess.run([sys.executable, "-c", blocks[0]], env=env, capture_output=True,
                             text=True, timeout=120)
        self.assertEqual(out.returncode, 0, out.stderr)
        self.assertIn("actions (8, 7)", out.stdout)


if __name__ == "__main__":
    unittest.main()
