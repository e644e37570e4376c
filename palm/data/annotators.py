"""Annotator interfaces: the models the paper labels real data with, behind small Protocols.

The paper's labels come from Grounding DINO + SAM (Global masks), contact annotations (Local),
SpatialVLM + RoboPoint (Spatial points) and CoTracker (Dynamic tracks). None of those models can
run here (no weights, no network), so:

- each role is a Protocol (`Detector`, `Segmenter`, `SpatialReasoner`, `PointProposer`,
  `PointTracker`) that an adapter for the real model implements;
- `require(role)` returns the adapter registered for a role, or raises `AnnotatorUnavailable`
  with a message that says what is missing and how to load precomputed outputs instead;
- `AnnotationFiles` loads those outputs from files (one `.npz` per episode, documented below)
  and `labels_from_annotations` turns them into the episode's label arrays with the label makers.

Annotation file `DIR/episode_XXXXXX.npz` (any subset of keys; C cameras in dataset order):
    masks          bool/uint8 (T, C, H, W)   referred object (+ goal) masks      -> global_mask
    contact_points float32    (T, C, K, 2)   xy pixels, NaN where absent          -> local_heatmap
    spatial_points float32    (T, C, P, 2)   xy pixels, NaN where absent          -> spatial_points
    tracks         float32    (C, T, N, 2)   xy pixels (CoTracker layout per cam) -> dynamic_mask
    visible        bool       (C, T, N)
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np

from palm.data.labels import dynamic_masks_for_frames, gaussian_heatmap


class AnnotatorUnavailable(RuntimeError):
    """An annotator model is not installed or has no weights here."""


@dataclass(frozen=True)
class Box:
    xyxy: tuple[float, float, float, float]  # pixels
    score: float
    label: str


@runtime_checkable
class Detector(Protocol):
    """Open-vocabulary detection (Grounding DINO): the referent of an instruction in an image."""

    def detect(self, image: np.ndarray, text: str) -> list[Box]: ...


@runtime_checkable
class Segmenter(Protocol):
    """Promptable segmentation (SAM): one bool (H, W) mask per box."""

    def segment(self, image: np.ndarray, boxes: list[Box]) -> np.ndarray: ...


@runtime_checkable
class SpatialReasoner(Protocol):
    """Spatial semantics of an instruction (SpatialVLM), e.g. "on the white plate"."""

    def spatial_semantics(self, image: np.ndarray, instruction: str) -> str: ...


@runtime_checkable
class PointProposer(Protocol):
    """Executable placement points for a spatial phrase (RoboPoint): float32 (P, 2) xy pixels."""

    def propose(self, image: np.ndarray, phrase: str) -> np.ndarray: ...


@runtime_checkable
class PointTracker(Protocol):
    """Point tracking (CoTracker): video (T, H, W, 3) uint8 and queries (N, 3) = (t, x, y) ->
    tracks float32 (T, N, 2) xy pixels and visibility bool (T, N)."""

    def track(self, video: np.ndarray, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


ROLES: dict[str, tuple[type, str]] = {
    "detector": (Detector, "Grounding DINO"),
    "segmenter": (Segmenter, "SAM"),
    "spatial": (SpatialReasoner, "SpatialVLM"),
    "points": (PointProposer, "RoboPoint"),
    "tracker": (PointTracker, "CoTracker"),
}
_REGISTRY: dict[str, Callable[[], object]] = {}


def register(role: str, factory: Callable[[], object]) -> None:
    """Register an adapter factory for a role (an installed model's wrapper)."""
    if role not in ROLES:
        raise ValueError(f"role: expected one of {sorted(ROLES)}, got {role!r}")
    _REGISTRY[role] = factory


def require(role: str) -> object:
    """The adapter for `role`, checked against its Protocol, or a clear `AnnotatorUnavailable`."""
    if role not in ROLES:
        raise ValueError(f"role: expected one of {sorted(ROLES)}, got {role!r}")
    proto, model = ROLES[role]
    if role not in _REGISTRY:
        raise AnnotatorUnavailable(
            f"{model} ({role}) is not available: no adapter is registered and its weights are not on this machine. "
            f"Register one with palm.data.annotators.register({role!r}, factory), or precompute its outputs and load "
            f"them with AnnotationFiles(dir) (one episode_XXXXXX.npz per episode; see palm/data/annotators.py)."
        )
    obj = _REGISTRY[role]()
    if not isinstance(obj, proto):
        raise TypeError(f"{role}: the registered adapter {type(obj).__name__} does not implement {proto.__name__}")
    return obj


class AnnotationFiles:
    """Precomputed annotator outputs, one `.npz` per episode (keys as in the module docstring)."""

    KEYS = ("masks", "contact_points", "spatial_points", "tracks", "visible")

    def __init__(self, root: str | Path):
        self.root = Path(root)
        if not self.root.is_dir():
            raise FileNotFoundError(f"{self.root}: annotation directory does not exist")

    def path(self, episode: int) -> Path:
        return self.root / f"episode_{episode:06d}.npz"

    def load(self, episode: int) -> dict[str, np.ndarray]:
        p = self.path(episode)
        if not p.is_file():
            raise FileNotFoundError(f"{p}: no annotations for episode {episode}")
        with np.load(p) as z:
            unknown = sorted(set(z.files) - set(self.KEYS))
            if unknown:
                raise ValueError(f"{p}: unknown keys {unknown}; expected a subset of {list(self.KEYS)}")
            return {k: z[k] for k in z.files}

    def save(self, episode: int, **arrays: np.ndarray) -> Path:
        unknown = sorted(set(arrays) - set(self.KEYS))
        if unknown:
            raise ValueError(f"arrays: unknown keys {unknown}; expected a subset of {list(self.KEYS)}")
        np.savez_compressed(self.path(episode), **arrays)
        return self.path(episode)


@dataclass(frozen=True)
class LabelParams:
    """How annotations become targets (pixel sizes at the stored image resolution)."""

    chunk: int = 3  # n: targets are at t+n; the dynamic window ends there
    delta: int = 3  # the short history: tracks are queried at t - delta
    heatmap_sigma: float = 3.0  # Gaussian std of a contact point, pixels
    motion_threshold: float = 2.0  # cumulative displacement that counts as motion, pixels
    track_radius: float = 4.0  # disk drawn per moving track, pixels (fills between sparse tracks)

    @staticmethod
    def for_image_size(size: int, chunk: int = 3) -> "LabelParams":
        """Defaults scaled from 128 px images."""
        s = size / 128.0
        return LabelParams(chunk=chunk, heatmap_sigma=3.0 * s, motion_threshold=2.0 * s, track_radius=4.0 * s)


def _points_and_valid(pts: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """NaN-padded xy pixels -> (zeros where invalid, valid) with in-image points valid."""
    h, w = size
    ok = np.all(np.isfinite(pts), axis=-1)
    ok &= (pts[..., 0] >= -0.5) & (pts[..., 0] <= w - 0.5) & (pts[..., 1] >= -0.5) & (pts[..., 1] <= h - 0.5)
    return np.where(ok[..., None], np.nan_to_num(pts), 0.0).astype(np.float32), ok


def labels_from_annotations(ann: dict[str, np.ndarray], size: tuple[int, int], params: LabelParams) -> dict[str, np.ndarray]:
    """Label arrays of an episode (as `Episode.labels`) from annotator outputs, via the label makers.

    Every label is that of its own frame; the sampler uses frame t+n as the target of step t.
    """
    h, w = size
    out: dict[str, np.ndarray] = {}
    if "masks" in ann:
        out["global_mask"] = (np.asarray(ann["masks"]) > 0).astype(np.uint8)
    if "contact_points" in ann:
        cp = np.asarray(ann["contact_points"], np.float32)
        pts, ok = _points_and_valid(cp, size)
        finite = np.all(np.isfinite(cp), axis=-1)  # off-image contacts still shape the heatmap tail
        T, C = cp.shape[:2]
        heat = np.zeros((T, C, h, w), np.float32)
        for t in range(T):
            for c in range(C):
                heat[t, c] = gaussian_heatmap(np.nan_to_num(cp[t, c]), size, params.heatmap_sigma, finite[t, c])
        out.update(local_heatmap=heat, contact_points=pts, contact_valid=ok)
    if "spatial_points" in ann:
        pts, ok = _points_and_valid(np.asarray(ann["spatial_points"], np.float32), size)
        out.update(spatial_points=pts, spatial_valid=ok)
    if "tracks" in ann:
        tracks, vis = np.asarray(ann["tracks"]), np.asarray(ann["visible"], bool)
        out["dynamic_mask"] = np.stack(
            [dynamic_masks_for_frames(tracks[c], vis[c], params.chunk, params.delta, params.motion_threshold, size, params.track_radius)
             for c in range(tracks.shape[0])], axis=1)
    return out


def label_dataset(src: str | Path, annotations: str | Path, out: str | Path, params: LabelParams | None = None,
                  compression: str = "gzip") -> Path:
    """Copy dataset `src` to `out`, labelling each episode from its annotation file (when present).

    This is the real-data path: import (e.g. `palm.data.lerobot`), run the annotators offline into
    `AnnotationFiles(annotations)` keyed by dataset position, then label. Returns out/dataset.json.
    """
    from palm.data.format import EpisodeDataset, write_episode, write_index

    ds = EpisodeDataset(src)
    files = AnnotationFiles(annotations)
    entries = []
    for i in range(len(ds)):
        ep = ds.load(i)
        h, w = next(iter(ep.images.values())).shape[1:3]
        if files.path(i).is_file():
            ep.labels = labels_from_annotations(files.load(i), (h, w), params or LabelParams.for_image_size(h))
        entries.append(write_episode(out, ep, i, compression))
    meta = {k: v for k, v in ds.meta.items() if k not in ("episodes", "num_episodes", "num_steps", "format", "format_version")}
    meta["labelled_from"] = {"dataset": str(Path(src).resolve()), "annotations": str(Path(annotations).resolve())}
    return write_index(out, entries, meta)
