"""Frame-path benchmark of the fruit table: default mujoco.Renderer vs palm.sim's FrameRenderer.

    MUJOCO_GL=egl python benchmarks/sim_frames.py --size 128 --steps 60

Prints, in one run on this machine:
  - ms per step to render both cameras with the default mujoco.Renderer on the same scene built
    with MuJoCo's default visual settings (one Renderer, two update_scene + render per step, as a
    naive loop would);
  - the same Renderer on the tuned model (small offscreen buffer, no multisampling, no shadows,
    coarser tessellation), to separate the settings' share from the frame path's;
  - ms per step with FrameRenderer (one GL context, both cameras into one small offscreen strip,
    one readPixels into a reused buffer);
  - control steps per second of the env: expert collection with both cameras rendered, the same
    without rendering (what the expert-only loop runs), and with ground-truth labels as well.
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402

from palm.sim import CAMERAS, FruitTableEnv, ScriptedExpert  # noqa: E402
from palm.sim.scene import build_mjcf  # noqa: E402


def _time(fn, n: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def rollout_rate(env: FruitTableEnv, steps: int, labels: bool = False, seed: int = 0) -> float:
    """Control steps per second of expert roll-outs (resetting when an episode ends)."""
    env.reset(seed=seed)
    expert = ScriptedExpert(env, seed)
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, term, trunc, _ = env.step(expert.act())
        if labels:
            env.ground_truth()
        if term or trunc:
            seed += 1
            env.reset(seed=seed)
            expert.reset(seed)
    return steps / (time.perf_counter() - t0)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--size", type=int, default=128, help="camera size in pixels (square)")
    p.add_argument("--steps", type=int, default=60, help="steps per measurement")
    args = p.parse_args(argv)

    env = FruitTableEnv(image_size=args.size, render_images=True)
    env.reset(seed=0)
    print(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}  size={args.size}x{args.size}  cameras={CAMERAS}")

    # The baseline: the same scene with MuJoCo's default visual settings and mujoco.Renderer.
    naive_model = mujoco.MjModel.from_xml_string(build_mjcf(args.size, fast_visual=False))
    naive_data = mujoco.MjData(naive_model)
    naive_data.qpos[:] = env.data.qpos
    naive_model.body_pos[:] = env.model.body_pos
    mujoco.mj_forward(naive_model, naive_data)
    default = mujoco.Renderer(naive_model, args.size, args.size)

    def default_both():
        for cam in CAMERAS:
            default.update_scene(naive_data, camera=cam)
            default.render()

    n = max(5, args.steps // 4)
    t_default = _time(default_both, n)
    default.close()
    # The same Renderer on the tuned model: how much comes from the visual settings alone.
    tuned = mujoco.Renderer(env.model, args.size, args.size)

    def tuned_both():
        for cam in CAMERAS:
            tuned.update_scene(env.data, camera=cam)
            tuned.render()

    t_tuned = _time(tuned_both, args.steps)
    tuned.close()
    t_fast = _time(lambda: env.renderer.rgb(env.data), args.steps)
    t_seg = _time(lambda: env.renderer.segmentation(env.data), args.steps)
    print(f"default mujoco.Renderer, both cameras  : {1000 * t_default:7.2f} ms/step  "
          f"({1 / t_default:6.1f} steps/s of frames)")
    print(f"mujoco.Renderer on the tuned model     : {1000 * t_tuned:7.2f} ms/step  ({1 / t_tuned:6.1f} steps/s)")
    print(f"FrameRenderer, both cameras           : {1000 * t_fast:7.2f} ms/step  ({1 / t_fast:6.1f} steps/s)"
          f"  speed-up x{t_default / t_fast:.1f}")
    print(f"FrameRenderer segmentation, both      : {1000 * t_seg:7.2f} ms/step")

    rate_render = rollout_rate(env, args.steps * 3)
    env_blind = FruitTableEnv(image_size=args.size, render_images=False)
    rate_blind = rollout_rate(env_blind, args.steps * 3)
    rate_labels = rollout_rate(env, args.steps, labels=True)
    print(f"expert collection, both cameras       : {rate_render:7.1f} control steps/s (target >= 15)")
    print(f"expert without rendering              : {rate_blind:7.1f} control steps/s")
    print(f"expert + cameras + ground_truth()     : {rate_labels:7.1f} control steps/s")
    env.close()
    env_blind.close()


if __name__ == "__main__":
    main()
