"""Per-frame rows of a dataset in one memory-mapped .npy, (frames, ...), episodes one after another:
what the frozen-feature cache (`palm.train.trainer.FeatureCache`) and the image cache
(`palm.train.image_cache.ImageCache`) both hold, built, opened and read the same way.

Beside each store, `<store>.episodes.json` names the recorded episode behind each row range (its
episode file, through a merge's links, with its size and modification time) and what the rows
hold (`tag`: the cameras and the encoder or image size). A new store copies an episode's rows from
any store in the same folder that holds the same recorded episode under the same tag, so merging
datasets (palm.data.merge) re-encodes only the episodes no cache has seen.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from tqdm import tqdm

from palm.data.format import EpisodeDataset

EPISODE_LIST_SUFFIX = ".episodes.json"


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


def recorded_episode(ds: EpisodeDataset, e: int) -> str:
    """Who episode `e` is, wherever it is linked from: its file's real path, size and mtime (a
    dataset re-collected at the same path is another recording)."""
    path = (ds.root / ds.entries[e]["file"]).resolve()
    st = path.stat()
    return f"{path}:{st.st_size}:{st.st_mtime_ns}"


def episode_list_path(store: Path) -> Path:
    return store.with_name(store.stem + EPISODE_LIST_SUFFIX)


def cached_episodes(
    directory: Path, tag: str, row_shape: tuple[int, ...], dtype
) -> dict[str, tuple[np.ndarray, int, int]]:
    """Every complete store in `directory` with rows of `tag`: recorded episode -> (store, first row, end row)."""
    found: dict[str, tuple[np.ndarray, int, int]] = {}
    for listing in sorted(directory.glob("*" + EPISODE_LIST_SUFFIX)):
        store_path = listing.with_name(listing.name[: -len(EPISODE_LIST_SUFFIX)] + ".npy")
        try:
            meta = json.loads(listing.read_text())
            if meta.get("tag") != tag or not store_path.is_file():
                continue
            store = np.load(store_path, mmap_mode="r")
        except (OSError, ValueError):
            continue  # unreadable or half-written: not a source
        rows = np.cumsum([0] + [int(n) for _, n in meta.get("episodes", [])])
        if store.shape != (rows[-1], *row_shape) or store.dtype != np.dtype(dtype):
            continue
        for (episode, _), lo, hi in zip(meta["episodes"], rows[:-1], rows[1:]):
            found.setdefault(episode, (store, int(lo), int(hi)))
    return found


def build_frame_store(
    path: Path,
    ds: EpisodeDataset,
    offsets: np.ndarray,
    row_shape: tuple[int, ...],
    dtype,
    tag: str,
    fill: Callable[[int, np.ndarray], None],
    desc: str,
) -> None:
    """Write the store at `path`, (frames, *row_shape) `dtype`, and its episode list. Episode e's
    rows are copied from a cached store of the same recorded episode and `tag` where one exists,
    else `fill(e, rows)` writes them into rows (its (length, *row_shape) view of the store)."""
    sources = cached_episodes(path.parent, tag, row_shape, dtype)
    tmp = path.with_suffix(".partial.npy")
    store = np.lib.format.open_memmap(tmp, mode="w+", dtype=dtype, shape=(int(offsets[-1]), *row_shape))
    episodes, copied = [], 0
    for e in tqdm(range(len(ds)), desc=desc, unit="episode"):
        lo, hi = int(offsets[e]), int(offsets[e + 1])
        episodes.append([recorded_episode(ds, e), hi - lo])
        hit = sources.get(episodes[-1][0])
        if hit is not None and hit[2] - hit[1] == hi - lo:
            store[lo:hi] = hit[0][hit[1] : hit[2]]
            copied += 1
        else:
            fill(e, store[lo:hi])
    if copied:
        print(f"{desc}: {copied} of {len(ds)} episodes copied from caches of the same recordings")
    store.flush()
    del store
    listing = episode_list_path(path)
    listing.with_suffix(".partial").write_text(json.dumps({"tag": tag, "episodes": episodes}))
    os.replace(listing.with_suffix(".partial"), listing)
    os.replace(tmp, path)  # last: the store's presence says the build is done
