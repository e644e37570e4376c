"""palm-demo: the whole loop in one command.

Starts `palm-serve` on the shipped fruit-table checkpoint (or --ckpt DIR, or --random-init),
waits until it is SERVING, runs `palm-sim` against it for one episode with a recorded video and a
progress plot, then stops the server.

    palm-demo                          # -> out/demo/: episode mp4, progress plot, frame, summary.json
    palm-demo --episodes 3 --seed 10 --out out/demo3
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="palm-demo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--ckpt", help="checkpoint directory to serve (default: the shipped fruit-table checkpoint)")
    src.add_argument("--random-init", metavar="PRESET", help="serve random weights of a preset instead (tiny|paper)")
    ap.add_argument("--episodes", type=int, default=1, help="episodes to run (default 1)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    ap.add_argument("--out", default="out/demo", help="where palm-sim records videos and plots (default out/demo)")
    ap.add_argument("--max-steps", type=int, default=400, help="control steps per episode at 10 Hz (default 400)")
    args = ap.parse_args(argv)

    port = _free_port()
    serve = [sys.executable, "-m", "palm_server.cli", "--grpc-port", str(port), "--zmq-port", "0"]
    if args.ckpt:
        serve += ["--ckpt", args.ckpt]
    elif args.random_init:
        serve += ["--preset", args.random_init, "--random-init"]
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    print(f"palm-demo: starting {' '.join(serve[2:])}", flush=True)
    server = subprocess.Popen(serve, env=env)
    try:
        from palm_client.harness import sim_loop

        return int(sim_loop.main(["--server", f"grpc://127.0.0.1:{port}", "--episodes", str(args.episodes), "--seed", str(args.seed),
                                  "--record", args.out, "--max-steps", str(args.max_steps), "--timeout", "180"]) or 0)
    finally:
        server.terminate()
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            server.kill()


if __name__ == "__main__":
    raise SystemExit(main())
