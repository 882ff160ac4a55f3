#!/usr/bin/env python3
"""Meta-World MT10 for lmoe: the scripted experts, demonstrations, and a Python process that
is the camera and the robot of a running `lmoe serve`.

Subcommands (each prints one JSON object per episode on stdout, then a summary line):

  reference --policy expert|random   the scripted expert (with Gaussian action noise) or
                                     uniform random actions, in this harness
  record                             expert demonstrations as JSON lines (the frames as
                                     base64 PNG), which `lmoe-bench metaworld record` writes
                                     as a LeRobotDataset v3
  probe                              frames and object positions for `lmoe sim probe --frames`
  serve                              episodes whose every action comes from `lmoe serve`:
                                     this process renders the camera, publishes the frame
                                     into shared memory, sends the arm's state and the
                                     task's instruction, and executes the chunk

Everything is seeded. A *split* names which task variants (Meta-World's random object and
goal positions) an episode draws from: `demo` variants for demonstrations and `eval`
variants for evaluation come from two different MT10 benchmark seeds derived from --seed,
so they are disjoint (checked by `variants`). Success is Meta-World's own `info["success"]`
within its 500-step limit.

Observation settings: `pixels` (proprio = the hand's position and the gripper opening, 4
values; the objects only through the camera) and `state` (Meta-World's observation as
proprio: the current 18 values and the 3 of the goal, 21 in all; its copy of the previous
step's 18 values is left out because a request carries at most 32 proprio values). Actions are Meta-World's 4 values (hand displacement and grip) in
[-1, 1].

Needs `metaworld` and `mujoco` (PyPI) and, for rendering, an OpenGL for MUJOCO_GL (egl by
default; Debian's libegl1 libegl-mesa0 libgl1-mesa-dri, or libosmesa6 with
MUJOCO_GL=osmesa). `serve` also needs the project's `lmoe` package (found beside this file
when not installed).
"""

import argparse
import base64
import io
import json
import os
import pathlib
import sys
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] == "osmesa":
    os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")

import numpy as np  # noqa: E402

warnings.filterwarnings("ignore", message=".*Constant\\(s\\) may be too high.*")

import metaworld  # noqa: E402
import metaworld.policies as P  # noqa: E402

# The world this harness defines: bump it when anything an episode depends on changes
# (tasks, instructions, splits, camera, observation settings, noise), so records say which.
WORLD_VERSION = "mt10-v1"

# MT10's tasks, their scripted experts and one natural instruction each.
TASKS = [
    ("reach-v3", P.SawyerReachV3Policy, "reach to the goal"),
    ("push-v3", P.SawyerPushV3Policy, "push the puck to the goal"),
    ("pick-place-v3", P.SawyerPickPlaceV3Policy, "pick up the puck and place it at the goal"),
    ("door-open-v3", P.SawyerDoorOpenV3Policy, "open the door"),
    ("drawer-open-v3", P.SawyerDrawerOpenV3Policy, "open the drawer"),
    ("drawer-close-v3", P.SawyerDrawerCloseV3Policy, "close the drawer"),
    ("button-press-topdown-v3", P.SawyerButtonPressTopdownV3Policy, "press the button down from above"),
    ("peg-insert-side-v3", P.SawyerPegInsertionSideV3Policy, "insert the peg into the hole from the side"),
    ("window-open-v3", P.SawyerWindowOpenV3Policy, "slide the window open"),
    ("window-close-v3", P.SawyerWindowCloseV3Policy, "slide the window closed"),
]
NAMES = [t[0] for t in TASKS]
ACTION_DIM = 4
MAX_STEPS = 500
FPS = 80.0  # Meta-World's control step: 5 physics steps of 2.5 ms
CAMERA = "corner"
EXPERT_NOISE = 0.1


def split_seed(seed, split):
    """The MT10 benchmark seed whose variants a split draws from (disjoint per split)."""
    return 1_000_003 * seed + {"demo": 1, "eval": 2}[split]


class World:
    """The MT10 environments of one split, created once, rendering at `size` x `size`."""

    def __init__(self, seed, split, size=224, camera=CAMERA):
        self.mt10 = metaworld.MT10(seed=split_seed(seed, split))
        self.size = size
        self.camera = camera
        self.envs = {}
        self.renderers = {}
        self.variants = {n: [t for t in self.mt10.train_tasks if t.env_name == n] for n in NAMES}

    def env(self, name):
        if name not in self.envs:
            self.envs[name] = self.mt10.train_classes[name]()
        return self.envs[name]

    def reset(self, name, episode, seed):
        """Start episode `episode` of task `name`: its variant is drawn by the seeds."""
        rng = np.random.default_rng([seed, NAMES.index(name), episode])
        variants = self.variants[name]
        variant = int(rng.integers(len(variants)))
        env = self.env(name)
        env.set_task(variants[variant])
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        return env, obs, variant, rng

    def frame(self, env):
        """The camera's RGB frame, upright, drawn without shadows, reflections or skybox: in software
        OpenGL they cost about 3.5x the rest of the frame (112 ms against 32 ms at 112 x 112
        on two loaded cores). One `mujoco.Renderer` per environment, which makes its own GL
        context current on every call: gymnasium's `render()` does not when several
        environments render in one process, and then draws one environment's scene from a
        wrong viewpoint (seen: a reach frame from under the table after a window-open one)."""
        import mujoco

        r = self.renderers.get(id(env))
        if r is None:
            r = mujoco.Renderer(env.model, height=self.size, width=self.size)
            self.renderers[id(env)] = r
        r.update_scene(env.data, camera=self.camera)
        for flag in (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION,
                     mujoco.mjtRndFlag.mjRND_SKYBOX):
            r.scene.flags[flag] = 0
        # Upright: MuJoCo's image of Meta-World's cameras is bottom-up.
        return np.ascontiguousarray(r.render()[::-1])

    def close(self):
        for r in self.renderers.values():
            r.close()
        self.renderers.clear()
        for e in self.envs.values():
            e.close()
        self.envs.clear()


STATE_DIM = {"pixels": 4, "state": 21}


def proprio(obs, setting):
    """The proprio of an observation setting (Meta-World's 39 values: 18 now, 18 the step
    before, 3 of the goal)."""
    if setting == "pixels":
        return np.asarray(obs[:4], dtype=np.float32)
    return np.concatenate([obs[:18], obs[36:39]]).astype(np.float32)


def expert_action(expert, obs, rng, noise):
    """The scripted expert's action with Gaussian noise, clipped to the action range."""
    return np.clip(expert.get_action(obs) + rng.normal(0.0, noise, ACTION_DIM), -1.0, 1.0)


def step(env, act):
    """One control step of `act` (clipped): the observation, whether the task succeeded,
    and whether the episode is over (success, or the 500-step limit)."""
    obs, _, _, truncated, info = env.step(np.clip(act, -1.0, 1.0))
    return obs, bool(info["success"]), bool(info["success"] or truncated)


def png(frame):
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG")
    return buf.getvalue()


def tasks_arg(text):
    if text == "all":
        return list(NAMES)
    names = [NAMES[int(t)] if t.isdigit() else t for t in text.split(",")]
    for n in names:
        if n not in NAMES:
            raise argparse.ArgumentTypeError(f"unknown task '{n}': one of {', '.join(NAMES)} or 0-9")
    return names


def emit(obj):
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def wilson(k, n, z=1.96):
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * np.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def summary(results, extra):
    per_task = {}
    for r in results:
        t = per_task.setdefault(r["task"], {"episodes": 0, "successes": 0})
        t["episodes"] += 1
        t["successes"] += int(r["success"])
    for t in per_task.values():
        t["rate"] = t["successes"] / t["episodes"]
        t["wilson95"] = wilson(t["successes"], t["episodes"])
    n = sum(t["episodes"] for t in per_task.values())
    k = sum(t["successes"] for t in per_task.values())
    emit({"summary": True, "world": WORLD_VERSION, "episodes": n, "successes": k,
          "mean_task_rate": float(np.mean([t["rate"] for t in per_task.values()])) if per_task else 0.0,
          "per_task": per_task, **extra})


def reference(a):
    """The scripted expert (with --noise) or uniform random actions, in this harness."""
    world = World(a.seed, a.split)
    experts = {n: cls() for n, cls, _ in TASKS}
    results = []
    t0 = time.monotonic()
    for name in a.tasks:
        for ep in range(a.episodes):
            env, obs, variant, rng = world.reset(name, ep, a.seed)
            success, steps = False, 0
            for steps in range(1, MAX_STEPS + 1):
                if a.policy == "expert":
                    act = expert_action(experts[name], obs, rng, a.noise)
                else:
                    act = rng.uniform(-1.0, 1.0, ACTION_DIM)
                obs, success, over = step(env, act)
                if over:
                    break
            r = {"task": name, "episode": ep, "variant": variant, "success": success, "steps": steps}
            results.append(r)
            emit(r)
    world.close()
    summary(results, {"policy": a.policy, "noise": a.noise, "split": a.split, "seed": a.seed,
                      "wall_s": time.monotonic() - t0})


def record(a):
    """Expert demonstrations, one JSON line per episode: instruction, proprio, actions and
    the frame before each action (PNG). Only successful episodes are kept (a failed try is
    reported and skipped; the episode index then moves on)."""
    world = World(a.seed, a.split, size=a.size)
    experts = {n: cls() for n, cls, _ in TASKS}
    instruction = {n: text for n, _, text in TASKS}
    t0 = time.monotonic()
    render_s = 0.0
    kept = 0
    for name in a.tasks:
        ep = 0
        done = 0
        while done < a.episodes:
            env, obs, variant, rng = world.reset(name, ep, a.seed)
            states, actions, frames = [], [], []
            success = False
            for _ in range(MAX_STEPS):
                t = time.monotonic()
                frame = world.frame(env)
                render_s += time.monotonic() - t
                act = expert_action(experts[name], obs, rng, a.noise)
                states.append(proprio(obs, a.obs).tolist())
                actions.append(act.astype(np.float32).tolist())
                frames.append(base64.b64encode(png(frame)).decode("ascii"))
                obs, success, over = step(env, act)
                if over:
                    break
            if success:
                emit({"task": name, "instruction": instruction[name], "episode": ep, "variant": variant, "fps": FPS,
                      "state": states, "action": actions, "png": frames})
                done += 1
                kept += 1
            else:
                sys.stderr.write(f"record: {name} episode {ep} (variant {variant}) failed; skipped\n")
            ep += 1
    world.close()
    emit({"summary": True, "world": WORLD_VERSION, "episodes": kept, "obs": a.obs, "size": a.size,
          "fps": FPS, "state_dim": STATE_DIM[a.obs], "action_dim": ACTION_DIM,
          "render_s": render_s, "wall_s": time.monotonic() - t0})


def load_lmoe():
    """The project's `lmoe` package: installed, or the checkout's `client/python/src`."""
    try:
        import lmoe
    except ImportError:
        sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "client/python/src"))
        import lmoe
    return lmoe


def serve(a):
    """Episodes through a running `lmoe serve`: the frame is rendered only when a request
    needs it. The simulation waits for each answer; with --delay D the next request is sent
    D ticks before the queue runs dry and its chunk starts at row D, the rows the arm ran in
    the meantime (a chunk with no row left is dropped, as the Rust executor does); --rtc
    sends those rows as real-time chunking's prefix, which the server holds, and --forecast
    sends the hand as they will leave it and runs the chunk from its row 0. With
    --video the first episodes of each task are also drawn every VIDEO_STRIDE steps, frames
    that no request sees, into a GIF."""
    lmoe = load_lmoe()
    world = World(a.seed, a.split, size=a.size)
    instruction = {n: text for n, _, text in TASKS}
    camera = lmoe.CameraPublisher(a.namespace, max_bytes=a.size * a.size * 3)
    policy = lmoe.PolicyClient(a.namespace)
    results = []
    t0 = time.monotonic()
    render_s = 0.0
    video_s = 0.0  # the frames only a video needs
    wait_s = 0.0
    chunks = 0
    for name in a.tasks:
        for ep in range(a.episodes):
            env, obs, variant, rng = world.reset(name, ep, a.seed)
            queue = []  # rows still to run, in order
            pending = None  # (request id, tick it was sent)
            success, steps, late, dropped_ticks = False, 0, 0, 0
            experts_used = []  # the first DDIM step's expert of each chunk
            expert_steps = None  # DDIM steps routed to each expert
            noise_base = int(rng.integers(2**62))
            film = [] if a.video and ep < a.video_episodes else None
            for steps in range(1, MAX_STEPS + 1):
                if film is not None and (steps - 1) % VIDEO_STRIDE == 0:
                    t = time.monotonic()
                    film.append(world.frame(env))
                    video_s += time.monotonic() - t
                if pending is None and len(queue) <= a.delay:
                    t = time.monotonic()
                    frame = world.frame(env)
                    render_s += time.monotonic() - t
                    camera.publish(frame)
                    state, rtc = proprio(obs, a.obs), None
                    if a.forecast:
                        state = forecast(state, queue, env.action_scale)
                    elif a.rtc and queue:
                        rtc = lmoe.Rtc(prefix=np.stack(queue).astype(np.float32), delay=len(queue))
                    rid = policy.send(state, a.instruction or instruction[name], noise_seed=noise_base + steps,
                                      min_frame_sequence=camera.sequence, action_period=1.0 / FPS, rtc=rtc)
                    pending = (rid, steps, rtc)
                if pending is not None and steps - pending[1] >= a.delay:
                    t = time.monotonic()
                    chunk = policy.wait(pending[0], timeout=a.timeout)
                    wait_s += time.monotonic() - t
                    if not chunk.ok:
                        raise SystemExit(f"lmoe_metaworld: the server refused a request: {chunk.status}: {chunk.error}")
                    chunks += 1
                    experts_used.append(int(chunk.experts[0]))
                    # Every DDIM step's top-1 expert, counted per expert of the gate.
                    routed = np.bincount(chunk.experts, minlength=chunk.gate.shape[1])
                    expert_steps = routed if expert_steps is None else expert_steps + routed
                    if pending[2] is not None and (chunk.rtc is None or chunk.rtc.delay != pending[2].delay):
                        raise SystemExit(f"lmoe_metaworld: the server held {chunk.rtc} of a {pending[2].delay}-row prefix")
                    # The chunk's row 0 is the request's tick, or with --forecast the tick the
                    # forecast was for: now (the simulation waited for it).
                    d = 0 if a.forecast else steps - pending[1]
                    rows = chunk.actions[d:chunk.n_action_steps]
                    if len(rows) == 0:
                        late += 1
                    else:
                        queue = [np.asarray(r, dtype=np.float64) for r in rows]
                    pending = None
                if queue:
                    act = queue.pop(0)
                else:
                    act = np.zeros(ACTION_DIM)  # nothing to run: hold still
                    dropped_ticks += 1
                obs, success, over = step(env, act)
                if over:
                    break
            if pending is not None:
                policy.cancel(pending[0])
            r = {"task": name, "episode": ep, "variant": variant, "success": success, "steps": steps,
                 "late_chunks": late, "idle_ticks": dropped_ticks, "experts": experts_used,
                 "expert_steps": [] if expert_steps is None else expert_steps.tolist()}
            if film is not None:
                film.append(world.frame(env))
                r["video"] = write_gif(pathlib.Path(a.video) / f"{name}-ep{ep}.gif", film,
                                       f"{name} ({a.obs})", success, steps)
            results.append(r)
            emit(r)
    world.close()
    summary(results, {"policy": "served", "obs": a.obs, "split": a.split, "seed": a.seed, "delay": a.delay,
                      "rtc": a.rtc, "forecast": a.forecast,
                      "chunks": chunks, "render_s": render_s, "video_render_s": video_s, "wait_s": wait_s,
                      "wall_s": time.monotonic() - t0})


def forecast(state, queue, action_scale):
    """The proprio as the arm will have it when the queued rows have run: the hand moves by
    each row's first three values times the action scale (Meta-World's mocap target step),
    the rest as now. A model, not the physics: the hand lags its target."""
    state = state.copy()
    for row in queue:
        state[:3] += np.clip(row[:3], -1.0, 1.0) * action_scale
    return state


VIDEO_STRIDE = 8  # control steps per video frame: 10 frames a second at Meta-World's 80 Hz
VIDEO_SIDE = 128


def write_gif(path, frames, title, success, steps):
    """A served episode as an animated GIF at real time (one frame every VIDEO_STRIDE
    steps), VIDEO_SIDE pixels a side, captioned with the task, the step and, on the last
    frame, the outcome. Returns the file's name."""
    from PIL import Image, ImageDraw

    path.parent.mkdir(parents=True, exist_ok=True)
    images = []
    for i, f in enumerate(frames):
        im = Image.fromarray(f).resize((VIDEO_SIDE, VIDEO_SIDE), Image.BILINEAR)
        draw = ImageDraw.Draw(im)
        last = i == len(frames) - 1
        step = steps if last else i * VIDEO_STRIDE
        draw.text((3, 2), title, fill=(255, 255, 255))
        outcome = ("success" if success else "failed") if last else ""
        draw.text((3, VIDEO_SIDE - 12), f"step {step} {outcome}", fill=(255, 255, 255))
        images.append(im.quantize(colors=48, method=Image.Quantize.MEDIANCUT))
    ms = int(round(1000 * VIDEO_STRIDE / FPS))
    durations = [ms] * (len(images) - 1) + [1500]  # hold the outcome
    images[0].save(path, save_all=True, append_images=images[1:], duration=durations, loop=0, optimize=True)
    return path.name


def probe(a):
    """Frames for `lmoe sim probe --frames`: the camera at a random point of an expert
    episode of a random task, with the task object's position (gated: it is seen only
    through the camera in the pixels setting) and the hand's (reported) as targets. Training
    frames come from demonstration variants, held-out frames from evaluation variants. Frame
    `i` of a split depends on the seed and `i` alone (`--start` picks the first), whatever
    was rendered before it."""
    experts = {n: cls() for n, cls, _ in TASKS}
    emit({"targets": ["object x", "object y", "object z", "hand x", "hand y", "hand z"], "gated": 3,
          "world": WORLD_VERSION, "size": a.size, "camera": a.camera})
    for split, count, name in (("train", a.frames, "demo"), ("held_out", a.held_out, "eval")):
        world = World(a.seed, name, size=a.size, camera=a.camera)
        for i in range(a.start, a.start + count):
            task = NAMES[i % len(NAMES)]
            env, obs, _, rng = world.reset(task, 1_000_000 + i, a.seed)
            for _ in range(int(rng.integers(0, 80))):
                obs, _, over = step(env, expert_action(experts[task], obs, rng, EXPERT_NOISE))
                if over:
                    break
            frame = world.frame(env)
            emit({"split": split, "task": task, "png": base64.b64encode(png(frame)).decode("ascii"),
                  "target": [float(x) for x in list(obs[4:7]) + list(obs[0:3])]})
        world.close()


def variants(a):
    """The variants (object and goal positions) of each split, to check they are disjoint."""
    out = {}
    for split in ("demo", "eval"):
        world = World(a.seed, split)
        vecs = {}
        for name in NAMES:
            env = world.env(name)
            rows = []
            for task in world.variants[name]:
                env.set_task(task)
                rows.append([float(x) for x in env._last_rand_vec])
            vecs[name] = rows
        out[split] = vecs
        world.close()
    emit({"world": WORLD_VERSION, "seed": a.seed, **out})


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p, split):
        p.add_argument("--tasks", type=tasks_arg, default=list(NAMES), help="all, or names or indices, comma separated")
        p.add_argument("--episodes", type=int, default=10, help="episodes per task")
        p.add_argument("--seed", type=int, default=0)
        p.add_argument("--split", choices=["demo", "eval"], default=split)

    p = sub.add_parser("reference")
    common(p, "eval")
    p.add_argument("--policy", choices=["expert", "random"], default="expert")
    p.add_argument("--noise", type=float, default=EXPERT_NOISE)
    p.set_defaults(run=reference)
    p = sub.add_parser("record")
    common(p, "demo")
    p.add_argument("--noise", type=float, default=EXPERT_NOISE)
    p.add_argument("--obs", choices=["pixels", "state"], default="pixels")
    p.add_argument("--size", type=int, default=224, help="camera frame side in pixels")
    p.set_defaults(run=record)
    p = sub.add_parser("serve")
    common(p, "eval")
    p.add_argument("--namespace", default="lmoe")
    p.add_argument("--obs", choices=["pixels", "state"], default="pixels")
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--delay", type=int, default=0, help="ticks a request is in flight")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for one chunk")
    p.add_argument("--rtc", action="store_true",
                   help="with --delay: send the queued rows as real-time chunking's prefix (NS/act_rtc), held by the server")
    p.add_argument("--forecast", action="store_true",
                   help="with --delay: send the hand as the queued rows will leave it; the chunk's row 0 runs on arrival")
    p.add_argument("--instruction", help="send this instead of each task's (a language-blind policy's own)")
    p.add_argument("--video", metavar="DIR", help="write the first episodes of each task as GIFs here")
    p.add_argument("--video-episodes", type=int, default=1, help="episodes per task filmed with --video")
    p.set_defaults(run=serve)
    p = sub.add_parser("probe")
    p.add_argument("--frames", type=int, default=3000, help="training frames (demonstration variants)")
    p.add_argument("--held-out", type=int, default=300, help="held-out frames (evaluation variants)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--camera", default=CAMERA, help="a Meta-World camera (the world's is corner)")
    p.add_argument("--start", type=int, default=0, help="index of the first frame of each split")
    p.set_defaults(run=probe)
    p = sub.add_parser("variants")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(run=variants)
    a = ap.parse_args()
    if getattr(a, "rtc", False) and getattr(a, "forecast", False):
        ap.error("--rtc and --forecast: one or the other (as lmoe robot)")
    for k in ("episodes",):
        if getattr(a, k, 1) < 1:
            ap.error(f"--{k} must be at least 1")
    try:
        a.run(a)
    except KeyboardInterrupt:
        sys.exit(130)
    except Exception as e:  # one line, as the Rust tools report
        name = type(e).__name__
        sys.exit(f"lmoe_metaworld: {name}: {e}")


if __name__ == "__main__":
    main()
