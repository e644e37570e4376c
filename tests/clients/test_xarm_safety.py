"""The xArm driver's safety layer: every clamp engages on an out-of-bounds action; the watchdog trips."""

import threading
import time

import numpy as np
import pytest

from palm_client.harness.xarm_safety import SafetyFilter, SafetyLimits, Watchdog

HOME = np.array([0.40, 0.0, 0.25, 0.0, 0.0, 0.0])


def test_in_bounds_action_passes_unchanged():
    f = SafetyFilter(SafetyLimits())
    cmd = f.apply(HOME, np.array([0.01, -0.005, 0.0, 0.02, 0.0, -0.05, 1.0]))
    assert cmd.clamps == []
    np.testing.assert_allclose(cmd.pose, HOME + [0.01, -0.005, 0.0, 0.02, 0.0, -0.05])
    assert cmd.gripper == 1.0


@pytest.mark.parametrize("action, clamp", [
    ([0.30, 0.0, 0.0, 0, 0, 0, 0], "max_translation"),
    ([0.0, 0.0, 0.0, 0.9, 0, 0, 0], "max_rotation"),
    ([0.0, 0.0, 0.0, 0, -0.5, 3.0, 0], "max_rotation"),
    ([0.0, 0.0, 0.0, 0, 0, 0, 1.7], "gripper"),
    ([0.0, 0.0, 0.0, 0, 0, 0, -0.4], "gripper"),
])
def test_each_clamp_engages(action, clamp):
    lim = SafetyLimits()
    cmd = SafetyFilter(lim).apply(HOME, np.array(action, float))
    assert clamp in cmd.clamps
    assert np.linalg.norm(cmd.pose[:3] - HOME[:3]) <= lim.max_translation_m + 1e-12
    assert np.all(np.abs(cmd.pose[3:] - HOME[3:]) <= lim.max_rotation_rad + 1e-12)
    assert lim.gripper_min <= cmd.gripper <= lim.gripper_max


def test_translation_clamp_keeps_direction():
    cmd = SafetyFilter(SafetyLimits(max_translation_m=0.02)).apply(HOME, np.array([0.3, 0.4, 0, 0, 0, 0, 0.0]))
    step = cmd.pose[:3] - HOME[:3]
    np.testing.assert_allclose(step, [0.012, 0.016, 0.0], atol=1e-12)


def test_workspace_box_engages_at_every_face():
    lim = SafetyLimits(max_translation_m=0.05)
    f = SafetyFilter(lim)
    lo, hi = np.array(lim.workspace_min), np.array(lim.workspace_max)
    for axis in range(3):
        for side, bound in ((+1, hi), (-1, lo)):
            pose = HOME.copy()
            pose[axis] = bound[axis] - side * 0.01  # 1 cm inside the face
            action = np.zeros(7)
            action[axis] = side * 0.04  # asks for 3 cm beyond it
            cmd = f.apply(pose, action)
            assert "workspace" in cmd.clamps
            assert cmd.pose[axis] == pytest.approx(bound[axis])
            assert np.all(cmd.pose[:3] >= lo - 1e-12) and np.all(cmd.pose[:3] <= hi + 1e-12)


def test_outside_the_box_it_approaches_at_the_step_limit():
    lim = SafetyLimits(max_translation_m=0.02)
    pose = HOME.copy()
    pose[2] = lim.workspace_max[2] + 0.2  # started 20 cm above the box
    cmd = SafetyFilter(lim).apply(pose, np.zeros(7))
    assert "workspace" in cmd.clamps
    assert pose[2] - cmd.pose[2] == pytest.approx(0.02)


def test_gripper_limits_are_configurable():
    lim = SafetyLimits(gripper_min=0.0, gripper_max=0.6)  # e.g. never fully close on a fragile object
    cmd = SafetyFilter(lim).apply(HOME, np.array([0, 0, 0, 0, 0, 0, 1.0]))
    assert cmd.gripper == 0.6 and cmd.clamps == ["gripper"]


def test_non_finite_action_is_an_error_naming_the_field():
    with pytest.raises(ValueError, match="action: expected finite"):
        SafetyFilter(SafetyLimits()).apply(HOME, np.array([np.nan, 0, 0, 0, 0, 0, 0]))


def test_limits_validate_with_field_names():
    with pytest.raises(ValueError, match="safety.max_translation_m"):
        SafetyLimits(max_translation_m=0)
    with pytest.raises(ValueError, match="workspace_min"):
        SafetyLimits(workspace_min=(0.8, 0, 0), workspace_max=(0.7, 1, 1))
    with pytest.raises(ValueError, match="unknown keys"):
        SafetyLimits.from_dict({"max_speed": 1})


def test_watchdog_trips_when_not_fed_and_not_while_fed():
    tripped = []
    wd = Watchdog(0.15, tripped.append, poll_s=0.005).start()
    try:
        for _ in range(10):  # fed every 50 ms: stays quiet for 0.5 s
            time.sleep(0.05)
            wd.feed()
        assert not wd.tripped.is_set()
        assert wd.tripped.wait(2.0)  # then starved
        assert len(tripped) == 1 and "no Act result" in tripped[0]
    finally:
        wd.close()


def test_watchdog_fires_while_the_loop_is_blocked():
    stopped = threading.Event()
    wd = Watchdog(0.1, lambda reason: stopped.set(), poll_s=0.005).start()
    try:
        blocker = threading.Event()
        blocker.wait(0.5)  # the main thread is stuck (as in a call to a dead server)
        assert stopped.is_set()
    finally:
        wd.close()
