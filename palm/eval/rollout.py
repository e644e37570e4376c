"""One closed-loop evaluation episode in the fruit-table simulator, logged for the metrics.

The policy is a PALM server reached through `palm_client` (chunks played by its
`ChunkExecutor`), or the scripted expert (`policy=None`), which checks the harness and the
failure detectors against behaviour known to be right.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from palm.eval.metrics import EpisodeLog

PERTURBATIONS = ("relocate", "lighting", "distractors")
PERTURB_EVENTS = 2  # the paper injects each perturbation twice per episode
PERTURB_WINDOW = (10, 120)  # ... at random control steps in this range


@dataclass
class EvalOptions:
    """How episodes run. `progress=False` is the no-progress ablation (see palm/eval/cli.py)."""

    max_steps: int = 400
    variant: str = "paper"
    progress: bool = True
    stop_on_done: bool = True
    replan: str = "chunk"
    ensemble: bool = False
    encoding: str = "raw"


def perturbation_schedule(kind: str, seed: int) -> list[tuple[int, str]]:
    """Where the `kind` perturbation strikes in episode `seed`: PERTURB_EVENTS distinct steps."""
    if kind == "none":
        return []
    if kind not in PERTURBATIONS:
        raise ValueError(f"perturbation: expected one of {['none', *PERTURBATIONS]}, got {kind!r}")
    rng = np.random.default_rng([seed, 7331])
    steps = rng.choice(np.arange(*PERTURB_WINDOW), size=PERTURB_EVENTS, replace=False)
    return [(int(s), kind) for s in sorted(steps)]


def _held_fruit(env: Any) -> str | None:
    from palm.sim.scene import FRUITS
    from palm.sim.task import is_grasped

    for f in FRUITS:
        if is_grasped(env.index, env.data, f.name):
            return f.name
    return None


def _perturb(env: Any, kind: str, remaining: int) -> Any:
    """One perturbation event; distractors are shared out so that every event adds some."""
    if kind == "distractors":
        from palm.sim.scene import DISTRACTORS

        parked = sum(1 for d in DISTRACTORS if env.data.xpos[env.model.body(d.name).id][2] < -0.1)
        return env.add_distractors(n=max(1, -(-parked // remaining)))
    return env.perturb(kind)


def run_episode(env: Any, seed: int, condition: str, opts: EvalOptions, client: Any = None) -> EpisodeLog:
    """Reset `env` with `seed`, run the policy until success, the step budget, or (with
    `opts.stop_on_done`) the server's episode_done; returns the per-step log."""
    from palm.sim.expert import ScriptedExpert

    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed, options={"variant": opts.variant})
    variant = env.variant
    schedule = perturbation_schedule(condition, seed)
    expert = executor = episode = None
    if client is None:
        expert = ScriptedExpert(env, seed)
    else:
        from palm_client import ChunkExecutor

        subtasks = variant.subtask_instructions if opts.progress else None
        episode = client.reset(variant.instruction, subtasks=subtasks, seed=seed)
        executor = ChunkExecutor(episode, replan=opts.replan, ensemble=opts.ensemble)
    tcp, grip, held, sub, pred, srv = [], [], [], [], [], []
    events: list[dict[str, Any]] = []
    server_done: int | None = None
    acts, k = 0, 0
    try:
        for t in range(opts.max_steps):
            for j, (step, kind) in enumerate(schedule):
                if step == t:
                    ev = _perturb(env, kind, len(schedule) - j)
                    events.append({"kind": ev.kind, "step": ev.step, **ev.detail})
                    obs = {**obs, "state": env.state(), **({"images": env.images()} if env.render_images else {})}
            tcp.append(obs["state"][:3].copy())
            held.append(_held_fruit(env))
            sub.append(env.subtask_index)
            if executor is None:
                action = expert.act()
                pred.append(np.nan)
                srv.append(-1)
            else:
                action = executor.step(obs["images"], obs["state"])
                k = 0 if executor.acts != acts else k + 1  # position of this tick in its chunk
                acts = executor.acts
                r = executor.last
                pred.append(float(r.progress[min(k, len(r.progress) - 1)]))
                srv.append(int(r.subtask_index))
                if r.episode_done and server_done is None:
                    server_done = t
            grip.append(float(action[6] >= 0.5))
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or (opts.stop_on_done and server_done is not None):
                break
    finally:
        if episode is not None:
            try:
                episode.end()
            except Exception:  # the result stands even if the server already dropped the episode
                pass
    return EpisodeLog(
        seed=seed,
        condition=condition,
        instruction=variant.instruction,
        subtask_kinds=[s.kind for s in variant.subtasks],
        subtask_objects=[s.obj for s in variant.subtasks],
        tcp=np.array(tcp, dtype=np.float32),
        gripper=np.array(grip, dtype=np.float32),
        held=held,
        subtask=np.array(sub, dtype=np.int64),
        pred_progress=np.array(pred, dtype=np.float32),
        server_subtask=np.array(srv, dtype=np.int64),
        completion_steps=list(env.completion_steps),
        server_done_step=server_done,
        events=events,
        wall_s=time.perf_counter() - t0,
    )
