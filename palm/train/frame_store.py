"""Per-frame rows of a dataset in one memory-mapped .npy, (frames, ...), episodes one after another:
what the frozen-feature cache (`palm.train.trainer.FeatureCache`) and the image cache
(`palm.train.image_cache.ImageCache`) both hold, opened and read the same way."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from palm.data.format import EpisodeDataset


def episode_offsets(ds: EpisodeDataset) -> np.ndarray:
    """(episodes + 1,) int64: the first row of each episode, then the total."""
    return np.concatenate([[0], np.cumsum(ds.lengths)]).astype(np.int64)


def open_frame_store(path: Path, offsets: np.ndarray, ds: EpisodeDataset, what: str) -> np.ndarray:
    """The memory-mapped store at `path`, checked to hold one row per frame of `ds`."""
    store = np.load(path, mmap_mode="r")
    if store.shape[0] != offsets[-1]:  # a cache's key names the dataset's path, not its contents
        raise ValueError(
            f"{path}: the {what} holds {store.shape[0]} frames but {ds.root} has "
            f"{offsets[-1]}: the dataset changed since it was cached; delete the file to rebuild it"
        )
    return store


def read_rows(store: np.ndarray, offsets: np.ndarray, episode, frame_index, dtype) -> torch.Tensor:
    """episode (b,), frame_index (b, T) -> the frames' rows (b, T, ...) as `dtype`."""
    rows = (offsets[np.asarray(episode)][:, None] + np.asarray(frame_index)).reshape(-1)
    order = np.argsort(rows, kind="stable")  # read the memmap in file order, then put rows back
    out = np.empty((len(rows), *store.shape[1:]), dtype)
    out[order] = store[rows[order]]
    return torch.from_numpy(out).view(*np.shape(frame_index), *store.shape[1:])
