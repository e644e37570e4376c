"""Fixtures of the robot-client tests: a real `palm-serve --preset tiny --random-init` process on
loopback (a separate process, so a test can kill it mid-episode)."""

from __future__ import annotations

import contextlib

import pytest

from palm_client.serve_process import ServeProcess


@contextlib.contextmanager
def palm_serve_process(*extra: str, wait_s: float = 240.0):
    """Start palm-serve tiny random-init on free loopback ports; yield (Popen, urls); always stop it."""
    args = ["--preset", "tiny", "--random-init", "--log-level", "warning", *extra]
    with ServeProcess(args, start_timeout_s=wait_s, env={"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}) as srv:
        yield srv.proc, srv.urls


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
