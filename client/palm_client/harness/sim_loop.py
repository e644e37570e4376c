"""palm-sim: run the MuJoCo fruit table against a policy server, or with the scripted expert.

    palm-sim --policy expert --episodes 1 --record out/
    palm-sim --server grpc://127.0.0.1:50051 --episodes 5 --seed 0
    palm-sim --server zmq://127.0.0.1:5555 --perturb relocate@20 --perturb lighting@random

Each episode prints the subtasks completed in a row (the paper's metric); the run ends with a
table of the share of episodes that completed at least k subtasks in a row, and the average
length. Torch-free: it imports palm_client and palm.sim only.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

PERTURBATIONS = ("relocate", "lighting", "distractors")


@dataclass
class Perturbation:
    kind: str
    step: int | None  # None: a random step, drawn per episode

    @staticmethod
    def parse(spec: str) -> "Perturbation":
        kind, _, at = spec.partition("@")
        if kind not in PERTURBATIONS:
            raise argparse.ArgumentTypeError(
                f"--perturb: kind must be one of {', '.join(PERTURBATIONS)}, got {kind!r} in {spec!r}")
        if at in ("", "random"):
            return Perturbation(kind, None)
        if not at.isdigit():
            raise argparse.ArgumentTypeError(f"--perturb: expected KIND@STEP or KIND@random, got {spec!r}")
        return Perturbation(kind, int(at))


@dataclass
class EpisodeResult:
    episode: int
    seed: int
    instruction: str
    subtasks_completed: int
    subtask_count: int
    steps: int
    wall_s: float
    events: list = field(default_factory=list)
    files: list = field(default_factory=list)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="palm-sim",
        description=__doc__.split("\n\n")[0] + "\n\n" + "\n\n".join(__doc__.split("\n\n")[1:]),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--policy", choices=("server", "expert"), default=None,
                   help="who acts: 'server' (needs --server) or the privileged scripted 'expert'. "
                        "Default: server when --server is given, else expert.")
    p.add_argument("--server", default=None, metavar="URL",
                   help="policy server address, grpc://HOST:PORT or zmq://HOST:PORT")
    p.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    p.add_argument("--seed", type=int, default=0,
                   help="seed of the first episode; episode i uses seed+i (scene layout, expert noise, "
                        "random perturbation steps, policy noise)")
    p.add_argument("--variant", default="paper",
                   help="task: 'paper' (the paper's six subtasks), 'random' (1-3 fruits, random "
                        "assignment, drawn per seed) or 'chain1'/'chain2'/'chain3' (default paper)")
    p.add_argument("--max-steps", type=int, default=400, help="control steps per episode at 10 Hz (default 400)")
    p.add_argument("--image-size", type=int, default=None,
                   help="render size of both cameras; default: the server's camera size, or 128")
    p.add_argument("--record", default=None, metavar="DIR",
                   help="write per episode an mp4 (both cameras, subtask and progress overlaid), a PNG "
                        "plot of progress and subtask index over time, a PNG frame, and summary.json")
    p.add_argument("--video-format", choices=("mp4", "gif"), default="mp4", help="video container (default mp4)")
    p.add_argument("--perturb", action="append", type=Perturbation.parse, default=[], metavar="KIND@STEP",
                   help="inject a perturbation: relocate (move the current target fruit), lighting (switch "
                        "to another illumination) or distractors (drop extra objects near the target), at "
                        "control step STEP or at a random step (KIND@random). Repeatable.")
    p.add_argument("--replan", choices=("chunk", "step"), default="chunk",
                   help="server policy: play whole chunks (default) or re-ask every step")
    p.add_argument("--ensemble", action="store_true", help="temporal ensembling of overlapping chunks (with --replan step)")
    p.add_argument("--encoding", choices=("raw", "jpeg", "png"), default="raw", help="image encoding on the wire")
    p.add_argument("--timeout", type=float, default=30.0, help="seconds to wait for the server to come up")
    p.add_argument("--stop-on-server-done", action="store_true",
                   help="end an episode when the server reports episode_done (default: only the "
                        "simulator's detectors and --max-steps end it)")
    p.add_argument("--quiet", action="store_true", help="print only the summary")
    return p


def _perturb_steps(perturbations: list[Perturbation], rng: np.random.Generator, max_steps: int) -> list[tuple[int, str]]:
    out = []
    for p in perturbations:
        step = p.step if p.step is not None else int(rng.integers(5, max(6, min(max_steps, 100))))
        out.append((step, p.kind))
    return sorted(out)


def run_episode(env, episode: int, seed: int, args, client=None, recorder_cls=None) -> EpisodeResult:
    """One episode: reset, act until done or max steps, perturb on schedule, record if asked."""
    from palm.sim import ScriptedExpert, progress_labels

    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed)
    rng = np.random.default_rng(seed + 104729)
    schedule = _perturb_steps(args.perturb, rng, args.max_steps)
    recorder = recorder_cls() if recorder_cls is not None else None
    expert = ScriptedExpert(env, seed) if client is None else None
    executor = None
    ep = None
    if client is not None:
        from palm_client import ChunkExecutor

        ep = client.reset(env.variant.instruction, subtasks=env.variant.subtask_instructions, seed=seed)
        executor = ChunkExecutor(ep, replan=args.replan, ensemble=args.ensemble)
    events = []
    done = False
    chunk_start = 0  # the tick whose observation produced the chunk being played
    try:
        while not done:
            for step, kind in schedule:
                if step == env.step_count:
                    ev = env.perturb(kind)
                    events.append({"kind": ev.kind, "step": ev.step, **ev.detail})
                    if recorder:
                        recorder.mark(ev.step, kind)
                    obs = env.observe()
            images = obs.get("images")
            progress = subtask_pred = None
            if executor is not None:
                acts = executor.acts
                action = executor.step(images, obs["state"])
                if executor.acts > acts:
                    chunk_start = executor.tick - 1
                last = executor.last
                k = min(executor.tick - 1 - chunk_start, len(last.progress) - 1)
                progress, subtask_pred = float(last.progress[k]), int(last.subtask_index)
            else:
                action = expert.act()
            if recorder:
                recorder.add(images, env.subtask_index, len(env.variant.subtasks),
                             info["subtask_instruction"], progress, subtask_pred)
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated or (executor is not None and executor.last.episode_done
                                               and args.stop_on_server_done)
    finally:
        if ep is not None:
            try:
                ep.end()
            except Exception:  # the episode result stands even if the server already dropped it
                pass
    result = EpisodeResult(episode, seed, env.variant.instruction, info["subtasks_completed"],
                           info["subtask_count"], env.step_count, time.perf_counter() - t0, events)
    if recorder is not None:
        if expert is not None:  # the expert has no progress of its own: show the labels
            idx = np.array(recorder.subtask_true)
            recorder.progress = list(progress_labels(idx, expert.keyframes))
        out = Path(args.record)
        stem = f"episode{episode:03d}_seed{seed}"
        label = "progress label (keyframes)" if expert is not None else "predicted progress"
        title = f"{env.variant.instruction}  [{result.subtasks_completed}/{result.subtask_count} in a row]"
        if any(im is not None for im in recorder.images):
            result.files.append(str(recorder.write_video(out / f"{stem}.{args.video_format}")))
            result.files.append(str(recorder.write_frame(out / f"{stem}_frame.png")))
        result.files.append(str(recorder.write_plot(out / f"{stem}_progress.png", title, label)))
    return result


def summary_table(results: list[EpisodeResult]) -> tuple[str, dict]:
    """The paper's table: share of episodes with at least k subtasks in a row, and Avg. Len."""
    n_max = max(r.subtask_count for r in results)
    done = np.array([r.subtasks_completed for r in results])
    rates = {k: float(np.mean(done >= k)) for k in range(1, n_max + 1)}
    avg = float(done.mean())
    head = " ".join(f"{k:>6d}" for k in rates) + "  Avg.Len"
    row = " ".join(f"{100 * v:5.1f}%" for v in rates.values()) + f"  {avg:7.2f}"
    all_done = float(np.mean([r.subtasks_completed == r.subtask_count for r in results]))
    text = (f"subtasks in a row (share of {len(results)} episodes with >= k):\n  k: {head}\n     {row}\n"
            f"episodes with every subtask done: {100 * all_done:.1f}%")
    return text, {"in_a_row": rates, "avg_len": avg, "episodes": len(results), "all_done": all_done}


def run(argv: list[str] | None = None) -> dict:
    """Parse, run every episode, print; returns the summary (also written to --record DIR)."""
    args = build_parser().parse_args(argv)
    policy = args.policy or ("server" if args.server else "expert")
    if policy == "server" and not args.server:
        raise SystemExit("palm-sim: --policy server needs --server grpc://HOST:PORT or zmq://HOST:PORT")
    if args.episodes < 1:
        raise SystemExit(f"palm-sim: --episodes expected >= 1, got {args.episodes}")
    from palm.sim import FruitTableEnv
    from palm.sim.record import EpisodeRecorder

    client = None
    size = args.image_size
    if policy == "server":
        from palm_client import PolicyClient

        client = PolicyClient.connect(args.server, wait_s=args.timeout, encoding=args.encoding)
        if size is None:
            size = int(client.cameras.get("base", (128, 128))[0])
    size = size or 128
    # The expert needs no pixels unless we record; a served policy always does.
    render = policy == "server" or args.record is not None
    env = FruitTableEnv(image_size=size, render_images=render, variant=args.variant, max_steps=args.max_steps)
    results = []
    try:
        for i in range(args.episodes):
            res = run_episode(env, i, args.seed + i, args, client,
                              EpisodeRecorder if args.record else None)
            results.append(res)
            if not args.quiet:
                ev = "".join(f" {e['kind']}@{e['step']}" for e in res.events)
                print(f"episode {i} seed {res.seed}: {res.subtasks_completed}/{res.subtask_count} subtasks "
                      f"in a row, {res.steps} steps, {res.steps / res.wall_s:.1f} steps/s{ev}", flush=True)
    finally:
        env.close()
        if client is not None:
            client.close()
    text, summary = summary_table(results)
    print(text)
    summary["policy"] = policy
    summary["episodes_detail"] = [r.__dict__ for r in results]
    if args.record:
        Path(args.record).mkdir(parents=True, exist_ok=True)
        (Path(args.record) / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> int:
    from palm_client import errors

    try:
        run(argv)
    except errors.PolicyError as exc:  # a server that is down or refuses: one line, not a traceback
        print(f"palm-sim: policy server error {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
