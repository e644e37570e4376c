"""The gymnasium env: registration, seeded reset, step, render, limits, determinism, no torch."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import palm.sim
from palm.sim import PAPER_INSTRUCTION, PAPER_VARIANT, ScriptedExpert, TaskVariant, sample_variant
from palm.sim.env import MAX_DELTA_POS, WORKSPACE_HIGH
from palm.sim.scene import JOINT_LIMITS


def test_gymnasium_make_reset_step_render():
    env = gym.make(palm.sim.ENV_ID, image_size=64)
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["images"]["base"].shape == (64, 64, 3) and obs["images"]["wrist"].dtype == np.uint8
    assert obs["state"].shape == (7,) and obs["joints"].shape == (6,)
    assert info["subtask_count"] == 6 and info["instruction"] == PAPER_INSTRUCTION
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert env.observation_space.contains(obs)
    frame = env.render()
    assert frame.shape == (64, 128, 3)
    env.close()


def test_gymnasium_env_checker_passes():
    from gymnasium.utils.env_checker import check_env

    env = gym.make(palm.sim.ENV_ID, image_size=32).unwrapped  # made: it has a spec
    check_env(env)
    env.close()


def test_paper_variant_and_sampled_variants():
    assert PAPER_VARIANT.subtask_instructions == [
        "pick up the pineapple", "place the pineapple on the white plate", "pick up the grape",
        "place the grape in the white bowl", "pick up the orange", "place the orange in the blue bowl"]
    v = sample_variant(3, n_objects=2)
    assert len(v.subtasks) == 4 and v == sample_variant(3, n_objects=2)
    assert v.instruction.startswith("Put the ") and " and the " in v.instruction
    sizes = {len(sample_variant(s).assignment) for s in range(30)}
    assert sizes == {1, 2, 3}
    with pytest.raises(ValueError, match="assignment container"):
        TaskVariant.from_assignment([("grape", "green_bowl")])
    with pytest.raises(ValueError, match="distinct"):
        TaskVariant.from_assignment([("grape", "blue_bowl"), ("orange", "blue_bowl")])


def test_actions_are_clipped_and_the_tool_stays_in_the_workspace(env):
    env.reset(seed=0)
    z0 = env.state()[2]
    env.step(np.array([0, 0, 1.0, 0, 0, 0, 0]))  # asks for 1 m up in one step
    assert env.state()[2] - z0 <= MAX_DELTA_POS + 0.005
    for _ in range(15):
        env.step(np.array([0, 0, 1.0, 0, 0, 0, 0]))
    assert env.target_pos[2] <= WORKSPACE_HIGH[2] + 1e-9
    with pytest.raises(ValueError, match="action"):
        env.step(np.zeros(6))
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([np.nan] * 7))


def test_joints_stay_within_the_xarm6_limits_over_an_expert_episode(env):
    env.reset(seed=8)
    expert = ScriptedExpert(env, 8)
    q = []
    while env.subtask is not None and env.step_count < 300:
        env.step(expert.act())
        q.append(env.joints())
    q = np.array(q)
    assert (q >= JOINT_LIMITS[:, 0] - 1e-3).all() and (q <= JOINT_LIMITS[:, 1] + 1e-3).all()


def test_same_seed_same_episode_and_another_seed_another(render_env):
    def rollout(seed, steps=25):
        render_env.reset(seed=seed)
        expert = ScriptedExpert(render_env, seed)
        states, images = [], []
        for _ in range(steps):
            obs, *_ = render_env.step(expert.act())
            states.append(obs["state"])
            images.append(obs["images"]["base"])
        return np.array(states), np.array(images), render_env.data.qpos.copy()

    s1, i1, q1 = rollout(4)
    s2, i2, q2 = rollout(4)
    s3, _, _ = rollout(5)
    assert np.array_equal(s1, s2) and np.array_equal(i1, i2) and np.array_equal(q1, q2)
    assert not np.allclose(s1, s3)


def test_a_fresh_env_replays_the_same_episode(env):
    def states(e, seed=6, steps=30):
        e.reset(seed=seed)
        expert = ScriptedExpert(e, seed)
        return np.array([e.step(expert.act())[0]["state"] for _ in range(steps)])

    other = palm.sim.FruitTableEnv(image_size=32, render_images=False)
    assert np.array_equal(states(env), states(other))


def test_the_sim_and_the_sim_loop_never_import_torch():
    code = ("import sys, palm.sim, palm.sim.record, palm.eval.sim_cli; "
            "from palm.sim import FruitTableEnv; FruitTableEnv(image_size=32, render_images=False); "
            "assert 'torch' not in sys.modules, 'torch imported'")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def test_reset_layouts_are_seeded_and_never_overlap(env):
    from palm.sim.scene import CONTAINERS, FRUITS

    names = [c.name for c in CONTAINERS] + [f.name for f in FRUITS]
    radius = {c.name: c.footprint for c in CONTAINERS} | {f.name: f.footprint for f in FRUITS}
    layouts = []
    for seed in range(12):
        env.reset(seed=seed)
        xy = {n: env.body_pose(n)[0][:2] for n in names}
        layouts.append(np.array([xy[n] for n in names]))
        for i, a in enumerate(names):
            for b in names[i + 1:]:
                assert np.linalg.norm(xy[a] - xy[b]) > radius[a] + radius[b], (seed, a, b)
    env.reset(seed=3)
    assert np.array_equal(np.array([env.body_pose(n)[0][:2] for n in names]), layouts[3])
    assert len({tuple(np.round(l.ravel(), 3)) for l in layouts}) == 12
