"""palm-libero against real LIBERO (libero_10 in .venv-libero) and palm-serve tiny random-init.

Skipped, with the reason, when the LIBERO environment is absent: `bash scripts/setup_libero_env.sh`
creates it (about 2.2 GB; about 1 minute from a warm pip cache).
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from palm_client.harness import libero_harness
from palm_client.harness.libero_harness import EpisodeOutcome, format_report, parse_range, success_stats
from palm_client.usage import UsageError

ROOT = Path(__file__).resolve().parents[2]
VENV = Path(os.environ.get("LIBERO_VENV", ROOT / ".venv-libero"))
PY = VENV / "bin" / "python"


def _have_libero() -> bool:
    return PY.exists() and any(VENV.glob("lib/python*/site-packages/libero/libero/benchmark/__init__.py"))


needs_libero = pytest.mark.skipif(
    not _have_libero(), reason=f"LIBERO environment absent at {VENV}: run `bash scripts/setup_libero_env.sh`")


def _venv_run(args: list[str], timeout: float = 420) -> subprocess.CompletedProcess:
    # The working tree's palm_client, not the copy installed in the venv.
    env = {**os.environ, "PYTHONPATH": str(ROOT / "client"), "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl",
           "OMP_NUM_THREADS": "1"}
    return subprocess.run([str(PY), "-m", *args], env=env, capture_output=True, text=True, timeout=timeout)


@needs_libero
def test_one_task_20_steps_then_replay_and_init_states(palm_serve, tmp_path):
    out = tmp_path / "results.json"
    run = _venv_run(["palm_client.harness.libero_harness", "--server", palm_serve["grpc"], "--tasks", "0",
                     "--init-states", "0-1", "--max-steps", "20", "--record", "--out", str(out),
                     "--video-dir", str(tmp_path / "videos"), "--videos", "0:1"])
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    assert "Paper layout (Table 2" in run.stdout and "Long" in run.stdout
    res = json.loads(out.read_text())
    ep = res["episodes"][0]
    assert (ep["task_id"], ep["init_id"]) == (0, 0)
    assert ep["steps"] == 20 and ep["acts"] == 7  # ceil(20 / 3) chunks
    assert len(ep["actions"]) == 20 and all(len(a) == 7 and all(-1 <= v <= 1 for v in a) for a in ep["actions"])
    assert ep["video"] is None and len(ep["seen"]) == 7  # image digests of its 7 Acts
    video = res["episodes"][1]["video"]
    assert video and Path(video).stat().st_size > 1000 and "task00_init01" in video
    # The replay through env.step alone, and the exactness of the official init states.
    check = _venv_run(["palm_client.harness.libero_check", "--replay", str(out)])
    assert check.returncode == 0, check.stdout[-3000:] + check.stderr[-3000:]
    rep = json.loads(check.stdout.strip().splitlines()[-1])
    assert rep["init_states"]["exact"] and rep["init_states"]["repeatable"], rep
    assert rep["replay"]["identical"] and rep["replay"]["steps"] == 20, rep
    assert rep["replay"]["images_identical"] and rep["replay"]["acts"] == 7, rep
    assert all(v["ok"] for v in rep["directions"].values()), rep["directions"]
    print(f"LIBERO timing: harness env.step {ep['env_step_ms']:.0f} ms, Act {ep['act_ms']:.0f} ms; "
          f"replay env.step {rep['timing']['env_step_ms']:.0f} ms, env build {rep['env_build_s']:.1f} s")


@needs_libero
def test_help_in_the_libero_env():
    run = _venv_run(["palm_client.harness.libero_harness", "--help"], timeout=60)
    assert run.returncode == 0 and "--init-states" in run.stdout and "--workers" in run.stdout


def test_cli_parsing_and_report_layout(capsys):
    assert parse_range("0-2,5", "--tasks", 10) == [0, 1, 2, 5]
    assert parse_range("all", "--tasks", 3) == [0, 1, 2]
    with pytest.raises(UsageError, match="--init-states: expected indices in 0-49"):
        parse_range("48-50", "--init-states", 50)
    with pytest.raises(UsageError, match="expected ranges"):
        parse_range("a-b", "--tasks", 10)
    assert success_stats([True, False, False, True]) == (50.0, 25.0)
    results = [EpisodeOutcome(t, i, (t + i) % 3 == 0, 100, 34, 10.0, 50.0, 20.0) for t in range(2) for i in range(3)]
    text = format_report(results, {0: "put both the alphabet soup and the tomato sauce in the basket", 1: "x"}, "T")
    lines = text.splitlines()
    assert any(line.strip().startswith("0  put both") and "33.3%" in line for line in lines)
    assert any("PALM (this server)" in line and "33.3 +/- 19.2%" in line for line in lines)
    with pytest.raises(SystemExit) as e:
        libero_harness.main(["--help"])
    assert e.value.code == 0
    assert "10 no-op wait steps" in capsys.readouterr().out


def test_workers_that_cannot_start_end_the_evaluation():
    """A worker whose start fails (here: no server) ends the run with the reason instead of being
    respawned forever (palm_client.workers; runs without LIBERO: the client connects first)."""
    from palm_client.serve_process import free_port

    cfg = libero_harness.EvalConfig(server=f"grpc://127.0.0.1:{free_port()}", connect_wait_s=0.0)
    with pytest.raises(RuntimeError, match="worker process could not start.*UNAVAILABLE"):
        libero_harness.evaluate(cfg, [(0, 0), (0, 1)], workers=2, log=lambda s: None)
