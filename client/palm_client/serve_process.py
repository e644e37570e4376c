"""Start a `palm-serve` process and wait for its ready line: the one launcher of the project.

    with ServeProcess(["--preset", "tiny", "--random-init"], log_path="out/server.log") as srv:
        client = PolicyClient.connect(srv.url)        # srv.urls: {"grpc": ..., "zmq": ...}

Every transport binds a free port (`-1`) unless the arguments say otherwise, on 127.0.0.1.
palm-serve prints `palm-serve: serving URL...` (`contract.READY_PREFIX`) once every transport is
bound and the model is warm (health SERVING), so reading that line is the whole readiness rule:
no port guessing, no health polling. Leaving the block sends SIGTERM (the server finishes the
requests in flight), then SIGKILL after `stop_timeout_s`.

It lives in the client package because palm-bench, palm-eval and palm-demo all start servers and
the client is the layer every one of them may import; it runs palm-serve as a subprocess and
imports nothing of the server. `ChildProcess` is the same rule for any child with a ready line
(palm-bench's echo server).
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import IO

from palm_client.contract import READY_PREFIX
from palm_client.usage import USAGE_EXIT, UsageError


class ChildProcess:
    """`cmd` as a child; `start()` returns once a stdout line starts with `ready_prefix` (kept in
    `ready_line`). Its stdout and stderr go to `log_path` (a temporary file if None)."""

    def __init__(
        self,
        cmd: list[str],
        ready_prefix: str,
        start_timeout_s: float = 240.0,
        log_path: str | Path | None = None,
        env: dict | None = None,
        stop_timeout_s: float = 15.0,
    ):
        self.cmd = list(cmd)
        self.ready_prefix = ready_prefix
        self.start_timeout_s = start_timeout_s
        self.stop_timeout_s = stop_timeout_s
        self.log_path = Path(log_path) if log_path is not None else None
        self.env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        self.ready_line = ""
        self.proc: subprocess.Popen | None = None
        self._log: IO[str] | None = None
        self._ready = threading.Event()

    # ------------------------------------------------------------------ life cycle

    def start(self) -> "ChildProcess":
        # Append mode: the child's stderr and our copy of its stdout share the file, and reading
        # it back (output()) must never move where either writes.
        if self.log_path is not None:
            self.log_path.parent.mkdir(parents=True, exist_ok=True)
            self.log_path.write_text("")
            self._log = open(self.log_path, "a+")
        else:
            fd, path = tempfile.mkstemp(prefix="palm-child-", suffix=".log")
            os.close(fd)
            self._log = open(path, "a+")
            os.unlink(path)  # gone when closed
        self.proc = subprocess.Popen(
            self.cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, text=True, env=self.env
        )
        threading.Thread(target=self._pump, daemon=True, name="child-stdout").start()
        deadline = time.monotonic() + self.start_timeout_s
        while not self._ready.wait(0.1):
            if self.proc.poll() is not None:
                self._ready.wait(0.5)  # the pump may still hold the last lines
                self.stop()
                raise RuntimeError(
                    f"{self.name} exited with code {self.proc.returncode} before it was ready; "
                    f"its output:\n{self.output_tail()}"
                )
            if time.monotonic() > deadline:
                self.stop()
                raise TimeoutError(
                    f"{self.name} not ready after {self.start_timeout_s:.0f} s; its output:\n{self.output_tail()}"
                )
        return self

    def _pump(self) -> None:
        """Copy the child's stdout into the log (so it never blocks on a full pipe); spot the ready line."""
        assert self.proc is not None and self.proc.stdout is not None
        for line in self.proc.stdout:
            if not self.ready_line and line.startswith(self.ready_prefix):
                self.ready_line = line.strip()
                self._ready.set()
            log = self._log
            if log is not None:
                try:
                    log.write(line)
                    log.flush()
                except ValueError:  # closed by stop()
                    return

    def stop(self) -> None:
        """SIGTERM (after closing stdin: the echo server exits on EOF), then SIGKILL if it lingers."""
        if self.proc is not None and self.proc.poll() is None:
            try:
                self.proc.stdin.close()
            except OSError:
                pass
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(self.stop_timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._log is not None:
            self._log.flush()

    def close(self) -> None:
        self.stop()
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self):
        return self.start() if self.proc is None else self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ inspection

    @property
    def name(self) -> str:
        return " ".join(Path(self.cmd[0]).name if i == 0 else a for i, a in enumerate(self.cmd[:4])) + " ..."

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def output(self) -> str:
        """Everything the child wrote so far (stdout and stderr)."""
        if self._log is None:
            return self.log_path.read_text() if self.log_path and self.log_path.exists() else ""
        self._log.flush()
        self._log.seek(0)
        text = self._log.read()
        self._log.seek(0, os.SEEK_END)
        return text

    def output_tail(self, n: int = 2000) -> str:
        return self.output()[-n:]


def palm_serve_command(args: list[str]) -> list[str]:
    """`palm-serve ARGS` by this interpreter, on 127.0.0.1 with free gRPC and ZeroMQ ports unless
    ARGS choose (0 turns a transport off)."""
    given = {a.split("=")[0] for a in args if a.startswith("--")}
    cmd = [sys.executable, "-m", "palm_server.cli", *args]
    for flag, value in (("--host", "127.0.0.1"), ("--grpc-port", "-1"), ("--zmq-port", "-1")):
        if flag not in given:
            cmd += [flag, value]
    return cmd


class ServeProcess(ChildProcess):
    """`palm-serve ARGS` as a child, ready when it prints its URLs; `urls` by scheme, `url` the gRPC one."""

    def __init__(
        self,
        args: list[str],
        log_path: str | Path | None = None,
        start_timeout_s: float = 240.0,
        env: dict | None = None,
        stop_timeout_s: float = 15.0,
    ):
        super().__init__(palm_serve_command(args), READY_PREFIX, start_timeout_s, log_path, env, stop_timeout_s)
        self.urls: dict[str, str] = {}

    def start(self) -> "ServeProcess":
        """Start and wait for the ready line; palm-serve's own one-line usage error (exit 2: a bad
        flag, a folder that is not a checkpoint) is raised as a UsageError carrying that line."""
        try:
            super().start()
        except RuntimeError:
            if self.proc is not None and self.proc.returncode == USAGE_EXIT:
                lines = [ln for ln in self.output().splitlines() if ln.startswith("palm-serve: ")]
                if lines:
                    raise UsageError(None, lines[-1]) from None
            raise
        self.urls = {u.split("://")[0]: u for u in self.ready_line[len(READY_PREFIX) :].split()}
        return self

    @property
    def url(self) -> str:
        return self.urls.get("grpc") or next(iter(self.urls.values()))


def free_port(host: str = "127.0.0.1") -> int:
    """A port nobody listened on a moment ago: for a client test that needs an address where no
    server answers (a server of ours binds port -1 instead, which cannot race)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])
