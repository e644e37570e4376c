"""Training windows from flat, memory-mapped arrays: the fast path of `WindowSampler`.

`WindowSampler` reads an HDF5 episode per sample; that costs as much as the model step. This
module reads every episode once into flat arrays (one row per control step of the whole dataset:
state, action, stage, progress, instruction ids, and the affordance targets and future frames at
the map size), stores them as `.npy` files, and gathers a whole batch of windows with a few
vectorized indexing operations. The window rules are the sampler's (stride, left pad, action and
progress chunks past the end, targets at t+n): the targets are even made by the sampler's own
`_targets`, and tests check the batches equal the sampler's samples.

Only the newest window step's affordance targets are returned (shape (b, 1, C, ...)): the heads
decode the step that is served (`affordance.supervised_steps = "last"`).

torch is not imported here.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from palm.config import InstructionMode
from palm.data.format import EpisodeDataset
from palm.data.sampler import LagProgress, WindowSampler
from palm_client.workers import WorkerPool

TARGETS = ("global_mask", "local_heatmap", "dynamic_mask", "spatial_points", "spatial_valid", "future_frame")
TARGET_DTYPES = {
    "global_mask": np.float16,
    "local_heatmap": np.float16,
    "dynamic_mask": np.float16,
    "spatial_points": np.float32,
    "spatial_valid": np.bool_,
    "future_frame": np.uint8,
}
STEP_ARRAYS = ("state", "action", "stage", "progress", "subtask_text")
DONE_FILE = "arrays.json"


def build_once(done: Path, build: Callable[[], None], poll_s: float = 2.0) -> None:
    """Run `build` unless `done` exists. One process builds (it holds `done`.lock, with its pid);
    another that finds the lock waits for `done`, or takes over when the builder is gone."""
    lock = done.with_name(done.name + ".lock")
    while not done.exists():
        try:
            fd = os.open(lock, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            try:
                os.kill(int(lock.read_text() or 0), 0)  # the builder still runs: wait for it
            except (ProcessLookupError, ValueError, FileNotFoundError):
                lock.unlink(missing_ok=True)  # a builder that died: take over
            time.sleep(poll_s)
            continue
        try:
            os.write(fd, str(os.getpid()).encode())
            if not done.exists():
                build()
        finally:
            os.close(fd)
            lock.unlink(missing_ok=True)


def _target_shapes(cameras: int, map_size: int, max_points: int) -> dict[str, tuple[int, ...]]:
    C, S, P = cameras, map_size, max_points
    return {
        "global_mask": (C, S, S),
        "local_heatmap": (C, S, S),
        "dynamic_mask": (C, S, S),
        "spatial_points": (C, P, 2),
        "spatial_valid": (C, P),
        "future_frame": (C, S, S, 3),
    }


def _fill_episodes(root: str, directory: str, sampler_kwargs: dict, episodes: list[int], offsets: list[int]) -> None:
    """Worker: the per-frame targets of `episodes`, written into the shared memmaps (disjoint rows)."""
    sampler = WindowSampler(EpisodeDataset(root), load_images=False, **sampler_kwargs)
    shapes = _target_shapes(len(sampler.cameras), sampler.map_size, sampler.max_points)
    stores = {k: np.lib.format.open_memmap(Path(directory) / f"{k}.partial.npy", mode="r+") for k in TARGETS}
    for e in episodes:
        f = sampler.ds.episode(e)
        frames = np.arange(f.num_steps)
        targets = sampler._targets(
            f, frames, {c: f.images(c, frames) for c in sampler.cameras}
        )  # per frame j: labels of j
        lo = offsets[e]
        for k in TARGETS:
            assert targets[k].shape[1:] == shapes[k], (k, targets[k].shape)
            stores[k][lo : lo + f.num_steps] = targets[k].astype(TARGET_DTYPES[k])
        sampler.ds.release(e)
    for v in stores.values():
        v.flush()
    sampler.ds.close()


def _fill_part(part: tuple) -> None:
    """`_fill_episodes` on one worker's arguments."""
    _fill_episodes(*part)


class TrainingArrays:
    """Flat arrays of a dataset, built once into `directory` (keyed by the dataset and the sizes).

    Args:
        dataset: the `EpisodeDataset` (or its path).
        directory: where the arrays live (a cache shared by runs on the same data).
        cameras, map_size, max_points: as `WindowSampler`.
        workers: processes that build the target arrays the first time.
    """

    def __init__(
        self,
        dataset: "EpisodeDataset | str | os.PathLike[str]",
        directory: "str | os.PathLike[str]",
        cameras: list[str] | None = None,
        map_size: int = 32,
        max_points: int = 8,
        workers: int = 1,
        progress: bool = True,
    ):
        self.ds = dataset if isinstance(dataset, EpisodeDataset) else EpisodeDataset(dataset)
        self.cameras = list(cameras) if cameras is not None else self.ds.cameras
        self.map_size, self.max_points = int(map_size), int(max_points)
        self.lengths = self.ds.lengths
        self.offsets = np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)
        key = hashlib.sha256(
            json.dumps(
                [str(self.ds.root.resolve()), len(self.ds), self.cameras, self.map_size, self.max_points]
            ).encode()
        ).hexdigest()[:16]
        self.dir = Path(directory) / f"arrays-{key}"
        self.dir.mkdir(parents=True, exist_ok=True)
        build_once(self.dir / DONE_FILE, lambda: self._build(workers, progress))
        meta = json.loads((self.dir / DONE_FILE).read_text())
        self.texts: list[str] = meta["texts"]
        self.task_text = np.asarray(meta["task_text"], np.int64)  # (E,) id of each episode's task instruction
        self.has_labels = np.asarray(meta["has_labels"], bool)  # (E,)
        self.a = {k: np.load(self.dir / f"{k}.npy", mmap_mode="r") for k in (*STEP_ARRAYS, *TARGETS)}
        self.step_arrays = {k: np.asarray(self.a[k]) for k in STEP_ARRAYS}  # small: kept in memory
        self.steps_into_subtask, self.previous_text = self._subtask_runs()

    def _subtask_runs(self) -> tuple[np.ndarray, np.ndarray]:
        """Per row (N,): the steps since its subtask began, and the text id of the subtask just before
        it in the episode (-1 at an episode's first subtask, or where the one before is not stage - 1)."""
        stage, text = self.step_arrays["stage"], self.step_arrays["subtask_text"]
        n = len(stage)
        rows = np.arange(n)
        starts = np.zeros(n, bool)
        starts[self.offsets[:-1][self.lengths > 0]] = True
        starts[1:] |= stage[1:] != stage[:-1]
        run_start = np.maximum.accumulate(np.where(starts, rows, 0))  # (N,) first row of each row's run
        before = run_start - 1
        episode_start = self.offsets[np.searchsorted(self.offsets, rows, side="right") - 1]
        follows = (run_start > episode_start) & (stage[np.maximum(before, 0)] == stage - 1)
        return rows - run_start, np.where(follows, text[np.maximum(before, 0)], -1)

    def __len__(self) -> int:
        return int(self.offsets[-1])

    # ------------------------------------------------------------------------------------------
    def _build(self, workers: int, progress: bool) -> None:
        n = len(self)
        texts: dict[str, int] = {}
        cols: dict[str, list[np.ndarray]] = {k: [] for k in STEP_ARRAYS}
        task_text, has_labels = [], []
        for e in range(len(self.ds)):
            f = self.ds.episode(e)
            cols["state"].append(f.state.astype(np.float32))
            cols["action"].append(f.action.astype(np.float32))
            cols["stage"].append(f.stage.astype(np.int64))
            cols["progress"].append(f.progress.astype(np.float32))
            cols["subtask_text"].append(
                np.array([texts.setdefault(f.subtask_instruction(t), len(texts)) for t in range(f.num_steps)], np.int64)
            )
            task_text.append(texts.setdefault(f.instruction, len(texts)))
            has_labels.append(bool(f.has_labels))
            self.ds.release(e)
        for k, v in cols.items():
            np.save(self.dir / f"{k}.npy", np.concatenate(v))
        shapes = _target_shapes(len(self.cameras), self.map_size, self.max_points)
        for k in TARGETS:  # zeros: an episode without labels keeps zero targets, as the sampler's
            np.lib.format.open_memmap(
                self.dir / f"{k}.partial.npy", mode="w+", dtype=TARGET_DTYPES[k], shape=(n, *shapes[k])
            ).flush()
        kwargs = {"cameras": self.cameras, "map_size": self.map_size, "max_points": self.max_points}
        order = np.argsort(-self.lengths)  # longest first: balanced workers
        parts = [[int(e) for e in order[w :: max(1, workers)]] for w in range(max(1, workers))]
        args = [(str(self.ds.root), str(self.dir), kwargs, part, self.offsets.tolist()) for part in parts if part]
        if progress:
            print(
                f"building training arrays: {len(self.ds)} episodes ({n} steps), {len(args)} workers, in {self.dir}",
                flush=True,
            )
        if len(args) == 1:
            _fill_episodes(*args[0])
        else:
            with WorkerPool(len(args)) as pool:
                list(pool.map(_fill_part, args))
        for k in TARGETS:
            os.replace(self.dir / f"{k}.partial.npy", self.dir / f"{k}.npy")
        inv = sorted(texts, key=texts.get)
        (self.dir / DONE_FILE).write_text(
            json.dumps(
                {"texts": inv, "task_text": task_text, "has_labels": has_labels, "episodes": len(self.ds), "steps": n}
            )
        )

    # ------------------------------------------------------------------------------------------
    def locate(self, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Global sample indices (b,) -> (episode (b,), step t (b,))."""
        index = np.asarray(index, np.int64)
        e = np.searchsorted(self.offsets, index, side="right") - 1
        return e, index - self.offsets[e]

    def batch(
        self,
        index: np.ndarray,
        history: int,
        stride: int,
        chunk: int,
        instruction_mode: InstructionMode = "subtask",
        targets: bool = True,
        lag: np.ndarray | None = None,
        lag_steps: int = 0,
        lag_progress: LagProgress = "complete",
    ) -> dict[str, Any]:
        """The windows ending at global steps `index` (b,), stacked: the sampler's contract, vectorized.

        lag (b,) bool, with lag_steps: windows shown as the served policy sees a subtask's end. The
        server switches the instruction only at the Act after the one whose progress crossed the
        threshold, so the first steps of subtask k are served under instruction k-1. Where the newest
        step is among the first `lag_steps` of its subtask (not the episode's first subtask), the
        window's steps of that subtask carry instruction k-1 and progress 1 (k-1 is complete), or,
        with lag_progress "unsupervised", no progress target (progress_known False there); the
        actions stay the expert's, who goes on with subtask k.

        Returns numpy arrays: state (b, H, 7), valid (b, H), actions (b, H, n, 7), progress (b, H, n),
        progress_known (b, H) (False: the step's progress is not a target), stage (b, H), text_id
        (b, H) (index into `texts`), episode (b,), frame_index (b, H), future_index (b, H),
        has_labels (b,) and, with `targets`, each target at the newest step's t+n as (b, 1, ...).
        """
        e, t = self.locate(index)
        H, n = int(history), int(chunk)
        lo = self.offsets[e][:, None]  # (b, 1) first row of each episode
        T = self.lengths[e][:, None]  # (b, 1)
        raw = t[:, None] - stride * np.arange(H - 1, -1, -1)[None]  # (b, H) oldest first
        steps = np.clip(raw, 0, None)
        future = np.minimum(steps + n, T - 1)  # (b, H)
        ahead = steps[..., None] + np.arange(n)  # (b, H, n)
        inside = ahead < T[..., None]
        ahead_rows = lo[..., None] + np.minimum(ahead, T[..., None] - 1)  # (b, H, n)
        rows = lo + steps  # (b, H)
        A = self.step_arrays
        actions = A["action"][ahead_rows]  # (b, H, n, 7)
        actions[~inside, :-1] = 0.0
        stage = A["stage"][rows]  # (b, H)
        progress = A["progress"][ahead_rows]  # (b, H, n)
        progress[~inside | (A["stage"][ahead_rows] > stage[..., None])] = 1.0
        text_id = (
            A["subtask_text"][rows]
            if instruction_mode == "subtask"
            else np.repeat(self.task_text[e][:, None], H, axis=1)
        )
        progress_known = np.ones(stage.shape, bool)  # (b, H)
        if lag is not None and lag_steps > 0 and instruction_mode == "subtask":
            newest = rows[:, -1]
            late = (
                np.asarray(lag, bool)
                & (self.steps_into_subtask[newest] < lag_steps)
                & (self.previous_text[newest] >= 0)
            )
            same = late[:, None] & (stage == stage[:, -1:])  # (b, H) the window's steps of the newest subtask
            text_id = np.where(same, self.previous_text[newest][:, None], text_id)
            progress[same] = 1.0
            if lag_progress == "unsupervised":
                progress_known[same] = False
        out: dict[str, Any] = {
            "state": A["state"][rows],
            "valid": raw >= 0,
            "actions": actions,
            "progress": progress,
            "progress_known": progress_known,
            "stage": stage,
            "text_id": text_id,
            "episode": e,
            "frame_index": steps,
            "future_index": future,
            "has_labels": self.has_labels[e],
        }
        if targets:
            frows = np.sort(lo[:, 0] + future[:, -1])  # sorted rows: a memmap reads them in one pass
            order = np.argsort(np.argsort(lo[:, 0] + future[:, -1], kind="stable"), kind="stable")
            for k in TARGETS:
                out[k] = np.asarray(self.a[k][frows])[order][:, None]  # (b, 1, ...)
        return out
