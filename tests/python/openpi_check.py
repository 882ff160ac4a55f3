"""Drives `lmoe bridge --side openpi` with the real openpi-client (PyPI), as robot code does.

Usage: openpi_check.py MODE HOST PORT [WORKDIR]. Prints one JSON object; tests/tests/openpi.rs
checks it (chunks against `lmoe infer`, every refusal by its message).

Modes:
  main      metadata, chunks to compare with `lmoe infer`, eight clients at once, a Runtime
            with ActionChunkBroker on a small environment, every bad input class, a client
            killed mid-request, slow and half-open connections, /healthz
  guarded   a gateway with an API key and --max-rate 2
  tls       wss:// with the certificate in SSL_CERT_FILE; plain ws:// is refused
  fails     one infer on a gateway whose server is dead: the error and how long it took
  until-ok  new clients until one gets a chunk (the server came back), at most 90 s
"""

import json
import os
import socket
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import websockets.sync.client
from openpi_client import action_chunk_broker, msgpack_numpy
from openpi_client.base_policy import BasePolicy
from openpi_client.runtime import environment, runtime
from openpi_client.runtime.agents import policy_agent
from openpi_client.websocket_client_policy import WebsocketClientPolicy
from PIL import Image

PROMPT = "stack the green cube on the blue one"


def image(seed, h=48, w=64):
    return np.random.default_rng(seed).integers(0, 256, size=(h, w, 3), dtype=np.uint8)


def obs(seed, state=None, prompt=PROMPT, noise_seed=None, **extra):
    o = {
        "observation/image": image(seed),
        "observation/state": np.asarray(state if state is not None else [0.1, -0.2, 0.3, 0, 0, 0.5, -1], np.float32),
        "prompt": prompt,
    }
    if noise_seed is not None:
        o["noise_seed"] = noise_seed
    o.update(extra)
    return o


def refusal(host, port, observation, **kw):
    """The error text a bad observation gets, and whether the connection closed after it."""
    c = WebsocketClientPolicy(host, port, **kw)
    try:
        c.infer(observation)
        return {"error": None}
    except RuntimeError as e:
        text = str(e)
    try:
        c._ws.recv(timeout=5)
        closed = False
    except websockets.exceptions.ConnectionClosed:
        closed = True
    return {"error": text, "closed": closed}


def raw(host, port, payload):
    """Send one raw frame (bytes or text) on a plain WebSocket; the text that comes back."""
    with websockets.sync.client.connect(f"ws://{host}:{port}", compression=None, max_size=None) as ws:
        ws.recv(timeout=5)  # metadata
        ws.send(payload)
        return ws.recv(timeout=30)


def cases(c, work):
    """Chunks to compare with `lmoe infer`: HWC and CHW images, float32 and float64 states."""
    cases = []
    for i, (chw, dtype) in enumerate([(False, np.float32), (True, np.float64), (False, np.float64)]):
        img = image(100 + i)
        Image.fromarray(img).save(os.path.join(work, f"case{i}.png"))
        state = np.asarray([0.1 * i, -0.2, 0.3, 0, 0, 0.5, -1], dtype)
        o = {
            "observation/image": np.ascontiguousarray(img.transpose(2, 0, 1)) if chw else img,
            "observation/state": state,
            "prompt": f"{PROMPT} {i}",
            "noise_seed": 40 + i,
        }
        r = c.infer(o)
        a = r["actions"]
        cases.append({
            "png": f"case{i}.png",
            "prompt": o["prompt"],
            "state": [float(x) for x in np.asarray(state, np.float32)],
            "seed": 40 + i,
            "actions": a.tolist(),
            "dtype": str(a.dtype),
            "server_timing": r["server_timing"],
            "lmoe": r["lmoe"],
        })
    return cases


def main(host, port, work):
    out = {}
    c = WebsocketClientPolicy(host, port)
    md = c.get_server_metadata()
    out["metadata"] = md
    out["cases"] = cases(c, work)

    # Eight clients at once, each its own image, prompt and seed; then the same observations
    # one by one on one client: every concurrent chunk must be its own.
    def conc(i, into):
        p = WebsocketClientPolicy(host, port)
        into[i] = p.infer(obs(200 + i, prompt=f"{PROMPT} robot {i}", noise_seed=300 + i))["actions"]

    got = {}
    threads = [threading.Thread(target=conc, args=(i, got)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    same = [bool(np.array_equal(got[i], c.infer(obs(200 + i, prompt=f"{PROMPT} robot {i}", noise_seed=300 + i))["actions"])) for i in range(8)]
    distinct = len({got[i].tobytes() for i in range(8)})
    out["concurrent"] = {"answered": len(got), "equal_to_sequential": same, "distinct": distinct}

    # A Runtime with ActionChunkBroker, as openpi's examples run: the environment applies each
    # row the broker hands out; a counting policy records the chunks it was given.
    class Counting(BasePolicy):
        def __init__(self, inner):
            self.inner, self.chunks = inner, []

        def infer(self, o):
            r = self.inner.infer(o)
            self.chunks.append(r["actions"])
            return r

        def reset(self):
            self.inner.reset()

    class Table(environment.Environment):
        def __init__(self):
            self.applied, self.state, self.steps = [], None, 0

        def reset(self):
            self.state, self.steps = np.zeros(7, np.float32), 0

        def is_episode_complete(self):
            return self.steps >= 12

        def get_observation(self):
            return obs(int(self.steps), state=self.state.copy(), noise_seed=500 + self.steps)

        def apply_action(self, action):
            a = np.asarray(action["actions"], np.float32)
            self.applied.append(a)
            self.state = self.state + 0.01 * a[:7]
            self.steps += 1

    steps = int(md["n_action_steps"])
    counting = Counting(WebsocketClientPolicy(host, port))
    env = Table()
    rt = runtime.Runtime(env, policy_agent.PolicyAgent(action_chunk_broker.ActionChunkBroker(counting, steps)), [], num_episodes=1, max_episode_steps=12)
    rt.run()
    rows_match = all(np.array_equal(env.applied[k], counting.chunks[k // steps][k % steps]) for k in range(len(env.applied)))
    out["runtime"] = {"applied": len(env.applied), "chunks": len(counting.chunks), "rows_match": rows_match, "steps": steps}

    # Every bad input class, each by its message; the gateway serves on after each.
    bad = {}
    o = obs(1)
    del o["observation/image"]
    bad["missing_key"] = refusal(host, port, o)
    bad["float_image"] = refusal(host, port, obs(1, **{"observation/image": np.zeros((8, 8, 3), np.float32)}))
    bad["wrong_shape"] = refusal(host, port, obs(1, **{"observation/image": np.zeros((8, 8, 4), np.uint8)}))
    bad["nan_state"] = refusal(host, port, obs(1, state=[0.1, float("nan"), 0, 0, 0, 0, 0]))
    bad["wrong_state_dim"] = refusal(host, port, obs(1, state=[0.1, 0.2]))
    o = obs(1)
    del o["prompt"]
    bad["missing_prompt"] = refusal(host, port, o)
    bad["overlong_prompt"] = refusal(host, port, obs(1, prompt="x" * 600))
    bad["oversized"] = refusal(host, port, obs(1, **{"observation/image": np.zeros((800, 800, 3), np.uint8)}))
    bad["tiny_image"] = refusal(host, port, obs(1, **{"observation/image": np.zeros((2, 2, 3), np.uint8)}))
    bad["not_msgpack"] = {"error": raw(host, port, b"\x81\xa1")}
    bad["text_frame"] = {"error": raw(host, port, "hello")}
    out["bad"] = bad
    # A client killed mid-request: its chunk has nowhere to go; nothing else notices.
    code = (
        "import os, sys, numpy as np; from openpi_client.websocket_client_policy import WebsocketClientPolicy as W;"
        f"c = W('{host}', {port}); img = np.zeros((48, 64, 3), np.uint8);"
        "c._ws.send(c._packer.pack({'observation/image': img, 'observation/state': np.zeros(7, np.float32), 'prompt': 'x'}));"
        "os._exit(0)"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=60)
    time.sleep(0.5)
    out["after_killed_client"] = WebsocketClientPolicy(host, port).infer(obs(7, noise_seed=1))["actions"].shape
    # Slow and half-open peers: a request head that never finishes and a WebSocket that goes
    # quiet are closed by the gateway's timeouts.
    s = socket.create_connection((host, port))
    s.sendall(b"GET / HTTP/1.1\r\nHost: x\r\n")
    t = time.monotonic()
    s.settimeout(30)
    try:
        data = s.recv(100)
    except ConnectionResetError:
        data = b""
    out["slow_head"] = {"closed_after_s": time.monotonic() - t, "data": data.decode(errors="replace")}
    s.close()
    with websockets.sync.client.connect(f"ws://{host}:{port}", compression=None, max_size=None, ping_interval=None) as ws:
        ws.recv(timeout=5)
        t = time.monotonic()
        try:
            ws.recv(timeout=30)
            quiet = None
        except websockets.exceptions.ConnectionClosed:
            quiet = time.monotonic() - t
    out["quiet_closed_after_s"] = quiet
    with urllib.request.urlopen(f"http://{host}:{port}/healthz", timeout=10) as r:
        out["healthz"] = [r.status, r.read().decode()]
    out["still_serving"] = WebsocketClientPolicy(host, port).infer(obs(3, noise_seed=2))["actions"].shape
    return out


def guarded(host, port):
    out = {}
    for name, key in [("no_key", None), ("wrong_key", "nope")]:
        try:
            WebsocketClientPolicy(host, port, api_key=key)
            out[name] = "connected"
        except websockets.exceptions.InvalidStatus as e:
            out[name] = e.response.status_code
    c = WebsocketClientPolicy(host, port, api_key="s3cret-key")
    out["with_key"] = c.infer(obs(1, noise_seed=1))["actions"].shape
    try:
        for i in range(10):
            c.infer(obs(1, noise_seed=i))
        out["rate"] = "never refused"
    except RuntimeError as e:
        out["rate"] = str(e)
    return out


def tls(host, port):
    """wss:// with the certificate in SSL_CERT_FILE (set by the caller); plain ws:// fails."""
    out = {"shape": WebsocketClientPolicy(f"wss://{host}:{port}").infer(obs(1, noise_seed=1))["actions"].shape}
    try:
        WebsocketClientPolicy(f"ws://{host}:{port}")
        out["plain"] = "connected"
    except Exception as e:  # the TLS listener refuses a plain handshake; any error will do
        out["plain"] = type(e).__name__
    return out


def fails(host, port):
    c = WebsocketClientPolicy(host, port)
    t = time.monotonic()
    try:
        c.infer(obs(1, noise_seed=1))
        return {"error": None}
    except RuntimeError as e:
        return {"error": str(e), "after_s": time.monotonic() - t}


def only_cases(host, port, work):
    """The chunks to compare with `lmoe infer`, and nothing else."""
    return {"cases": cases(WebsocketClientPolicy(host, port), work)}


def until_ok(host, port):
    t, last = time.monotonic(), None
    while time.monotonic() - t < 90:
        try:
            c = WebsocketClientPolicy(host, port)
            return {"shape": c.infer(obs(1, noise_seed=1))["actions"].shape, "after_s": time.monotonic() - t, "metadata": c.get_server_metadata()}
        except (RuntimeError, OSError, websockets.exceptions.WebSocketException) as e:
            last = str(e)
            time.sleep(0.5)
    return {"error": last}


if __name__ == "__main__":
    mode, host, port = sys.argv[1], sys.argv[2], int(sys.argv[3])
    r = {"main": lambda: main(host, port, sys.argv[4]), "guarded": lambda: guarded(host, port), "tls": lambda: tls(host, port),
         "fails": lambda: fails(host, port), "until-ok": lambda: until_ok(host, port),
         "cases": lambda: only_cases(host, port, sys.argv[4])}[mode]()
    print(json.dumps(r, default=lambda x: list(x) if isinstance(x, tuple) else str(x)))
