"""Fixtures of the robot-client tests: a real `palm-serve --preset tiny --random-init` process on
loopback (a separate process, so a test can kill it mid-episode)."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest

from palm_client import PolicyClient
from palm_server.testing import free_port


@contextlib.contextmanager
def palm_serve_process(*extra: str, wait_s: float = 240.0):
    """Start palm-serve tiny random-init on free loopback ports; yield (proc, urls); always stop it."""
    grpc_port, zmq_port = free_port(), free_port()
    exe = shutil.which("palm-serve")
    cmd = [exe] if exe else [sys.executable, "-c", "import sys; from palm_server.cli import main; sys.exit(main())"]
    cmd += ["--preset", "tiny", "--random-init", "--host", "127.0.0.1", "--grpc-port", str(grpc_port),
            "--zmq-port", str(zmq_port), "--log-level", "warning", *extra]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    urls = {"grpc": f"grpc://127.0.0.1:{grpc_port}", "zmq": f"zmq://127.0.0.1:{zmq_port}"}
    try:
        deadline = time.monotonic() + wait_s
        while True:
            if proc.poll() is not None:
                raise RuntimeError(f"palm-serve exited with {proc.returncode}: {proc.stderr.read()[-2000:]}")
            try:
                client = PolicyClient.connect(urls["grpc"], timeout_s=2.0)
                ok = client.health() == "SERVING"
                client.close()
                if ok:
                    break
            except Exception:  # noqa: BLE001 - still starting
                pass
            if time.monotonic() > deadline:
                raise RuntimeError(f"palm-serve did not become SERVING within {wait_s} s")
            time.sleep(0.5)
        yield proc, urls
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture(scope="session")
def palm_serve():
    """One shared tiny random-init server for the whole client suite: {"grpc": url, "zmq": url}.
    Random weights predict random progress; --min-subtask-steps keeps its episodes from finishing
    early so a test's step count is its own."""
    with palm_serve_process("--min-subtask-steps", "1000") as (_, urls):
        yield urls


@pytest.fixture
def palm_serve_factory():
    """`palm_serve_process` itself, for a test that needs a server of its own (to kill it)."""
    return palm_serve_process
