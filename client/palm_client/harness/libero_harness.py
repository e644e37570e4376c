"""palm-libero: evaluate a running PALM policy server on LIBERO-LONG (libero_10).

The protocol is LIBERO's own: `benchmark.get_benchmark_dict()["libero_10"]`, its 10 tasks, the
official 50 init states per task through `env.set_init_state`, the task's language instruction,
10 no-op wait steps (objects settle), then at most 520 policy steps; an episode succeeds as soon as
`env.check_success()` is true. Each Act returns a chunk of 3 actions that the ChunkExecutor plays
open loop, one per env step.

Runs inside the LIBERO environment (`bash scripts/setup_libero_env.sh` -> .venv-libero); the
server runs anywhere (`palm-serve ...`). LIBERO is imported only when an evaluation starts, so
`--help` and the mapping work without it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from palm_client import ChunkExecutor
from palm_client.harness.libero_mapping import LIBERO_CAMERAS, NOOP_ACTION, LiberoMapping, upright
from palm_client.security import ClientSecurity, add_connection_args, connect_from_args, security_from_args
from palm_client.usage import ArgumentParser, UsageError, at_least, run_cli
from palm_client.workers import WorkerPool

SUITE = "libero_10"
MAX_STEPS = 520  # LIBERO-LONG's episode budget (the longest demonstration plus margin)
WAIT_STEPS = 10
CONTROL_HZ = 20  # robosuite control frequency in LIBERO

# ------------------------------------------------------------------------------------------------
# LIBERO access (lazy imports)
# ------------------------------------------------------------------------------------------------


def load_suite(name: str = SUITE):
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    try:
        from libero.libero import benchmark
    except ImportError as e:  # the harness runs in its own venv
        raise UsageError(None, f"LIBERO is not installed in this Python ({sys.executable}); run "
                               "`bash scripts/setup_libero_env.sh` and use .venv-libero/bin/palm-libero") from e
    return benchmark.get_benchmark_dict()[name]()


def make_env(suite, task_id: int, render_size: int = 128, env_seed: int = 0):
    """The task's OffScreenRenderEnv, as LIBERO's evaluation builds it."""
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    task = suite.get_task(task_id)
    bddl = os.path.join(get_libero_path("bddl_files"), task.problem_folder, task.bddl_file)
    env = OffScreenRenderEnv(bddl_file_name=bddl, camera_heights=render_size, camera_widths=render_size)
    env.seed(env_seed)
    return env


def controller_output_max(env) -> tuple[float, ...]:
    cfg = env.env.robots[0].controller_config
    if cfg.get("type") != "OSC_POSE" or not cfg.get("control_delta", False):
        raise RuntimeError(f"LIBERO controller: expected delta OSC_POSE, got {cfg.get('type')} "
                           f"(control_delta={cfg.get('control_delta')})")
    return tuple(float(v) for v in cfg["output_max"])


def camera_sizes(metadata: dict) -> dict[str, int]:
    """Server camera name -> square size, from GetMetadata."""
    sizes = {}
    for cam in metadata["cameras"]:
        name = cam["name"] if isinstance(cam, dict) else cam[0]
        h = int(cam["height"] if isinstance(cam, dict) else cam[1])
        w = int(cam["width"] if isinstance(cam, dict) else cam[2])
        if h != w:
            raise ValueError(f"metadata.cameras[{name}]: expected a square size, got {h}x{w}")
        sizes[name] = h
    return sizes


# ------------------------------------------------------------------------------------------------
# One episode
# ------------------------------------------------------------------------------------------------


@dataclass
class EpisodeOutcome:
    task_id: int
    init_id: int
    success: bool
    steps: int  # policy steps taken (wait steps excluded)
    acts: int
    episode_s: float
    env_step_ms: float  # mean wall time of one env.step
    act_ms: float  # mean round trip of one Act
    video: str | None = None
    actions: list[list[float]] = field(default_factory=list)  # LIBERO actions sent (record mode)
    eef: list[list[float]] = field(default_factory=list)  # eef pos after each step (record mode)
    seen: list[dict[str, str]] = field(default_factory=list)  # sha1 of each image sent, per Act (record mode)


def run_episode(env, episode_factory, mapping: LiberoMapping, instruction: str, init_state: np.ndarray,
                seed: int, task_id: int = 0, init_id: int = 0, max_steps: int = MAX_STEPS,
                wait_steps: int = WAIT_STEPS, frames: list | None = None, record: bool = False) -> EpisodeOutcome:
    """Play one LIBERO episode against the server.

    episode_factory(instruction, seed) -> a palm_client Episode (PolicyClient.reset).
    frames: when a list, the upright agentview|wrist frame of every step is appended (video).
    record: keep the LIBERO actions and end-effector positions (for the replay check).
    """
    t0 = time.perf_counter()
    ep = None
    try:
        env.reset()
        obs = env.set_init_state(init_state)
        mapping.reset()
        for _ in range(wait_steps):
            obs, _, _, _ = env.step(NOOP_ACTION.tolist())
        out = EpisodeOutcome(task_id, init_id, False, 0, 0, 0.0, 0.0, 0.0)
        env_time = act_time = 0.0
        ep = episode_factory(instruction, seed)
        executor = ChunkExecutor(ep, replan="chunk", control_hz=CONTROL_HZ)
        while out.steps < max_steps:
            acting = executor.needs_act()
            t = time.perf_counter()
            images = mapping.images(obs) if acting else {}
            action = executor.step(images, mapping.state(obs))
            if acting:
                act_time += time.perf_counter() - t
            libero_action = mapping.to_libero(action, obs)
            t = time.perf_counter()
            obs, _, _, _ = env.step(libero_action.tolist())
            env_time += time.perf_counter() - t
            out.steps += 1
            if record:
                if acting:
                    out.seen.append({k: image_digest(v) for k, v in images.items()})
                out.actions.append(libero_action.tolist())
                out.eef.append(np.asarray(obs["robot0_eef_pos"]).tolist())
            if frames is not None:
                frames.append(np.concatenate([upright(obs[LIBERO_CAMERAS["base"]]),
                                              upright(obs[LIBERO_CAMERAS["wrist"]])], axis=1))
            if env.check_success():
                out.success = True
                break
        out.acts = executor.acts
    finally:
        if ep is not None:
            ep.end()
    out.episode_s = time.perf_counter() - t0
    out.env_step_ms = 1000.0 * env_time / max(out.steps, 1)
    out.act_ms = 1000.0 * act_time / max(out.acts, 1)
    return out


def image_digest(img: np.ndarray) -> str:
    return hashlib.sha1(np.ascontiguousarray(img).tobytes()).hexdigest()


def write_video(path: Path, frames: list[np.ndarray], fps: int = CONTROL_HZ) -> None:
    import cv2

    if not frames:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    h, w = frames[0].shape[:2]
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (w, h))
    for f in frames:
        vw.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    vw.release()


# ------------------------------------------------------------------------------------------------
# Workers
# ------------------------------------------------------------------------------------------------


@dataclass
class EvalConfig:
    server: str
    suite: str = SUITE
    max_steps: int = MAX_STEPS
    wait_steps: int = WAIT_STEPS
    render_size: int = 128
    seed: int = 0
    camera_keys: dict[str, str] = field(default_factory=lambda: dict(LIBERO_CAMERAS))
    video_dir: str | None = None
    videos: str = "none"  # none | all | failures | T:I,T:I,...
    record: bool = False
    connect_wait_s: float = 60.0
    security: ClientSecurity | None = None  # token, TLS, CURVE (palm_client.security)


def _wants_video(spec: str, task_id: int, init_id: int) -> bool:
    if spec in ("none", ""):
        return False
    if spec in ("all", "failures"):
        return True  # failures: decided after the episode
    return f"{task_id}:{init_id}" in {s.strip() for s in spec.split(",")}


class EpisodeRunner:
    """One worker: a client connection, the suite, and the env of the task it is on."""

    def __init__(self, cfg: EvalConfig):
        from palm_client import PolicyClient

        self.cfg = cfg
        self.client = PolicyClient.connect(cfg.server, wait_s=cfg.connect_wait_s, security=cfg.security)
        self.sizes = camera_sizes(self.client.metadata)
        self.suite = load_suite(cfg.suite)
        self._task_id: int | None = None
        self._env = None
        self.env_build_s = 0.0

    def env_for(self, task_id: int):
        if task_id != self._task_id:
            if self._env is not None:
                self._env.close()
            t = time.perf_counter()
            self._env = make_env(self.suite, task_id, self.cfg.render_size)
            self.env_build_s += time.perf_counter() - t
            self._task_id = task_id
        return self._env

    def run(self, task_id: int, init_id: int) -> EpisodeOutcome:
        cfg = self.cfg
        env = self.env_for(task_id)
        task = self.suite.get_task(task_id)
        init_states = self.suite.get_task_init_states(task_id)
        if not 0 <= init_id < len(init_states):
            raise ValueError(f"--init-states: task {task_id} has {len(init_states)} init states, got index {init_id}")
        mapping = LiberoMapping(self.sizes, cfg.camera_keys, controller_output_max(env))
        frames = [] if (cfg.video_dir and _wants_video(cfg.videos, task_id, init_id)) else None
        seed = cfg.seed * 100_000 + task_id * 1000 + init_id
        out = run_episode(env, lambda text, s: self.client.reset(text, seed=s), mapping, task.language,
                          init_states[init_id], seed, task_id, init_id, cfg.max_steps, cfg.wait_steps,
                          frames=frames, record=cfg.record)
        if frames is not None and not (cfg.videos == "failures" and out.success):
            tag = "success" if out.success else "fail"
            path = Path(cfg.video_dir) / f"task{task_id:02d}_init{init_id:02d}_{tag}.mp4"
            write_video(path, frames)
            out.video = str(path)
        return out

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
        self.client.close()


_RUNNER: EpisodeRunner | None = None


def _worker_init(cfg: EvalConfig) -> None:
    global _RUNNER
    _RUNNER = EpisodeRunner(cfg)


def _worker_job(job: tuple[int, int]) -> dict:
    assert _RUNNER is not None
    return asdict(_RUNNER.run(*job))


def evaluate(cfg: EvalConfig, jobs: list[tuple[int, int]], workers: int = 1, log=print) -> list[EpisodeOutcome]:
    """Run (task, init) jobs; with workers > 1, in that many spawned processes (one env each)."""
    results: list[EpisodeOutcome] = []

    def report(o: EpisodeOutcome) -> None:
        results.append(o)
        log(f"[{len(results)}/{len(jobs)}] task {o.task_id} init {o.init_id}: "
            f"{'success' if o.success else 'fail'} after {o.steps} steps, {o.episode_s:.1f} s "
            f"(env.step {o.env_step_ms:.0f} ms, Act {o.act_ms:.0f} ms)")

    if workers <= 1:
        runner = EpisodeRunner(cfg)
        try:
            for job in jobs:
                report(runner.run(*job))
        finally:
            runner.close()
    else:
        # Jobs are queued in task-major order, so each worker stays on one task's env for a stretch of init states.
        with WorkerPool(workers, initializer=_worker_init, initargs=(cfg,)) as pool:
            for d in pool.map(_worker_job, jobs, ordered=False):
                report(EpisodeOutcome(**d))
    results.sort(key=lambda o: (o.task_id, o.init_id))
    return results


# ------------------------------------------------------------------------------------------------
# Report
# ------------------------------------------------------------------------------------------------


def success_stats(flags: list[bool]) -> tuple[float, float]:
    """Mean and standard error (binomial) of a list of successes, in percent."""
    n = len(flags)
    if n == 0:
        return 0.0, 0.0
    p = sum(flags) / n
    return 100.0 * p, 100.0 * math.sqrt(p * (1 - p) / n)


def format_report(results: list[EpisodeOutcome], languages: dict[int, str], title: str) -> str:
    lines = [title, ""]
    lines.append(f"{'task':>4}  {'instruction':<70} {'success':>8} {'episodes':>9} {'mean steps':>11}")
    by_task: dict[int, list[EpisodeOutcome]] = {}
    for o in results:
        by_task.setdefault(o.task_id, []).append(o)
    for tid in sorted(by_task):
        eps = by_task[tid]
        sr, _ = success_stats([o.success for o in eps])
        text = languages.get(tid, "")
        text = text if len(text) <= 70 else text[:67] + "..."
        lines.append(f"{tid:>4}  {text:<70} {sr:>7.1f}% {len(eps):>9} {np.mean([o.steps for o in eps]):>11.0f}")
    mean, se = success_stats([o.success for o in results])
    per_task = [success_stats([o.success for o in eps])[0] for eps in by_task.values()]
    lines.append(f"{'':>4}  {'average over tasks':<70} {np.mean(per_task) if per_task else 0:>7.1f}% {len(results):>9}")
    lines += ["", "Paper layout (Table 2; mean +/- binomial standard error over the episodes run):", ""]
    lines.append(f"{'':<28} {'Average':>14} {'Spatial':>14} {'Object':>14} {'Goal':>14} {'Long':>14}")
    lines.append(f"{'PALM (this server)':<28} {'-':>14} {'-':>14} {'-':>14} {'-':>14} "
                 f"{f'{mean:.1f} +/- {se:.1f}%':>14}")
    steps = sum(o.steps for o in results)
    if steps:
        env_ms = sum(o.env_step_ms * o.steps for o in results) / steps
        act_ms = sum(o.act_ms * o.acts for o in results) / max(sum(o.acts for o in results), 1)
        lines += ["", f"timing: env.step {env_ms:.1f} ms, Act round trip {act_ms:.1f} ms, "
                      f"episode {np.mean([o.episode_s for o in results]):.1f} s on average ({len(results)} episodes)"]
    return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def parse_range(spec: str, name: str, upper: int) -> list[int]:
    """'0-9' / '0,3,5' / '2' / 'all' -> sorted indices, each in [0, upper)."""
    if spec == "all":
        return list(range(upper))
    out: set[int] = set()
    for part in spec.split(","):
        part = part.strip()
        try:
            if "-" in part:
                a, b = (int(x) for x in part.split("-", 1))
                out.update(range(a, b + 1))
            else:
                out.add(int(part))
        except ValueError:
            raise UsageError(name, f"expected ranges like 0-9 or 0,3,5, got {spec!r}") from None
    bad = [i for i in out if not 0 <= i < upper]
    if bad:
        raise UsageError(name, f"expected indices in 0-{upper - 1}, got {sorted(bad)}")
    return sorted(out)


def parse_camera_map(items: list[str]) -> dict[str, str]:
    out = dict(LIBERO_CAMERAS)
    for item in items:
        if "=" not in item:
            raise UsageError("--camera-map", f"expected NAME=LIBERO_KEY, got {item!r}")
        name, key = item.split("=", 1)
        out[name] = key
    return out


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="palm-libero",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__,
        epilog="""examples:
  palm-serve --ckpt runs/libero/ckpt &                       # the server, any machine
  .venv-libero/bin/palm-libero --server grpc://127.0.0.1:50051 --tasks 0-9 --init-states 0-49 --workers 2
  .venv-libero/bin/palm-libero --server zmq://gpu-box:5555 --tasks 3 --init-states 0-4 \\
      --video-dir runs/libero/videos --videos failures --out runs/libero/results.json

Camera mapping: agentview_image -> the server's `base` camera, robot0_eye_in_hand_image -> `wrist`
(both rotated by 180 degrees, resized to the advertised size). State: eef position, extrinsic XYZ
Euler angles from robot0_eef_quat, last gripper command. Action: dx,dy,dz / 0.05 m, the Euler
delta turned into LIBERO's world-frame axis-angle / 0.5 rad, gripper >= 0.5 -> +1 (close) else -1.""")
    p.add_argument("--server", required=True, help="policy server URL: grpc://HOST:PORT or zmq://HOST:PORT, or replicas grpc://H1:P1,H2:P2 "
                   "(the pool, README \"Scaling out\")")
    add_connection_args(p)
    p.add_argument("--tasks", default="0-9", help="task indices of libero_10 (default 0-9, all ten)")
    p.add_argument("--init-states", default="0-49", help="official init-state indices per task (default 0-49)")
    p.add_argument("--workers", type=at_least(1), default=1,
                   help="parallel env processes, each with its own client connection (default 1)")
    p.add_argument("--max-steps", type=int, default=MAX_STEPS, help=f"policy steps per episode (default {MAX_STEPS})")
    p.add_argument("--wait-steps", type=int, default=WAIT_STEPS, help=f"no-op steps before the policy starts (default {WAIT_STEPS})")
    p.add_argument("--render-size", type=int, default=128, help="LIBERO camera render size (default 128, LIBERO's)")
    p.add_argument("--seed", type=int, default=0, help="base of the per-episode policy noise seeds (default 0)")
    p.add_argument("--camera-map", action="append", default=[], metavar="NAME=KEY",
                   help="map a server camera to a LIBERO image key (repeatable; default base=agentview_image, "
                        "wrist=robot0_eye_in_hand_image)")
    p.add_argument("--video-dir", default=None, help="write MP4 videos (agentview | wrist) here")
    p.add_argument("--videos", default="failures",
                   help="which episodes get a video with --video-dir: all, failures, none, or TASK:INIT,... (default failures)")
    p.add_argument("--out", default=None, help="write per-episode results and the summary as JSON here")
    p.add_argument("--timeout", "--connect-wait", dest="connect_wait", type=at_least(0.0, float), default=60.0,
                   help="seconds to wait for the server to come up (default 60; --connect-wait is the older name)")
    p.add_argument("--suite", default=SUITE, help=argparse.SUPPRESS)
    p.add_argument("--record", action="store_true", help="keep the actions and eef positions in --out (replay checks)")
    return p


def main(argv: list[str] | None = None) -> int:
    return run_cli("palm-libero", _main, argv)


def _main(argv: list[str] | None) -> int:
    args = build_parser().parse_args(argv)
    t_setup = time.perf_counter()
    suite = load_suite(args.suite)
    tasks = parse_range(args.tasks, "--tasks", suite.n_tasks)
    n_init = len(suite.get_task_init_states(tasks[0]))
    inits = parse_range(args.init_states, "--init-states", n_init)
    cfg = EvalConfig(server=args.server, suite=args.suite, max_steps=args.max_steps, wait_steps=args.wait_steps,
                     render_size=args.render_size, seed=args.seed, camera_keys=parse_camera_map(args.camera_map),
                     video_dir=args.video_dir, videos=args.videos, record=args.record,
                     security=security_from_args(args))
    jobs = [(t, i) for t in tasks for i in inits]
    # Check the server once here: a wrong URL fails now, not in every worker.
    probe = connect_from_args(args, args.server, args.connect_wait, prog="palm-libero")
    meta = probe.metadata
    probe.close()
    cfg.connect_wait_s = args.connect_wait
    print(f"palm-libero: {len(tasks)} task(s) x {len(inits)} init state(s) = {len(jobs)} episodes, "
          f"{args.workers} worker(s), server {args.server} ({meta.get('model_name')}, "
          f"checkpoint {str(meta.get('checkpoint_hash'))[:12]})", flush=True)
    t0 = time.perf_counter()
    results = evaluate(cfg, jobs, args.workers, log=lambda s: print(s, flush=True))
    wall = time.perf_counter() - t0
    languages = {t: suite.get_task(t).language for t in tasks}
    title = (f"LIBERO-LONG ({args.suite}): {len(tasks)} tasks x {len(inits)} init states, "
             f"{args.max_steps} max steps, server {args.server}, {wall:.0f} s wall")
    print(format_report(results, languages, title))
    if args.out:
        mean, se = success_stats([o.success for o in results])
        summary = {"suite": args.suite, "server": args.server, "tasks": tasks, "init_states": inits,
                   "max_steps": args.max_steps, "wait_steps": args.wait_steps,
                   "success_rate": mean, "stderr": se, "wall_s": wall,
                   "setup_s": t0 - t_setup, "episodes": [asdict(o) for o in results]}
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(summary, indent=1))
        print(f"results -> {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
