"""Perturbations of the fruit table: what each does, the `--perturb` vocabulary, the schedule.

    relocate(env), set_lighting(env, "dim"), add_distractors(env, 2), perturb(env, kind)

One vocabulary for palm-sim and palm-eval, `--perturb KIND[@STEP]` (repeatable; a comma list
is accepted too):

- `KIND`          the paper's protocol: the perturbation strikes `PERTURB_EVENTS` times per
                  episode, at distinct seeded random control steps in `PERTURB_WINDOW`;
- `KIND@STEP`     once, at control step STEP;
- `KIND@random`   once, at one seeded random step in `PERTURB_WINDOW`.

Kinds: relocate (move the current target fruit), lighting (switch to another illumination),
distractors (drop extra objects near the target). The random steps of episode `seed` come from
`default_rng([seed, PERTURB_SEED_KEY])`, so a rerun strikes at the same steps.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from palm.sim.env import OBJECT_AREA_HIGH, OBJECT_AREA_LOW, OBJECT_GAP, ScheduledEvent
from palm.sim.scene import CONTAINERS, DISTRACTORS, FRUIT_BY_NAME, FRUITS
from palm_client.contract import PERTURB_SEED_KEY

PERTURBATIONS = ("relocate", "lighting", "distractors")
PERTURB_EVENTS = 2  # the paper injects each perturbation twice per episode
PERTURB_WINDOW = (10, 120)  # ... at random control steps in this range
PARKED_BELOW_Z = -0.1  # a distractor lower than this is parked under the table (DISTRACTOR_PARK), not on it
RELOCATE_CLEARANCE = 0.015  # a relocated fruit gets less room: the table is already set
LIGHT_PRESETS = {
    "default": None,
    "dim": (0.25, (1.0, 1.0, 1.0)),
    "bright": (1.8, (1.0, 1.0, 1.0)),
    "warm": (1.0, (1.0, 0.72, 0.45)),
    "cool": (1.0, (0.55, 0.7, 1.0)),
}


class PerturbationSkipped(RuntimeError):
    """A perturbation that cannot strike: no free spot on the table for its object, or no
    distractor left to drop. apply_perturbation records it as skipped instead of failing."""


SPEC_HELP = (
    "KIND[@STEP]: KIND is relocate, lighting or distractors; KIND alone strikes twice at seeded random steps "
    f"in [{PERTURB_WINDOW[0]}, {PERTURB_WINDOW[1]}) (the paper's protocol), KIND@STEP once at control step "
    "STEP, KIND@random once at a seeded random step"
)


@dataclass(frozen=True)
class Perturbation:
    """One `--perturb` value: a kind, and a step (None: seeded random) struck `times` times."""

    kind: str
    step: int | None = None
    times: int = PERTURB_EVENTS

    @property
    def label(self) -> str:
        """The spec as written: the name of a palm-eval condition."""
        if self.step is not None:
            return f"{self.kind}@{self.step}"
        return self.kind if self.times == PERTURB_EVENTS else f"{self.kind}@random"

    @staticmethod
    def parse(spec: str) -> "Perturbation":
        """`KIND`, `KIND@STEP` or `KIND@random`; a ValueError names the choices."""
        kind, at, step = spec.strip().partition("@")
        kind = "distractors" if kind == "distractor" else kind
        if kind not in PERTURBATIONS:
            raise ValueError(f"kind must be one of {', '.join(PERTURBATIONS)}, got {kind!r} in {spec!r}")
        if not at:
            return Perturbation(kind)
        if step == "random":
            return Perturbation(kind, None, 1)
        if not step.isdigit():
            raise ValueError(f"expected KIND, KIND@STEP (a step number) or KIND@random, got {spec!r}")
        return Perturbation(kind, int(step), 1)


def parse_perturbations(text: str) -> list[Perturbation]:
    """One `--perturb` argument, a spec or a comma list of specs."""
    return [Perturbation.parse(s) for s in text.split(",") if s.strip()]


# ------------------------------------------------------------------------------------------------
# The perturbations (each returns the ScheduledEvent it appended to env.events)
# ------------------------------------------------------------------------------------------------


def free_spot(
    env: Any, radius: float, exclude: set[str], near: np.ndarray | None = None, spread: float = 0.12, avoid=()
) -> np.ndarray:
    """A table spot for a disc of `radius` clear of every object on the table (except
    `exclude`) and farther than d from each (xy, d) in `avoid`; near a point if given."""
    keep_out = [
        (env.data.xpos[env.index.body[n]][:2], radius + r + OBJECT_GAP)
        for n, r in [(c.name, c.footprint) for c in CONTAINERS] + [(f.name, f.footprint) for f in FRUITS]
        if n not in exclude
    ]
    parked = parked_distractors(env)
    keep_out += [
        (env.data.xpos[env.model.body(dd.name).id][:2], radius + dd.footprint + OBJECT_GAP)
        for dd in DISTRACTORS
        if dd.name not in exclude and dd not in parked
    ]
    keep_out += list(avoid)
    low, high = OBJECT_AREA_LOW - [0.03, 0.03], OBJECT_AREA_HIGH + [0.0, 0.03]
    for _ in range(4000):
        centre = env.rng.uniform(low, high) if near is None else near + env.rng.uniform(-spread, spread, 2)
        xy = np.clip(centre, low, high)
        if all(np.linalg.norm(xy - p) > d for p, d in keep_out):
            return xy
    raise PerturbationSkipped(f"no free spot of radius {radius:.3f} m on the table for the perturbation")


def relocate(
    env: Any, obj: str | None = None, xy=None, yaw: float | None = None, min_shift: float = 0.08
) -> ScheduledEvent:
    """Move a fruit (default: the current subtask's) to a free spot on the table at least
    `min_shift` metres from where it was."""
    obj = obj or (env.subtask.obj if env.subtask else env.variant.subtasks[-1].obj)
    if obj not in FRUIT_BY_NAME:
        raise ValueError(f"relocate obj: expected one of {sorted(FRUIT_BY_NAME)}, got {obj!r}")
    spec = FRUIT_BY_NAME[obj]
    old = env.data.xpos[env.index.body[obj]].copy()
    if xy is None:
        xy = free_spot(env, spec.footprint + RELOCATE_CLEARANCE, exclude={obj}, avoid=[(old[:2], min_shift)])
    yaw = float(env.rng.uniform(-np.pi, np.pi)) if yaw is None else float(yaw)
    env._set_free_pose(obj, [xy[0], xy[1], spec.rest_height + 0.001], yaw)
    mujoco.mj_forward(env.model, env.data)
    event = ScheduledEvent(
        "relocate", env.step_count, {"object": obj, "from": old.tolist(), "to": [float(xy[0]), float(xy[1])]}
    )
    env.events.append(event)
    return event


def set_lighting(env: Any, preset: str = "random", intensity: float | None = None, color=None) -> ScheduledEvent:
    """Switch the lights: a preset name ("default", "dim", "bright", "warm", "cool", "random")
    or an explicit intensity scale and RGB colour. Physics is untouched."""
    base_diffuse, head_diffuse, head_ambient = env._light_defaults
    if intensity is None and color is None:
        if preset == "random":
            preset = str(env.rng.choice([p for p in LIGHT_PRESETS if p != "default"]))
        if preset not in LIGHT_PRESETS:
            raise ValueError(f"lighting preset: expected one of {sorted(LIGHT_PRESETS) + ['random']}, got {preset!r}")
        intensity, color = LIGHT_PRESETS[preset] or (1.0, (1.0, 1.0, 1.0))
    scale = float(intensity if intensity is not None else 1.0) * np.asarray(
        color if color is not None else (1.0, 1.0, 1.0), dtype=np.float64
    )
    env.model.light_diffuse[:] = base_diffuse * scale
    env.model.vis.headlight.diffuse[:] = head_diffuse * scale
    env.model.vis.headlight.ambient[:] = head_ambient * scale
    event = ScheduledEvent("lighting", getattr(env, "step_count", 0), {"preset": preset, "scale": scale.tolist()})
    if preset != "default" or intensity is not None:
        env.events.append(event)
    return event


def parked_distractors(env: Any) -> list:
    """The distractors still parked below the table (`DISTRACTOR_PARK`), free to be dropped on it."""
    return [dd for dd in DISTRACTORS if env.data.xpos[env.model.body(dd.name).id][2] < PARKED_BELOW_Z]


def add_distractors(env: Any, n: int | None = None) -> ScheduledEvent:
    """Drop n (default: 1 to 3 at random) distractor objects onto the table near the current
    target (anywhere on the table when there is no room near it; fewer if the table is full)."""
    parked = parked_distractors(env)
    if not parked:
        raise PerturbationSkipped("add_distractors: all distractors are already on the table")
    n = int(env.rng.integers(1, len(parked) + 1)) if n is None else min(int(n), len(parked))
    target = env.subtask.obj if env.subtask else FRUITS[0].name
    near = env.data.xpos[env.index.body[target]][:2].copy()
    names = []
    for spec in parked:
        if len(names) == n:
            break
        try:  # near the target if there is room, else anywhere on the table, else skip it
            xy = free_spot(env, spec.footprint, exclude={spec.name}, near=near, spread=0.15)
        except PerturbationSkipped:
            try:
                xy = free_spot(env, spec.footprint, exclude={spec.name})
            except PerturbationSkipped:
                continue
        env._set_free_pose(spec.name, [xy[0], xy[1], spec.rest_height + 0.001], float(env.rng.uniform(-np.pi, np.pi)))
        mujoco.mj_forward(env.model, env.data)
        names.append(spec.name)
    if not names:
        raise PerturbationSkipped("add_distractors: no room on the table for any distractor")
    event = ScheduledEvent("distractors", env.step_count, {"objects": names})
    env.events.append(event)
    return event


def perturb(env: Any, kind: str) -> ScheduledEvent:
    """One perturbation by name: "relocate", "lighting" or "distractors"."""
    if kind == "relocate":
        return relocate(env)
    if kind == "lighting":
        return set_lighting(env, "random")
    if kind == "distractors":
        return add_distractors(env)
    raise ValueError(f"perturbation kind: expected 'relocate', 'lighting' or 'distractors', got {kind!r}")


# ------------------------------------------------------------------------------------------------
# The schedule
# ------------------------------------------------------------------------------------------------


def perturbation_schedule(specs: Iterable[Perturbation], seed: int) -> list[tuple[int, str]]:
    """(step, kind) of every event of episode `seed`, sorted by step."""
    rng = np.random.default_rng([seed, PERTURB_SEED_KEY])
    out = []
    for p in specs:
        if p.step is not None:
            out.append((p.step, p.kind))
        else:
            steps = rng.choice(np.arange(*PERTURB_WINDOW), size=p.times, replace=False)
            out += [(int(s), p.kind) for s in steps]
    return sorted(out)


def apply_perturbation(env: Any, kind: str, schedule: Sequence[tuple[int, str]], index: int) -> Any:
    """Event `index` of `schedule` on `env`; distractors are shared out so that each of the
    episode's distractor events adds some. Returns the env's ScheduledEvent. An event that finds
    no room on the table (the robot and the objects can crowd it), or no distractor left to drop,
    changes nothing and comes back with `detail["skipped"]` saying why, so one crowded episode
    does not end an evaluation."""
    try:
        if kind == "distractors":
            remaining = sum(1 for _, k in schedule[index:] if k == "distractors")
            parked = len(parked_distractors(env))
            return add_distractors(env, n=max(1, -(-parked // remaining)))
        return perturb(env, kind)
    except PerturbationSkipped as e:
        return ScheduledEvent(kind, env.step_count, {"skipped": str(e)})
