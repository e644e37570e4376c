"""The CALVIN adapter: the mapping on CALVIN-shaped observations, the model object against a real
palm-serve, and the chain protocol on the fruit table's own chains (a CALVIN-style env wrapper
around palm.sim, with CALVIN's rollout loop)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from palm_client import PolicyClient
from palm_client.chain import chain_table, format_chain_table
from palm_client.harness.calvin_adapter import (CHAIN_LEN, PalmCalvinModel, calvin_images, calvin_rollout,
                                                calvin_state, goal_text, run_chain, to_calvin_action)

REL_POS, REL_ORN = 0.05, 0.25  # the fruit table's per-step limits play CALVIN's max_rel_pos / max_rel_orn


def calvin_obs(rng=None, gripper_action=1.0):
    rng = rng or np.random.default_rng(0)
    robot_obs = np.concatenate([[0.1, -0.2, 0.5], [3.1, -0.05, 1.5], [0.08], rng.normal(size=7), [gripper_action]])
    return {"rgb_obs": {"rgb_static": rng.integers(0, 255, (200, 200, 3), dtype=np.uint8),
                        "rgb_gripper": rng.integers(0, 255, (84, 84, 3), dtype=np.uint8)},
            "depth_obs": {"depth_static": np.zeros((200, 200), np.float32)},
            "robot_obs": robot_obs, "scene_obs": np.zeros(24)}


# ------------------------------------------------------------------------------------------------
# Mapping
# ------------------------------------------------------------------------------------------------


def test_observation_mapping_on_calvin_shapes():
    obs = calvin_obs(gripper_action=-1.0)
    imgs = calvin_images(obs, {"base": 128, "wrist": 128}, {"base": "rgb_static", "wrist": "rgb_gripper"})
    assert {k: v.shape for k, v in imgs.items()} == {"base": (128, 128, 3), "wrist": (128, 128, 3)}
    np.testing.assert_array_equal(imgs["base"], cv2.resize(obs["rgb_obs"]["rgb_static"], (128, 128),
                                                           interpolation=cv2.INTER_AREA))
    s = calvin_state(obs["robot_obs"])
    assert s.dtype == np.float32 and s.shape == (7,)
    np.testing.assert_allclose(s[:6], obs["robot_obs"][:6], rtol=1e-6)
    assert s[6] == 1.0  # gripper_action -1 = closed
    assert calvin_state(calvin_obs(gripper_action=1.0)["robot_obs"])[6] == 0.0
    with pytest.raises(ValueError, match=r"robot_obs'\]: expected shape \(15,\)"):
        calvin_state(np.zeros(16))  # quaternion observations are not CALVIN's evaluation setting
    with pytest.raises(KeyError, match="wrist"):
        calvin_images({"rgb_obs": {"rgb_static": obs["rgb_obs"]["rgb_static"]}}, {"base": 128, "wrist": 128},
                      {"base": "rgb_static", "wrist": "rgb_gripper"})


def test_action_mapping_relative_and_absolute():
    robot_obs = calvin_obs()["robot_obs"]
    rel = to_calvin_action(np.array([0.01, -0.03, 0.0, 0.025, 0.0, -0.2, 0.8]), robot_obs)
    np.testing.assert_allclose(rel, [0.5, -1.0, 0.0, 0.5, 0.0, -1.0, -1])  # / 0.02 m, / 0.05 rad, clipped
    assert to_calvin_action(np.array([0, 0, 0, 0, 0, 0, 0.1]), robot_obs)[6] == 1  # open
    pos, orn, g = to_calvin_action(np.array([0.01, 0, 0, 0, 0, 0.1, 0.0]), robot_obs, mode="absolute")
    np.testing.assert_allclose(pos, robot_obs[:3] + [0.01, 0, 0])
    np.testing.assert_allclose(orn, robot_obs[3:6] + [0, 0, 0.1])
    assert g == 1
    with pytest.raises(ValueError, match="action_mode"):
        to_calvin_action(np.zeros(7), robot_obs, mode="joint")


def test_goal_forms():
    assert goal_text("open the drawer") == "open the drawer"
    assert goal_text({"lang": "push the blue block left"}) == "push the blue block left"
    with pytest.raises(TypeError, match="language annotation string"):
        goal_text(np.zeros(384))


def test_chain_table_of_calvin_chains():
    stats = chain_table([5, 0, 2, 3, 5, 1], CHAIN_LEN)
    np.testing.assert_allclose(list(stats["in_a_row"].values()), [5 / 6, 4 / 6, 3 / 6, 2 / 6, 2 / 6])
    assert stats["avg_len"] == pytest.approx(16 / 6) and stats["all_done"] == pytest.approx(2 / 6)
    table = format_chain_table(stats, unit="chains")
    assert "Avg. Len." in table and "83.3%" in table and "2.67" in table and "6 chains" in table
    with pytest.raises(ValueError, match=r"completed: expected values in \[0, 5\]"):
        chain_table([6], CHAIN_LEN)
    attempted = []
    assert run_chain(["a", "b", "c", "d", "e"], lambda s: attempted.append(s) or s != "c") == 2
    assert attempted == ["a", "b", "c"]  # nothing after the first failure


# ------------------------------------------------------------------------------------------------
# The fruit table behind CALVIN's env interface
# ------------------------------------------------------------------------------------------------


class FruitTableCalvinEnv:
    """palm.sim's FruitTableEnv with CALVIN's env surface: get_obs(), get_info(), step(rel action)
    -> (obs, reward, done, info); observations shaped as CALVIN's (200x200 static, 84x84 gripper,
    15-D robot_obs with gripper_action +1 open / -1 closed)."""

    def __init__(self, seed: int):
        from palm.sim.env import FruitTableEnv

        self.env = FruitTableEnv(image_size=128, max_steps=10_000)
        self.env.reset(seed=seed)
        self.subtasks = self.env.variant.subtask_instructions

    def get_obs(self):
        e = self.env
        imgs = e.images()
        pos, rpy = e.tcp_pose()
        grip = -1.0 if e.gripper_closed else 1.0
        robot_obs = np.concatenate([pos, rpy, [0.0], np.zeros(7), [grip]])
        return {"rgb_obs": {"rgb_static": cv2.resize(imgs["base"], (200, 200)),
                            "rgb_gripper": cv2.resize(imgs["wrist"], (84, 84))},
                "robot_obs": robot_obs}

    def get_info(self):
        return {"subtasks_completed": self.env.subtask_index}

    def step(self, rel_action):
        rel = np.asarray(rel_action, np.float64)
        assert rel.shape == (7,) and np.all(np.abs(rel[:6]) <= 1) and rel[6] in (-1, 1), rel
        delta = np.concatenate([rel[:3] * REL_POS, rel[3:6] * REL_ORN, [1.0 if rel[6] < 0 else 0.0]])
        _, _, _, _, info = self.env.step(delta)
        return self.get_obs(), 0.0, False, self.get_info()


class FruitTableOracle:
    """CALVIN's task-oracle call: which of the asked subtasks got done between two infos."""

    def __init__(self, subtasks):
        self.index = {s: i for i, s in enumerate(subtasks)}

    def get_task_info_for_set(self, start_info, current_info, tasks):
        return {t for t in tasks if start_info["subtasks_completed"] <= self.index[t] < current_info["subtasks_completed"]}


class ExpertCalvinModel:
    """The sim's scripted expert behind CALVIN's model interface (reset, step(obs, goal))."""

    def __init__(self, env: FruitTableCalvinEnv, stall_on: str | None = None):
        from palm.sim.expert import ScriptedExpert

        self.expert = ScriptedExpert(env.env, seed=0)
        self.stall_on = stall_on
        self.resets = 0

    def reset(self):
        self.resets += 1

    def step(self, obs, goal):
        if goal == self.stall_on:  # a policy that never solves this one
            return to_calvin_action(np.zeros(7), obs["robot_obs"], max_rel_pos=REL_POS, max_rel_orn=REL_ORN)
        return to_calvin_action(self.expert.act(), obs["robot_obs"], max_rel_pos=REL_POS, max_rel_orn=REL_ORN)


def test_chain_protocol_on_fruit_table_chains():
    """Five instructions in a row from one initial state, through CALVIN's rollout loop: the expert
    completes all five; a policy that stalls on the third scores 2 and the rest is never tried."""
    lengths = []
    for stall in (None, 2):
        env = FruitTableCalvinEnv(seed=1)
        chain = env.subtasks[:5]
        model = ExpertCalvinModel(env, stall_on=None if stall is None else chain[stall])
        oracle = FruitTableOracle(env.subtasks)
        n = run_chain(chain, lambda s: calvin_rollout(env, model, oracle, s, s, ep_len=120))
        lengths.append(n)
        assert model.resets == (5 if stall is None else 3)  # reset before each subtask tried
        env.env.close()
    assert lengths == [5, 2]
    stats = chain_table(lengths, CHAIN_LEN)
    assert list(stats["in_a_row"].values()) == [1.0, 1.0, 0.5, 0.5, 0.5] and stats["avg_len"] == 3.5


def test_palm_model_over_a_real_server_in_calvins_rollout(palm_serve):
    client = PolicyClient.connect(palm_serve["zmq"])
    model = PalmCalvinModel(client, max_rel_pos=REL_POS, max_rel_orn=REL_ORN, seed=7)
    env = FruitTableCalvinEnv(seed=2)
    oracle = FruitTableOracle(env.subtasks)
    actions = []
    orig_step = env.step

    def recording_step(a):
        actions.append(np.asarray(a))
        return orig_step(a)

    env.step = recording_step
    n = run_chain(env.subtasks[:5], lambda s: calvin_rollout(env, model, oracle, s, s, ep_len=7))
    assert n == 0  # random weights do not pick up a fruit in 7 steps
    assert len(actions) == 7 and model.episodes == 1
    assert model.last_result.seq == 2  # 7 steps = 3 Acts (chunks of 3)
    model.reset()  # what CALVIN calls before the next subtask: the server episode is ended
    assert model.last_result is None
    acts = np.stack(actions)
    assert np.all(np.abs(acts[:, :6]) <= 1) and set(acts[:, 6]) <= {-1.0, 1.0}
    # The next instruction opens a new server episode.
    a = model.step(env.get_obs(), "pick up the grape")
    assert model.episodes == 2 and model.last_result.subtask_count >= 1 and a.shape == (7,)
    model.close()
    client.close()
    env.env.close()
