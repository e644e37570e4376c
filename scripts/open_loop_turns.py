"""Does a checkpoint turn the tool where the expert does? Its action chunks' yaw against the expert's, open loop.

    python scripts/open_loop_turns.py --ckpt palm/assets/checkpoints/fruit-tiny \
        --data data/fruit-turn-within-heldout40 --episodes 40

Each recorded episode is served as palm-serve serves it (`palm.policy.PALMPolicy`: one Act every
`history_stride` control steps on the recorded frames and state, under the subtask instruction
active at that step), and the yaw of each Act's chunk (the sum of its dyaw steps) is set against
the expert's over the same steps. Printed separately for the first subtask (the pineapple pick: the
turn must be read from the images, the fruit's axis) and the later ones (mostly turns back from
the pineapple's yaw, which the tool's own yaw in the state gives away), over the chunks where the
expert turns more than `--min-turn` rad: how often the signs agree, the mean |yaw| of both and
their correlation, and the mean |yaw| where the expert does not turn.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable

import numpy as np

from palm_client.contract import ACTION_NAMES

YAW = ACTION_NAMES.index("dyaw")


def chunk_yaws(policy, ds, episodes: Iterable[int], whole_task: bool = False) -> np.ndarray:
    """(n, 3) rows of (subtask index, the policy's chunk yaw, the expert's yaw over the same steps), one per Act.
    `whole_task`: the episode's whole instruction on every step (a no-progress ablation), not the subtask's."""
    stride, chunk = policy.spec.history_stride, policy.spec.chunk
    rows = []
    for e in episodes:
        f = ds.episode(e)
        ep = policy.new_episode(f.instruction if whole_task else f.subtask_instruction(0), seed=e)
        for t in range(0, f.num_steps - chunk + 1, stride):
            if not whole_task and f.subtask_instruction(t) != ep.instruction:
                policy.set_instruction(ep, f.subtask_instruction(t))
            result = policy.step(ep, {c: f.images(c, [t])[0] for c in f.cameras}, f.state[t])
            rows.append((f.stage[t], float(result.actions[:, YAW].sum()), float(f.action[t : t + chunk, YAW].sum())))
        ds.release(e)
    return np.array(rows, dtype=np.float64).reshape(-1, 3)


def turn_agreement(rows: np.ndarray, min_turn: float) -> dict[str, float]:
    """rows from `chunk_yaws` -> the figures over chunks where the expert turns more than `min_turn` rad."""
    turning = np.abs(rows[:, 2]) > min_turn
    pred, expert = rows[turning, 1], rows[turning, 2]
    corr = float(np.corrcoef(pred, expert)[0, 1]) if turning.sum() > 2 and pred.std() > 0 else float("nan")
    return {
        "acts": int(len(rows)),
        "turning": int(turning.sum()),
        "sign_agree": float((np.sign(pred) == np.sign(expert)).mean()) if turning.any() else float("nan"),
        "policy_turn": float(np.abs(pred).mean()) if turning.any() else float("nan"),
        "expert_turn": float(np.abs(expert).mean()) if turning.any() else float("nan"),
        "corr": corr,
        "policy_turn_when_still": float(np.abs(rows[~turning, 1]).mean()) if (~turning).any() else float("nan"),
    }


def main(argv: list[str] | None = None) -> int:
    import torch

    from palm.data.format import EpisodeDataset
    from palm.policy import PALMPolicy

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--ckpt", required=True, help="checkpoint directory")
    p.add_argument("--data", required=True, help="episode dataset (palm-collect output)")
    p.add_argument("--episodes", type=int, default=40, help="its first N episodes (default 40)")
    p.add_argument(
        "--min-turn", type=float, default=0.3, help="the expert turns: |chunk yaw| > this, rad (default 0.3)"
    )
    p.add_argument(
        "--no-progress", action="store_true", help="a no-progress ablation: the whole instruction on every step"
    )
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    ds = EpisodeDataset(a.data)
    rows = chunk_yaws(PALMPolicy.from_checkpoint(a.ckpt), ds, range(min(a.episodes, len(ds))), whole_task=a.no_progress)
    print(
        f"{a.ckpt} on {a.data} ({min(a.episodes, len(ds))} episodes), chunks where the expert turns > {a.min_turn} rad:"
    )
    for name, keep in (("first subtask", rows[:, 0] == 0), ("later subtasks", rows[:, 0] > 0)):
        f = turn_agreement(rows[keep], a.min_turn)
        print(
            f"  {name}: {f['turning']} of {f['acts']} Acts; sign agrees {f['sign_agree']:.2f}, "
            f"|yaw| {f['policy_turn']:.3f} vs the expert's {f['expert_turn']:.3f} rad, correlation {f['corr']:.2f}; "
            f"|yaw| {f['policy_turn_when_still']:.3f} where the expert does not turn"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
