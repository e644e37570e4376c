"""Start a `palm-serve` subprocess for an evaluation and wait until its health check says SERVING."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path


def free_port() -> int:
    """A TCP port that was free a moment ago on 127.0.0.1."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def serve_command(args: list[str]) -> list[str]:
    exe = shutil.which("palm-serve")
    return [exe, *args] if exe else [sys.executable, "-c", "import sys; from palm_server.cli import main; sys.exit(main())", *args]


class ServerProcess:
    """`palm-serve ARGS --grpc-port <free> --zmq-port 0` as a context manager.

    `url` is the gRPC address. The server's output goes to `log_path`. Leaving the context sends
    SIGTERM (the server finishes requests in flight), then SIGKILL after `stop_timeout_s`.
    """

    def __init__(self, args: list[str], log_path: str | Path, start_timeout_s: float = 180.0, stop_timeout_s: float = 15.0):
        self.port = free_port()
        self.url = f"grpc://127.0.0.1:{self.port}"
        self.cmd = serve_command([*args, "--host", "127.0.0.1", "--grpc-port", str(self.port), "--zmq-port", "0"])
        self.log_path = Path(log_path)
        self.start_timeout_s = start_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.proc: subprocess.Popen | None = None

    def _tail(self, n: int = 2000) -> str:
        try:
            return self.log_path.read_text()[-n:]
        except OSError:
            return ""

    def start(self) -> "ServerProcess":
        from palm_client import PolicyClient, errors

        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "w")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.proc = subprocess.Popen(self.cmd, stdout=self._log, stderr=subprocess.STDOUT, env=env)
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"palm-serve exited with code {self.proc.returncode} before serving; log {self.log_path}:\n{self._tail()}")
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(f"palm-serve not SERVING after {self.start_timeout_s:.0f} s; log {self.log_path}:\n{self._tail()}")
            try:
                with PolicyClient(self.url, timeout_s=2.0) as c:
                    if c.health() == "SERVING":
                        return self
            except (errors.PolicyError, OSError):
                pass
            time.sleep(0.5)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if getattr(self, "_log", None) is not None:
            self._log.close()
            self._log = None

    def __enter__(self) -> "ServerProcess":
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
