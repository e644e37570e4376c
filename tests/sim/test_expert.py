"""The scripted expert through `palm-sim --policy expert` (no rendering: fast)."""

import pytest

from palm.eval import sim_cli


def test_expert_completes_all_six_subtasks_on_95_percent_of_20_seeds(capsys):
    summary = sim_cli.run(["--policy", "expert", "--episodes", "20", "--seed", "0"])
    out = capsys.readouterr().out
    assert "subtasks in a row" in out
    assert summary["episodes"] == 20
    assert summary["all_done"] >= 0.95, summary["episodes_detail"]
    for ep in summary["episodes_detail"]:
        assert ep["subtask_count"] == 6
        assert ep["steps"] < 250  # a few hundred control steps at most for six subtasks


def test_expert_solves_random_variants():
    summary = sim_cli.run(["--policy", "expert", "--episodes", "6", "--seed", "100", "--variant", "random",
                            "--quiet"])
    assert summary["all_done"] >= 5 / 6
    counts = {ep["subtask_count"] for ep in summary["episodes_detail"]}
    assert counts <= {2, 4, 6}


def test_expert_records_keyframes_inside_their_subtasks(env):
    from palm.sim import progress_labels, run_expert_episode

    indices = []
    res = run_expert_episode(env, seed=3, on_step=lambda obs, a, info: indices.append(info["subtask_index"]))
    assert res["success"]
    kinds = [(k["kind"], k["subtask"]) for k in res["keyframes"]]
    assert kinds == [("grasp_contact", 0), ("release", 1), ("grasp_contact", 2), ("release", 3),
                     ("grasp_contact", 4), ("release", 5)]
    # subtask being worked on at each observation t = the index before step t
    worked = [0] + indices[:-1]
    progress = progress_labels(worked, res["keyframes"])
    assert progress.min() >= 0 and progress.max() <= 1
    for s in range(6):
        p = progress[[i for i, w in enumerate(worked) if w == s]]
        assert p[0] == 0.0 and p[-1] == 1.0
        assert (p[1:] >= p[:-1]).all()  # monotone within a subtask
    kf = res["keyframes"][0]
    assert abs(progress[kf["step"]] - 0.6) < 1e-6  # the grasp-contact anchor


def test_progress_labels_from_anchors_with_a_retried_grasp():
    from palm.sim import progress_labels

    index = [0] * 11 + [1] * 5
    keyframes = [{"step": 2, "kind": "grasp_contact", "subtask": 0},  # a failed first attempt
                 {"step": 8, "kind": "grasp_contact", "subtask": 0},
                 {"step": 13, "kind": "release", "subtask": 1}]
    p = progress_labels(index, keyframes)
    assert p[0] == 0 and abs(p[8] - 0.6) < 1e-6 and p[10] == 1.0
    assert abs(p[4] - 0.6 * 4 / 8) < 1e-6  # linear between the anchors
    assert p[11] == 0 and abs(p[13] - 0.7) < 1e-6 and p[15] == 1.0


def test_progress_labels_of_a_miss_are_the_training_labels():
    """What palm-eval plots for the expert is what palm-collect trains on: a seen miss climbs to
    MISS_PROGRESS at its close and falls back to 0 at its retry."""
    import numpy as np

    from palm.data.labels import MISS_PROGRESS, stage_progress, subtask_anchors
    from palm.sim import progress_labels

    index = np.array([0] * 12 + [1] * 4)
    keyframes = [{"step": 1, "kind": "miss_start", "subtask": 0}, {"step": 3, "kind": "miss_close", "subtask": 0},
                 {"step": 5, "kind": "retry", "subtask": 0}, {"step": 9, "kind": "grasp_contact", "subtask": 0},
                 {"step": 14, "kind": "release", "subtask": 1}]
    p = progress_labels(index, keyframes)
    assert abs(p[3] - MISS_PROGRESS) < 1e-6 and p[5] == 0 and abs(p[9] - 0.6) < 1e-6 and p[11] == 1
    assert p[12] == 0 and abs(p[14] - 0.7) < 1e-6 and p[15] == 1
    _, trained = stage_progress(16, [11, 15], subtask_anchors(keyframes, [11, 15]), fallbacks=True)
    np.testing.assert_array_equal(p, trained)
    with pytest.raises(ValueError, match="subtask_index"):
        progress_labels([0, 0, 2, 2], keyframes)


def test_a_deliberate_miss_closes_beside_the_fruit_and_is_retried(env):
    import numpy as np

    from palm.sim import ScriptedExpert
    from palm.sim.expert import MISS_DISTANCE

    env.reset(seed=2)
    expert = ScriptedExpert(env, 2, miss_rate=1.0)
    done, info, gaps = False, {}, []
    while not done:
        before = len(expert.keyframes)
        action = expert.act()
        if any(k["kind"] == "miss_close" for k in expert.keyframes[before:]):  # where the hand closes
            fruit = env.body_pose(env.subtask.obj)[0]
            gaps.append(float(np.linalg.norm(env.target_pos[:2] - fruit[:2])))
        _, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    assert info["success"]
    kinds = [k["kind"] for k in expert.keyframes if k["kind"].startswith("miss") or k["kind"] == "retry"]
    assert kinds == ["miss_start", "miss_close", "miss_lift", "retry"] * 3  # every pick's first attempt misses
    assert len(gaps) == 3 and min(gaps) > MISS_DISTANCE[0] - 0.01


def test_misses_draw_from_their_own_stream(env):
    from palm.sim import ScriptedExpert

    # the episode's timing and speeds are the same with or without misses (its own random stream)
    params = []
    for rate in (0.0, 1.0):
        env.reset(seed=4)
        e = ScriptedExpert(env, 4, miss_rate=rate)
        for _ in range(3):
            env.step(e.act())
        params.append((e.speed, e.hover, e.close_wait, e.release_wait, tuple(e._offset), e._yaw_noise))
    assert params[0] == params[1]


def test_miss_rate_must_be_a_probability(env):
    import pytest

    from palm.sim import ScriptedExpert

    with pytest.raises(ValueError, match="miss_rate"):
        ScriptedExpert(env, 0, miss_rate=1.5)


def test_a_detour_drives_sideways_only_in_free_space_and_leaves_the_expert_unchanged(env):
    import numpy as np

    from palm.sim import ScriptedExpert
    from palm.sim.expert import DETOUR_PHASES, DETOUR_STEPS, Detours

    env.reset(seed=2)
    expert = ScriptedExpert(env, 2)
    detours = Detours(expert, rate=1.0)  # a detour whenever one may start
    phases, sideways = [], 0
    for _ in range(120):
        action = expert.act()
        started = detours.left == 0 and expert.phase in DETOUR_PHASES
        executed = detours.executed(action)
        if started:
            assert DETOUR_STEPS[0] - 1 <= detours.left < DETOUR_STEPS[1]
        if not np.array_equal(executed, action):
            sideways += 1
            assert abs(np.linalg.norm(executed[:2]) - expert.speed) < 1e-6  # sideways at the expert's speed
            assert executed[2] == 0 and np.array_equal(executed[3:], action[3:])  # level; rotation, gripper: the expert
        phases.append(expert.phase)
        env.step(executed)
    assert sideways == detours.steps > 0 and "approach" in phases
    env.reset(seed=2)
    off = Detours(ScriptedExpert(env, 2), rate=0.0)
    a = off.expert.act()
    assert np.array_equal(off.executed(a), a) and off.steps == 0


def test_nearest_yaw_turns_to_the_grasp_yaw_nearest_the_tool(env):
    import numpy as np

    from palm.sim import ScriptedExpert
    from palm.sim.env import YAW_LIMIT

    env.reset(seed=5, options={"variant": "paper"})
    pos, _ = env.body_pose("pineapple")
    env.set_object_pose("pineapple", pos, 1.5)  # lying near the +-pi/2 flip of the fixed goal
    axis = env.object_axis("pineapple")
    fixed = ScriptedExpert(env, 5)._grasp_yaw("pineapple")  # before the first act: no yaw noise yet
    assert -np.pi / 2 <= fixed < np.pi / 2
    nearest = ScriptedExpert(env, 5, nearest_yaw=True)
    for tool in (-2.0, -0.3, 0.4, 2.5, YAW_LIMIT):
        env.target_rpy[2] = tool
        goal = nearest._grasp_yaw("pineapple")
        assert abs(goal) <= YAW_LIMIT and abs(np.sin(goal - fixed)) < 1e-9  # the same grasp, modulo pi
        assert abs(np.cos(goal) * axis[0] + np.sin(goal) * axis[1]) > 0.99  # tool x along the capsule's axis
        others = [g for g in (fixed - np.pi, fixed, fixed + np.pi) if abs(g) <= YAW_LIMIT]
        assert abs(goal - tool) == min(abs(g - tool) for g in others)
    env.target_rpy[2] = 0.0
    assert nearest._grasp_yaw("pineapple") == fixed  # from the start yaw both agree


def test_the_nearest_yaw_expert_with_turning_detours_completes_its_episodes(env):
    import numpy as np

    from palm.sim import ScriptedExpert
    from palm.sim.expert import MAX_TURN, Detours

    for seed in range(6):
        env.reset(seed=seed, options={"variant": "paper"})
        expert = ScriptedExpert(env, seed, nearest_yaw=True)
        detours = Detours(expert, rate=0.1, turn=True)
        done, info, turned = False, {}, 0
        while not done:
            action = expert.act()
            executed = detours.executed(action)
            if not np.array_equal(executed, action):
                assert abs(executed[5]) <= MAX_TURN and np.array_equal(executed[3:5], action[3:5])
                assert executed[6] == action[6]  # the gripper stays the expert's
                turned += executed[5] != action[5]
            _, _, terminated, truncated, info = env.step(executed)
            done = terminated or truncated
        assert info["success"], seed
        assert turned > 0 and detours.steps >= turned


def test_detour_rate_must_be_a_probability(env):
    import pytest

    from palm.sim import ScriptedExpert
    from palm.sim.expert import Detours

    with pytest.raises(ValueError, match="--detour-rate"):
        Detours(ScriptedExpert(env, 0), rate=2.0)


def test_turn_within_holds_the_yaw_until_the_tool_is_above_the_fruit(env):
    import numpy as np

    from palm.sim import ScriptedExpert

    radius = 0.04
    turned_far = turned_near = 0
    for seed in range(4):
        env.reset(seed=seed, options={"variant": "paper"})
        pos, _ = env.body_pose("pineapple")
        env.set_object_pose("pineapple", pos, 1.0 + 0.3 * seed)  # across the start yaw: a turn of >= 0.4 rad
        expert = ScriptedExpert(env, seed, nearest_yaw=True, turn_within=radius)
        done, info, steps = False, {}, 0
        while not done:
            action = expert.act()
            if env.subtask_index == 0 and expert.phase == "approach":
                goal_xy = env.body_pose("pineapple")[0][:2] + expert._offset
                far = np.linalg.norm(goal_xy - env.target_pos[:2]) > radius
                if far:
                    turned_far += action[5] != 0
                else:
                    turned_near += action[5] != 0
            _, _, terminated, truncated, info = env.step(action)
            done, steps = terminated or truncated, steps + 1
        assert info["success"], seed
    assert turned_far == 0 and turned_near >= 4 * 2  # every turn is made above the fruit, none on the way


def test_turn_descending_turns_on_the_way_down_and_closes_at_the_grasp_yaw(env):
    import numpy as np

    from palm.sim import ScriptedExpert
    from palm.sim.expert import YAW_REACHED

    hover_turns = {}
    for descending in (False, True):
        hover_turns[descending] = 0
        for seed in range(3):
            env.reset(seed=seed, options={"variant": "paper"})
            pos, _ = env.body_pose("pineapple")
            env.set_object_pose("pineapple", pos, 1.0 + 0.3 * seed)  # across the start yaw: a turn of >= 0.4 rad
            expert = ScriptedExpert(env, seed, nearest_yaw=True, turn_within=0.04, turn_descending=descending)
            done, info, closed_at = False, {}, []
            while not done:
                before = expert.phase
                action = expert.act()
                if env.subtask_index == 0:
                    if before == "approach" and abs(action[5]) > 0.05 and np.linalg.norm(action[:3]) < 1e-3:
                        hover_turns[descending] += 1  # turning in place above the fruit
                    if before == "descend" and expert.phase == "close":
                        yaw_err = abs(expert._grasp_yaw("pineapple") - env.target_rpy[2])
                        closed_at.append((yaw_err, env.target_pos[2] - env.body_pose("pineapple")[0][2]))
                _, _, terminated, truncated, info = env.step(action)
                done = terminated or truncated
            assert info["success"], (descending, seed)
            assert closed_at and all(err < YAW_REACHED and height < 0.01 for err, height in closed_at), closed_at
    assert hover_turns[False] >= 3 and hover_turns[True] == 0, hover_turns


def test_turn_within_must_be_a_positive_distance(env):
    from palm.sim import ScriptedExpert

    with pytest.raises(ValueError, match="turn_within"):
        ScriptedExpert(env, 0, turn_within=0.0)
