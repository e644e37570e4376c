"""Subprocesses palm-bench starts and always stops: its own palm-serve and the echo server.

Each gets its own interpreter, so the server's work never shares the bench's GIL (as in
deployment, where the robot and the server are different processes). Both are started by the
project's one launcher, `palm_client.serve_process` (ready when the child prints its ready line).
"""

from __future__ import annotations

import sys
import time

from palm_client.serve_process import ChildProcess, ServeProcess


def start_server(args, threads: int) -> tuple[ServeProcess, dict[str, str]]:
    """palm-serve on free loopback ports with every transport; returns it and its URLs by scheme."""
    serve = [
        "--ws-port",
        "-1",
        "--dtype",
        args.dtype,
        "--device",
        args.device,
        "--max-batch",
        str(args.max_batch),
        "--max-wait-ms",
        str(args.max_wait_ms),
        "--log-level",
        "warning",
    ]
    serve += ["--ckpt", args.ckpt] if args.ckpt else ["--preset", args.preset, "--random-init"]
    env = {
        "OMP_NUM_THREADS": str(threads),
        "MKL_NUM_THREADS": str(threads),
        "HF_HUB_OFFLINE": "1",
        "TRANSFORMERS_OFFLINE": "1",
    }
    t0 = time.monotonic()
    child = ServeProcess(serve, start_timeout_s=600, env=env).start()
    urls = {**child.urls, "_startup_s": f"{time.monotonic() - t0:.1f}"}
    return child, urls


def start_echo() -> tuple[ChildProcess, dict[str, int]]:
    child = ChildProcess([sys.executable, "-m", "palm_client.bench.echo"], "echo:", start_timeout_s=60).start()
    ports = dict(kv.split("=") for kv in child.ready_line.split()[1:])
    return child, {k: int(v) for k, v in ports.items()}
