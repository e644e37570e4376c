"""The window sampler: 7-step histories with 3-step action/progress targets, as numpy dicts.

Every step t of every episode is one sample: the window of `history` observations ending at t,
`stride` control steps apart (t - stride * (history - 1), ..., t - stride, t): the server adds one
observation per Act and the client Acts every `stride` ticks, so a served window is spaced the
same way. The padding rules (documented in palm/data/README.md, and matched by inference in
`palm.policy`):

- window start: steps before 0 repeat step 0 (left pad) and are marked `valid = False`;
- action chunk: for window step s, actions s..s+chunk-1; past the episode end, the last action
  with zero motion (zero deltas, the last gripper target);
- progress chunk: progress of the same steps; past the end, or in a later subtask than step s,
  progress is 1 (the subtask of step s is complete);
- affordance targets of window step s are the labels of step min(s + chunk, T - 1) (t+n).

torch is not imported here; `palm.data.torch_dataset.WindowDataset` wraps this for a DataLoader.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any, Literal

import numpy as np

from palm.config import INSTRUCTION_MODES, InstructionMode
from palm.data.format import EpisodeDataset, EpisodeFile
from palm.data.labels import normalize_points, resize_stack

# a switch-lag window's progress target past the switch: 1 (the previous subtask is done) or none
LagProgress = Literal["complete", "unsupervised"]


class WindowSampler:
    """Random access to training windows of an `EpisodeDataset`.

    Args:
        dataset: an `EpisodeDataset` or the path of one.
        history: H, observation steps per window (7 in the paper).
        stride: control steps between two observations of the window (the model's `history_stride`).
        chunk: n, action steps per prediction (3); affordances are targets at t+n.
        map_size: S, side of the affordance maps and future frames returned (nearest/area resize
            from the stored resolution; 32 for the `tiny` model).
        max_points: P, spatial placement points per camera, padded with `spatial_valid = False`.
        cameras: the camera views to return, in token order (default: the dataset's).
        image_size: resize window images to this side (default: as stored).
        load_images: False skips window images (when the trainer uses cached encoder features,
            looked up by `episode` and `frame_index`).
        instruction_mode: "subtask": each window step carries the instruction of its own subtask
            (the server switches to the next one when progress crosses the threshold, and the
            policy keeps the instruction each observation arrived with); "task": the whole-task
            instruction on every step (the no-progress ablation, which never switches).
    """

    def __init__(
        self,
        dataset: "EpisodeDataset | str | os.PathLike[str]",
        history: int = 7,
        chunk: int = 3,
        stride: int = 1,
        map_size: int = 32,
        max_points: int = 8,
        cameras: Sequence[str] | None = None,
        image_size: int | None = None,
        load_images: bool = True,
        instruction_mode: InstructionMode = "subtask",
    ):
        self.ds = dataset if isinstance(dataset, EpisodeDataset) else EpisodeDataset(dataset)
        for name, v in (("history", history), ("chunk", chunk), ("stride", stride), ("map_size", map_size), ("max_points", max_points)):
            if int(v) < 1:
                raise ValueError(f"{name}: expected a positive int, got {v}")
        if instruction_mode not in INSTRUCTION_MODES:
            raise ValueError(f"instruction_mode: expected one of {', '.join(INSTRUCTION_MODES)}, got {instruction_mode!r}")
        self.history, self.chunk, self.map_size, self.max_points = int(history), int(chunk), int(map_size), int(max_points)
        self.stride = int(stride)
        self.cameras = list(cameras) if cameras is not None else self.ds.cameras
        if not self.cameras:
            raise ValueError("cameras: the dataset lists no cameras; pass cameras=[...]")
        self.image_size = image_size
        self.load_images = load_images
        self.instruction_mode = instruction_mode
        self._offsets = np.concatenate([[0], np.cumsum(self.ds.lengths)])

    def __len__(self) -> int:
        return int(self._offsets[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """Global sample index -> (episode, step t)."""
        if not 0 <= i < len(self):
            raise IndexError(f"index: expected [0, {len(self) - 1}], got {i}")
        e = int(np.searchsorted(self._offsets, i, side="right") - 1)
        return e, int(i - self._offsets[e])

    def __getitem__(self, i: int) -> dict[str, Any]:
        return self.window(*self.locate(int(i)))

    def batch(self, indices: Sequence[int]) -> dict[str, Any]:
        """Samples stacked along a new first axis (strings become lists)."""
        return stack([self[int(i)] for i in indices])

    # ------------------------------------------------------------------------------------------
    def window(self, episode: int, t: int) -> dict[str, Any]:
        """The sample whose window ends at step t of `episode`."""
        f = self.ds.episode(episode)
        T, H, n, S = f.num_steps, self.history, self.chunk, self.map_size
        if not 0 <= t < T:
            raise IndexError(f"t: expected a step in [0, {T - 1}] of episode {episode}, got {t}")
        raw = t - self.stride * np.arange(H - 1, -1, -1)  # (H,) oldest first, `stride` steps apart
        steps = np.clip(raw, 0, None)  # (H,) left pad repeats step 0
        valid = raw >= 0
        future = np.minimum(steps + n, T - 1)  # (H,) affordance targets at t+n
        ahead = steps[:, None] + np.arange(n)[None, :]  # (H, n)
        inside = ahead < T
        ahead_c = np.minimum(ahead, T - 1)

        actions = f.action[ahead_c].astype(np.float32)  # (H, n, 7)
        actions[~inside, :-1] = 0.0  # past the end: zero motion, keep the last gripper target
        stage = f.stage[steps]  # (H,)
        progress = f.progress[ahead_c].astype(np.float32)  # (H, n)
        progress[~inside | (f.stage[ahead_c] > stage[:, None])] = 1.0

        out: dict[str, Any] = {
            "state": f.state[steps].astype(np.float32),
            "valid": valid,
            "actions": actions,
            "progress": progress,
            "stage": stage.astype(np.int64),
            "instruction": f.subtask_instruction(t) if self.instruction_mode == "subtask" else f.instruction,
            "step_instructions": tuple(f.subtask_instruction(s) if self.instruction_mode == "subtask" else f.instruction for s in steps),
            "task_instruction": f.instruction,
            "subtask_instruction": f.subtask_instruction(t),
            "episode": int(episode),
            "frame_index": steps.astype(np.int64),
            "future_index": future.astype(np.int64),
            "has_labels": bool(f.has_labels),
        }
        if self.load_images:  # one read per camera covers the window and its t+n frames
            frames = {c: f.images(c, np.concatenate([steps, future])) for c in self.cameras}
            out["images"] = {c: self._resized(v[:H]) for c, v in frames.items()}
            futures = {c: v[H:] for c, v in frames.items()}
        else:
            futures = {c: f.images(c, future) for c in self.cameras}
        out.update(self._targets(f, future, futures))
        return out

    def _resized(self, imgs: np.ndarray) -> np.ndarray:
        if self.image_size is None:
            return imgs
        return resize_stack(imgs, self.image_size)

    def _cam_index(self, f: EpisodeFile) -> list[int]:
        missing = [c for c in self.cameras if c not in f.cameras]
        if missing:
            raise KeyError(f"cameras: {missing} not in episode file {f.path} (has {f.cameras})")
        return [f.cameras.index(c) for c in self.cameras]

    def _targets(self, f: EpisodeFile, future: np.ndarray, future_frames: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        H, C, S, P = len(future), len(self.cameras), self.map_size, self.max_points
        out = {
            "global_mask": np.zeros((H, C, S, S), np.float32),
            "local_heatmap": np.zeros((H, C, S, S), np.float32),
            "dynamic_mask": np.zeros((H, C, S, S), np.float32),
            "spatial_points": np.zeros((H, C, P, 2), np.float32),
            "spatial_valid": np.zeros((H, C, P), bool),
            "future_frame": np.zeros((H, C, S, S, 3), np.uint8),
        }
        for j, c in enumerate(self.cameras):
            out["future_frame"][:, j] = resize_stack(future_frames[c], S)
        if not f.has_labels:
            return out
        cams = self._cam_index(f)
        names = set(f.label_names())
        for name in ("global_mask", "local_heatmap", "dynamic_mask"):
            if name in names:
                rows = f.label(name, future)[:, cams]  # (H, C, h, w)
                out[name][:] = resize_stack(rows.reshape(-1, *rows.shape[2:]), S).reshape(H, C, S, S)
        if "spatial_points" in names:
            pts = f.label("spatial_points", future)[:, cams]  # (H, C, K, 2) pixels
            ok = f.label("spatial_valid", future)[:, cams]
            K = pts.shape[2]
            if K > P and ok[..., P:].any():
                raise ValueError(f"max_points: episode {f.path} has up to {K} spatial points per camera; pass max_points >= {K}")
            k = min(K, P)
            out["spatial_points"][:, :, :k] = np.where(ok[..., :k, None], normalize_points(pts[:, :, :k], f.image_size), 0.0)
            out["spatial_valid"][:, :, :k] = ok[..., :k]
        return out


def stack(samples: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Stack a list of sample dicts (nested dicts recurse; strings and ints become lists/arrays)."""
    out: dict[str, Any] = {}
    for k, v in samples[0].items():
        vals = [s[k] for s in samples]
        if isinstance(v, dict):
            out[k] = stack(vals)
        elif isinstance(v, str):
            out[k] = vals
        else:
            out[k] = np.stack([np.asarray(x) for x in vals])
    return out
