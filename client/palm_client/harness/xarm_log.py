"""palm-xarm's episode log, a format the robot client owns (numpy + JSON, no torch, no HDF5):

    episode_NNNNNN.npz    state (T, 7), action (T, 7) executed, stage (T,), progress (T,),
                          images_<camera> (T, H, W, 3) uint8
    episode_NNNNNN.json   instruction, subtasks, info: outcome, the policy's own actions,
                          per-step timestamps, Act round trips, safety clamps

`read_step_log(path)` reads one back: the arrays and the JSON.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


class StepLog:
    """Every step of one run, written as one episode file pair in `root`."""

    def __init__(self, instruction: str, cameras: list[str]):
        self.instruction = instruction
        self.images: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
        self.rows: dict[str, list] = {k: [] for k in ("state", "action", "policy_action", "stage", "progress")}
        self.steps: list[dict] = []
        self.subtasks: list[str] = []

    def add(self, images, state, action, policy_action, stage, progress, subtask, meta: dict) -> None:
        for c, img in images.items():
            self.images[c].append(img)
        for k, v in (
            ("state", state),
            ("action", action),
            ("policy_action", policy_action),
            ("stage", stage),
            ("progress", progress),
        ):
            self.rows[k].append(v)
        while len(self.subtasks) <= stage:
            self.subtasks.append(subtask if len(self.subtasks) == stage else "")
        self.steps.append(meta)

    def __len__(self) -> int:
        return len(self.steps)

    def write(self, root: str | Path, info: dict) -> Path | None:
        """The next free episode_NNNNNN.npz (+ .json) in `root`; None when nothing was logged."""
        if not self.steps:
            return None
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        arrays = {
            "state": np.asarray(self.rows["state"], np.float32),
            "action": np.asarray(self.rows["action"], np.float32),
            "stage": np.asarray(self.rows["stage"], np.int64),
            "progress": np.clip(np.asarray(self.rows["progress"], np.float32), 0, 1),
        }
        images = {f"images_{c}": np.stack(v).astype(np.uint8) for c, v in self.images.items()}
        info = {
            **info,
            "source": "palm-xarm",
            "policy_action": np.asarray(self.rows["policy_action"]).tolist(),
            "steps": self.steps,
        }
        subtasks = [s or self.instruction for s in self.subtasks]
        idx = len(list(root.glob("episode_*.npz")))
        path = root / f"episode_{idx:06d}.npz"
        np.savez_compressed(path, **arrays, **images)
        path.with_suffix(".json").write_text(
            json.dumps(
                {"instruction": self.instruction, "subtasks": subtasks, "cameras": list(self.images), "info": info},
                default=float,
            )
        )
        return path


def read_step_log(path: str | Path) -> tuple[dict[str, np.ndarray], dict]:
    """(arrays, meta) of one logged episode: the .npz's arrays and its .json."""
    path = Path(path)
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    return arrays, json.loads(path.with_suffix(".json").read_text())
