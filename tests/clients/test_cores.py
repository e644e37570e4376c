"""The server's default torch threads: usable cores (affinity, cgroup quota), one left to the I/O threads."""

import os

import pytest

from palm_client.cores import cgroup_cpu_limit, model_threads, usable_cores
from palm_server.cli import load_config, torch_threads


@pytest.mark.parametrize(
    ("text", "cores"),
    [
        ("max 100000\n", None),
        ("150000 100000\n", 2),
        ("50000 100000", 1),
        ("400000 100000", 4),
        ("garbage", None),
        ("", None),
    ],
)
def test_cgroup_quota_in_whole_cores(tmp_path, text, cores):
    path = tmp_path / "cpu.max"
    path.write_text(text)
    assert cgroup_cpu_limit(path) == cores


def test_no_cgroup_file_means_no_limit(tmp_path):
    assert cgroup_cpu_limit(tmp_path / "absent") is None


def test_usable_cores_never_exceed_the_affinity():
    assert 1 <= usable_cores() <= len(os.sched_getaffinity(0))


@pytest.mark.parametrize(("cores", "threads"), [(1, 1), (2, 2), (3, 2), (4, 3), (16, 15)])
def test_one_core_is_left_to_the_io_threads_from_3_cores(cores, threads):
    assert model_threads(cores) == threads


def test_model_threads_rejects_no_cores():
    with pytest.raises(ValueError, match="cores"):
        model_threads(0)


def test_threads_flag_beats_the_environment_which_beats_the_core_count(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "3")
    assert torch_threads(load_config(["--threads", "5"])) == (5, "--threads")
    assert torch_threads(load_config([])) == (3, "OMP_NUM_THREADS")
    monkeypatch.delenv("OMP_NUM_THREADS")
    threads, why = torch_threads(load_config([]))
    assert threads == model_threads(usable_cores()) and why == f"{usable_cores()} usable cores"


def test_threads_flag_is_checked():
    from palm_client.usage import UsageError

    with pytest.raises(UsageError, match="threads"):
        load_config(["--threads", "0"])
