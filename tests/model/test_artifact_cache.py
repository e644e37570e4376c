"""palm.artifact_cache: its folder, bound, lock and rebuilds, on real files in a temp folder (ages set through
their mtimes)."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import pytest

from palm.artifact_cache import (
    cache_hit,
    default_cache_dir,
    load_or_build,
    max_cache_bytes,
    private_dir,
    prune,
    publish,
    temporary_path,
)


def _file(folder, name, size, age_s=0.0):
    path = folder / name
    path.write_bytes(b"x" * size)
    t = path.stat().st_mtime - age_s
    os.utime(path, (t, t))
    return path


def test_prune_removes_the_least_recently_used_until_the_folder_fits(tmp_path):
    old, mid, new = (_file(tmp_path, f"{n}.pt2", 100, age) for n, age in (("old", 300), ("mid", 200), ("new", 100)))
    other = _file(tmp_path, "notes.txt", 10_000, 400)  # not this kind: never counted or removed
    assert prune(tmp_path, ".pt2", keep=new, max_bytes=250) == [old]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mid.pt2", "new.pt2", "notes.txt"]
    assert prune(tmp_path, ".pt2", keep=new, max_bytes=None) == []  # no bound
    assert prune(tmp_path, ".pt2", keep=mid, max_bytes=0) == [new]  # the one kept stays even alone over the bound
    assert mid.exists() and other.exists()


def test_a_load_marks_its_file_used(tmp_path):
    a = _file(tmp_path, "a.onnx", 100, 300)
    b = _file(tmp_path, "b.onnx", 100, 200)
    assert cache_hit(a) and not cache_hit(tmp_path / "gone.onnx")
    c = _file(tmp_path, "c.onnx", 100)
    assert prune(tmp_path, ".onnx", keep=c, max_bytes=250) == [b]  # a was used after b


def test_temporaries_of_dead_writers_go_and_a_running_writers_stay(tmp_path):
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    orphan = _file(tmp_path, f"sampling-k.tmp{int(dead.stdout)}.pt2", 100)
    writing = temporary_path(tmp_path / "encode-k.pt2")  # this process's own
    writing.write_bytes(b"x" * 100)
    assert prune(tmp_path, ".pt2", keep=tmp_path / "none.pt2", max_bytes=None) == [orphan]
    assert writing.exists()


def test_publish_bounds_the_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("PALM_CACHE_MAX_GB", "0.00000025")  # 250 bytes
    old = _file(tmp_path, "old.pt2", 200, 100)
    tmp = temporary_path(tmp_path / "new.pt2")
    tmp.write_bytes(b"y" * 100)
    path = publish(tmp, tmp_path / "new.pt2", "test", 0.0)
    assert path.read_bytes() == b"y" * 100 and not old.exists() and not tmp.exists()


@pytest.mark.parametrize("raw", ["lots", "-1", "nan", "inf"])
def test_a_bad_bound_names_the_variable(tmp_path, monkeypatch, raw):
    monkeypatch.setenv("PALM_CACHE_MAX_GB", raw)
    with pytest.raises(ValueError, match="PALM_CACHE_MAX_GB: expected a size in GB, 0 or more"):
        private_dir(tmp_path / "cache", "compile_cache")  # before any work the bound would apply to


def test_the_bound_defaults_to_4_gb_and_0_means_none(monkeypatch):
    monkeypatch.delenv("PALM_CACHE_MAX_GB", raising=False)
    assert max_cache_bytes() == 4_000_000_000
    monkeypatch.setenv("PALM_CACHE_MAX_GB", "0")
    assert max_cache_bytes() is None


def _builder(path, log, delay_s=0.0):
    def build():
        log.append("build")
        time.sleep(delay_s)
        tmp = temporary_path(path)
        tmp.write_text("artifact")
        publish(tmp, path, "test", 0.0)

    return build


def _load(path):
    text = path.read_text()
    if text != "artifact":
        raise ValueError(f"unreadable: {text!r}")
    return text


def test_load_or_build_builds_once_then_loads(tmp_path):
    path, log = tmp_path / "a.pt2", []
    assert load_or_build(path, _builder(path, log), _load) == ("artifact", False)
    assert load_or_build(path, _builder(path, log), _load) == ("artifact", True)
    assert log == ["build"]


def test_an_unreadable_cached_file_is_removed_and_built_again(tmp_path, caplog):
    path, log = tmp_path / "a.pt2", []
    path.write_text("trunc")  # a file cut short
    with caplog.at_level(logging.WARNING, logger="palm.artifact_cache"):
        assert load_or_build(path, _builder(path, log), _load) == ("artifact", False)
    assert log == ["build"] and "event=cache_unreadable" in caplog.text and "unreadable: 'trunc'" in caplog.text


def test_starts_sharing_a_folder_build_once_and_the_others_wait_and_load(tmp_path, caplog):
    path, log, results = tmp_path / "a.pt2", [], []
    with caplog.at_level(logging.INFO, logger="palm.artifact_cache"):
        threads = [
            threading.Thread(target=lambda: results.append(load_or_build(path, _builder(path, log, 0.5), _load)))
            for _ in range(3)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=30)
    assert log == ["build"]  # each thread's own lock file handle: flock excludes them as it would processes
    assert sorted(results) == [("artifact", False), ("artifact", True), ("artifact", True)]
    assert "event=cache_wait" in caplog.text


def test_the_default_folder_is_the_users_cache_and_the_temp_dir_without_one(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))  # not there yet: created on first use
    assert default_cache_dir("compile") == tmp_path / "xdg" / "palm" / "compile"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/cache")  # not absolute: ignored, as the XDG spec says
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert default_cache_dir("encoder") == tmp_path / "home" / ".cache" / "palm" / "encoder"
    blocked = tmp_path / "not-a-folder"
    blocked.write_text("")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(blocked))  # nothing can be created under it
    assert default_cache_dir("compile") == Path(tempfile.gettempdir()) / f"palm-compile-cache-{os.getuid()}"
