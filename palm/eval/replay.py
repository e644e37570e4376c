"""Served-path replay: `python -m palm.eval.replay --ckpt DIR --data DIR [--episodes N]`.

The policy answers recorded episodes as a server would (one Act per history stride, each step's
own subtask instruction, the frames and states the expert saw) and its chunks are compared with
the expert's recorded actions: the reach cosine of the chunk's summed xy motion, over all chunks
in which the expert moves at least 1 cm and over those of the episodes' first `START_STEPS`
steps (the first reach, with no motion in the history to continue). A model whose reach comes
from continuing the motion in its history scores high on the first and low on the second; the
closed loop then fails, since in it there is no expert motion to continue.
"""

from __future__ import annotations

import numpy as np

from palm.data.format import EpisodeDataset
from palm.train.trainer import START_STEPS
from palm_client.usage import ArgumentParser, UsageError, at_least, run_cli

MOVING_M = 0.01  # the expert's chunk moves at least this far in xy for its direction to count


def replay_reach(policy, ds: EpisodeDataset, episodes: list[int]) -> dict[str, float | int]:
    """Reach cosines of `policy` (a PALMPolicy) on the recorded `episodes` of `ds`."""
    stride, chunk = policy.model.cfg.history_stride, policy.model.cfg.chunk
    every, start = [], []
    for e in episodes:
        f = ds.episode(e)
        ep = policy.new_episode(f.instruction, seed=e)
        for t in range(0, f.num_steps - chunk, stride):
            policy.set_instruction(ep, f.subtask_instruction(t))
            res = policy.step(ep, {c: f.images(c, [t])[0] for c in f.cameras}, f.state[t])
            pred, expert = res.actions[:chunk, :2].sum(0), f.action[t : t + chunk, :2].sum(0)  # (2,) xy motion
            if np.linalg.norm(expert) >= MOVING_M:
                cos = float(pred @ expert / (np.linalg.norm(pred) * np.linalg.norm(expert) + 1e-9))
                every.append(cos)
                if t < START_STEPS:
                    start.append(cos)
        ds.release(e)
    return {
        "reach_cos": float(np.mean(every)) if every else float("nan"),
        "chunks": len(every),
        "reach_cos_start": float(np.mean(start)) if start else float("nan"),
        "chunks_start": len(start),
    }


def main(argv: list[str] | None = None) -> int:
    return run_cli("palm.eval.replay", _main, argv)


def _main(argv: list[str] | None) -> int:
    p = ArgumentParser(prog="python -m palm.eval.replay", description=__doc__.split("\n\n")[0])
    p.add_argument("--ckpt", required=True, help="serving or training checkpoint directory")
    p.add_argument("--data", required=True, help="episode dataset (palm-collect output)")
    p.add_argument("--episodes", type=at_least(1), default=10, help="the dataset's last N episodes (default 10)")
    a = p.parse_args(argv)
    from palm.policy import PALMPolicy

    try:
        ds = EpisodeDataset(a.data)
    except (FileNotFoundError, ValueError) as exc:
        raise UsageError("--data", str(exc)[:400]) from None
    try:
        policy = PALMPolicy.from_checkpoint(a.ckpt)
    except (FileNotFoundError, ValueError) as exc:
        raise UsageError("--ckpt", str(exc).removeprefix("ckpt: ")[:400]) from None
    r = replay_reach(policy, ds, list(range(max(0, len(ds) - a.episodes), len(ds))))
    print(
        f"{a.ckpt}: served reach cosine {r['reach_cos']:.3f} over {r['chunks']} chunks; "
        f"first {START_STEPS} steps {r['reach_cos_start']:.3f} over {r['chunks_start']}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
