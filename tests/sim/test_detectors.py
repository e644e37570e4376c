"""The paper's success detectors on constructed states."""

import numpy as np
import pytest

from palm.sim import ScriptedExpert
from palm.sim.task import on_container
from palm.sim.scene import BOWL_FLOOR, CONTAINER_BY_NAME, FRUIT_BY_NAME, PLATE_THICKNESS

# The paper variant: 0 pick pineapple, 1 place it on the white plate, 2 pick grape,
# 3 place it in the white bowl, 4 pick orange, 5 place it in the blue bowl.
PLACE_PINEAPPLE, PICK_GRAPE, PLACE_ORANGE = 1, 2, 5


def _put(env, fruit, container, offset=(0.0, 0.0)):
    cpos, _ = env.body_pose(container)
    floor = PLATE_THICKNESS if CONTAINER_BY_NAME[container].kind == "plate" else BOWL_FLOOR
    env.set_object_pose(fruit, [cpos[0] + offset[0], cpos[1] + offset[1],
                                floor + FRUIT_BY_NAME[fruit].size[0] + 0.002])
    env.settle(6)


@pytest.fixture()
def fresh(env):
    env.reset(seed=5)
    return env


def test_on_the_plate_is_a_place(fresh):
    _put(fresh, "pineapple", "white_plate")
    assert fresh.check_subtask(PLACE_PINEAPPLE)


def test_beside_the_plate_is_not(fresh):
    r = CONTAINER_BY_NAME["white_plate"].radius
    cpos, _ = fresh.body_pose("white_plate")
    fresh.set_object_pose("pineapple", [cpos[0], cpos[1] + r + 0.06, FRUIT_BY_NAME["pineapple"].size[0] + 0.002])
    fresh.settle(6)
    assert not fresh.check_subtask(PLACE_PINEAPPLE)


def test_overhanging_the_plate_edge_is_not(fresh):
    # centre beyond the support radius: half on the table, not "fully supported by the plate"
    r = CONTAINER_BY_NAME["white_plate"].radius
    _put(fresh, "pineapple", "white_plate", offset=(0.0, r + 0.01))
    assert not fresh.check_subtask(PLACE_PINEAPPLE)


def test_the_right_bowl_is_a_place_and_the_wrong_bowl_is_not(fresh):
    _put(fresh, "orange", "white_bowl")
    assert not fresh.check_subtask(PLACE_ORANGE)  # the instruction says the blue bowl
    _put(fresh, "orange", "blue_bowl")
    assert fresh.check_subtask(PLACE_ORANGE)


def test_a_placed_fruit_still_in_the_closed_gripper_is_not_placed(env):
    env.reset(seed=2)
    expert = ScriptedExpert(env, 2)
    while env.subtask_index < 1:  # until the pineapple is picked
        env.step(expert.act())
    cpos, _ = env.body_pose("white_plate")
    for _ in range(40):  # carry it over the plate and lower it onto the plate, gripper closed
        goal = np.array([cpos[0], cpos[1], PLATE_THICKNESS + 0.02])  # pressed onto the plate
        delta = np.clip(goal - env.target_pos, -0.04, 0.04)
        env.step(np.r_[delta, 0, 0, 0, 1.0])
    assert on_container(env.index, env.data, "pineapple", "white_plate")  # it is on the plate...
    assert not env.check_subtask(PLACE_PINEAPPLE)  # ...but not released and retracted


def test_pick_is_grasped_and_lifted_and_a_drop_undoes_it(env):
    env.reset(seed=4)
    expert = ScriptedExpert(env, 4)
    for _ in range(200):
        env.step(expert.act())
        if env.subtask_index == 3:  # the grape was just picked (subtask 2 done)
            break
    assert env.check_subtask(PICK_GRAPE)
    # dropped: open the gripper above the table and let the grape fall
    env.step(np.r_[0, 0, 0, 0, 0, 0, 0.0])
    env.settle(8)
    assert not env.check_subtask(PICK_GRAPE)
    assert env.body_pose("grape")[0][2] < 0.05


def test_a_fruit_on_the_table_under_a_closed_gripper_is_not_picked(fresh):
    fresh.step(np.r_[0, 0, 0, 0, 0, 0, 1.0])
    fresh.settle(5)
    assert not fresh.check_subtask(PICK_GRAPE)


def test_subtasks_complete_in_order_only(fresh):
    # the orange already in the blue bowl does not count while the pineapple is still to pick
    _put(fresh, "orange", "blue_bowl")
    fresh.settle(3)
    assert fresh.subtask_index == 0
