"""The episode dataset on disk: a directory of HDF5 files, one per episode, plus `dataset.json`.

The layout is documented in `palm/data/README.md` (any HDF5 reader can open it: h5py, MATLAB,
`h5dump`). Each episode is written once by `write_episode`, never appended to, so parallel
collection workers write their own files and the index is written at the end. `EpisodeDataset`
reads lazily: opening a dataset reads only `dataset.json`; arrays are read per step on demand.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

FORMAT = "palm-episodes"
FORMAT_VERSION = 1
INDEX_FILE = "dataset.json"
EPISODE_DIR = "episodes"
STATE_DIM = 7
ACTION_DIM = 7

# Per-frame label maps, (T, C, H, W) on disk (point sets are (T, C, K, 2) xy pixels).
MAP_LABELS = ("global_mask", "local_heatmap", "dynamic_mask")
TRACK_CLIP = 4096.0  # |pixel| bound of stored track coordinates


def episode_filename(index: int) -> str:
    return f"{EPISODE_DIR}/episode_{index:06d}.h5"


# ---------------------------------------------------------------------------------------------
# The in-memory episode
# ---------------------------------------------------------------------------------------------


@dataclass
class Episode:
    """One demonstration, every array indexed by step first (T steps).

    Labels are those of each frame itself; the sampler turns them into targets at t+n.
    `labels` may be empty (data without affordance annotations, e.g. an imported dataset).
    """

    instruction: str
    images: dict[str, np.ndarray]  # cam -> uint8 (T, H, W, 3)
    state: np.ndarray  # float32 (T, 7)
    action: np.ndarray  # float32 (T, 7): the action taken at step t
    stage: np.ndarray  # int (T,): subtask index
    progress: np.ndarray  # float32 (T,): progress within the subtask, [0, 1]
    subtasks: list[str] = field(default_factory=list)  # instruction of each subtask
    # labels: global_mask / dynamic_mask uint8 {0,1} (T, C, H, W); local_heatmap float [0,1]
    # (T, C, H, W); contact_points / spatial_points float32 (T, C, K, 2) xy pixels with
    # contact_valid / spatial_valid bool (T, C, K).
    labels: dict[str, np.ndarray] = field(default_factory=dict)
    keyframes: dict[str, np.ndarray] = field(default_factory=dict)  # name -> int steps
    tracks: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # cam -> ((T,N,2), (T,N))
    seed: int | None = None
    variant: dict[str, Any] = field(default_factory=dict)
    info: dict[str, Any] = field(default_factory=dict)  # anything else (success, completed, source)

    @property
    def num_steps(self) -> int:
        return int(self.state.shape[0])

    @property
    def cameras(self) -> list[str]:
        return list(self.images)

    def validate(self) -> None:
        """Check shapes, dtypes and ranges; errors name the field and the expected value."""
        T = self.num_steps
        if not self.instruction:
            raise ValueError("instruction: expected a non-empty string")
        if not self.images:
            raise ValueError("images: expected at least one camera")
        _expect(self.state, "state", (T, STATE_DIM), np.floating)
        _expect(self.action, "action", (T, ACTION_DIM), np.floating)
        _expect(self.stage, "stage", (T,), np.integer)
        _expect(self.progress, "progress", (T,), np.floating)
        if T == 0:
            raise ValueError("state: expected at least one step, got 0")
        for cam, img in self.images.items():
            if img.dtype != np.uint8 or img.ndim != 4 or img.shape[0] != T or img.shape[3] != 3:
                raise ValueError(f"images[{cam!r}]: expected ({T}, H, W, 3) uint8, got {img.shape} {img.dtype}")
        if not (np.all(np.isfinite(self.state)) and np.all(np.isfinite(self.action))):
            raise ValueError("state, action: expected finite values, found NaN or inf")
        if self.progress.min() < 0 or self.progress.max() > 1:
            raise ValueError(f"progress: expected values in [0, 1], got [{self.progress.min()}, {self.progress.max()}]")
        if self.subtasks and (self.stage.min() < 0 or self.stage.max() >= len(self.subtasks)):
            raise ValueError(f"stage: expected indices in [0, {len(self.subtasks) - 1}], got [{self.stage.min()}, {self.stage.max()}]")
        C = len(self.images)
        h, w = next(iter(self.images.values())).shape[1:3]
        for name in MAP_LABELS:
            if name in self.labels:
                _expect(self.labels[name], f"labels[{name!r}]", (T, C, h, w), None)
        for name, valid in (("contact_points", "contact_valid"), ("spatial_points", "spatial_valid")):
            if name in self.labels:
                pts = self.labels[name]
                if pts.ndim != 4 or pts.shape[:2] != (T, C) or pts.shape[3] != 2:
                    raise ValueError(f"labels[{name!r}]: expected ({T}, {C}, K, 2) xy pixels, got {pts.shape}")
                if valid not in self.labels or self.labels[valid].shape != pts.shape[:3]:
                    raise ValueError(f"labels[{valid!r}]: expected bool {pts.shape[:3]} beside {name}")


def _expect(a: np.ndarray, name: str, shape: tuple[int, ...], kind: type | None) -> None:
    a = np.asarray(a)
    if a.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {a.shape}")
    if kind is not None and not np.issubdtype(a.dtype, kind):
        raise ValueError(f"{name}: expected a {kind.__name__} dtype, got {a.dtype}")


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


def _compression_kwargs(compression: str) -> dict[str, Any]:
    if compression == "gzip":
        return {"compression": "gzip", "compression_opts": 4}
    if compression == "lzf":
        return {"compression": "lzf"}
    if compression == "none":
        return {}
    raise ValueError(f"compression: expected 'gzip', 'lzf' or 'none', got {compression!r}")


def write_episode(root: str | os.PathLike, ep: Episode, index: int, compression: str = "gzip") -> dict[str, Any]:
    """Write episode `index` to `root/episodes/episode_{index:06d}.h5` (once; an existing file is an error).

    Arrays that change per step are chunked one step per chunk, so a reader fetches single
    frames without decompressing the episode. Returns the episode's entry for `dataset.json`.
    """
    ep.validate()
    rel = episode_filename(index)
    path = Path(root) / rel
    if path.exists():
        raise FileExistsError(f"{path}: episode files are written once; remove it first")
    path.parent.mkdir(parents=True, exist_ok=True)
    comp = _compression_kwargs(compression)
    T, C = ep.num_steps, len(ep.images)
    tmp = path.with_suffix(".h5.tmp")
    with h5py.File(tmp, "w") as f:
        a = f.attrs
        a["format"] = FORMAT
        a["format_version"] = FORMAT_VERSION
        a["episode_index"] = int(index)
        a["num_steps"] = T
        a["instruction"] = ep.instruction
        a["subtasks"] = json.dumps(ep.subtasks)
        a["cameras"] = json.dumps(ep.cameras)
        a["seed"] = -1 if ep.seed is None else int(ep.seed)
        a["variant"] = json.dumps(ep.variant, sort_keys=True)
        a["info"] = json.dumps(ep.info, sort_keys=True, default=json_default)
        for cam, img in ep.images.items():
            f.create_dataset(f"images/{cam}", data=img, chunks=(1, *img.shape[1:]), **comp)
        f.create_dataset("state", data=np.asarray(ep.state, np.float32))
        f.create_dataset("action", data=np.asarray(ep.action, np.float32))
        f.create_dataset("stage", data=np.asarray(ep.stage, np.int16))
        f.create_dataset("progress", data=np.asarray(ep.progress, np.float32))
        sub = [ep.subtasks[int(s)] if ep.subtasks else ep.instruction for s in ep.stage]
        f.create_dataset("subtask_instruction", data=np.array(sub, dtype=object), dtype=h5py.string_dtype())
        for name, steps in ep.keyframes.items():
            f.create_dataset(f"keyframes/{name}", data=np.asarray(steps, np.int64).reshape(-1))
        for name, arr in ep.labels.items():
            arr = np.asarray(arr)
            if name == "local_heatmap":  # [0, 1] floats quantized to 1/255: 4x smaller, error < 0.002
                arr = np.round(np.clip(arr, 0.0, 1.0) * 255.0).astype(np.uint8)
                f.create_dataset(f"labels/{name}", data=arr, chunks=(1, *arr.shape[1:]), **comp)
                f[f"labels/{name}"].attrs["scale"] = 1.0 / 255.0
            elif name in MAP_LABELS:
                arr = (arr > 0).astype(np.uint8)
                f.create_dataset(f"labels/{name}", data=arr, chunks=(1, *arr.shape[1:]), **comp)
            elif name in ("contact_valid", "spatial_valid"):
                f.create_dataset(f"labels/{name}", data=arr.astype(bool))
            else:
                f.create_dataset(f"labels/{name}", data=arr.astype(np.float32))
        for cam, (tr, vis) in ep.tracks.items():
            # float16 keeps 1/16 px inside a 128-px image; far off-image points are clipped
            tr = np.clip(np.nan_to_num(np.asarray(tr, np.float32), nan=-TRACK_CLIP), -TRACK_CLIP, TRACK_CLIP)
            f.create_dataset(f"tracks/{cam}/points", data=tr.astype(np.float16), **comp)
            f.create_dataset(f"tracks/{cam}/visible", data=np.asarray(vis, bool), **comp)
    os.replace(tmp, path)
    h, w = next(iter(ep.images.values())).shape[1:3]
    return {
        "index": int(index),
        "file": rel,
        "num_steps": T,
        "num_cameras": C,
        "image_size": [int(h), int(w)],
        "instruction": ep.instruction,
        "subtasks": list(ep.subtasks),
        "seed": ep.seed,
        "variant": ep.variant,
        "has_labels": bool(ep.labels),
        "info": json.loads(json.dumps(ep.info, default=json_default)),
    }


def json_default(o: Any) -> Any:
    """`json.dumps(..., default=json_default)`: numpy scalars and arrays as plain JSON."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(f"not JSON serializable: {type(o).__name__}")


def write_index(root: str | os.PathLike, entries: Sequence[Mapping[str, Any]], meta: Mapping[str, Any]) -> Path:
    """Write `dataset.json`: dataset-level metadata plus one entry per episode, sorted by index."""
    root = Path(root)
    entries = sorted((dict(e) for e in entries), key=lambda e: e["index"])
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        **dict(meta),
        "num_episodes": len(entries),
        "num_steps": int(sum(e["num_steps"] for e in entries)),
        "episodes": entries,
    }
    tmp = root / (INDEX_FILE + ".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=json_default))
    os.replace(tmp, root / INDEX_FILE)
    return root / INDEX_FILE


def write_dataset(root: str | os.PathLike, episodes: Sequence[Episode], meta: Mapping[str, Any] | None = None, compression: str = "gzip") -> Path:
    """Write a whole dataset from in-memory episodes (tests, importers); returns the index path."""
    root = Path(root)
    entries = [write_episode(root, ep, i, compression) for i, ep in enumerate(episodes)]
    cameras = episodes[0].cameras if episodes else []
    return write_index(root, entries, {"cameras": cameras, **(meta or {})})


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


class EpisodeFile:
    """Lazy view of one episode file: small arrays are read once, frames on demand."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._f = h5py.File(self.path, "r")
        a = self._f.attrs
        if a.get("format") != FORMAT:
            raise ValueError(f"{self.path}: attribute format: expected {FORMAT!r}, got {a.get('format')!r}")
        if int(a["format_version"]) > FORMAT_VERSION:
            raise ValueError(f"{self.path}: format_version {int(a['format_version'])} is newer than this reader ({FORMAT_VERSION})")
        self.num_steps = int(a["num_steps"])
        self.instruction = str(a["instruction"])
        self.subtasks: list[str] = json.loads(a["subtasks"])
        self.cameras: list[str] = json.loads(a["cameras"])
        self.seed = int(a["seed"])
        self.variant = json.loads(a["variant"])
        self.info = json.loads(a["info"])
        self.state = self._f["state"][()]
        self.action = self._f["action"][()]
        self.stage = self._f["stage"][()].astype(np.int64)
        self.progress = self._f["progress"][()]
        self.has_labels = "labels" in self._f
        self._labels = sorted(self._f["labels"].keys()) if self.has_labels else []
        self._ds: dict[str, Any] = {}  # dataset handles: h5py lookups cost more than small reads
        self._scale = {n: float(self._f[f"labels/{n}"].attrs.get("scale", 1.0)) for n in self._labels if n in MAP_LABELS}
        self._subtask_text = [v.decode() if isinstance(v, bytes) else str(v) for v in self._f["subtask_instruction"][()]]
        self.image_size = tuple(self._f[f"images/{self.cameras[0]}"].shape[1:3])

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "EpisodeFile":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # frames ------------------------------------------------------------------------------------
    def _rows(self, key: str, steps: np.ndarray) -> np.ndarray:
        """Rows `steps` of dataset `key` (any order, repeats allowed)."""
        steps = np.asarray(steps, dtype=np.int64)
        if steps.size and (steps.min() < 0 or steps.max() >= self.num_steps):
            raise IndexError(f"{self.path}: steps must lie in [0, {self.num_steps - 1}], got {steps.tolist()}")
        ds = self._ds.get(key)
        if ds is None:
            ds = self._ds[key] = self._f[key]
        if steps.size == 0:
            return ds[0:0]
        lo, hi = int(steps.min()), int(steps.max())
        return ds[lo : hi + 1][steps - lo]  # one contiguous read: windows are short ranges

    def images(self, cam: str, steps: np.ndarray | Sequence[int]) -> np.ndarray:
        """uint8 (len(steps), H, W, 3)."""
        if cam not in self.cameras:
            raise KeyError(f"cam: expected one of {self.cameras}, got {cam!r}")
        return self._rows(f"images/{cam}", np.asarray(steps))

    def label(self, name: str, steps: np.ndarray | Sequence[int]) -> np.ndarray:
        """Label rows at `steps`; maps come back float32 in [0, 1] (heatmaps de-quantized)."""
        if name not in self._labels:
            raise KeyError(f"{self.path}: no label {name!r}; labels here: {self._labels}")
        rows = self._rows(f"labels/{name}", np.asarray(steps))
        if name in MAP_LABELS:
            return rows.astype(np.float32) * self._scale[name]
        return rows

    def label_names(self) -> list[str]:
        return list(self._labels)

    def subtask_instruction(self, step: int) -> str:
        return self._subtask_text[int(step)]

    def keyframes(self) -> dict[str, np.ndarray]:
        return {k: v[()] for k, v in self._f["keyframes"].items()} if "keyframes" in self._f else {}

    def tracks(self, cam: str) -> tuple[np.ndarray, np.ndarray]:
        g = self._f[f"tracks/{cam}"]
        return g["points"][()].astype(np.float32), g["visible"][()]


class EpisodeDataset:
    """A dataset directory: `dataset.json` plus episode files, opened lazily and fork-safely.

    Each process opens its own HDF5 handles on first use (h5py handles must not cross a fork),
    so a sampler built in the parent works inside DataLoader workers.
    """

    def __init__(self, root: str | os.PathLike):
        self.root = Path(root)
        index = self.root / INDEX_FILE
        if not index.is_file():
            raise FileNotFoundError(f"{index}: not a palm episode dataset (no {INDEX_FILE}); make one with palm-collect")
        self.meta: dict[str, Any] = json.loads(index.read_text())
        if self.meta.get("format") != FORMAT:
            raise ValueError(f"{index}: format: expected {FORMAT!r}, got {self.meta.get('format')!r}")
        self.entries: list[dict[str, Any]] = self.meta["episodes"]
        self._open: dict[int, EpisodeFile] = {}
        self._pid = os.getpid()

    def __len__(self) -> int:
        return len(self.entries)

    @property
    def lengths(self) -> np.ndarray:
        return np.array([e["num_steps"] for e in self.entries], dtype=np.int64)

    @property
    def cameras(self) -> list[str]:
        return list(self.meta.get("cameras") or [])

    def episode(self, i: int) -> EpisodeFile:
        if os.getpid() != self._pid:  # forked: the parent's handles are not ours
            self._open, self._pid = {}, os.getpid()
        if i not in self._open:
            if not 0 <= i < len(self.entries):
                raise IndexError(f"episode: expected an index in [0, {len(self.entries) - 1}], got {i}")
            self._open[i] = EpisodeFile(self.root / self.entries[i]["file"])
        return self._open[i]

    def close(self) -> None:
        for f in self._open.values():
            f.close()
        self._open.clear()

    def release(self, i: int) -> None:
        """Close episode i's file (a pass over every episode must not hold them all open: each
        open file keeps HDF5 chunk caches, gigabytes over a thousand episodes)."""
        f = self._open.pop(i, None)
        if f is not None:
            f.close()

    def __getstate__(self) -> dict[str, Any]:  # pickling for spawn workers: drop open handles
        d = dict(self.__dict__)
        d["_open"] = {}
        return d

    def stats(self) -> dict[str, dict[str, list[float]]]:
        """Mean, std, min and max of state and action over every step (reads only small arrays)."""
        out: dict[str, dict[str, list[float]]] = {}
        for key in ("state", "action"):
            rows = np.concatenate([getattr(self.episode(i), key) for i in range(len(self))]).astype(np.float64)
            out[key] = {"mean": rows.mean(0).tolist(), "std": rows.std(0).tolist(), "min": rows.min(0).tolist(), "max": rows.max(0).tolist()}
        return out

    def load(self, i: int) -> Episode:
        """Read a whole episode back into memory (round trips, conversions)."""
        f = self.episode(i)
        steps = np.arange(f.num_steps)
        labels: dict[str, np.ndarray] = {}
        for name in f.label_names():
            labels[name] = f.label(name, steps)
        tracks = {cam: f.tracks(cam) for cam in f._f["tracks"].keys()} if "tracks" in f._f else {}
        return Episode(
            instruction=f.instruction,
            images={c: f.images(c, steps) for c in f.cameras},
            state=f.state,
            action=f.action,
            stage=f.stage,
            progress=f.progress,
            subtasks=f.subtasks,
            labels=labels,
            keyframes=f.keyframes(),
            tracks=tracks,
            seed=None if f.seed < 0 else f.seed,
            variant=f.variant,
            info=f.info,
        )


__all__ = [
    "Episode",
    "EpisodeDataset",
    "EpisodeFile",
    "FORMAT",
    "FORMAT_VERSION",
    "episode_filename",
    "write_dataset",
    "write_episode",
    "write_index",
]
