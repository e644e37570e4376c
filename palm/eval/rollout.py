"""The closed-loop episode runner over the fruit table: palm-sim and palm-eval both run on it.

The policy is a PALM server reached through `palm_client` (chunks played by its
`ChunkExecutor`), or the scripted expert (`client=None`), which checks the harness and the
failure detectors against behaviour known to be right. Perturbations strike on the schedule of
`palm.sim.perturb`; an `EpisodeRecorder` (palm-sim --record) gets every step's cameras and curves.
Torch-free: it imports palm_client and palm.sim only.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from palm.eval.metrics import EpisodeLog
from palm.sim.perturb import Perturbation, apply_perturbation, perturbation_schedule
from palm_client.contract import GRIPPER_INDEX, NOISE_SEED_KEY, gripper_closed
from palm_client.usage import UsageError, lower_choice


def add_execution_args(group) -> None:
    """The flags of how a client plays the server's chunks, shared by palm-eval and palm-sim:
    --replan, --ensemble (EpisodeOptions) and --encoding (PolicyClient)."""
    group.add_argument(
        "--replan", choices=("chunk", "step"), default="chunk", help="play whole chunks (default) or re-ask every step"
    )
    group.add_argument(
        "--ensemble", action="store_true", help="temporal ensembling of overlapping chunks (with --replan step)"
    )
    group.add_argument(
        "--encoding",
        type=lower_choice(("raw", "jpeg", "png")),
        default="raw",
        metavar="{raw,jpeg,png}",
        help="image encoding on the wire: raw, jpeg or png (default raw)",
    )


@dataclass
class EpisodeOptions:
    """How episodes run. `progress=False` is the no-progress ablation (see palm/eval/cli.py): the
    server gets the whole instruction and no subtask list."""

    max_steps: int = 400
    variant: str = "paper"
    progress: bool = True
    stop_on_done: bool = True  # end when the server declares the episode done
    replan: str = "chunk"
    ensemble: bool = False
    noise_seed: int = 0  # 0: the policy's Reset seed is the episode seed; N > 0: another draw (`policy_seed`)
    switch: str = "server"  # "simulator": the simulator's detectors switch the instruction (palm/eval/cli.py)


def policy_seed(seed: int, noise_seed: int) -> int:
    """The seed an episode's Reset sends the policy (its sampling noise): the episode seed itself for
    noise_seed 0, else a 63-bit mix of both, so the same layouts run with other noise draws."""
    if noise_seed == 0:
        return seed
    return int(np.random.SeedSequence([seed, NOISE_SEED_KEY, noise_seed]).generate_state(1, np.uint64)[0] >> 1)


def _held_fruit(env: Any) -> str | None:
    from palm.sim.scene import FRUITS
    from palm.sim.task import is_grasped

    for f in FRUITS:
        if is_grasped(env.index, env.data, f.name):
            return f.name
    return None


def _open_episode(client: Any, variant: Any, seed: int, opts: EpisodeOptions, subtask: int) -> tuple[Any, Any]:
    """A server episode and its chunk executor: the whole task, or under the simulator's switch only
    subtask `subtask` (its own noise seed, so each subtask's episode draws afresh)."""
    from palm_client import ChunkExecutor

    noise = policy_seed(seed, opts.noise_seed)
    if opts.switch == "simulator":
        one = [variant.subtask_instructions[subtask]]
        episode = client.reset(variant.instruction, subtasks=one, seed=(noise + subtask) % 2**64)
    else:
        subtasks = variant.subtask_instructions if opts.progress else None
        episode = client.reset(variant.instruction, subtasks=subtasks, seed=noise)
    try:
        return episode, ChunkExecutor(episode, replan=opts.replan, ensemble=opts.ensemble)
    except ValueError as exc:  # e.g. replan "step" with a model trained on strided history
        episode.end()
        raise UsageError("--replan", str(exc).removeprefix("replan: ")) from None


def run_episode(
    env: Any,
    seed: int,
    opts: EpisodeOptions,
    client: Any = None,
    perturbations: Sequence[Perturbation] = (),
    condition: str = "none",
    recorder: Any = None,
) -> EpisodeLog:
    """Reset `env` with `seed`, run the policy until every subtask is done, the step budget ends,
    or (with `opts.stop_on_done`) the server says episode_done; returns the per-step log."""
    from palm.sim.expert import ScriptedExpert

    t0 = time.perf_counter()
    obs, info = env.reset(seed=seed, options={"variant": opts.variant})
    variant = env.variant
    schedule = perturbation_schedule(perturbations, seed)
    expert = executor = episode = None
    if client is None:
        expert = ScriptedExpert(env, seed)
    else:
        episode, executor = _open_episode(client, variant, seed, opts, 0)
    opened = 0  # the subtask the server episode was opened for, under the simulator's switch
    tcp, grip, held, sub, pred, srv, target, stages = [], [], [], [], [], [], [], []
    events: list[dict[str, Any]] = []
    server_done: int | None = None
    try:
        for t in range(opts.max_steps):
            for j, (step, kind) in enumerate(schedule):
                if step == t:
                    ev = apply_perturbation(env, kind, schedule, j)
                    events.append({"kind": ev.kind, "step": ev.step, **ev.detail})
                    if recorder is not None:
                        recorder.mark(ev.step, kind)
                    obs = env.observe()
            tcp.append(obs["state"][:3].copy())
            fruit = env.subtask.obj if env.subtask is not None else None
            target.append(env.body_pose(fruit)[0][:2].copy() if fruit is not None else np.full(2, np.nan))
            held.append(_held_fruit(env))
            sub.append(env.subtask_index)
            progress = subtask_pred = None
            stage = -1
            if executor is None:
                action = expert.act()
            else:
                action = executor.step(obs["images"], obs["state"])
                r = executor.last
                stage = int(r.stage)
                progress, subtask_pred = executor.progress, opened + int(r.subtask_index)
                last_subtask = opened == len(variant.subtasks) - 1
                if r.episode_done and server_done is None and (opts.switch == "server" or last_subtask):
                    server_done = t
            pred.append(np.nan if progress is None else progress)
            srv.append(-1 if subtask_pred is None else subtask_pred)
            stages.append(stage)
            if recorder is not None:
                recorder.add(
                    obs.get("images"),
                    env.subtask_index,
                    len(variant.subtasks),
                    info["subtask_instruction"],
                    progress,
                    subtask_pred,
                )
            grip.append(float(gripper_closed(action[GRIPPER_INDEX])))
            obs, _, terminated, truncated, info = env.step(action)
            if terminated or truncated or (opts.stop_on_done and server_done is not None):
                break
            if opts.switch == "simulator" and env.subtask_index != opened:
                episode.end()
                opened = env.subtask_index
                episode, executor = _open_episode(client, variant, seed, opts, opened)
    finally:
        if episode is not None:
            try:
                episode.end()
            except Exception:  # the result stands even if the server already dropped the episode
                pass
    if recorder is not None and expert is not None:  # the expert has no progress of its own: show the labels
        from palm.sim import progress_labels

        recorder.progress = list(progress_labels(np.array(recorder.subtask_true), expert.keyframes))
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
        target_xy=np.array(target, dtype=np.float32).reshape(-1, 2),
        pred_stage=np.array(stages, dtype=np.int64),
    )
