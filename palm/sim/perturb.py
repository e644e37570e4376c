"""Perturbations of the fruit table: the kinds, the `--perturb` vocabulary and the schedule.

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

import numpy as np

from palm_client.contract import PERTURB_SEED_KEY

PERTURBATIONS = ("relocate", "lighting", "distractors")
PERTURB_EVENTS = 2  # the paper injects each perturbation twice per episode
PERTURB_WINDOW = (10, 120)  # ... at random control steps in this range
SPEC_HELP = ("KIND[@STEP]: KIND is relocate, lighting or distractors; KIND alone strikes twice at seeded random steps "
             f"in [{PERTURB_WINDOW[0]}, {PERTURB_WINDOW[1]}) (the paper's protocol), KIND@STEP once at control step "
             "STEP, KIND@random once at a seeded random step")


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
    episode's distractor events adds some. Returns the env's ScheduledEvent."""
    if kind == "distractors":
        from palm.sim.scene import DISTRACTORS

        remaining = sum(1 for _, k in schedule[index:] if k == "distractors")
        parked = sum(1 for d in DISTRACTORS if env.data.xpos[env.model.body(d.name).id][2] < -0.1)
        return env.add_distractors(n=max(1, -(-parked // remaining)))
    return env.perturb(kind)
