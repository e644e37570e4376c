"""The openpi mode: the real openpi-client (its own venv, numpy<2) against palm-serve's --ws-port.

Skips when the venv is absent: build it with `bash scripts/setup_openpi_env.sh` (about 20 s with a
warm pip cache).
"""

import math

import pytest

from palm_client.bench.cli import find_openpi_python

OPENPI_PY = find_openpi_python(None)
pytestmark = pytest.mark.skipif(OPENPI_PY is None, reason="no openpi venv (.venv-openpi or $OPENPI_VENV): "
                                "run `bash scripts/setup_openpi_env.sh` to test the openpi mode")


def test_openpi_client_against_our_ws_port(run_bench):
    res = run_bench("--preset", "tiny", "--modes", "openpi,zmq", "--steps", "10", "--warmup", "2",
                    "--concurrency", "1,2", "--threads", "1")
    assert res["meta"]["openpi_python"] == OPENPI_PY
    runs = {(r["mode"], r["concurrency"]): r for r in res["runs"]}
    assert set(runs) == {("openpi", 1), ("openpi", 2), ("zmq", 1), ("zmq", 2)}
    for n in (1, 2):
        r = runs[("openpi", n)]
        assert r["acts"] == 10 * n
        for stage in ("encode", "backbone", "sampling", "total"):  # openpi's server_timing, from our server
            assert r["server_ms"][stage]["p50"] > 0
        assert r["latency_ms"]["p50"] >= r["server_ms"]["total"]["p50"]
        # openpi's msgpack-numpy request carries the same two raw images as our ZeroMQ request
        assert abs(r["bytes"]["request"] - runs[("zmq", n)]["bytes"]["request"]) < 1024
    echo = res["echo"]["openpi"]
    assert math.isfinite(echo["p50"]) and echo["p50"] > 0 and echo["bytes"] > 2 * 128 * 128 * 3
    assert any(t["name"] == "zmq overhead / openpi overhead, 1 episode" for t in res["targets"])
