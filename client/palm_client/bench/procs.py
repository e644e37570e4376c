"""Subprocesses palm-bench starts and always stops: its own palm-serve and the echo server.

Each gets its own interpreter, so the server's work never shares the bench's GIL (as in
deployment, where the robot and the server are different processes).
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import threading
import time


class ChildProcess:
    """Start `cmd`, wait for a stdout line starting with `ready_prefix`, keep that line in `ready_line`."""

    def __init__(self, cmd: list[str], ready_prefix: str, timeout_s: float, env: dict | None = None):
        self.cmd = cmd
        self.log = tempfile.TemporaryFile(mode="w+")
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self.log, text=True,
                                     env={**os.environ, **(env or {})})
        self.ready_line = ""
        lines: list[str] = []
        reader = threading.Thread(target=self._read, args=(ready_prefix, lines), daemon=True)
        reader.start()
        reader.join(timeout_s)
        if not self.ready_line:
            self.stop()
            raise RuntimeError(f"{' '.join(cmd[:4])} ...: not ready after {timeout_s:.0f} s; its output:\n"
                               f"{''.join(lines)[-1500:]}{self.stderr_tail()}")

    def _read(self, prefix: str, lines: list[str]) -> None:
        for line in self.proc.stdout:
            lines.append(line)
            if line.startswith(prefix):
                self.ready_line = line.strip()
                return

    def stderr_tail(self, n: int = 2000) -> str:
        self.log.flush()
        self.log.seek(0)
        return self.log.read()[-n:]

    def stop(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.close()  # the echo server exits on EOF
            except OSError:
                pass
            self.proc.terminate()  # palm-serve drains on SIGTERM
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        self.log.close()


def start_server(args, threads: int) -> tuple[ChildProcess, dict[str, str]]:
    """palm-serve on free loopback ports with every transport; returns it and its URLs by scheme."""
    cmd = [sys.executable, "-m", "palm_server.cli", "--host", "127.0.0.1", "--grpc-port", "-1", "--zmq-port", "-1",
           "--ws-port", "-1", "--dtype", args.dtype, "--device", args.device, "--max-batch", str(args.max_batch),
           "--max-wait-ms", str(args.max_wait_ms), "--log-level", "warning"]
    cmd += ["--ckpt", args.ckpt] if args.ckpt else ["--preset", args.preset, "--random-init"]
    env = {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads), "HF_HUB_OFFLINE": "1",
           "TRANSFORMERS_OFFLINE": "1"}
    t0 = time.monotonic()
    child = ChildProcess(cmd, "palm-serve: serving", timeout_s=600, env=env)
    urls = {u.split("://")[0]: u for u in child.ready_line.split()[2:]}
    urls["_startup_s"] = f"{time.monotonic() - t0:.1f}"
    return child, urls


def start_echo() -> tuple[ChildProcess, dict[str, int]]:
    child = ChildProcess([sys.executable, "-m", "palm_client.bench.echo"], "echo:", timeout_s=60)
    ports = dict(kv.split("=") for kv in child.ready_line.split()[1:])
    return child, {k: int(v) for k, v in ports.items()}
