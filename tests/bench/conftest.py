"""Fixtures of the palm-bench tests: real servers on loopback, short runs, the openpi venv if present."""

import json

import pytest


@pytest.fixture
def run_bench(tmp_path):
    """run_bench(*args) -> the JSON palm-bench wrote (its exit code must be 0)."""
    from palm_client.bench.cli import main

    def run(*args: str) -> dict:
        out = tmp_path / "bench.json"
        rc = main([*args, "--json", str(out)])
        assert rc == 0, f"palm-bench {' '.join(args)} exited with {rc}"
        return json.loads(out.read_text())

    return run


@pytest.fixture(scope="session")
def policy():
    """A tiny random PALM policy for servers started inside the test process."""
    import torch

    from palm.policy import PALMPolicy

    torch.set_num_threads(1)
    return PALMPolicy.random_init("tiny", device="cpu", dtype="fp32", seed=0)
