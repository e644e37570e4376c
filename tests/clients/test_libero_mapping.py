"""LIBERO <-> PALM mapping, pure numpy (runs without LIBERO)."""

import numpy as np
import pytest

from palm_client.harness.libero_mapping import (LiberoMapping, euler_xyz_to_matrix, matrix_to_axis_angle,
                                                matrix_to_euler_xyz, quat_xyzw_to_matrix, upright)


def rodrigues(v):
    angle = np.linalg.norm(v)
    if angle < 1e-12:
        return np.eye(3)
    k = v / angle
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def matrix_to_quat_xyzw(R):
    w = np.sqrt(max(1 + np.trace(R), 1e-12)) / 2
    return np.array([(R[2, 1] - R[1, 2]) / (4 * w), (R[0, 2] - R[2, 0]) / (4 * w), (R[1, 0] - R[0, 1]) / (4 * w), w])


def test_euler_is_extrinsic_xyz():
    r, p, y = 0.3, -0.2, 1.1
    Rx = rodrigues(np.array([r, 0, 0]))
    Ry = rodrigues(np.array([0, p, 0]))
    Rz = rodrigues(np.array([0, 0, y]))
    np.testing.assert_allclose(euler_xyz_to_matrix([r, p, y]), Rz @ Ry @ Rx, atol=1e-12)


def test_rotation_round_trips():
    rng = np.random.default_rng(0)
    for _ in range(200):
        e = rng.uniform([-np.pi, -1.5, -np.pi], [np.pi, 1.5, np.pi])
        R = euler_xyz_to_matrix(e)
        np.testing.assert_allclose(matrix_to_euler_xyz(R), e, atol=1e-9)
        np.testing.assert_allclose(quat_xyzw_to_matrix(matrix_to_quat_xyzw(R)), R, atol=1e-9)
        v = rng.normal(size=3)
        v *= rng.uniform(0, np.pi - 1e-3) / np.linalg.norm(v)
        np.testing.assert_allclose(matrix_to_axis_angle(rodrigues(v)), v, atol=1e-7)
    # near pi the axis comes from the diagonal
    v = np.array([0.0, 0.6, 0.8]) * (np.pi - 1e-8)
    np.testing.assert_allclose(rodrigues(matrix_to_axis_angle(rodrigues(v))), rodrigues(v), atol=1e-6)


def _obs(euler=(np.pi, 0.0, 0.3)):
    base = np.zeros((128, 128, 3), np.uint8)
    base[0, 0] = 255  # top-left in LIBERO's (upside-down) render
    return {"agentview_image": base, "robot0_eye_in_hand_image": np.full((128, 128, 3), 7, np.uint8),
            "robot0_eef_pos": np.array([0.1, -0.2, 1.0]),
            "robot0_eef_quat": matrix_to_quat_xyzw(euler_xyz_to_matrix(euler))}


def test_images_are_rotated_upright_and_named_for_the_server():
    m = LiberoMapping({"base": 224, "wrist": 224})
    imgs = m.images(_obs())
    assert set(imgs) == {"base", "wrist"}
    assert imgs["base"][-1, -1, 0] == 255 and imgs["base"][0, 0, 0] == 0
    np.testing.assert_array_equal(upright(upright(_obs()["agentview_image"])), _obs()["agentview_image"])


def test_missing_camera_map_names_the_camera():
    with pytest.raises(ValueError, match="overhead"):
        LiberoMapping({"overhead": 128})
    with pytest.raises(KeyError, match="agentview_image"):
        LiberoMapping({"base": 128}).images({"robot0_eye_in_hand_image": np.zeros((8, 8, 3), np.uint8)})


def test_state_is_pose_euler_and_last_gripper_command():
    m = LiberoMapping({"base": 128, "wrist": 128})
    obs = _obs((0.2, -0.1, 0.3))
    s = m.state(obs)
    assert s.dtype == np.float32 and s.shape == (7,)
    np.testing.assert_allclose(s[:6], [0.1, -0.2, 1.0, 0.2, -0.1, 0.3], atol=1e-6)
    assert s[6] == 0.0
    m.to_libero(np.array([0, 0, 0, 0, 0, 0, 0.9]), obs)
    assert m.state(obs)[6] == 1.0
    m.reset()
    assert m.state(obs)[6] == 0.0


def test_action_scaling_rotation_and_gripper():
    m = LiberoMapping({"base": 128, "wrist": 128})
    obs = _obs((0.2, -0.1, 0.3))
    a = m.to_libero(np.array([0.01, -0.02, 0.5, 0.0, 0.0, 0.1, 1.0]), obs)
    np.testing.assert_allclose(a[:3], [0.2, -0.4, 1.0])  # / 0.05 m, clipped to 1
    np.testing.assert_allclose(a[3:6], [0, 0, 0.2], atol=1e-9)  # a yaw delta is a world-z rotation / 0.5
    assert a[6] == 1.0
    assert m.to_libero(np.array([0, 0, 0, 0, 0, 0, 0.2]), obs)[6] == -1.0
    # A roll delta at a yawed pose: the world-frame rotation takes R to R(e + d) exactly.
    d = np.array([0.08, -0.05, 0.02])
    rot = m.to_libero(np.concatenate([[0, 0, 0], d, [0]]), obs)[3:6] * 0.5
    R = quat_xyzw_to_matrix(obs["robot0_eef_quat"])
    np.testing.assert_allclose(rodrigues(rot) @ R, euler_xyz_to_matrix(np.array([0.2, -0.1, 0.3]) + d), atol=1e-9)
    with pytest.raises(ValueError, match=r"action: expected shape \(7,\)"):
        m.to_libero(np.zeros(6), obs)
