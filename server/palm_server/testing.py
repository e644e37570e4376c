"""Helpers for tests and benchmarks that need a real server on loopback.

    with running_server(policy, max_batch=4) as server:
        client = PolicyClient.connect(server.urls["grpc"])

Every transport binds a free port (so suites can run in parallel) unless told otherwise, and the
server is stopped when the block ends.
"""

from __future__ import annotations

import contextlib
from typing import Iterator

from palm_server.config import ServerConfig
from palm_server.server import PolicyServer


@contextlib.contextmanager
def running_server(policy, warmup: bool = True, **overrides) -> Iterator[PolicyServer]:
    """A started PolicyServer on 127.0.0.1 with gRPC, ZeroMQ and websocket on free ports."""
    fields = {"host": "127.0.0.1", "grpc_port": -1, "zmq_port": -1, "ws_port": -1, "log_level": "warning"}
    fields.update(overrides)
    server = PolicyServer(policy, ServerConfig(**fields))
    try:
        server.start(warmup=warmup)
        yield server
    finally:
        server.stop(grace=2.0)
