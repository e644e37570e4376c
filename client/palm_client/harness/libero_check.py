"""Checks that the LIBERO harness is faithful (run inside the LIBERO environment).

    python -m palm_client.harness.libero_check --replay results.json [--task 0]

1. The official init states reproduce exactly: after `env.set_init_state(s)` the flattened MuJoCo
   state equals `s` bit for bit, and setting the same state again, after the env was driven
   elsewhere, gives identical observations (images included).
2. Replay: the LIBERO actions a `palm-libero --record --out results.json` run sent are replayed
   directly on a fresh env (same init state, same 10 no-op steps, `env.step` only): the
   end-effector trajectory must equal the one recorded through the harness.
3. Timing: env construction, env.step (with the two 128x128 cameras rendered), episode estimate.

Prints one JSON object; exits 1 when a check fails.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from palm_client.harness.libero_harness import MAX_STEPS, WAIT_STEPS, load_suite, make_env
from palm_client.harness.libero_mapping import NOOP_ACTION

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


def replay(env, init_state: np.ndarray, actions: list[list[float]], wait_steps: int) -> tuple[np.ndarray, float]:
    env.reset()
    env.set_init_state(init_state)
    for _ in range(wait_steps):
        env.step(NOOP_ACTION.tolist())
    eef = []
    t = time.perf_counter()
    for a in actions:
        obs, _, _, _ = env.step(list(a))
        eef.append(np.asarray(obs["robot0_eef_pos"]))
    step_ms = 1000.0 * (time.perf_counter() - t) / max(len(actions), 1)
    return np.asarray(eef), step_ms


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
    eef, step_ms = replay(env, init_states[init_id], episode["actions"], rec.get("wait_steps", WAIT_STEPS))
    recorded = np.asarray(episode["eef"])
    result["replay"] = {"steps": len(eef), "max_abs_diff": float(np.abs(eef - recorded).max()) if len(eef) else 0.0,
                        "identical": bool(np.array_equal(eef, recorded))}
    result["timing"] = {"env_step_ms": step_ms,
                        "episode_estimate_s": (MAX_STEPS + WAIT_STEPS) * step_ms / 1000.0}
    env.close()
    print(json.dumps(result))
    ok = result["init_states"]["exact"] and result["init_states"]["repeatable"] and result["replay"]["identical"]
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
