"""palm-demo: the whole loop in one command.

Starts `palm-serve` on the shipped fruit-table checkpoint (or --ckpt DIR, or --preset PRESET
--random-init), waits for its ready line, runs palm-sim against it with a recorded video and a
progress plot, stops the server, and prints where everything went. The server's own log goes to
OUT/server.log (--server-log shows it in the terminal instead).

    palm-demo                          # -> out/demo/: episode video, progress plot, frame, summary.json
    palm-demo --episodes 3 --seed 10 --out out/demo3
"""

from __future__ import annotations

import argparse
from pathlib import Path

from palm.eval import sim_cli
from palm.eval.served_model import add_served_model_args, check_served_model, served_model_args
from palm_client.serve_process import ServeProcess
from palm_client.usage import ArgumentParser, at_least, run_cli, sigterm_as_interrupt

PROG = "palm-demo"


def build_parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_argument_group("what to serve (default: the shipped fruit-table checkpoint)")
    add_served_model_args(
        src,
        ckpt_help="a checkpoint directory to serve instead",
        random_init_help="serve random weights of --preset (as palm-serve; the older form --random-init PRESET still "
        "works)",
    )
    ap.add_argument("--episodes", type=at_least(1), default=1, help="episodes to run (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    ap.add_argument("--out", default="out/demo", help="where the videos, plots and logs go (default out/demo)")
    ap.add_argument(
        "--max-steps", type=at_least(1), default=400, help="control steps per episode at 10 Hz (default 400)"
    )
    ap.add_argument("--server-log", action="store_true", help="show the server's log in the terminal too, at the end")
    return ap


def demo(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out)
    check_served_model(args)
    serve = served_model_args(args) + ["--zmq-port", "0"]
    log = out / "server.log"
    what = " ".join(serve[:-2]) or "the shipped fruit-table checkpoint"
    print(f"{PROG}: starting palm-serve ({what}); its log: {log}", flush=True)
    with ServeProcess(serve, log_path=log) as server:
        print(f"{PROG}: serving at {server.url}; running {args.episodes} episode(s), recording to {out}", flush=True)
        summary = sim_cli.run(
            [
                "--server",
                server.url,
                "--episodes",
                str(args.episodes),
                "--seed",
                str(args.seed),
                "--record",
                str(out),
                "--max-steps",
                str(args.max_steps),
                "--timeout",
                "60",
            ]
        )
    if args.server_log:
        print(log.read_text(), end="")
    print()
    print(
        f"{PROG}: done. {summary['avg_len']:.2f} of {max(e['subtask_count'] for e in summary['episodes_detail'])} "
        f"subtasks completed in a row on average, {summary['steps_per_s']:.1f} control steps/s"
    )
    for ep in summary["episodes_detail"]:
        print(
            f"  episode {ep['episode']} (seed {ep['seed']}): {ep['subtasks_completed']}/{ep['subtask_count']} subtasks"
        )
        for f in ep["files"]:
            print(f"    {f}")
    print(f"  summary: {summary['summary_path']}")
    print(f"  server log: {log}")
    return 0


def main(argv: list[str] | None = None) -> int:
    with sigterm_as_interrupt():  # SIGTERM stops the palm-serve it started, as Ctrl-C does
        return run_cli(PROG, demo, argv)


if __name__ == "__main__":
    raise SystemExit(main())
