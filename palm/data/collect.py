"""palm-collect: expert demonstrations from the fruit-table simulator, labelled, on disk.

Each worker process owns one `FruitTableEnv` and rolls out the scripted expert. Per step it keeps
the two camera images, the state, the action and the simulator's ground truth (segmentation
masks, gripper contacts, placement candidates, tracked surface points, camera poses), which the
label makers of `palm.data.labels` turn into training targets, exactly as they would turn
annotator outputs on real data (`palm.data.annotators.labels_from_annotations`). The label
makers render nothing: they reuse the ground-truth arrays taken during the roll-out.

Slot k of a collection uses seed `seed + k`; an expert failure is not written and its slot is
redone with a fresh seed after the first pass, so the same command gives the same dataset whatever
the number of workers.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from contextlib import nullcontext
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from palm.data.annotators import LabelParams, labels_from_annotations
from palm.data.format import INDEX_FILE, Episode, write_episode, write_index
from palm.data.labels import MISS_PROGRESS, PROGRESS_ANCHORS, project_points, stage_progress, subtask_anchors
from palm_client.usage import ArgumentParser, UsageError, at_least, run_cli
from palm_client.workers import WorkerPool

MISS_KEYFRAMES = ("miss_start", "miss_close", "miss_lift", "retry")
MAX_CONTACTS = 8
VARIANT_NAMES = ("paper", "random", "chain1", "chain2", "chain3")


# ---------------------------------------------------------------------------------------------
# Sim ground truth -> annotation arrays -> labels
# ---------------------------------------------------------------------------------------------


def opencv_camera(env: Any, cam: str) -> tuple[np.ndarray, np.ndarray]:
    """(K, world_to_camera) of a sim camera in the OpenCV pinhole convention of `palm.data.labels`.

    MuJoCo cameras look along -z with +y up; OpenCV looks along +z with +y down. The sim measures
    pixels from the image corner (centre of pixel 0 at 0.5); ours puts pixel centres at integers.
    """
    from palm.sim.labels import camera_intrinsics

    K = camera_intrinsics(env.model, cam, env.image_size).copy()
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    cid = env.model.camera(cam).id
    R = env.data.cam_xmat[cid].reshape(3, 3)
    flip = np.diag([1.0, -1.0, -1.0])
    M = np.eye(4)
    M[:3, :3] = flip @ R.T
    M[:3, 3] = -M[:3, :3] @ env.data.cam_xpos[cid]
    return K, M


def _grasp_points(contacts_world: list[np.ndarray], keyframes: list[dict], stage: np.ndarray, kinds: list[str]) -> list[np.ndarray]:
    """World points of the Local target per frame.

    Before a pick's grasp contact the gripper touches nothing yet: the target is where it will
    touch, the contacts recorded at that pick's grasp keyframe (the fruit rests until then).
    Otherwise it is the frame's own gripper-fruit contacts (none after a release).
    """
    grasp_at = {int(k["subtask"]): int(k["step"]) for k in keyframes if k["kind"] == "grasp_contact"}
    out = []
    for t, pts in enumerate(contacts_world):
        s = int(stage[t])
        g = grasp_at.get(s)
        if len(pts) == 0 and kinds[s] == "pick" and g is not None and t < g:
            pts = contacts_world[g]
        out.append(pts)
    return out


def annotations_from_sim(frames: list[dict], keyframes: list[dict], stage: np.ndarray, kinds: list[str], cams: list[str]) -> dict[str, np.ndarray]:
    """Per-frame sim ground truth -> the annotation-file layout of `palm.data.annotators`."""
    T, C = len(frames), len(cams)
    world = _grasp_points([f["contact_world"] for f in frames], keyframes, stage, kinds)
    contacts = np.full((T, C, MAX_CONTACTS, 2), np.nan, np.float32)
    for t, f in enumerate(frames):
        pts = world[t][:MAX_CONTACTS]
        if len(pts):
            for j, cam in enumerate(cams):
                K, M = f["camera"][cam]
                uv, _ = project_points(pts, K, M)
                contacts[t, j, : len(pts)] = uv
    masks = np.stack([np.stack([f["cameras"][c]["target_mask"] | (f["cameras"][c]["goal_mask"] & (kinds[int(stage[t])] == "place"))
                                for c in cams]) for t, f in enumerate(frames)])
    half = np.float32(0.5)  # sim pixels start at the corner, ours at the first pixel's centre
    spatial = np.stack([np.stack([f["cameras"][c]["placement_px"] - half for c in cams]) for f in frames])
    tracks = np.stack([np.stack([f["cameras"][c]["track_px"] - half for f in frames]) for c in cams])
    visible = np.stack([np.stack([f["cameras"][c]["track_visible"] for f in frames]) for c in cams])
    return {"masks": masks, "contact_points": contacts, "spatial_points": spatial, "tracks": tracks, "visible": visible}


# ---------------------------------------------------------------------------------------------
# One roll-out
# ---------------------------------------------------------------------------------------------


def pick_variant(spec: str, seed: int) -> str:
    """A `--variant` spec ("paper", "random", or weighted "paper:0.5,random:0.5") -> a name for this seed."""
    parts = [p.split(":") for p in spec.split(",") if p]
    names = [p[0] for p in parts]
    for n in names:
        if n not in VARIANT_NAMES:
            raise ValueError(f"--variant: expected names from {list(VARIANT_NAMES)}, got {n!r}")
    weights = np.array([float(p[1]) if len(p) > 1 else 1.0 for p in parts])
    if len(names) == 1:
        return names[0]
    rng = np.random.default_rng([seed, 17])
    return str(names[rng.choice(len(names), p=weights / weights.sum())])


def rollout(env: Any, seed: int, variant: str, params: LabelParams, store_tracks: bool = True,
            miss_rate: float = 0.0, detour_rate: float = 0.0, driver: Any = None,
            detour_max_steps: int | None = None, nearest_yaw: bool = False,
            detour_turn: bool = False, turn_within: float | None = None, turn_descending: bool = False) -> Episode | None:
    """One expert episode with labels, or None when the expert fails within the step budget.
    With `detour_rate` > 0 some free-space steps are detours (`palm.sim.expert.Detours`): the arm is
    driven off the expert's path while the recorded action stays the expert's way back; `driver`
    (a `palm.data.policy_driver.PolicyDriver`) drives the detours instead of sideways moves, and
    `detour_turn` turns the tool during the sideways ones. `nearest_yaw`: the expert turns to the
    grasp yaw (modulo pi) nearest the tool's, and with `turn_within` (metres) only once that close to the point
    above the fruit; `turn_descending`: it turns on the way down, not before (`palm.sim.expert.ScriptedExpert`)."""
    from palm.sim.expert import DETOUR_STEPS, Detours, ScriptedExpert

    obs, info = env.reset(seed=seed, options={"variant": variant})
    expert = ScriptedExpert(env, seed, miss_rate, nearest_yaw, turn_within, turn_descending)
    span = DETOUR_STEPS if detour_max_steps is None else (DETOUR_STEPS[0], detour_max_steps + 1)
    detours = Detours(expert, detour_rate, driver, span, detour_turn)
    if driver is not None:
        driver.reset(seed, driver.instruction(info))
    cams = list(obs["images"])
    images: dict[str, list[np.ndarray]] = {c: [] for c in cams}
    states, actions, frames, sub_index = [], [], [], []
    done = False
    while True:
        for c in cams:
            images[c].append(obs["images"][c])
        states.append(obs["state"])
        sub_index.append(env.subtask_index)
        gt = env.ground_truth()
        frames.append({
            "contact_world": gt["contact_world"],
            "cameras": {c: {k: gt["cameras"][c][k] for k in ("target_mask", "goal_mask", "placement_px", "track_px", "track_visible")} for c in cams},
            "camera": {c: opencv_camera(env, c) for c in cams},
        })
        if done:  # the terminal frame: stay still, hand stays as it is
            last = actions[-1] if actions else np.zeros(7, np.float32)
            actions.append(np.concatenate([np.zeros(6, np.float32), last[6:]]))
            break
        if driver is not None:
            driver.observe(obs, driver.instruction(info))
        a = np.asarray(expert.act(), np.float32)
        actions.append(a)  # the expert's action, also on a detour's steps
        obs, _, terminated, truncated, info = env.step(detours.executed(a))
        if truncated and not terminated:
            return None
        done = terminated
    T = len(states)
    variant_obj = env.variant
    subtasks = variant_obj.subtask_instructions
    kinds = [s.kind for s in variant_obj.subtasks]
    ends = [c - 1 for c in env.completion_steps]
    anchors = subtask_anchors(expert.keyframes, ends)
    stage, progress = stage_progress(T, ends, anchors, fallbacks=True)
    recorded = np.minimum(np.array(sub_index), len(subtasks) - 1)
    if not np.array_equal(stage, recorded):
        raise AssertionError(f"stage labels disagree with the env's subtask index (seed {seed})")
    ann = annotations_from_sim(frames, expert.keyframes, stage, kinds, cams)
    labels = labels_from_annotations(ann, (env.image_size, env.image_size), params)
    return Episode(
        instruction=variant_obj.instruction,
        images={c: np.stack(v) for c, v in images.items()},
        state=np.stack(states).astype(np.float32),
        action=np.stack(actions).astype(np.float32),
        stage=stage,
        progress=progress,
        subtasks=list(subtasks),
        labels=labels,
        keyframes={
            **{kind: np.array([k["step"] for k in expert.keyframes if k["kind"] == kind], np.int64)
               for kind in ("grasp_contact", "release", *(MISS_KEYFRAMES if miss_rate > 0 else ()))},
            "subtask_end": np.array(ends, np.int64),
        },
        tracks={c: (ann["tracks"][j], ann["visible"][j]) for j, c in enumerate(cams)} if store_tracks else {},
        seed=seed,
        variant={"name": variant, "assignment": [list(p) for p in variant_obj.assignment], "subtask_kinds": kinds},
        info={"subtasks_completed": len(ends), "expert_keyframes": expert.keyframes, "detour_steps": detours.steps},
    )


# ---------------------------------------------------------------------------------------------
# Workers
# ---------------------------------------------------------------------------------------------

_ENV: Any = None
_DRIVER: Any = None  # the --detour-policy, one per worker
_JOB: dict[str, Any] = {}


def _init_worker(job: dict[str, Any]) -> None:
    global _ENV, _JOB, _DRIVER
    os.environ.setdefault("MUJOCO_GL", "egl")
    from palm.sim.env import FruitTableEnv

    _JOB = job
    _ENV = FruitTableEnv(image_size=job["image_size"], render_images=True, max_steps=job["max_steps"])
    if job["detour_policy"]:
        from palm.data.policy_driver import PolicyDriver

        _DRIVER = PolicyDriver(job["detour_policy"])


def _run_slot(slot: int) -> tuple[int, dict[str, Any] | None, int, float]:
    """Roll out slot `slot`; returns (slot, dataset entry or None on failure, steps, seconds)."""
    t0 = time.perf_counter()
    seed = _JOB["seed"] + slot
    variant = pick_variant(_JOB["variant"], seed)
    ep = rollout(_ENV, seed, variant, LabelParams(**_JOB["label_params"]), _JOB["store_tracks"], _JOB["miss_rate"],
                 _JOB["detour_rate"], _DRIVER, _JOB["detour_max_steps"], _JOB["nearest_yaw"], _JOB["detour_turn"],
                 _JOB["turn_within"], _JOB["turn_descending"])
    if ep is None:
        return slot, None, _ENV.step_count, time.perf_counter() - t0
    entry = write_episode(_JOB["out"], ep, slot, _JOB["compression"])
    entry["cameras"] = ep.cameras
    entry["misses"] = int(len(ep.keyframes.get("miss_start", ())))  # the trainer reads only these episodes' keyframes
    return slot, entry, ep.num_steps, time.perf_counter() - t0


def collect(out: str | Path, episodes: int, workers: int = 1, seed: int = 0, variant: str = "paper", image_size: int = 128,
            max_steps: int = 400, compression: str = "gzip", store_tracks: bool = True, max_rounds: int = 4,
            progress_bar: bool = True, miss_rate: float = 0.0, detour_rate: float = 0.0, detour_policy: str | None = None,
            detour_max_steps: int | None = None, nearest_yaw: bool = False, detour_turn: bool = False,
            turn_within: float | None = None, turn_descending: bool = False) -> dict[str, Any]:
    """Collect `episodes` successful expert episodes into `out`; returns the throughput summary."""
    from tqdm import tqdm

    out = Path(out)
    if (out / INDEX_FILE).exists():
        raise FileExistsError(f"{out / INDEX_FILE}: a dataset is already there (datasets are written once); choose another --out")
    out.mkdir(parents=True, exist_ok=True)
    pick_variant(variant, seed)  # validate before starting workers
    if not 0.0 <= miss_rate <= 1.0:
        raise ValueError(f"--miss-rate: expected a probability in [0, 1], got {miss_rate}")
    if not 0.0 <= detour_rate <= 1.0:
        raise ValueError(f"--detour-rate: expected a probability in [0, 1], got {detour_rate}")
    if turn_within is not None and not turn_within > 0:
        raise ValueError(f"--turn-within: expected a distance > 0 in metres, got {turn_within}")
    from palm.sim.expert import DETOUR_STEPS

    detour_max_steps = DETOUR_STEPS[1] - 1 if detour_max_steps is None else int(detour_max_steps)
    if detour_max_steps < DETOUR_STEPS[0]:
        raise ValueError(f"--detour-max-steps: expected at least {DETOUR_STEPS[0]}, got {detour_max_steps}")
    if detour_policy is not None:
        from palm.checkpoint import read_meta

        try:
            size = read_meta(detour_policy)["config"]["vision"]["image_size"]
        except (FileNotFoundError, ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"--detour-policy: expected a checkpoint directory, got {detour_policy} ({exc})") from None
        if size != image_size:
            raise ValueError(f"--detour-policy: {detour_policy} takes {size} px frames, the simulator would render "
                             f"{image_size} px (--image-size)")
    params = LabelParams.for_image_size(image_size)
    job = {"out": str(out), "seed": seed, "variant": variant, "image_size": image_size, "max_steps": max_steps,
           "compression": compression, "store_tracks": store_tracks, "label_params": asdict(params),
           "miss_rate": miss_rate, "detour_rate": detour_rate,
           "detour_policy": str(detour_policy) if detour_policy else None, "detour_max_steps": detour_max_steps,
           "nearest_yaw": bool(nearest_yaw), "detour_turn": bool(detour_turn),
           "turn_within": None if turn_within is None else float(turn_within), "turn_descending": bool(turn_descending)}
    entries: list[dict[str, Any]] = []
    failed: list[int] = []
    steps = 0
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, unit="ep", desc="palm-collect", disable=not progress_bar, file=sys.stderr)
    pool = WorkerPool(workers, initializer=_init_worker, initargs=(job,)) if workers > 1 else None
    if pool is None:
        _init_worker(job)
    try:
        with pool or nullcontext():  # the pool's exit: an error or Ctrl-C ends its workers at once
            todo, next_slot = list(range(episodes)), episodes
            for _ in range(max_rounds):
                results = pool.map(_run_slot, todo, ordered=False) if pool is not None else map(_run_slot, todo)
                again = 0
                for slot, entry, n, _dt in results:
                    steps += n
                    if entry is None:
                        failed.append(seed + slot)
                        again += 1
                    else:
                        entries.append(entry)
                        bar.update(1)
                    el = time.perf_counter() - t0
                    bar.set_postfix(steps_s=f"{steps / el:.1f}", failed=len(failed))
                if not again:
                    break
                todo, next_slot = list(range(next_slot, next_slot + again)), next_slot + again
    finally:
        bar.close()
        if pool is None and _ENV is not None:
            _ENV.close()
    elapsed = time.perf_counter() - t0
    size_mb = sum(p.stat().st_size for p in (out / "episodes").glob("*.h5")) / 2**20
    kept = int(sum(e["num_steps"] for e in entries))
    summary = {
        "episodes": len(entries), "failed_seeds": failed, "steps": kept, "steps_simulated": steps, "seconds": round(elapsed, 2),
        "episodes_per_min": round(60 * len(entries) / elapsed, 2), "steps_per_s": round(steps / elapsed, 1),
        "workers": workers, "size_mb": round(size_mb, 1), "mb_per_episode": round(size_mb / max(len(entries), 1), 2),
    }
    from palm.sim.env import CAMERAS, CONTROL_HZ

    meta = {
        "created_by": "palm-collect", "cameras": list(CAMERAS), "image_size": image_size, "control_hz": CONTROL_HZ,
        "collection": {"seed": seed, "variant": variant, "max_steps": max_steps, "compression": compression,
                       "label_params": asdict(params), "progress_anchors": PROGRESS_ANCHORS, "miss_rate": miss_rate,
                       "detour_rate": detour_rate, "detour_policy": job["detour_policy"],
                       "detour_max_steps": detour_max_steps, "miss_progress": MISS_PROGRESS,
                       "nearest_yaw": job["nearest_yaw"], "detour_turn": job["detour_turn"],
                       "turn_within": job["turn_within"], "turn_descending": job["turn_descending"], **summary},
    }
    write_index(out, entries, meta)
    return summary


def main(argv: list[str] | None = None) -> int:
    return run_cli("palm-collect", _main, argv)


def _main(argv: list[str] | None) -> int:
    from palm.sim.expert import DETOUR_STEPS

    p = ArgumentParser(
        prog="palm-collect",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__.split("\n\n")[0] + "\n\n" + "\n\n".join(__doc__.split("\n\n")[1:]),
        epilog="example:\n  palm-collect --episodes 200 --workers 2 --out data/fruit-200 --variant paper:0.5,random:0.5\n\n"
        "The dataset layout is documented in palm/data/README.md; read it with palm.data.EpisodeDataset.",
    )
    p.add_argument("--episodes", type=at_least(1), required=True, help="successful episodes to collect")
    p.add_argument("--out", required=True, help="output directory (must not hold a dataset yet)")
    p.add_argument("--workers", type=at_least(1), default=1, help="parallel simulator processes (default 1)")
    p.add_argument("--seed", type=int, default=0, help="seed of slot 0; slot k uses seed + k (default 0)")
    p.add_argument("--variant", default="paper",
                   help="task variant(s): paper, random, chain1..chain3, or a weighted mix such as "
                   "'paper:0.5,random:0.5' drawn per seed (default paper)")
    p.add_argument("--image-size", type=int, default=128, help="camera image side in pixels (default 128, the tiny preset)")
    p.add_argument("--max-steps", type=int, default=400, help="control steps before an expert roll-out counts as failed")
    p.add_argument("--compression", choices=["gzip", "lzf", "none"], default="gzip", help="HDF5 compression of images and maps")
    p.add_argument("--no-tracks", action="store_true", help="do not store the raw 2-D point tracks (labels are kept)")
    p.add_argument("--miss-rate", type=float, default=0.0,
                   help="recovery demonstrations: the probability that a pick's first attempt is aimed beside the fruit, "
                   "closes on nothing and is retried (progress falls back; the trainer does not imitate the miss itself). "
                   "Default 0")
    p.add_argument("--detour-rate", type=float, default=0.0,
                   help="corrective demonstrations: the probability per free-space step that the arm is driven off the "
                   "expert's path for 2-6 steps while the recorded action stays the expert's way back (default 0)")
    p.add_argument("--detour-max-steps", type=int, default=None,
                   help=f"the longest detour, in steps (each lasts {DETOUR_STEPS[0]} to this; default {DETOUR_STEPS[1] - 1})")
    p.add_argument("--detour-policy", metavar="CKPT", default=None,
                   help="DAgger-style: this checkpoint's policy (in-process, CPU) drives the detours instead of sideways "
                   "moves; the recorded actions stay the expert's")
    p.add_argument("--detour-turn", action="store_true",
                   help="the sideways detours also turn the tool (a random yaw rate per detour), so the recorded "
                   "actions show turning back from off-path yaws")
    p.add_argument("--nearest-yaw", action="store_true",
                   help="the expert turns across an elongated fruit to the grasp yaw (modulo pi) nearest the tool's "
                   "current one, not to the one in [-pi/2, pi/2): the turn follows from the state, not from which "
                   "side of +-90 degrees the fruit lies")
    p.add_argument("--turn-within", type=float, default=None, metavar="M",
                   help="the expert holds the tool's yaw until it is within M metres (xy) of the point above the fruit, "
                   "then turns there, where the wrist camera sees the fruit (default: it turns from the start)")
    p.add_argument("--turn-descending", action="store_true",
                   help="the expert descends as soon as it is above the fruit and turns to the grasp yaw on the way down, "
                   "landing at the grasp height as the turn ends (default: it turns above the fruit, then descends)")
    p.add_argument("--no-progress-bar", action="store_true", help="no tqdm bar (logs)")
    a = p.parse_args(argv)
    try:
        s = collect(a.out, a.episodes, a.workers, a.seed, a.variant, a.image_size, a.max_steps, a.compression,
                    not a.no_tracks, progress_bar=not a.no_progress_bar, miss_rate=a.miss_rate,
                    detour_rate=a.detour_rate, detour_policy=a.detour_policy, detour_max_steps=a.detour_max_steps,
                    nearest_yaw=a.nearest_yaw, detour_turn=a.detour_turn, turn_within=a.turn_within,
                    turn_descending=a.turn_descending)
    except FileExistsError as exc:  # its message names the file and says what to do
        raise UsageError("--out", str(exc)[:400]) from None
    except ValueError as exc:
        if not str(exc).startswith("--"):  # not about a flag: a real error, with its traceback
            raise
        raise UsageError(None, str(exc)[:400]) from None
    print(json.dumps(s))
    print(f"collected {s['episodes']} episodes ({s['steps']} steps, {s['size_mb']} MB) in {s['seconds']} s: "
          f"{s['episodes_per_min']} episodes/min, {s['steps_per_s']} steps/s with {s['workers']} worker(s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
