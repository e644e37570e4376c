"""LIBERO <-> PALM: observation and action mapping (pure numpy, no LIBERO import).

LIBERO side (robosuite 1.4, Panda, OSC_POSE delta controller at 20 Hz):
- `agentview_image`, `robot0_eye_in_hand_image`: uint8 (H, W, 3), rendered upside down (OpenGL
  origin): both are rotated by 180 degrees before they go to the server, as LIBERO evaluations do;
  PolicyClient then resizes them to the size the server advertised.
- `robot0_eef_pos` (3,) metres, `robot0_eef_quat` (4,) x, y, z, w.
- action (7,) in [-1, 1]: position delta scaled by the controller's output_max (0.05 m), an
  axis-angle rotation delta in the world frame scaled by 0.5 rad, gripper -1 open / +1 close.

PALM side (docs/contracts.md): state (7,) = x, y, z, roll, pitch, yaw (extrinsic XYZ), gripper
{0 open, 1 closed}; action (7,) = dx, dy, dz (m), droll, dpitch, dyaw (rad), gripper target.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from palm_client.contract import GRIPPER_INDEX, GRIPPER_THRESHOLD

LIBERO_CAMERAS = {"base": "agentview_image", "wrist": "robot0_eye_in_hand_image"}
# robosuite 1.4 OSC_POSE defaults, as LIBERO configures them; the harness reads the live values.
OSC_OUTPUT_MAX = (0.05, 0.05, 0.05, 0.5, 0.5, 0.5)
NOOP_ACTION = np.array([0, 0, 0, 0, 0, 0, -1], dtype=np.float64)  # keep still, gripper open

# ------------------------------------------------------------------------------------------------
# Rotations
# ------------------------------------------------------------------------------------------------


def quat_xyzw_to_matrix(q: np.ndarray) -> np.ndarray:
    x, y, z, w = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def euler_xyz_to_matrix(e: np.ndarray) -> np.ndarray:
    """Extrinsic XYZ (roll about x, then pitch about y, then yaw about z): R = Rz Ry Rx."""
    r, p, y = np.asarray(e, np.float64)
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def matrix_to_euler_xyz(R: np.ndarray) -> np.ndarray:
    """Inverse of euler_xyz_to_matrix; pitch in [-pi/2, pi/2]."""
    pitch = np.arcsin(np.clip(-R[2, 0], -1.0, 1.0))
    if abs(R[2, 0]) < 1 - 1e-9:
        roll = np.arctan2(R[2, 1], R[2, 2])
        yaw = np.arctan2(R[1, 0], R[0, 0])
    else:  # gimbal lock: put all of the rotation about z into yaw
        roll = 0.0
        yaw = np.arctan2(-R[0, 1], R[1, 1])
    return np.array([roll, pitch, yaw])


def matrix_to_axis_angle(R: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, angle in [0, pi])."""
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-9:
        return np.zeros(3)
    if np.pi - angle < 1e-6:  # near pi the antisymmetric part vanishes: use the diagonal
        axis = np.sqrt(np.maximum((np.diag(R) + 1.0) / 2.0, 0.0))
        k = int(np.argmax(axis))
        signs = np.sign(R[k] + R[:, k])  # off-diagonals fix the relative signs
        signs[k] = 1.0
        axis = axis * np.where(signs == 0, 1.0, signs)
        return axis / np.linalg.norm(axis) * angle
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / (2.0 * np.sin(angle))
    return axis * angle


# ------------------------------------------------------------------------------------------------
# Observation -> Act request
# ------------------------------------------------------------------------------------------------


def upright(img: np.ndarray) -> np.ndarray:
    """LIBERO renders with OpenGL's bottom-left origin: rotate by 180 degrees."""
    return np.ascontiguousarray(img[::-1, ::-1])


def eef_state(obs: dict, gripper_closed: float) -> np.ndarray:
    """PALM state (7,) from LIBERO's end-effector pose and the last gripper command."""
    pos = np.asarray(obs["robot0_eef_pos"], np.float64)
    rpy = matrix_to_euler_xyz(quat_xyzw_to_matrix(obs["robot0_eef_quat"]))
    return np.concatenate([pos, rpy, [gripper_closed]]).astype(np.float32)


@dataclass
class LiberoMapping:
    """Maps one LIBERO observation to an Act request and one PALM action back.

    camera_sizes: server camera name -> square size from GetMetadata.
    camera_keys: server camera name -> LIBERO observation key (default base/wrist as LIBERO_CAMERAS).
    output_max: the OSC controller's output_max (metres x3, radians x3), read from the live env.
    """

    camera_sizes: dict[str, int]
    camera_keys: dict[str, str] = field(default_factory=lambda: dict(LIBERO_CAMERAS))
    output_max: tuple[float, ...] = OSC_OUTPUT_MAX
    gripper_closed: float = 0.0  # the last gripper command, which is the policy's gripper state

    def __post_init__(self) -> None:
        missing = set(self.camera_sizes) - set(self.camera_keys)
        if missing:
            raise ValueError(f"camera map: no LIBERO image key for server camera(s) {sorted(missing)}; "
                             f"expected a --camera-map entry NAME=KEY for each of {sorted(self.camera_sizes)}")

    def reset(self) -> None:
        self.gripper_closed = 0.0

    def images(self, obs: dict) -> dict[str, np.ndarray]:
        out = {}
        for name in self.camera_sizes:
            key = self.camera_keys[name]
            if key not in obs:
                raise KeyError(f"LIBERO observation: no key {key!r} for camera {name!r}; "
                               f"image keys are {sorted(k for k in obs if k.endswith('_image'))}")
            out[name] = upright(np.asarray(obs[key], np.uint8))  # PolicyClient resizes to `size`
        return out

    def state(self, obs: dict) -> np.ndarray:
        return eef_state(obs, self.gripper_closed)

    def to_libero(self, action: np.ndarray, obs: dict) -> np.ndarray:
        """PALM action (7,) at observation `obs` -> LIBERO OSC_POSE action (7,) in [-1, 1]."""
        action = np.asarray(action, np.float64)
        if action.shape != (7,):
            raise ValueError(f"action: expected shape (7,), got {action.shape}")
        scale = np.asarray(self.output_max, np.float64)
        dpos = action[:3] / scale[:3]
        # The policy's rotation is a change of the Euler angles; OSC wants the world-frame rotation
        # that takes the current orientation to the target: R_delta = R_target @ R_current^T.
        cur = quat_xyzw_to_matrix(obs["robot0_eef_quat"])
        target = euler_xyz_to_matrix(matrix_to_euler_xyz(cur) + action[3:6])
        drot = matrix_to_axis_angle(target @ cur.T) / scale[3:]
        closed = 1.0 if action[GRIPPER_INDEX] >= GRIPPER_THRESHOLD else 0.0
        self.gripper_closed = closed
        grip = 1.0 if closed else -1.0
        return np.concatenate([np.clip(dpos, -1, 1), np.clip(drot, -1, 1), [grip]])
