"""Where does a policy's reach direction come from: the images or the state?

    python scripts/state_shortcut_probe.py --ckpt runs/fruit-tiny-cnn/best --data data/fruit1000 --episodes 30

On the last N episodes of a recorded dataset, at a few steps of the first reach, the policy
answers in-process three times: with the step's own frames and state, with *another episode's*
frames at the same step (same state), and with its own frames but the state's xy set back to the
episode's start pose. Printed: the mean cosine of the chunk's summed xy motion with the expert's
next `chunk` actions in each case. A policy that reads the direction off the state keeps its
cosine with another episode's images and loses it with the start-pose xy.
"""

from __future__ import annotations

import argparse

import numpy as np

from palm.data.format import EpisodeDataset
from palm.policy import PALMPolicy

CASES = ("own", "other episode's images", "start-pose xy")


def cosine(a: np.ndarray, b: np.ndarray) -> float:
    return float(a @ b / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-9))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="checkpoint directory")
    ap.add_argument("--data", required=True, help="recorded dataset (its last --episodes episodes are used)")
    ap.add_argument("--episodes", type=int, default=30, help="episodes, at least 2")
    ap.add_argument("--steps", type=int, nargs="+", default=[0, 2, 4], help="steps of the first reach to ask at")
    args = ap.parse_args()
    policy = PALMPolicy.from_checkpoint(args.ckpt)
    cams, n = policy.cfg.cameras, policy.cfg.chunk
    ds = EpisodeDataset(args.data)
    episodes = list(range(len(ds) - args.episodes, len(ds)))
    scores = {(t, case): [] for t in args.steps for case in CASES}
    for k, e in enumerate(episodes):
        f, other = ds.episode(e), ds.episode(episodes[(k + 7) % len(episodes)])
        for t in args.steps:
            expert = np.asarray(f.action[t : t + n, :2]).sum(0)  # (2,) the expert's next n moves
            for case in CASES:
                state = np.asarray(f.state[t], np.float32).copy()
                if case == "start-pose xy":
                    state[:2] = f.state[0][:2]
                source = other if case == "other episode's images" else f
                images = {c: source.images(c, np.array([t]))[0] for c in cams}
                answer = policy.step(policy.new_episode(f.subtasks[0], seed=0), images, state)
                scores[(t, case)].append(cosine(answer.actions[:n, :2].sum(0), expert))
    print(f"{args.ckpt}: mean cosine of the first chunk's xy with the expert's ({len(episodes)} episodes)")
    print("step  " + "  ".join(f"{c:>24}" for c in CASES))
    for t in args.steps:
        print(f"{t:>4}  " + "  ".join(f"{np.mean(scores[(t, c)]):>24.2f}" for c in CASES))


if __name__ == "__main__":
    main()
