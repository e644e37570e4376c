"""Every frame of a dataset at the trainable encoder's input size, uint8, memory-mapped from disk.

A trainable encoder (`vision.kind: cnn_keypoints`) cannot use the frozen-feature cache, and reading
the episode files per window is too slow for training (an HDF5 read and decompression per frame).
This cache holds each frame area-downsampled to `vision.cnn_size` exactly as the encoder does it
(`palm.model.cnn_encoder.area_downsample`), so a cached frame and a served one are the same pixels:
(frames, C, s, s, 3) uint8, 2 x 12 KiB per frame at 64 px. A merged dataset copies the frames of
the recordings another cache in the folder holds (`palm.train.frame_store.build_frame_store`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from palm.data.arrays import build_once
from palm.data.format import EpisodeDataset
from palm.model.cnn_encoder import area_downsample
from palm.train.frame_store import build_frame_store, episode_offsets, open_frame_store, read_rows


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
        def fill(e: int, rows: np.ndarray) -> None:  # rows (s, C, size, size, 3)
            f = ds.episode(e)
            steps = np.arange(f.num_steps)
            for c, cam in enumerate(cameras):
                frames = torch.from_numpy(np.ascontiguousarray(f.images(cam, steps)))  # (s, H, W, 3)
                rows[:, c] = area_downsample(frames, size).numpy()
            ds.release(e)

        tag = json.dumps({"images_px": size, "cameras": cameras})
        build_frame_store(
            path, ds, self.offsets, (len(cameras), size, size, 3), np.uint8, tag, fill, f"caching {size}px frames"
        )

    def lookup(self, episode: np.ndarray, frame_index: np.ndarray) -> torch.Tensor:
        """episode (b,), frame_index (b, T) -> uint8 frames (b, T, C, s, s, 3)."""
        return read_rows(self.store, self.offsets, episode, frame_index, np.uint8)
