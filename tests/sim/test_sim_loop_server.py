"""palm-sim against a real `palm-serve --preset tiny --random-init`, over gRPC and over ZeroMQ."""

import json
import shutil
import socket
import subprocess
import sys

import pytest

from palm_client.harness import sim_loop


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server():
    grpc_port, zmq_port = _free_port(), _free_port()
    exe = shutil.which("palm-serve")  # the console script; the module when it is not on PATH
    launcher = [exe] if exe else [sys.executable, "-c", "from palm_server.cli import main; raise SystemExit(main())"]
    cmd = [*launcher, "--preset", "tiny", "--random-init", "--host", "127.0.0.1",
           "--grpc-port", str(grpc_port), "--zmq-port", str(zmq_port), "--log-level", "warning"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
    try:
        yield {"grpc": f"grpc://127.0.0.1:{grpc_port}", "zmq": f"zmq://127.0.0.1:{zmq_port}", "proc": proc}
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.parametrize("transport", ["grpc", "zmq"])
def test_palm_sim_runs_an_episode_against_palm_serve(server, transport, tmp_path, capsys):
    if server["proc"].poll() is not None:
        pytest.fail(f"palm-serve exited early: {server['proc'].stdout.read().decode()[-2000:]}")
    summary = sim_loop.run(["--server", server[transport], "--episodes", "1", "--seed", "1", "--max-steps", "6",
                            "--timeout", "120", "--record", str(tmp_path)])
    out = capsys.readouterr().out
    assert "episode 0 seed 1:" in out and "subtasks in a row" in out
    assert summary["policy"] == "server"
    ep = summary["episodes_detail"][0]
    assert ep["steps"] == 6 and ep["subtask_count"] == 6
    assert (tmp_path / "episode000_seed1.mp4").exists()
    assert (tmp_path / "episode000_seed1_progress.png").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["policy"] == "server"


def test_palm_sim_reports_an_unreachable_server_in_one_line(capsys):
    rc = sim_loop.main(["--server", f"grpc://127.0.0.1:{_free_port()}", "--timeout", "0.5"])
    err = capsys.readouterr().err
    assert rc == 2 and "palm-sim: policy server error Unavailable" in err


def test_palm_sim_needs_a_server_for_the_server_policy():
    with pytest.raises(SystemExit, match="--server"):
        sim_loop.run(["--policy", "server"])
