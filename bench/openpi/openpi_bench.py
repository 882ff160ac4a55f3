"""The Python half of `lmoe-bench openpi`.

  openpi_bench.py server PORT
      A baseline openpi server: Python `websockets` with openpi-client's msgpack codec,
      serving a constant policy, shaped as openpi's own WebsocketPolicyServer (metadata on
      connect, then one response per observation, with server_timing). Prints "ready".
      An observation may carry `bench_delay_ms`: the policy then sleeps that long before
      answering (a constant policy that takes as long as a real one, so that the client
      waits as long between requests as it does on lmoe).
  openpi_bench.py client HOST PORT N WIDTH HEIGHT [DELAY_MS]
      N requests from openpi-client's WebsocketClientPolicy with a WIDTHxHEIGHT uint8 image,
      one after another. Prints one JSON object: each request's end to end (ns, around
      `infer`) and the server's own time (ns): lmoe's `server_received` to `response_sent`
      stamps when the response has them, else `server_timing.infer_ms`; for lmoe also each
      request's legs (client to gateway, gateway to frame published, published to the server,
      the server's response to the gateway replying, the reply to the client).
"""

import asyncio
import json
import sys
import time

import numpy as np


def server(port):
    import websockets.asyncio.server as ws_server
    from openpi_client import msgpack_numpy

    actions = np.zeros((8, 7), np.float32)

    async def handler(ws):
        packer = msgpack_numpy.Packer()
        await ws.send(packer.pack({"server": "python-constant"}))
        while True:
            try:
                obs = msgpack_numpy.unpackb(await ws.recv())
            except Exception:
                return
            t = time.monotonic()
            if obs.get("bench_delay_ms"):
                time.sleep(obs["bench_delay_ms"] / 1000)  # blocking, as openpi's infer is
            out = {"actions": actions.copy()}
            out["server_timing"] = {"infer_ms": (time.monotonic() - t) * 1000}
            await ws.send(packer.pack(out))

    async def run():
        async with ws_server.serve(handler, "127.0.0.1", port, compression=None, max_size=None):
            print("ready", flush=True)
            await asyncio.Future()

    asyncio.run(run())


def client(host, port, n, w, h, delay_ms):
    from openpi_client.websocket_client_policy import WebsocketClientPolicy

    c = WebsocketClientPolicy(host, port)
    img = np.random.default_rng(0).integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    state = np.asarray([0.1, -0.2, 0.3, 0, 0, 0.5, -1], np.float32)
    e2e, own, legs = [], [], []
    for i in range(n + 10):
        o = {"observation/image": img, "observation/state": state, "prompt": "stack the green cube on the blue one", "noise_seed": i}
        if delay_ms:
            o["bench_delay_ms"] = delay_ms
        t0 = time.monotonic_ns()
        r = c.infer(o)
        t1 = time.monotonic_ns()
        if i < 10:
            continue  # warm-up
        s = r.get("lmoe", {}).get("stamps_ns")
        e2e.append(t1 - t0)
        own.append(s["response_sent"] - s["server_received"] if s else int(r["server_timing"]["infer_ms"] * 1e6))
        if s:
            g = r["lmoe"]
            legs.append([g["gateway_received_ns"] - t0, s["publish"] - g["gateway_received_ns"],
                         s["server_received"] - s["publish"], g["gateway_replying_ns"] - s["response_sent"],
                         t1 - g["gateway_replying_ns"]])
    print(json.dumps({"end_to_end_ns": e2e, "server_ns": own, "legs_ns": legs}))


if __name__ == "__main__":
    if sys.argv[1] == "server":
        server(int(sys.argv[2]))
    else:
        delay = float(sys.argv[7]) if len(sys.argv) > 7 else 0.0
        client(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]), int(sys.argv[5]), int(sys.argv[6]), delay)
