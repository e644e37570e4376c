"""Closed-loop metrics: the paper's table, failure modes, and true progress of a roll-out.

Pure functions over `EpisodeLog`s (plain numpy), so the rules are testable on hand-built logs.

The paper's table (Table "Real-world experimental results"), the share of episodes that completed
at least k subtasks in a row and Avg. Len., is `palm_client.chain.chain_table` (shared with
palm-sim and the CALVIN adapter).

Failure modes (the paper's Table "Quantifying real-robot failure modes"; a rate is the fraction
of episodes with at least one event). Detection rules, on the simulator's ground truth:

- Repeat (small ineffective motions, redoing work):
  R1 the gripper grasps a fruit whose place subtask is already complete (redoing a finished step);
  R2 the gripper closes and re-opens `REPEAT_GRASPS` times or more while the same subtask stays
     incomplete (repeated ineffective grasp attempts);
  R3 over any `JITTER_WINDOW` consecutive steps the tool travels at least `JITTER_PATH` metres
     yet stays inside a box of `JITTER_SPAN` metres per axis, the gripper command does not
     change and no subtask completes (small motions back and forth: dithering in place; a real
     pick, which descends and rises more than the span, never counts).
  A perturbation spoils the attempt under way, so R2 counts afresh after one and R3 ignores
  windows that contain one.
- Skip (attempting later subtasks early): the gripper grasps a fruit of a later subtask than the
  current one (a pick that is not next in the instruction's order).
- Premature Stop (sustained near-zero motion before completion): the tool moves less than
  `STILL_MOVE` metres per step, with the gripper state unchanged, for `STILL_STEPS` consecutive
  steps before all subtasks are complete; or the policy declares the episode done (the server's
  `episode_done`) before the simulator does.

A diagnostic beside them, Switch Ahead: the server's subtask index runs ahead of the simulator's
for `AHEAD_STEPS` consecutive steps (the progress threshold fired before the subtask was done,
so the policy was switched to a later instruction: the mechanism behind many skips).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from palm.data.labels import PROGRESS_ANCHORS, stage_progress  # the training labels' anchors
from palm_client.contract import GRIPPER_THRESHOLD

REPEAT_GRASPS = 3
JITTER_WINDOW = 20
JITTER_PATH = 0.06
JITTER_SPAN = 0.03
STILL_MOVE = 0.002
STILL_STEPS = 30
AHEAD_STEPS = 10
SETTLED_STEPS = 10  # a step this far from every switch of the simulator's subtask is "settled" (stage_agreement)


@dataclass
class EpisodeLog:
    """One closed-loop episode, one row per control step t (before the step's action).

    `held[t]` names the fruit grasped at step t (both fingers touch it; None if none), `gripper[t]`
    the gripper command of step t's action (1 closed), `subtask[t]` the simulator's current subtask.
    `pred_progress[t]` is the policy's progress for step t (NaN when the policy has none).
    """

    seed: int
    condition: str
    instruction: str
    subtask_kinds: list[str]  # "pick" / "place" per subtask
    subtask_objects: list[str]  # the fruit of each subtask
    tcp: np.ndarray  # (T, 3) measured tool position at t
    gripper: np.ndarray  # (T,) commanded gripper at t
    held: list[str | None]
    subtask: np.ndarray  # (T,) int
    pred_progress: np.ndarray  # (T,) float
    server_subtask: np.ndarray  # (T,) int (-1 without a server)
    completion_steps: list[int]  # step count at which each subtask completed (in order)
    server_done_step: int | None = None  # first step at which the server said episode_done
    events: list[dict[str, Any]] = field(default_factory=list)  # perturbations
    wall_s: float = 0.0
    target_xy: np.ndarray | None = None  # (T, 2) xy of the simulator's current subtask's fruit at t
    pred_stage: np.ndarray | None = None  # (T,) int: the model's stage (its active subtask) at t; -1 without one

    @property
    def num_steps(self) -> int:
        return int(len(self.subtask))

    @property
    def completed(self) -> int:
        """Subtasks completed in a row (the simulator checks them in order)."""
        return len(self.completion_steps)

    @property
    def success(self) -> bool:
        return self.completed == len(self.subtask_kinds)


# ---------------------------------------------------------------------------------------------
# Failure modes
# ---------------------------------------------------------------------------------------------


def _grasp_onsets(held: Sequence[str | None]) -> list[tuple[int, str]]:
    """(step, fruit) where a grasp of `fruit` begins."""
    out, prev = [], None
    for t, h in enumerate(held):
        if h is not None and h != prev:
            out.append((t, h))
        prev = h
    return out


def _subtask_of(log: EpisodeLog, fruit: str, kind: str) -> int | None:
    for i, (k, o) in enumerate(zip(log.subtask_kinds, log.subtask_objects)):
        if k == kind and o == fruit:
            return i
    return None


def repeat_events(log: EpisodeLog) -> list[dict[str, Any]]:
    ev: list[dict[str, Any]] = []
    for t, fruit in _grasp_onsets(log.held):  # R1
        place = _subtask_of(log, fruit, "place")
        if place is not None and place < int(log.subtask[t]):
            ev.append({"rule": "R1", "step": t, "fruit": fruit})
    # A perturbation spoils the attempt under way: R2 and R3 start counting afresh after one.
    perturbed = sorted(int(e["step"]) for e in log.events)
    g = np.asarray(log.gripper) >= GRIPPER_THRESHOLD  # R2: close -> open cycles within one incomplete subtask
    cycles, since = 0, (-1, -1)
    for t in range(1, len(g)):
        key = (int(log.subtask[t]), sum(p <= t for p in perturbed))
        if key != since:
            cycles, since = 0, key
        if g[t - 1] and not g[t]:
            cycles += 1
            if cycles == REPEAT_GRASPS:
                ev.append({"rule": "R2", "step": t, "subtask": key[0]})
    tcp = np.asarray(log.tcp, dtype=np.float64)  # R3: dithering
    if len(tcp) > JITTER_WINDOW:
        step = np.linalg.norm(np.diff(tcp, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(step)])
        t = 0
        while t + JITTER_WINDOW < len(tcp):
            end = t + JITTER_WINDOW
            path = cum[end] - cum[t]
            span = float((tcp[t : end + 1].max(0) - tcp[t : end + 1].min(0)).max())
            finished = any(t < c <= end for c in log.completion_steps)
            spoiled = any(t < p <= end for p in perturbed)
            same_grip = bool(np.all(g[t : end + 1] == g[t]))
            if path >= JITTER_PATH and span <= JITTER_SPAN and same_grip and not (finished or spoiled):
                ev.append({"rule": "R3", "step": t, "path_m": float(path), "span_m": span})
                t = end  # one event per window
            else:
                t += 1
    return ev


def skip_events(log: EpisodeLog) -> list[dict[str, Any]]:
    ev = []
    for t, fruit in _grasp_onsets(log.held):
        pick = _subtask_of(log, fruit, "pick")
        cur = int(log.subtask[t])
        if pick is not None and pick > cur and cur < len(log.subtask_kinds):
            ev.append({"rule": "S", "step": t, "fruit": fruit, "current_subtask": cur, "its_subtask": pick})
    return ev


def premature_stop_events(log: EpisodeLog) -> list[dict[str, Any]]:
    ev: list[dict[str, Any]] = []
    end = log.completion_steps[-1] if log.success else log.num_steps
    tcp = np.asarray(log.tcp, dtype=np.float64)[: end + 1]
    g = np.asarray(log.gripper)[: end + 1] >= GRIPPER_THRESHOLD
    if len(tcp) > 1:
        still = (np.linalg.norm(np.diff(tcp, axis=0), axis=1) < STILL_MOVE) & (g[1:] == g[:-1])
        run = 0
        for t, s in enumerate(still):
            run = run + 1 if s else 0
            if run == STILL_STEPS:
                ev.append({"rule": "P1", "step": t + 1 - STILL_STEPS, "steps": STILL_STEPS})
    if log.server_done_step is not None and not (log.success and log.completion_steps[-1] <= log.server_done_step):
        ev.append({"rule": "P2", "step": log.server_done_step, "completed": log.completed})
    return ev


def switch_ahead_events(log: EpisodeLog) -> list[dict[str, Any]]:
    ev, run = [], 0
    ahead = (np.asarray(log.server_subtask) >= 0) & (np.asarray(log.server_subtask) > np.asarray(log.subtask))
    for t, a in enumerate(ahead):
        run = run + 1 if a else 0
        if run == AHEAD_STEPS:
            ev.append(
                {
                    "rule": "A",
                    "step": t + 1 - AHEAD_STEPS,
                    "server_subtask": int(log.server_subtask[t]),
                    "subtask": int(log.subtask[t]),
                }
            )
    return ev


MODES = ("repeat", "skip", "premature_stop", "switch_ahead")


def failure_modes(log: EpisodeLog) -> dict[str, list[dict[str, Any]]]:
    return {
        "repeat": repeat_events(log),
        "skip": skip_events(log),
        "premature_stop": premature_stop_events(log),
        "switch_ahead": switch_ahead_events(log),
    }


def failure_rates(logs: Sequence[EpisodeLog]) -> dict[str, float]:
    """Fraction of episodes with >= 1 event of each mode."""
    per = [failure_modes(lg) for lg in logs]
    return {m: float(np.mean([bool(p[m]) for p in per])) for m in MODES}


# ---------------------------------------------------------------------------------------------
# True progress of a roll-out
# ---------------------------------------------------------------------------------------------


GRASP_HOLD_STEPS = 10  # a close counts as a grasp when the fruit is held within this many steps
GRASP_NEAR_CM = 2.0


def grasp_attempts(log: EpisodeLog) -> list[dict[str, Any]]:
    """Every close of the gripper during a pick subtask: the step, the tool's xy distance from the
    fruit to pick (cm) and whether that fruit is held within `GRASP_HOLD_STEPS` steps."""
    if log.target_xy is None:
        return []
    closed = np.asarray(log.gripper) >= 0.5
    out = []
    for t in np.flatnonzero(closed & ~np.concatenate([[False], closed[:-1]])):
        k = int(log.subtask[t])
        if k >= len(log.subtask_kinds) or log.subtask_kinds[k] != "pick":
            continue
        fruit = log.subtask_objects[k]
        dist = float(np.linalg.norm(log.tcp[t, :2] - log.target_xy[t]))
        held = any(h == fruit for h in log.held[t : t + GRASP_HOLD_STEPS + 1])
        out.append({"step": int(t), "subtask": k, "distance_cm": round(100 * dist, 2), "held": held})
    return out


def grasp_summary(logs: Sequence[EpisodeLog]) -> dict[str, Any]:
    """Where the policy closes the gripper in its picks: closes per episode, the median distance
    from the fruit, the share within `GRASP_NEAR_CM`, the share that hold the fruit."""
    attempts = [a for lg in logs for a in grasp_attempts(lg)]
    if not attempts:
        return {"closes": 0, "per_episode": 0.0, "median_cm": None, "near": None, "held": None}
    dist = np.array([a["distance_cm"] for a in attempts])
    return {
        "closes": len(attempts),
        "per_episode": len(attempts) / max(len(logs), 1),
        "median_cm": float(np.median(dist)),
        "near": float(np.mean(dist <= GRASP_NEAR_CM)),
        "held": float(np.mean([a["held"] for a in attempts])),
    }


def true_progress(log: EpisodeLog) -> np.ndarray:
    """Ground-truth progress per step, labelled after the fact like the training data.

    Completed subtasks get the training anchors (0 at the start, 0.6 at the first grasp of a pick's
    fruit, 0.7 at the last gripper opening of a place, 1 on the step before it completes); steps of
    the unfinished subtask, and after the end, are NaN (their progress is unknown).
    """
    T = log.num_steps
    out = np.full(T, np.nan, dtype=np.float32)
    ends = [c - 1 for c in log.completion_steps if 0 < c <= T]
    if not ends:
        return out
    starts = [0] + [e + 1 for e in ends[:-1]]
    g = np.asarray(log.gripper) >= GRIPPER_THRESHOLD
    anchors: list[list[tuple[int, float]]] = []
    for s, (a, e) in enumerate(zip(starts, ends)):
        kf: list[tuple[int, float]] = []
        fruit = log.subtask_objects[s]
        if log.subtask_kinds[s] == "pick":
            hits = [t for t in range(a + 1, e) if log.held[t] == fruit]
            if hits:
                kf = [(hits[0], PROGRESS_ANCHORS["grasp_contact"])]
        else:
            opens = [t for t in range(a + 1, e) if g[t - 1] and not g[t]]
            if opens:
                kf = [(opens[-1], PROGRESS_ANCHORS["release"])]
        anchors.append(kf)
    _, prog = stage_progress(ends[-1] + 1, ends, anchors)
    out[: ends[-1] + 1] = prog
    return out


def stage_agreement(logs: Sequence[EpisodeLog]) -> dict[str, Any]:
    """How often the model's stage head names the simulator's current subtask, over the steps that have a
    model stage: the fraction that agree, that lie behind (an earlier subtask) or ahead, the agreement
    within each subtask (by the simulator's index), and the same three on the settled steps, those at least
    SETTLED_STEPS from every switch of the simulator's subtask (off a boundary, where the stage labels of
    training and the simulator's detectors may place a switch some steps apart)."""
    pred, true, settled = [], [], []
    for lg in logs:
        if lg.pred_stage is None:
            continue
        sub = np.asarray(lg.subtask)
        switches = np.flatnonzero(np.diff(sub)) + 1  # steps whose subtask differs from the one before
        far = np.ones(len(sub), bool)
        if switches.size:  # (T, switches) distances -> (T,)
            far = np.abs(np.arange(len(sub))[:, None] - switches[None, :]).min(1) >= SETTLED_STEPS
        ok = np.asarray(lg.pred_stage) >= 0
        pred.append(np.asarray(lg.pred_stage)[ok])
        true.append(sub[ok])
        settled.append(far[ok])
    if not pred or not sum(p.size for p in pred):
        return {"steps": 0}
    pred, true, settled = np.concatenate(pred), np.concatenate(true), np.concatenate(settled)

    def shares(mask: np.ndarray) -> dict[str, float]:
        p, q = pred[mask], true[mask]
        return {"agree": float((p == q).mean()), "behind": float((p < q).mean()), "ahead": float((p > q).mean())}

    by_subtask = [float((pred[true == k] == k).mean()) for k in range(int(true.max()) + 1) if (true == k).any()]
    out: dict[str, Any] = {"steps": int(pred.size), **shares(np.ones(pred.size, bool)), "by_subtask": by_subtask}
    if settled.any():
        out["settled"] = {"steps": int(settled.sum()), **shares(settled)}
    return out


def progress_error(logs: Sequence[EpisodeLog]) -> dict[str, float | None]:
    """Mean absolute error and Pearson r of predicted vs true progress over labelled steps."""
    p, q = [], []
    for lg in logs:
        tp = true_progress(lg)
        ok = np.isfinite(tp) & np.isfinite(lg.pred_progress)
        p.append(lg.pred_progress[ok])
        q.append(tp[ok])
    pred, true = np.concatenate(p) if p else np.zeros(0), np.concatenate(q) if q else np.zeros(0)
    if pred.size < 2:
        return {"mae": None, "pearson_r": None, "steps": int(pred.size)}
    r = float(np.corrcoef(pred, true)[0, 1]) if pred.std() > 0 and true.std() > 0 else None
    return {"mae": float(np.abs(pred - true).mean()), "pearson_r": r, "steps": int(pred.size)}
