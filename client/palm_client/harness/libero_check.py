"""Checks that the LIBERO harness is faithful (run inside the LIBERO environment).

    python -m palm_client.harness.libero_check --replay results.json [--task 0]

1. The official init states reproduce exactly: after `env.set_init_state(s)` the flattened MuJoCo
   state equals `s` bit for bit, and setting the same state again, after the env was driven
   elsewhere, gives identical observations (images included).
2. Replay: the LIBERO actions a `palm-libero --record --out results.json` run sent are replayed
   directly on a fresh env (same init state, same 10 no-op steps, `env.step` only): the
   end-effector trajectory must equal the one recorded through the harness, and the images the
   harness sent at each Act must equal the direct env's, pixel for pixel.
3. Directions: a +x, +z, +roll, +yaw command moves the end effector that way (signs and frames
   of the action mapping).
4. Timing: env construction, env.step (with the two 128x128 cameras rendered), episode estimate.

Prints one JSON object; exits 1 when a check fails.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np

from palm_client.harness.libero_harness import MAX_STEPS, WAIT_STEPS, image_digest, load_suite, make_env
from palm_client.harness.libero_mapping import LIBERO_CAMERAS, NOOP_ACTION, upright

OBS_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "agentview_image", "robot0_eye_in_hand_image")


def check_init_states(env, init_states: np.ndarray, ids: list[int]) -> dict:
    out = {"exact": True, "repeatable": True, "checked": ids}
    rng = np.random.default_rng(0)
    for i in ids:
        env.reset()
        first = env.set_init_state(init_states[i])
        if not np.array_equal(env.get_sim_state(), init_states[i]):
            out["exact"] = False
        for _ in range(5):  # drive the env somewhere else, then come back
            env.step(rng.uniform(-1, 1, 7).tolist())
        env.reset()
        again = env.set_init_state(init_states[i])
        for k in OBS_KEYS:
            if not np.array_equal(np.asarray(first[k]), np.asarray(again[k])):
                out["repeatable"] = False
                out.setdefault("differs", []).append(f"init {i}: {k}")
    return out


def check_directions(env, init_state: np.ndarray, steps: int = 6) -> dict:
    """Each PALM delta moves LIBERO's end effector the way it says: a +z, +yaw, +roll command
    changes that coordinate of the state (as the harness maps it) with the right sign, and more
    than any other coordinate of the same kind. (LIBERO's OSC moves only part of the way to each
    step's goal, so the size is a fraction of the command; the mapping is what is checked.)"""
    from palm_client.harness.libero_harness import controller_output_max
    from palm_client.harness.libero_mapping import LiberoMapping

    mapping = LiberoMapping({"base": 0}, output_max=controller_output_max(env))
    out = {}
    for name, axis in (("dx", 0), ("dz", 2), ("droll", 3), ("dyaw", 5)):
        env.reset()
        obs = env.set_init_state(init_state)
        for _ in range(WAIT_STEPS):  # as the protocol: let the scene settle first
            obs, _, _, _ = env.step(NOOP_ACTION.tolist())
        mapping.reset()
        s0 = mapping.state(obs)
        action = np.zeros(7)
        action[axis] = 0.01 if axis < 3 else 0.05
        for _ in range(steps):
            obs, _, _, _ = env.step(mapping.to_libero(action, obs).tolist())
        d = (mapping.state(obs) - s0)[:6].astype(np.float64)
        d[3:] = (d[3:] + np.pi) % (2 * np.pi) - np.pi
        group = slice(0, 3) if axis < 3 else slice(3, 6)
        others = np.delete(np.abs(d[group]), axis % 3)
        out[name] = {"delta": d.round(5).tolist(), "ok": bool(d[axis] > 0 and d[axis] > 2 * others.max())}
    return out


def replay(env, init_state: np.ndarray, actions: list[list[float]], wait_steps: int,
           chunk: int) -> tuple[np.ndarray, list[dict[str, str]], float]:
    """The actions straight into env.step, cameras always on. Returns the eef trajectory, the
    digests of the images the policy would see at every chunk-th step (upright, as sent), and the
    mean step time."""
    env.reset()
    obs = env.set_init_state(init_state)
    for _ in range(wait_steps):
        obs, _, _, _ = env.step(NOOP_ACTION.tolist())
    eef, seen = [], []
    t = time.perf_counter()
    for i, a in enumerate(actions):
        if i % chunk == 0:
            seen.append({name: image_digest(upright(obs[key])) for name, key in LIBERO_CAMERAS.items()})
        obs, _, _, _ = env.step(list(a))
        eef.append(np.asarray(obs["robot0_eef_pos"]))
    step_ms = 1000.0 * (time.perf_counter() - t) / max(len(actions), 1)
    return np.asarray(eef), seen, step_ms


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m palm_client.harness.libero_check", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--replay", required=True, help="palm-libero --record --out JSON to replay")
    p.add_argument("--init-checks", default="0,1", help="init-state indices to check for exact reproduction")
    args = p.parse_args(argv)
    rec = json.load(open(args.replay))
    episode = rec["episodes"][0]
    task_id, init_id = episode["task_id"], episode["init_id"]
    suite = load_suite(rec.get("suite", "libero_10"))
    init_states = suite.get_task_init_states(task_id)
    t = time.perf_counter()
    env = make_env(suite, task_id)
    build_s = time.perf_counter() - t
    result = {"task_id": task_id, "init_id": init_id, "env_build_s": build_s}
    result["init_states"] = check_init_states(env, init_states, [int(i) for i in args.init_checks.split(",")])
    result["directions"] = check_directions(env, init_states[init_id])
    chunk = max(1, math.ceil(len(episode["actions"]) / max(len(episode["seen"]), 1)))
    eef, seen, step_ms = replay(env, init_states[init_id], episode["actions"], rec.get("wait_steps", WAIT_STEPS), chunk)
    recorded = np.asarray(episode["eef"])
    result["replay"] = {"steps": len(eef), "max_abs_diff": float(np.abs(eef - recorded).max()) if len(eef) else 0.0,
                        "identical": bool(np.array_equal(eef, recorded)),
                        # the pixels the harness sent are the env's own (upright), Act by Act
                        "acts": len(seen), "images_identical": seen == episode["seen"]}
    result["timing"] = {"env_step_ms": step_ms,
                        "episode_estimate_s": (MAX_STEPS + WAIT_STEPS) * step_ms / 1000.0}
    env.close()
    print(json.dumps(result))
    ok = (result["init_states"]["exact"] and result["init_states"]["repeatable"] and result["replay"]["identical"]
          and result["replay"]["images_identical"]
          and all(v["ok"] for v in result["directions"].values()))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
