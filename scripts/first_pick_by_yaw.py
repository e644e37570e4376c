"""First picks of palm-eval runs split by the pineapple's grasp yaw: near the expert's yaw flip or not.

    python scripts/first_pick_by_yaw.py docs/results/fruit-tiny-cnn-history2-800-shipped \
        docs/results/fruit-tiny-cnn-history2-800-shipped-seeds100-199

The two fingers close across a capsule, so the scripted expert turns the tool to the capsule's
axis yaw modulo pi, in [-pi/2, pi/2) (`palm.sim.expert.capsule_grasp_yaw`). A pineapple lying near +-pi/2
looks the same either side of the flip, while the expert turns +90 degrees on one side and -90 on
the other. This prints, per palm-eval results folder (and over all of them), the share of episodes
whose first subtask (a pineapple pick) completed, for grasp yaws within `--band` of the flip and
elsewhere, with the standard error of the difference. It re-creates each seed's scene (no
rendering, no policy): seconds.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from palm.sim.env import FruitTableEnv
from palm.sim.expert import capsule_grasp_yaw
from palm.sim.scene import FRUIT_BY_NAME


def grasp_yaw(env: FruitTableEnv, seed: int, variant: str = "paper") -> float | None:
    """|yaw| the expert turns to for the seed's first subtask (`capsule_grasp_yaw`), or None when the
    first subtask is not a pineapple pick."""
    env.reset(seed=seed, options={"variant": variant})
    sub = env.subtask
    if sub.kind != "pick" or FRUIT_BY_NAME[sub.obj].shape != "capsule":
        return None
    return abs(capsule_grasp_yaw(env.object_axis(sub.obj)))


def split(rows: list[tuple[float, bool]], band: float) -> str:
    near = [ok for yaw, ok in rows if yaw >= np.pi / 2 - band]
    far = [ok for yaw, ok in rows if yaw < np.pi / 2 - band]
    if not near or not far:
        return f"{len(rows)} episodes: none on one side of the split"
    p_near, p_far = float(np.mean(near)), float(np.mean(far))
    se = float(np.sqrt(p_near * (1 - p_near) / len(near) + p_far * (1 - p_far) / len(far)))
    return (
        f"first pick {sum(near)}/{len(near)} ({p_near:.2f}) within {band:g} rad of the flip, "
        f"{sum(far)}/{len(far)} ({p_far:.2f}) elsewhere: difference {p_far - p_near:+.2f} (SE {se:.2f})"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("results", nargs="+", help="palm-eval output folders (results.json; condition 'none')")
    ap.add_argument("--band", type=float, default=0.37, help="radians from +-pi/2 that count as near the flip")
    args = ap.parse_args()
    env = FruitTableEnv(render_images=False)
    yaws: dict[tuple[str, int], float | None] = {}
    pooled: list[tuple[float, bool]] = []
    for folder in args.results:
        summary = json.loads((Path(folder) / "results.json").read_text())
        variant = summary.get("variant", "paper")
        rows = []
        for ep in summary["conditions"]["none"]["episodes_detail"]:
            key = (variant, ep["seed"])
            if key not in yaws:
                yaws[key] = grasp_yaw(env, ep["seed"], variant)
            if yaws[key] is not None:
                rows.append((yaws[key], ep["completed"] > 0))
        pooled += rows
        print(f"{folder}: {split(rows, args.band)}")
    if len(args.results) > 1:
        print(f"all: {split(pooled, args.band)}")
    env.close()


if __name__ == "__main__":
    main()
