"""`ChunkExecutor`: plays action chunks at the control rate.

Each Act returns a chunk of `n` actions for the steps t..t+n-1. The executor turns that into one
action per control tick:

- `replan="chunk"`: Act once, play the chunk's first `history_stride` actions (the server's
  Metadata: the ticks between the observations the model was trained on; n when absent), Act
  again. The server adds one observation to the episode's history per Act, so this keeps the
  served history spaced as in training;
- `replan="step"`: Act every tick and play the first action of the newest chunk (only for a model
  trained with `history_stride` 1 or on a window of one observation, Metadata.history 1);
- `ensemble=True` (with replan="step"): average every chunk's prediction for the current tick,
  weighted w_i = exp(-ensemble_decay * i) with i = 0 for the oldest (ACT's temporal ensembling).
  With replan="chunk" chunks do not overlap, so ensembling changes nothing.

The gripper entry is ensembled like the rest; the robot side thresholds it at 0.5 (contracts.md).

Where it is, after each `step`: `offset` is the returned action's position in the newest chunk
(0 on the tick that Acted) and `progress` the server's predicted progress of that step, so a
harness logs or overlays them without re-deriving the chunk arithmetic.
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass
from typing import Callable

import numpy as np

from palm_client.contract import CONTROL_HZ


@dataclass
class RunSummary:
    ticks: int          # actions applied
    acts: int           # Acts sent
    late_ticks: int     # ticks that started after their slot (the loop could not keep the rate)
    episode_done: bool


class ChunkExecutor:
    def __init__(self, episode, replan: str = "chunk", ensemble: bool = False, ensemble_decay: float = 0.5,
                 control_hz: float | None = None):
        if replan not in ("chunk", "step"):
            raise ValueError(f"replan: expected 'chunk' or 'step', got {replan!r}")
        if ensemble_decay < 0:
            raise ValueError(f"ensemble_decay: expected >= 0, got {ensemble_decay}")
        self.episode = episode
        self.replan = replan
        self.ensemble = ensemble
        self.ensemble_decay = ensemble_decay
        meta = getattr(getattr(episode, "client", None), "metadata", {}) or {}
        self.control_hz = float(control_hz or meta.get("control_hz") or CONTROL_HZ)
        self.stride = int(meta.get("history_stride") or meta.get("chunk") or 1)  # ticks per Act with replan="chunk"
        # a window of one observation has no spacing to keep: such a model may be re-asked every tick
        history = int(meta.get("history") or 0)  # 0: an older server that does not say
        if replan == "step" and self.stride > 1 and history != 1:
            raise ValueError(f"replan: 'step' Acts every tick, but this model was trained on {history or 'several'} "
                             f"observations {self.stride} ticks apart (Metadata.history, history_stride): use "
                             "replan='chunk'")
        self.tick = 0
        self.acts = 0
        self.last = None  # the newest ActResult
        self.offset = 0  # the last returned action's position in the newest chunk (0: this tick Acted)
        self._chunks: deque[tuple[int, np.ndarray]] = deque()  # (first tick, actions (n, d))

    def _current(self) -> tuple[int, np.ndarray] | None:
        return self._chunks[-1] if self._chunks else None

    def needs_act(self) -> bool:
        cur = self._current()
        return self.replan == "step" or cur is None or self.tick - cur[0] >= min(self.stride, len(cur[1]))

    def step(self, images: dict[str, np.ndarray], state) -> np.ndarray:
        """One control tick: Act if this tick needs a new chunk, then the action (action_dim,) to apply."""
        if self.needs_act():
            self.last = self.episode.act(images, state)
            self.acts += 1
            self._chunks.append((self.tick, np.asarray(self.last.actions, dtype=np.float32)))
        while self._chunks and self.tick - self._chunks[0][0] >= len(self._chunks[0][1]):
            self._chunks.popleft()  # chunks that no longer cover this tick
        if self.ensemble:
            preds = [a[self.tick - start] for start, a in self._chunks]  # oldest first
            w = np.exp(-self.ensemble_decay * np.arange(len(preds), dtype=np.float64))
            action = (np.stack(preds) * w[:, None]).sum(0) / w.sum()
        else:
            start, a = self._chunks[-1]
            action = a[self.tick - start]
        self.offset = self.tick - self._chunks[-1][0]
        self.tick += 1
        return np.asarray(action, dtype=np.float32)

    @property
    def progress(self) -> float | None:
        """The server's predicted progress of the step the last `step` returned (None before any)."""
        if self.last is None:
            return None
        p = np.asarray(self.last.progress).reshape(-1)
        return float(p[min(self.offset, len(p) - 1)])

    def run(self, observe: Callable[[], tuple[dict, np.ndarray]], apply: Callable[[np.ndarray], None],
            max_ticks: int, realtime: bool = True, stop_when_done: bool = True) -> RunSummary:
        """Loop observe -> step -> apply for up to `max_ticks` ticks, at `control_hz` when realtime."""
        period = 1.0 / self.control_hz
        t0 = time.monotonic()
        late = 0
        done = False
        for i in range(max_ticks):
            if realtime:
                slot = t0 + i * period
                wait = slot - time.monotonic()
                if wait > 0:
                    time.sleep(wait)
                elif wait < -0.5 * period:
                    late += 1
            images, state = observe()
            apply(self.step(images, state))
            done = bool(self.last is not None and self.last.episode_done)
            if done and stop_when_done:
                return RunSummary(i + 1, self.acts, late, True)
        return RunSummary(max_ticks, self.acts, late, done)
