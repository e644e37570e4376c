"""Shared builders for the data tests: small hand-made episodes with known contents."""

from __future__ import annotations

import numpy as np
import pytest

from palm.data.format import Episode


def make_episode(T: int = 10, size: int = 16, cams=("base", "wrist"), labels: bool = True, seed: int = 0) -> Episode:
    """An episode whose every value encodes its step, so tests can check which step they got.

    image[t] is filled with t (camera 0) and 100 + t (camera 1); state[t, 0] = t; action[t] =
    (t, ..., t, gripper = t % 2); two subtasks split at T // 2; global mask of step t is a
    single pixel at (row t % size, col 0); spatial point of step t at x = t.
    """
    C = len(cams)
    images = {c: np.full((T, size, size, 3), 0, np.uint8) for c in cams}
    for j, c in enumerate(cams):
        for t in range(T):
            images[c][t] = 100 * j + t
    state = np.zeros((T, 7), np.float32)
    state[:, 0] = np.arange(T)
    action = np.repeat(np.arange(T, dtype=np.float32)[:, None], 7, axis=1)
    action[:, 6] = np.arange(T) % 2
    half = T // 2
    stage = (np.arange(T) >= half).astype(np.int64)
    progress = np.where(stage == 0, np.arange(T) / max(half - 1, 1), (np.arange(T) - half) / max(T - half - 1, 1)).astype(np.float32)
    progress = np.clip(progress, 0, 1)
    lab: dict[str, np.ndarray] = {}
    if labels:
        gm = np.zeros((T, C, size, size), np.uint8)
        for t in range(T):
            gm[t, :, t % size, 0] = 1
        heat = np.zeros((T, C, size, size), np.float32)
        heat[:, :, 2, 3] = 0.5
        dyn = np.zeros((T, C, size, size), np.uint8)
        dyn[:, 1] = 1  # camera 1 fully dynamic, camera 0 never
        sp = np.zeros((T, C, 3, 2), np.float32)
        sp[:, :, 0, 0] = np.arange(T)[:, None]
        sv = np.zeros((T, C, 3), bool)
        sv[:, :, 0] = True
        lab = {
            "global_mask": gm,
            "local_heatmap": heat,
            "dynamic_mask": dyn,
            "spatial_points": sp,
            "spatial_valid": sv,
            "contact_points": np.zeros((T, C, 2, 2), np.float32),
            "contact_valid": np.zeros((T, C, 2), bool),
        }
    return Episode(
        instruction="put the fruit away",
        images=images,
        state=state,
        action=action,
        stage=stage,
        progress=progress,
        subtasks=["pick the fruit", "place the fruit"],
        labels=lab,
        keyframes={"grasp_contact": np.array([2]), "release": np.array([7])},
        seed=seed,
        variant={"objects": 1},
    )


@pytest.fixture
def episode_factory():
    return make_episode
