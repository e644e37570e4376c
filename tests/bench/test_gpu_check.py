"""scripts/gpu_check.sh and palm.gpu_check: what can be checked without a GPU (never timed here)."""

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from palm.gpu_check import NO_GPU_EXIT, format_report, main, targets

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "gpu_check.sh"


def test_the_script_is_valid_bash():
    bash = shutil.which("bash")
    assert subprocess.run([bash, "-n", str(SCRIPT)], capture_output=True).returncode == 0


def test_without_a_gpu_it_says_so_and_measures_nothing(capsys):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a GPU is here: the script would measure")
    assert main(["--batches", "1"]) == NO_GPU_EXIT
    assert "no CUDA GPU" in capsys.readouterr().err
    out = subprocess.run(["bash", str(SCRIPT)], capture_output=True, text=True, timeout=120)
    assert out.returncode == NO_GPU_EXIT and "nothing measured" in out.stderr


def test_the_harness_runs_every_batch_size_on_the_cpu(tmp_path, capsys):
    path = tmp_path / "step.json"
    assert (
        main(
            [
                "--preset",
                "tiny",
                "--device",
                "cpu",
                "--allow-cpu",
                "--no-compile",
                "--dtype",
                "fp32",
                "--batches",
                "1,2",
                "--steps",
                "2",
                "--warmup",
                "1",
                "--json",
                str(path),
            ]
        )
        == 0
    )
    report = json.loads(path.read_text())
    assert [r["batch"] for r in report["results"]] == [1, 2]
    for r in report["results"]:
        assert set(r["stages"]) == {"encode", "backbone", "sampling", "total"}
        assert all(v["p99"] >= v["p50"] > 0 for v in r["stages"].values())
        assert r["acts_per_s"] > 0
    assert "batch" in capsys.readouterr().out


def test_targets_and_report_from_figures():
    rows = [
        {
            "batch": b,
            "acts_per_s": a,
            "peak_mib": 100.0,
            "stages": {s: {"p50": t, "p99": 2 * t} for s in ("encode", "backbone", "sampling", "total")},
        }
        for b, a, t in ((1, 50.0, 20.0), (32, 300.0, 100.0))
    ]
    got = {t["target"]: t["met"] for t in targets(rows)}
    assert got == {"paper step p50, batch 1": True, "Acts/s at batch 32 / at batch 1": False}
    text = format_report(
        {"device_name": "X", "torch": "2", "preset": "paper", "dtype": "bf16", "compile": True, "steps": 5}, rows
    )
    assert "NOT met" in text and "6.0x" in text


def test_bad_batches_are_one_line(capsys):
    assert main(["--batches", "0,x"]) == 2
    assert "--batches" in capsys.readouterr().err
