"""palm-sim: run the MuJoCo fruit table against a policy server, or with the scripted expert.

    palm-sim --policy expert --episodes 1 --record out/
    palm-sim --server grpc://127.0.0.1:50051 --episodes 5 --seed 0
    palm-sim --server zmq://127.0.0.1:5555 --perturb relocate@20 --perturb lighting@random

Each episode prints the subtasks completed in a row (the paper's metric); the run ends with a
table of the share of episodes that completed at least k subtasks in a row, and the average
length. A thin recording CLI over the episode runner palm-eval uses (palm/eval/rollout.py);
torch-free: it imports palm_client and palm.sim only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from palm.eval.rollout import EpisodeOptions, add_execution_args, run_episode
from palm.sim.perturb import SPEC_HELP, parse_perturbations
from palm_client.chain import chain_table, format_chain_table
from palm_client.contract import IMAGE_SIZE
from palm_client.security import add_connection_args, connect_from_args
from palm_client.usage import ArgumentParser, UsageError, at_least, run_cli

PROG = "palm-sim"


def _perturb_arg(text: str):
    try:
        return parse_perturbations(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument(
        "--policy",
        choices=("server", "expert"),
        default=None,
        help="who acts: 'server' (needs --server) or the privileged scripted 'expert'. "
        "Default: server when --server is given, else expert.",
    )
    p.add_argument(
        "--server",
        default=None,
        metavar="URL",
        help="policy server address, grpc://HOST:PORT or zmq://HOST:PORT (or a list)",
    )
    add_connection_args(p)
    p.add_argument("--episodes", type=at_least(1), default=1, help="episodes to run (default 1)")
    p.add_argument(
        "--seed",
        type=int,
        default=0,
        help="seed of the first episode; episode i uses seed+i (scene layout, expert noise, "
        "random perturbation steps, policy noise)",
    )
    p.add_argument(
        "--variant",
        default="paper",
        help="task: 'paper' (the paper's six subtasks), 'random' (1-3 fruits, random "
        "assignment, drawn per seed) or 'chain1'/'chain2'/'chain3' (default paper)",
    )
    p.add_argument(
        "--max-steps", type=at_least(1), default=400, help="control steps per episode at 10 Hz (default 400)"
    )
    p.add_argument(
        "--image-size",
        type=at_least(16),
        default=None,
        help=f"render size of both cameras; default: the server's camera size, or {IMAGE_SIZE}",
    )
    p.add_argument(
        "--record",
        default=None,
        metavar="DIR",
        help="write per episode a video (both cameras, subtask and progress overlaid), a PNG "
        "plot of progress and subtask index over time, a PNG frame, and summary.json",
    )
    p.add_argument("--video-format", choices=("mp4", "gif"), default="mp4", help="video container (default mp4)")
    p.add_argument(
        "--perturb",
        action="append",
        type=_perturb_arg,
        default=[],
        metavar="KIND[@STEP]",
        help=f"inject perturbations into every episode (repeatable, or a comma list). {SPEC_HELP}",
    )
    add_execution_args(p)
    p.add_argument(
        "--timeout",
        type=at_least(0.0, float),
        default=30.0,
        help="seconds to wait for the server to answer its first call (default 30)",
    )
    p.add_argument(
        "--no-stop-on-done",
        action="store_true",
        help="keep running after the server reports episode_done (default: the episode ends there, as "
        "in palm-eval; the simulator's detectors and --max-steps end it too)",
    )
    p.add_argument("--stop-on-server-done", action="store_true", help=argparse.SUPPRESS)  # old flag, now the default
    p.add_argument("--quiet", action="store_true", help="print only the summary")
    return p


def _write_files(recorder, out: Path, episode: int, log, expert: bool, video_format: str) -> list[str]:
    stem = f"episode{episode:03d}_seed{log.seed}"
    label = "progress label (keyframes)" if expert else "predicted progress"
    title = f"{log.instruction}  [{log.completed}/{len(log.subtask_kinds)} in a row]"
    files = []
    if any(im is not None for im in recorder.images):
        files.append(str(recorder.write_video(out / f"{stem}.{video_format}")))
        files.append(str(recorder.write_frame(out / f"{stem}_frame.png")))
    files.append(str(recorder.write_plot(out / f"{stem}_progress.png", title, label)))
    return files


def run(argv: list[str] | None = None) -> dict:
    """Parse, run every episode, print; returns the summary (also written to --record DIR)."""
    args = build_parser().parse_args(argv)
    policy = args.policy or ("server" if args.server else "expert")
    if policy == "server" and not args.server:
        raise UsageError("--server", "--policy server needs the server's address, grpc://HOST:PORT or zmq://HOST:PORT")
    if policy == "expert" and args.server:
        raise UsageError("--policy", "expert takes no --server (drop one of them)")
    from palm.sim import FruitTableEnv
    from palm.sim.record import EpisodeRecorder

    perturbations = [p for group in args.perturb for p in group]
    opts = EpisodeOptions(
        max_steps=args.max_steps,
        variant=args.variant,
        stop_on_done=not args.no_stop_on_done,
        replan=args.replan,
        ensemble=args.ensemble,
    )
    client = None
    size = args.image_size
    if policy == "server":
        client = connect_from_args(args, args.server, args.timeout, prog=PROG, encoding=args.encoding)
        if size is None:
            size = int(client.cameras.get("base", (IMAGE_SIZE, IMAGE_SIZE))[0])
    size = size or IMAGE_SIZE
    # The expert needs no pixels unless we record; a served policy always does.
    render = policy == "server" or args.record is not None
    env = None
    results = []
    try:
        env = FruitTableEnv(image_size=size, render_images=render, variant=args.variant, max_steps=args.max_steps)
        for i in range(args.episodes):
            recorder = EpisodeRecorder() if args.record else None
            log = run_episode(env, args.seed + i, opts, client, perturbations, recorder=recorder)
            files = (
                _write_files(recorder, Path(args.record), i, log, client is None, args.video_format) if recorder else []
            )
            results.append(
                {
                    "episode": i,
                    "seed": log.seed,
                    "instruction": log.instruction,
                    "subtasks_completed": log.completed,
                    "subtask_count": len(log.subtask_kinds),
                    "steps": log.num_steps,
                    "wall_s": log.wall_s,
                    "server_done_step": log.server_done_step,
                    "events": log.events,
                    "files": files,
                }
            )
            if not args.quiet:
                ev = "".join(f" {e['kind']}@{e['step']}" for e in log.events)
                print(
                    f"episode {i} seed {log.seed}: {log.completed}/{len(log.subtask_kinds)} subtasks in a row, "
                    f"{log.num_steps} steps, {log.num_steps / max(log.wall_s, 1e-9):.1f} steps/s{ev}",
                    flush=True,
                )
    finally:
        if env is not None:
            env.close()
        if client is not None:
            client.close()
    table = chain_table([r["subtasks_completed"] for r in results], [r["subtask_count"] for r in results])
    print(format_chain_table(table, name="scripted expert" if policy == "expert" else "policy server"))
    print(f"episodes with every subtask done: {100 * table['all_done']:.1f}%")
    steps, wall = sum(r["steps"] for r in results), sum(r["wall_s"] for r in results)
    summary = {
        **table,
        "policy": policy,
        "server": args.server,
        "steps_per_s": steps / max(wall, 1e-9),
        "episodes_detail": results,
    }
    if args.record:
        Path(args.record).mkdir(parents=True, exist_ok=True)
        summary["summary_path"] = str(Path(args.record) / "summary.json")
        Path(summary["summary_path"]).write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> int:
    return run_cli(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
