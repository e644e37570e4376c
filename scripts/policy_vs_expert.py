"""Where a policy and the scripted expert disagree in closed loop: the policy drives, the expert shadows.

    MUJOCO_GL=egl python scripts/policy_vs_expert.py --ckpt runs/fruit-tiny-cnn-hidden-xy/best --episodes 3

The policy answers in-process every `history_stride` steps (instruction: the simulator's current
subtask) and its chunk drives the simulator; the expert, stepped on the same states, says what it
would do there. Printed per Act: the tool's xy distance to the subtask's fruit, the tool height,
the cosine of the chunk's summed xy motion with the expert's action xy at that state, the
expert's phase, and the gripper (policy / expert).
"""

from __future__ import annotations

import argparse

import numpy as np

from palm.policy import PALMPolicy
from palm.sim.env import FruitTableEnv
from palm.sim.expert import ScriptedExpert


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="checkpoint directory")
    ap.add_argument("--episodes", type=int, default=3, help="seeds 0..N-1")
    ap.add_argument("--max-steps", type=int, default=60, help="steps per episode")
    args = ap.parse_args()
    policy = PALMPolicy.from_checkpoint(args.ckpt)
    stride, n = policy.cfg.history_stride, policy.cfg.chunk
    env = FruitTableEnv(image_size=policy.cfg.vision.image_size, render_images=True)
    for seed in range(args.episodes):
        obs, info = env.reset(seed=seed, options={"variant": "paper"})
        expert = ScriptedExpert(env, seed)
        ep = policy.new_episode(info["subtask_instruction"], seed=seed)
        acts, chunk = [], None
        for t in range(args.max_steps):
            shadow = expert.act()
            if t % stride == 0:
                policy.set_instruction(ep, info["subtask_instruction"])
                chunk = policy.step(ep, obs["images"], obs["state"]).actions  # (chunk, 7)
                move, want = chunk[:n, :2].sum(0), shadow[:2]
                cos = move @ want / (np.linalg.norm(move) * np.linalg.norm(want) + 1e-9)
                fruit = env.subtask.obj
                dist = np.linalg.norm(env.body_pose(fruit)[0][:2] - env.target_pos[:2]) * 100
                acts.append(
                    f"{t}:{dist:.0f}cm z{env.target_pos[2] * 100:.0f} cos{cos:+.1f} {expert.phase[:3]} "
                    f"g{chunk[0, 6]:.0f}/{shadow[6]:.0f}"
                )
            obs, _, terminated, truncated, info = env.step(chunk[t % stride])
            if terminated or truncated:
                break
        print(f"seed {seed} ({info['subtasks_completed']} done): " + "  ".join(acts))
    env.close()


if __name__ == "__main__":
    main()
