"""CALVIN adapter: a PALM policy server behind CALVIN's evaluation interface.

`PalmCalvinModel` is a `CalvinBaseModel` as `calvin_agent/evaluation/evaluate_policy.py` expects
it: `reset()` before each subtask, `step(obs, goal) -> action` each env step. Per step it maps

- `obs["rgb_obs"]["rgb_static"]` (200x200) -> the server's `base` camera, `obs["rgb_obs"]
  ["rgb_gripper"]` (84x84) -> `wrist`, resized to the advertised size;
- `obs["robot_obs"]` (15,) = tcp pos (3), tcp orn Euler XYZ (3), gripper opening width,
  7 joint angles, gripper action (1 open / -1 closed) -> state (7,): pose, gripper {0 open, 1 closed};
- the language goal (the annotation string evaluate_policy passes) -> the episode's instruction;

and plays the returned chunk (3 actions) back, one per step, as CALVIN's relative action: position
delta / max_rel_pos (0.02 m), Euler delta / max_rel_orn (0.05 rad), clipped to [-1, 1], gripper
1 open / -1 close. `action_mode="absolute"` returns CALVIN's absolute form ((x,y,z), (r,p,y), g).

The chain protocol (`run_chain`, then `palm_client.chain`'s `chain_table` and `format_chain_table`): each of the 1,000
evaluation sequences is 5 instructions in a row from one initial state; a sequence scores the
number of instructions completed before the first failure; the table reports the share of
sequences with at least 1..5 completed and the average length (Avg. Len.), as Table 1 of the paper.

With CALVIN installed (calvin_agent, calvin_env and the task D validation data), run the official
sequences against a server with `python -m palm_client.harness.calvin_adapter --server URL
--dataset-path task_D_D` (see --help); or hand `PalmCalvinModel(...)` to CALVIN's own
`evaluate_policy(model, env, ...)` in place of its `CustomModel`.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from palm_client import ChunkExecutor
from palm_client.chain import chain_table, format_chain_table
from palm_client.codec import resize_image
from palm_client.contract import GRIPPER_INDEX, gripper_closed

CALVIN_CAMERAS = {"base": "rgb_static", "wrist": "rgb_gripper"}
MAX_REL_POS = 0.02  # calvin_env Robot defaults: a relative action of 1 moves 2 cm ...
MAX_REL_ORN = 0.05  # ... or 0.05 rad
EP_LEN = 360  # evaluate_policy's step budget per subtask
CHAIN_LEN = 5
NUM_SEQUENCES = 1000

# ------------------------------------------------------------------------------------------------
# Mapping
# ------------------------------------------------------------------------------------------------


def goal_text(goal: Any) -> str:
    """The instruction from evaluate_policy's goal: the annotation string (or a dict holding it)."""
    if isinstance(goal, str):
        return goal
    if isinstance(goal, dict):
        for key in ("lang_text", "lang", "language", "instruction"):
            if isinstance(goal.get(key), str):
                return goal[key]
    raise TypeError(f"goal: expected the language annotation string (or a dict with a 'lang' string), got "
                    f"{type(goal).__name__}; PALM embeds the text itself, precomputed embeddings are not used")


def calvin_state(robot_obs: np.ndarray) -> np.ndarray:
    robot_obs = np.asarray(robot_obs, np.float64)
    if robot_obs.shape != (15,):
        raise ValueError(f"obs['robot_obs']: expected shape (15,) (Euler observations), got {robot_obs.shape}")
    closed = 1.0 if robot_obs[14] < 0 else 0.0  # gripper_action: 1 open, -1 closed
    return np.concatenate([robot_obs[:6], [closed]]).astype(np.float32)


def calvin_images(obs: dict, sizes: dict[str, int], keys: dict[str, str]) -> dict[str, np.ndarray]:
    rgb = obs["rgb_obs"]
    out = {}
    for name, size in sizes.items():
        key = keys.get(name)
        if key is None or key not in rgb:
            raise KeyError(f"obs['rgb_obs']: no image for server camera {name!r} (mapped to {key!r}); "
                           f"have {sorted(rgb)}")
        img = np.asarray(rgb[key])
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"obs['rgb_obs'][{key!r}]: expected (H, W, 3) uint8, got {img.shape} {img.dtype}")
        out[name] = resize_image(img, size, size)
    return out


def to_calvin_action(action: np.ndarray, robot_obs: np.ndarray, mode: str = "relative",
                     max_rel_pos: float = MAX_REL_POS, max_rel_orn: float = MAX_REL_ORN):
    """PALM action (7,) -> CALVIN action: relative (7,) in [-1, 1], or absolute (pos, orn, gripper)."""
    action = np.asarray(action, np.float64)
    if action.shape != (7,):
        raise ValueError(f"action: expected shape (7,), got {action.shape}")
    gripper = -1 if gripper_closed(action[GRIPPER_INDEX]) else 1
    if mode == "relative":
        rel = np.concatenate([np.clip(action[:3] / max_rel_pos, -1, 1), np.clip(action[3:6] / max_rel_orn, -1, 1)])
        return np.concatenate([rel, [gripper]])
    if mode == "absolute":
        robot_obs = np.asarray(robot_obs, np.float64)
        return (robot_obs[:3] + action[:3], robot_obs[3:6] + action[3:6], gripper)
    raise ValueError(f"action_mode: expected 'relative' or 'absolute', got {mode!r}")


# ------------------------------------------------------------------------------------------------
# The model object
# ------------------------------------------------------------------------------------------------


class PalmCalvinModel:
    """CalvinBaseModel over a palm_client PolicyClient (one server episode per subtask rollout).

    client: a connected `palm_client.PolicyClient`. camera_keys: server camera -> rgb_obs key.
    action_mode: "relative" (CALVIN's default, what evaluate_policy's env expects) or "absolute".
    seed: base of the per-episode noise seeds (episode k gets seed + k).
    """

    def __init__(self, client: Any, camera_keys: dict[str, str] | None = None, action_mode: str = "relative",
                 max_rel_pos: float = MAX_REL_POS, max_rel_orn: float = MAX_REL_ORN, seed: int = 0):
        self.client = client
        self.keys = dict(camera_keys or CALVIN_CAMERAS)
        self.sizes = {}
        for cam in client.metadata["cameras"]:
            self.sizes[cam["name"]] = int(cam["height"])
        missing = set(self.sizes) - set(self.keys)
        if missing:
            raise ValueError(f"camera_keys: no rgb_obs key for server camera(s) {sorted(missing)}")
        to_calvin_action(np.zeros(7), np.zeros(15), action_mode)  # validate the mode early
        self.action_mode = action_mode
        self.max_rel_pos, self.max_rel_orn = max_rel_pos, max_rel_orn
        self.seed = seed
        self.episodes = 0
        self._ep = None
        self._text: str | None = None
        self._executor = None

    def reset(self) -> None:
        """Called by evaluate_policy before each subtask: end the server episode, drop the chunk."""
        self._end()

    @property
    def last_result(self):
        """The latest ActResult (progress, subtask index), for inspection."""
        return None if self._executor is None else self._executor.last

    def _end(self) -> None:
        if self._ep is not None:
            self._ep.end()
            self._ep = None
            self._executor = None

    def step(self, obs: dict, goal: Any):
        text = goal_text(goal)
        if self._ep is None or text != self._text:
            self._end()
            self._ep = self.client.reset(text, seed=self.seed + self.episodes)
            self.episodes += 1
            self._text = text
            self._executor = ChunkExecutor(self._ep, replan="chunk")
        robot_obs = obs["robot_obs"]
        action = self._executor.step(calvin_images(obs, self.sizes, self.keys), calvin_state(robot_obs))
        return to_calvin_action(action, robot_obs, self.action_mode, self.max_rel_pos, self.max_rel_orn)

    def close(self) -> None:
        self._end()


# ------------------------------------------------------------------------------------------------
# The chain protocol
# ------------------------------------------------------------------------------------------------


def run_chain(subtasks: Sequence[str], rollout: Callable[[str], bool]) -> int:
    """Roll out the subtasks in order from one initial state; the score is how many succeed
    before the first failure (CALVIN's evaluate_sequence)."""
    done = 0
    for subtask in subtasks:
        if not rollout(subtask):
            break
        done += 1
    return done


# ------------------------------------------------------------------------------------------------
# CALVIN's own evaluation loop, on the adapter (needs calvin_agent + calvin_env)
# ------------------------------------------------------------------------------------------------


def calvin_rollout(env, model, task_oracle, subtask: str, lang: str, ep_len: int = EP_LEN) -> bool:
    """One subtask as evaluate_policy's rollout does it: reset the model, step up to ep_len times,
    success when the task oracle sees the subtask done between the start and the current info."""
    obs = env.get_obs()
    model.reset()
    start_info = env.get_info()
    for _ in range(ep_len):
        obs, _, _, info = env.step(model.step(obs, lang))
        if task_oracle.get_task_info_for_set(start_info, info, {subtask}):
            return True
    return False


def evaluate_calvin(model, env, num_sequences: int = NUM_SEQUENCES, ep_len: int = EP_LEN,
                    log: Callable[[str], None] = print) -> dict:
    """The official multistep evaluation: CALVIN's 1,000 (initial state, 5 subtasks) sequences."""
    from pathlib import Path

    import calvin_agent
    import hydra
    from calvin_agent.evaluation.multistep_sequences import get_sequences
    from calvin_agent.evaluation.utils import get_env_state_for_initial_condition
    from omegaconf import OmegaConf

    conf_dir = Path(calvin_agent.__file__).absolute().parents[1] / "conf"
    task_oracle = hydra.utils.instantiate(OmegaConf.load(conf_dir / "callbacks/rollout/tasks/new_playtable_tasks.yaml"))
    annotations = OmegaConf.load(conf_dir / "annotations/new_playtable_validation.yaml")
    lengths = []
    for i, (initial_state, sequence) in enumerate(get_sequences(num_sequences)):
        robot_obs, scene_obs = get_env_state_for_initial_condition(initial_state)
        env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        lengths.append(run_chain(sequence, lambda s: calvin_rollout(env, model, task_oracle, s, annotations[s][0], ep_len)))
        stats = chain_table(lengths, CHAIN_LEN)
        log(f"[{i + 1}/{num_sequences}] " + " ".join(f"{k}/5: {100 * r:.1f}%" for k, r in stats["in_a_row"].items())
            + f" | Avg. Len. {stats['avg_len']:.2f}")
    return chain_table(lengths, CHAIN_LEN)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m palm_client.harness.calvin_adapter",
                                formatter_class=argparse.RawDescriptionHelpFormatter, description=__doc__)
    p.add_argument("--server", required=True, help="policy server URL: grpc://HOST:PORT or zmq://HOST:PORT, or replicas grpc://H1:P1,H2:P2 "
                   "(the pool, README \"Scaling out\")")
    p.add_argument("--dataset-path", required=True, help="CALVIN dataset root (its validation/ folder holds the scene config)")
    p.add_argument("--num-sequences", type=int, default=NUM_SEQUENCES, help=f"evaluation chains (default {NUM_SEQUENCES})")
    p.add_argument("--ep-len", type=int, default=EP_LEN, help=f"steps per subtask (default {EP_LEN})")
    p.add_argument("--action-mode", default="relative", choices=["relative", "absolute"])
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    try:
        from pathlib import Path

        from calvin_env.envs.play_table_env import get_env
    except ImportError as e:
        raise SystemExit("calvin_adapter: CALVIN is not installed (calvin_env, calvin_agent from the CALVIN "
                         "repository); the adapter itself needs only palm_client") from e
    from palm_client import PolicyClient

    client = PolicyClient.connect(args.server)
    model = PalmCalvinModel(client, action_mode=args.action_mode, seed=args.seed)
    env = get_env(Path(args.dataset_path) / "validation", show_gui=False)
    try:
        stats = evaluate_calvin(model, env, args.num_sequences, args.ep_len)
    finally:
        model.close()
        client.close()
    print(format_chain_table(stats, name="PALM (this server)", unit="chains"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
