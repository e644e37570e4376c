"""Every frame of a dataset at the trainable encoder's input size, uint8, memory-mapped from disk.

A trainable encoder (`vision.kind: cnn_keypoints`) cannot use the frozen-feature cache, and reading
the episode files per window is too slow for training (an HDF5 read and decompression per frame).
This cache holds each frame area-downsampled to `vision.cnn_size` exactly as the encoder does it
(`palm.model.cnn_encoder.area_downsample`), so a cached frame and a served one are the same pixels:
(frames, C, s, s, 3) uint8, 2 x 12 KiB per frame at 64 px.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from tqdm import tqdm

from palm.data.arrays import build_once
from palm.data.format import EpisodeDataset
from palm.model.cnn_encoder import area_downsample
from palm.train.frame_store import episode_offsets, open_frame_store, read_rows


class ImageCache:
    def __init__(self, ds: EpisodeDataset, cameras: list[str], size: int, directory: Path, key: str, rank: int = 0):
        directory.mkdir(parents=True, exist_ok=True)
        self.offsets = episode_offsets(ds)
        path = directory / f"images-{size}px-{key}.npy"
        if rank == 0:  # once, by one process
            build_once(path, lambda: self._build(ds, cameras, size, path))
        if dist.is_initialized():
            dist.barrier()
        self.store = open_frame_store(path, self.offsets, ds, "image cache")

    def _build(self, ds: EpisodeDataset, cameras: list[str], size: int, path: Path) -> None:
        tmp = path.with_suffix(".partial.npy")
        store = np.lib.format.open_memmap(
            tmp, mode="w+", dtype=np.uint8, shape=(int(self.offsets[-1]), len(cameras), size, size, 3)
        )
        for e in tqdm(range(len(ds)), desc=f"caching {size}px frames", unit="episode"):
            f = ds.episode(e)
            steps = np.arange(f.num_steps)
            for c, cam in enumerate(cameras):
                frames = torch.from_numpy(np.ascontiguousarray(f.images(cam, steps)))  # (s, H, W, 3)
                store[self.offsets[e] : self.offsets[e + 1], c] = area_downsample(frames, size).numpy()
            ds.release(e)
        store.flush()
        del store
        os.replace(tmp, path)

    def lookup(self, episode: np.ndarray, frame_index: np.ndarray) -> torch.Tensor:
        """episode (b,), frame_index (b, T) -> uint8 frames (b, T, C, s, s, 3)."""
        return read_rows(self.store, self.offsets, episode, frame_index, np.uint8)
