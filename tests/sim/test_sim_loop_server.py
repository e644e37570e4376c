"""palm-sim against a real `palm-serve --preset tiny --random-init`, over gRPC and over ZeroMQ."""

import json
import time

import pytest

from palm.eval import sim_cli
from palm_client.serve_process import ServeProcess, free_port


@pytest.fixture(scope="module")
def server():
    with ServeProcess(
        ["--preset", "tiny", "--random-init", "--log-level", "warning"], env={"OMP_NUM_THREADS": "1"}
    ) as srv:
        yield srv


@pytest.mark.parametrize("transport", ["grpc", "zmq"])
def test_palm_sim_runs_an_episode_against_palm_serve(server, transport, tmp_path, capsys):
    summary = sim_cli.run(
        [
            "--server",
            server.urls[transport],
            "--episodes",
            "1",
            "--seed",
            "1",
            "--max-steps",
            "6",
            "--timeout",
            "120",
            "--record",
            str(tmp_path),
        ]
    )
    out = capsys.readouterr().out
    assert "episode 0 seed 1:" in out and "Subtasks completed in a row" in out
    assert summary["policy"] == "server"
    ep = summary["episodes_detail"][0]
    assert ep["steps"] == 6 and ep["subtask_count"] == 6
    assert (tmp_path / "episode000_seed1.mp4").exists()
    assert (tmp_path / "episode000_seed1_progress.png").exists()
    assert json.loads((tmp_path / "summary.json").read_text())["policy"] == "server"


def test_palm_sim_reports_an_unreachable_server_in_one_line(capsys):
    url = f"grpc://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    rc = sim_cli.main(["--server", url, "--timeout", "2"])
    assert time.monotonic() - t0 < 4.0  # the timeout is honoured
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 2
    assert err[0] == f"palm-sim: waiting for the server at {url} (up to 2 s)"  # it says that it waits
    assert err[1].startswith(f"palm-sim: --server: no policy server answered at {url} within 2 s")


def test_palm_sim_needs_a_server_for_the_server_policy(capsys):
    assert sim_cli.main(["--policy", "server"]) == 2
    assert capsys.readouterr().err.startswith("palm-sim: --server: --policy server needs")


def test_replan_step_on_a_strided_model_is_one_line(server, capsys):
    """The tiny preset sees observations 3 ticks apart: re-asking every tick is refused, naming --replan."""
    rc = sim_cli.main(["--server", server.url, "--replan", "step", "--max-steps", "3", "--timeout", "60"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("palm-sim: --replan: 'step' Acts every tick"), err
