"""Private on-disk caches of artifacts built from a model at start-up (the ONNX encoder, the compiled
DiT step): a per-user folder, files named by a hash of what they depend on, written atomically.

The default folder is `$XDG_CACHE_HOME/palm/<kind>` (else `~/.cache/palm/<kind>`), which outlives a
reboot (many systems mount /tmp in memory: the cache there was gone after each one); where the home
folder cannot be written (a read-only container), the temp dir's `palm-<kind>-cache-<uid>`.

A cached file is loaded and run (an ONNX graph; a compiled shared library), so the folder must be
this user's alone: `private_dir` creates it 0700 and refuses one that another user owns or can
write to.

`load_or_build` loads an artifact, or builds it first under the folder's lock, so replicas that
start together on one machine build it once (the others wait, then load it); a cached file that
cannot be loaded (truncated, or from another build of torch) is removed and built again.

Each folder is bounded: when a new artifact is published, the least recently used ones of its kind
(the same suffix; a load marks its file used, `cache_hit`) are removed until the folder holds at
most `PALM_CACHE_MAX_GB` (environment, default 4; 0: no bound), never the new one; so are the
temporaries of writers that no longer run (a compile killed half way).
"""

from __future__ import annotations

import fcntl
import hashlib
import logging
import os
import re
import stat
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TypeVar

import torch

from palm_client.errors import clipped

T = TypeVar("T")
log = logging.getLogger("palm.artifact_cache")

MAX_GB_ENV = "PALM_CACHE_MAX_GB"
DEFAULT_MAX_GB = 4.0
LOCK_FILE = ".build.lock"
_TEMPORARY = re.compile(r"\.tmp(\d+)\.[^.]+$")  # temporary_path's names: <stem>.tmp<pid><suffix>


def default_cache_dir(kind: str) -> Path:
    """The default folder of one kind of artifact ("encoder", "compile"): in the user's cache folder, else
    (not writable) in the temp dir (module docstring)."""
    base = Path(os.environ.get("XDG_CACHE_HOME", ""))
    if not base.is_absolute():  # unset, or relative: ignored, as the XDG spec says
        try:
            base = Path.home() / ".cache"
        except RuntimeError:  # no home folder known
            base = None
    if base is not None and base.is_absolute() and _writable(base):
        return base / "palm" / kind
    return Path(tempfile.gettempdir()) / f"palm-{kind}-cache-{os.getuid()}"


def _writable(path: Path) -> bool:
    """Whether `path`, or the nearest folder above it that exists, lets this user create files."""
    while not path.exists():
        if path.parent == path:
            return False
        path = path.parent
    return path.is_dir() and os.access(path, os.W_OK | os.X_OK)


def private_dir(path: Path, field: str) -> Path:
    """`path`, created 0700; refused (naming `field`) when another user owns it or can write to it:
    a planted file would be loaded as ours. Checks PALM_CACHE_MAX_GB too, before the work it bounds."""
    max_cache_bytes()
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid != os.getuid() or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise ValueError(f"{field}: {path} must be owned by this user and writable by nobody else")
    return path


def hash_weights(h: "hashlib._Hash", module: torch.nn.Module) -> None:
    """Feed `module`'s weights (each name and its values as fp32) into the hash `h`: the part of a cache
    key that tells one model's artifact from another's."""
    for name, tensor in sorted(module.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().float().cpu().contiguous().numpy().tobytes())


def temporary_path(path: Path) -> Path:
    """Where to write `path` before `publish`: beside it, named by this process, its suffix kept."""
    return path.with_name(f"{path.stem}.tmp{os.getpid()}{path.suffix}")


def publish(tmp: Path, path: Path, event: str, t0: float) -> Path:
    """Move the finished `tmp` to `path` in one step (a reader never sees half a file), log it and bound
    the folder (`prune`)."""
    os.replace(tmp, path)
    mb = path.stat().st_size / 1e6
    log.info("event=%s file=%s mb=%.1f seconds=%.1f", event, path, mb, time.perf_counter() - t0)
    prune(path.parent, path.suffix, keep=path, max_bytes=max_cache_bytes())
    return path


def cache_hit(path: Path) -> bool:
    """Whether `path` is in the cache, marking it used (its mtime: `prune` removes the least recently used
    first). Checked as it is touched, so a file pruned by another process counts as a miss."""
    try:
        os.utime(path)
    except FileNotFoundError:
        return False
    return path.is_file()


def max_cache_bytes() -> int | None:
    """The most a cache folder keeps, from PALM_CACHE_MAX_GB (GB, default 4); None: no bound (0)."""
    raw = os.environ.get(MAX_GB_ENV, "").strip()
    try:
        gb = float(raw) if raw else DEFAULT_MAX_GB
    except ValueError:
        gb = -1.0
    if not gb >= 0 or gb == float("inf"):
        raise ValueError(f"{MAX_GB_ENV}: expected a size in GB, 0 or more (0: no bound), got {raw[:40]!r}")
    return int(gb * 1e9) if gb > 0 else None


def prune(directory: Path, suffix: str, keep: Path, max_bytes: int | None) -> list[Path]:
    """Remove the temporaries of dead writers and, while the `suffix` files of `directory` hold more than
    `max_bytes` (None: no bound), the least recently used of them, never `keep`. Other files are left
    alone. Returns what was removed."""
    artifacts, removed = [], []
    for path in directory.iterdir():
        if path.suffix != suffix or path.is_symlink() or not path.is_file():
            continue
        writer = _TEMPORARY.search(path.name)
        if writer is None:
            st = path.stat()
            artifacts.append((st.st_mtime, st.st_size, path))
        elif not _running(int(writer.group(1))):
            removed.append(path)
    total = sum(size for _, size, _ in artifacts)
    for _, size, path in sorted(artifacts):
        if max_bytes is None or total <= max_bytes:
            break
        if path != keep:
            removed.append(path)
            total -= size
    for path in removed:
        path.unlink(missing_ok=True)
        log.info("event=cache_pruned file=%s", path)
    return removed


def _running(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        pass
    return True


def load_or_build(path: Path, build: Callable[[], None], load: Callable[[Path], T]) -> tuple[T, bool]:
    """(`load(path)`, whether it came from the cache): the cached file, else `build()` (which publishes
    `path`) first, under the folder's lock; a cached file that `load` refuses is removed and built again."""
    if cache_hit(path):
        try:
            return load(path), True
        except Exception as exc:  # noqa: BLE001 - any unreadable file is rebuilt
            log_unreadable(path, exc)
            path.unlink(missing_ok=True)
    with build_lock(path.parent):
        from_cache = cache_hit(path)  # built by another process while this one waited
        if not from_cache:
            build()
    return load(path), from_cache


@contextmanager
def build_lock(directory: Path) -> Iterator[None]:
    """Held while an artifact is built in `directory` (an advisory lock on its LOCK_FILE): a second
    process waits, and says so in the log."""
    fd = os.open(directory / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o600)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            log.info("event=cache_wait folder=%s reason=another process is building an artifact there", directory)
            fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


def log_unreadable(path: Path, exc: BaseException) -> None:
    """Say that a cached `path` could not be read (and so is built again)."""
    log.warning("event=cache_unreadable file=%s error=%s", path, clipped(f"{type(exc).__name__}: {exc}", 300))
