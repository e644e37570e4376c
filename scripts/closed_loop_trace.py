"""Where a served model's arm goes: the tool's xy distance to the target fruit over an episode.

    MUJOCO_GL=egl python scripts/closed_loop_trace.py --ckpt runs/fruit-tiny-cnn/best --episodes 8

Starts palm-serve on the checkpoint (loopback, a free port), runs seeds 0..N-1 (or `--seeds`) for `--max-steps`
steps through the same roll-out as palm-eval, and prints per episode the distance (cm) to the
first subtask's fruit at a few steps, its minimum (with the tool's yaw error against the pineapple's
grasp yaw there, modulo pi), the tool height, the gripper closes (with that yaw error at each), the steps at
which the server moved to the next subtask (with the highest progress of the Acts before), and the
final distance to every fruit of a pick subtask (which fruit the arm ended beside).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import numpy as np

from palm.eval.rollout import EpisodeOptions, run_episode
from palm.sim.arm import wrap_angle
from palm.sim.env import FruitTableEnv
from palm.sim.expert import capsule_grasp_yaw
from palm_client import PolicyClient
from palm_client.contract import IMAGE_SIZE
from palm_client.serve_process import ServeProcess

TRACE_STEPS = (0, 5, 10, 20, 40, 80, 119)


class YawProbe:
    """Passed to run_episode as its recorder: per step, the tool's commanded yaw against the grasp yaw of
    the pineapple (`capsule_grasp_yaw`), as an error modulo pi in degrees (the fingers are symmetric)."""

    def __init__(self, env: FruitTableEnv):
        self.env, self.error_deg = env, []

    def add(self, *_step) -> None:
        goal = capsule_grasp_yaw(self.env.object_axis("pineapple"))
        self.error_deg.append(abs(np.degrees(wrap_angle(2 * (self.env.target_rpy[2] - goal)) / 2)))

    def mark(self, *_event) -> None:  # perturbation marks: not traced
        pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ckpt", required=True, help="checkpoint directory to serve")
    ap.add_argument("--episodes", type=int, default=8, help="seeds 0..N-1")
    ap.add_argument("--seeds", type=lambda v: [int(x) for x in v.split(",")], help="these seeds instead (e.g. 6,9,14)")
    ap.add_argument("--max-steps", type=int, default=120, help="steps per episode")
    ap.add_argument(
        "--no-progress",
        action="store_true",
        help="a no-progress ablation: the whole instruction, no subtask list (as palm-eval --no-progress)",
    )
    args = ap.parse_args()
    log = Path(tempfile.mkdtemp(prefix="palm-trace-")) / "server.log"
    with ServeProcess(["--ckpt", args.ckpt], log) as server, PolicyClient.connect(server.url) as client:
        env = FruitTableEnv(image_size=IMAGE_SIZE, render_images=True)
        for seed in args.seeds or range(args.episodes):
            yaw = YawProbe(env)
            opts = EpisodeOptions(max_steps=args.max_steps, progress=not args.no_progress)
            lg = run_episode(env, seed, opts, client, recorder=yaw)
            dist = np.linalg.norm(lg.tcp[:, :2] - lg.target_xy, axis=1) * 100  # (steps,) cm
            trace = " ".join(f"{t}:{dist[t]:.1f}cm/z{lg.tcp[t, 2] * 100:.0f}" for t in TRACE_STEPS if t < len(dist))
            picks = [o for o, k in zip(lg.subtask_objects, lg.subtask_kinds) if k == "pick"]
            final = {o: round(float(np.linalg.norm(env.body_pose(o)[0][:2] - lg.tcp[-1, :2])) * 100, 1) for o in picks}
            close_steps = np.flatnonzero(np.diff(lg.gripper) > 0) + 1  # steps the gripper closed
            closes = len(close_steps)
            close_yaw = [round(float(yaw.error_deg[min(t, len(yaw.error_deg) - 1)])) for t in close_steps[:6]]
            switches = [int(t) + 1 for t in np.flatnonzero(np.diff(lg.server_subtask) > 0)]  # steps the server moved on
            before = [float(np.nanmax(lg.pred_progress[max(0, t - 6) : t])) for t in switches]  # progress that switched
            print(
                f"seed {seed}: target {lg.subtask_objects[0]}, min {dist.min():.1f} cm at step {int(dist.argmin())} "
                f"(pineapple yaw error there {yaw.error_deg[int(dist.argmin())]:.0f} deg, at step 20 "
                f"{yaw.error_deg[min(20, len(yaw.error_deg) - 1)]:.0f}, start {yaw.error_deg[0]:.0f}); "
                f"{trace}; lowest z {lg.tcp[:, 2].min() * 100:.0f} cm; "
                f"closes {closes} at steps {close_steps[:6].tolist()} (pineapple yaw error {close_yaw} deg); "
                f"server switches at {switches[:6]} (progress {[round(p, 2) for p in before[:6]]}); "
                f"final cm to each fruit {final}",
                flush=True,
            )


if __name__ == "__main__":
    main()
