"""palm_client.workers.WorkerPool: real spawned processes running stdlib jobs (a job must be importable in a
spawned worker, and test modules are not under --import-mode=importlib)."""

from __future__ import annotations

import math
import os
import time

import pytest

from palm_client.usage import run_cli
from palm_client.workers import WorkerPool


def test_map_gives_every_result_in_order_or_as_finished():
    with WorkerPool(2) as pool:
        assert list(pool.map(math.factorial, [5, 3, 0, 4])) == [120, 6, 1, 24]
        assert sorted(pool.map(math.factorial, range(6), ordered=False)) == [1, 1, 2, 6, 24, 120]


def test_a_job_that_raises_ends_the_run_with_its_error():
    with pytest.raises(ValueError, match="math domain error"), WorkerPool(2) as pool:
        list(pool.map(math.sqrt, [4.0, -1.0, 9.0]))


def test_a_worker_that_cannot_start_names_why():
    missing = "/nonexistent/palm-workers-test"
    with pytest.raises(RuntimeError, match="worker process could not start: FileNotFoundError.*palm-workers-test"):
        with WorkerPool(2, initializer=os.chdir, initargs=(missing,)) as pool:
            list(pool.map(math.factorial, [1, 2, 3]))


def test_a_cli_prints_a_worker_that_cannot_start_as_one_line(capsys):
    def main(argv):
        with WorkerPool(2, initializer=os.chdir, initargs=("/nonexistent/palm-workers-cli",)) as pool:
            list(pool.map(math.factorial, [1, 2]))

    assert run_cli("palm-eval", main, []) == 2
    err = capsys.readouterr().err
    assert err.startswith("palm-eval: a worker process could not start: FileNotFoundError") and err.count("\n") == 1


def test_an_error_in_the_caller_ends_running_jobs_without_waiting_for_them():
    t0 = time.monotonic()
    with pytest.raises(KeyboardInterrupt), WorkerPool(2) as pool:
        for _ in pool.map(time.sleep, [0.0, 300.0, 300.0]):
            raise KeyboardInterrupt  # Ctrl-C while two workers sleep 300 s
    assert time.monotonic() - t0 < 60  # bounded by the spawn, not by the jobs


def test_workers_must_be_positive():
    with pytest.raises(ValueError, match="workers: expected at least 1, got 0"):
        WorkerPool(0)
