"""Ground-truth labels agree with the rendered pixels."""

import mujoco
import numpy as np
import pytest

from palm.sim import ScriptedExpert, stack_tracks
from palm.sim.labels import POINTS_PER_BODY, TRACKED_BODIES, project
from palm.sim.scene import FRUIT_BY_NAME

HIDDEN = [-1.2, 1.2, -0.72]  # on the floor behind the base camera's view of the table


def _changed(a, b):
    return np.abs(a.astype(int) - b.astype(int)).max(axis=2) > 6


def _iou(a, b):
    return (a & b).sum() / max((a | b).sum(), 1)


@pytest.fixture()
def scene(render_env):
    render_env.reset(seed=11)
    return render_env


def test_target_mask_is_the_pixels_the_object_covers(scene):
    gt = scene.ground_truth()
    assert gt["target_object"] == "pineapple" and gt["goal_container"] == "white_plate"
    before = scene.images()
    scene.set_object_pose("pineapple", HIDDEN)
    after = scene.images()
    for cam in ("base",):
        mask = gt["cameras"][cam]["target_mask"]
        assert mask.sum() > 20
        assert _iou(_changed(before[cam], after[cam]), mask) > 0.9


def test_goal_mask_is_the_pixels_the_container_covers(scene):
    gt = scene.ground_truth()
    before = scene.images()
    bid = scene.model.body("white_plate").id
    old = scene.model.body_pos[bid].copy()
    scene.model.body_pos[bid] = [3.0, 3.0, -0.75]
    mujoco.mj_forward(scene.model, scene.data)
    after = scene.images()
    scene.model.body_pos[bid] = old
    mask = gt["cameras"]["base"]["goal_mask"]
    changed = _changed(before["base"], after["base"])
    assert mask.sum() > 50
    assert _iou(changed, mask) > 0.9


def test_projected_centres_and_placement_points_land_on_their_objects(scene):
    gt = scene.ground_truth()
    for fruit in FRUIT_BY_NAME:
        seg = gt["cameras"]["base"]["segmentation"]
        (u, v), = project(scene.model, scene.data, "base", scene.body_pose(fruit)[0][None], scene.image_size)[0]
        assert seg[int(v), int(u)] == scene.model.body(fruit).id, fruit
    px = gt["cameras"]["base"]["placement_px"]
    mask = gt["cameras"]["base"]["goal_mask"]
    assert px.shape == (8, 2)
    on = [mask[int(v), int(u)] for u, v in px]
    assert sum(on) >= 7


def test_tracks_are_visible_where_the_surface_is_seen(scene):
    gt = scene.ground_truth()
    n = POINTS_PER_BODY * len(TRACKED_BODIES)
    cam = gt["cameras"]["base"]
    assert cam["track_px"].shape == (n, 2) and cam["track_visible"].shape == (n,)
    body = gt["track_body"]
    pine = body == scene.model.body("pineapple").id
    distractor = body == scene.model.body("distractor_cube").id
    assert 0.2 < cam["track_visible"][pine].mean() < 0.9  # the far side is hidden
    assert not cam["track_visible"][distractor].any()  # parked out of view
    # a visible point's pixel shows its body
    vis = cam["track_visible"]
    uv = cam["track_px"][vis].astype(int)
    assert (cam["segmentation"][uv[:, 1], uv[:, 0]] == body[vis]).all()
    # moving the body moves its visible points by the projected displacement
    before = cam["track_px"][pine]
    p, yaw = scene.body_pose("pineapple")
    scene.set_object_pose("pineapple", p + [0.0, 0.05, 0.0], yaw)
    after = scene.ground_truth()["cameras"]["base"]["track_px"][pine]
    shift = np.median(after - before, axis=0)
    expected = np.diff(project(scene.model, scene.data, "base", np.stack([p, p + [0, 0.05, 0]]),
                               scene.image_size)[0], axis=0)[0]
    assert np.allclose(shift, expected, atol=1.0)


def test_contacts_during_a_grasp_lie_on_the_fruit(render_env):
    env = render_env
    env.reset(seed=1)
    expert = ScriptedExpert(env, 1)
    while not expert.keyframes:
        env.step(expert.act())
    gt = env.ground_truth()
    assert len(gt["contact_world"]) >= 2
    centre = env.body_pose("pineapple")[0]
    spec = FRUIT_BY_NAME["pineapple"]
    assert (np.linalg.norm(gt["contact_world"] - centre, axis=1) < spec.size[0] + spec.size[1] + 0.003).all()
    seg = gt["cameras"]["base"]["segmentation"]
    near = {env.model.body(n).id for n in ("pineapple", "finger_left", "finger_right", "hand")}
    for u, v in gt["cameras"]["base"]["contact_px"]:
        patch = seg[max(int(v) - 3, 0):int(v) + 4, max(int(u) - 3, 0):int(u) + 4]
        assert set(np.unique(patch)) & near


def test_ground_truth_is_plain_numpy_and_stacks_into_cotracker_layout(render_env):
    env = render_env
    env.reset(seed=0)
    steps = []
    expert = ScriptedExpert(env, 0)
    for _ in range(3):
        env.step(expert.act())
        steps.append(env.ground_truth())
    tracks, vis = stack_tracks(steps, "wrist")
    n = POINTS_PER_BODY * len(TRACKED_BODIES)
    assert tracks.shape == (3, n, 2) and tracks.dtype == np.float32
    assert vis.shape == (3, n) and vis.dtype == bool
    cam = steps[0]["cameras"]["wrist"]
    assert cam["target_mask"].shape == (96, 96) and cam["target_mask"].dtype == bool
    assert steps[0]["subtask_instruction"] == "pick up the pineapple"


def test_wrist_mask_matches_the_pixels_above_the_fruit(render_env):
    env = render_env
    env.reset(seed=9)
    expert = ScriptedExpert(env, 9)
    while expert._phase != "descend":  # hovering over the pineapple: it fills part of the wrist view
        env.step(expert.act())
    gt = env.ground_truth()
    before = env.images()
    env.set_object_pose("pineapple", HIDDEN)
    after = env.images()
    mask = gt["cameras"]["wrist"]["target_mask"]
    assert mask.sum() > 100
    assert _iou(_changed(before["wrist"], after["wrist"]), mask) > 0.9
