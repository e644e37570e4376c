"""SIGTERM (a job's timeout, `kill PID`) mid-run: a command that started palm-serve children stops
them and exits 130, as on Ctrl-C. Real commands, real children, loopback only."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

HERE = str(Path(__file__).resolve().parents[2])


def _children(pid: int) -> list[int]:
    return [int(p) for p in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]


def _sigterm_mid_run(cmd: list[str], ready: str, stream: str) -> list[int]:
    """Start `cmd`, wait for the line containing `ready` on `stream`, SIGTERM it; returns the children
    it had then, after checking that it exited 130 and that none of them is left."""
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=HERE)
    server: list[int] = []
    try:
        lines = getattr(proc, stream)
        deadline = time.monotonic() + 180
        while ready not in lines.readline():
            assert time.monotonic() < deadline and proc.poll() is None, f"{cmd[2]} never printed {ready!r}"
        server += _children(proc.pid)
        assert server, f"{cmd[2]} has no child process while it runs"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 130
        for pid in server:
            with pytest.raises(ProcessLookupError):
                os.kill(pid, 0)
        return server
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for pid in server:  # a failed run's orphans: this test's own
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def test_sigterm_stops_the_server_palm_eval_started(tmp_path):
    pytest.importorskip("mujoco")
    out = tmp_path / "ev"
    cmd = [
        sys.executable,
        "-m",
        "palm.eval.cli",
        "--preset",
        "tiny",
        "--random-init",
        "--episodes",
        "500",
        "--max-steps",
        "10",
        "--workers",
        "1",
        "--out",
        str(out),
    ]
    _sigterm_mid_run(cmd, "seed 0:", "stdout")  # the first episode is done: the server is up
    assert "event=stopped" in (out / "server.log").read_text()


def test_sigterm_stops_the_server_palm_bench_started():
    cmd = [
        sys.executable,
        "-m",
        "palm_client.bench.cli",
        "--preset",
        "tiny",
        "--modes",
        "zmq",
        "--steps",
        "100000",
        "--warmup",
        "0",
        "--threads",
        "1",
        "--no-echo",
    ]
    _sigterm_mid_run(cmd, "zmq x1", "stderr")  # its palm-serve is up and answering
