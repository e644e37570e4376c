"""Private on-disk caches of artifacts built from a model at start-up (the ONNX encoder, the compiled
DiT step): a per-user folder, files named by a hash of what they depend on, written atomically.

A cached file is loaded and run (an ONNX graph; a compiled shared library), so the folder must be
this user's alone: `private_dir` creates it 0700 and refuses one that another user owns or can
write to.
"""

from __future__ import annotations

import hashlib
import logging
import os
import stat
import tempfile
import time
from pathlib import Path

import torch

log = logging.getLogger("palm.artifact_cache")


def default_cache_dir(kind: str) -> Path:
    """The default folder of one kind of artifact ("encoder", "compile"): private, in the temp dir."""
    return Path(tempfile.gettempdir()) / f"palm-{kind}-cache-{os.getuid()}"


def private_dir(path: Path, field: str) -> Path:
    """`path`, created 0700; refused (naming `field`) when another user owns it or can write to it:
    a planted file would be loaded as ours."""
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
    """Move the finished `tmp` to `path` in one step (a reader never sees half a file) and log it."""
    os.replace(tmp, path)
    mb = path.stat().st_size / 1e6
    log.info("event=%s file=%s mb=%.1f seconds=%.1f", event, path, mb, time.perf_counter() - t0)
    return path
