"""End-effector control of the arm: pose conventions and damped-least-squares IK.

An action moves a commanded tool pose (the `tcp` site); IK turns that pose into joint targets
for the arm's position actuators, always inside the xArm6 joint limits.
"""

from __future__ import annotations

import mujoco
import numpy as np

from palm.sim.scene import JOINT_LIMITS, JOINT_NAMES


def rpy_to_mat(rpy: np.ndarray) -> np.ndarray:
    """Extrinsic XYZ Euler angles (roll about x, then pitch about y, then yaw about z) -> (3, 3)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


def mat_to_rpy(mat: np.ndarray) -> np.ndarray:
    """Inverse of `rpy_to_mat` (pitch in [-pi/2, pi/2])."""
    pitch = np.arcsin(np.clip(-mat[2, 0], -1.0, 1.0))
    roll = np.arctan2(mat[2, 1], mat[2, 2])
    yaw = np.arctan2(mat[1, 0], mat[0, 0])
    return np.array([roll, pitch, yaw])


def wrap_angle(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


class ArmIK:
    """Damped least squares on the `tcp` site Jacobian, on a private MjData (the sim is untouched).

    A small pull towards a rest posture resolves the redundancy of joints 1, 4 and 6 (all vertical
    when the gripper points down), so the arm does not wander through its null space.
    """

    def __init__(self, model: mujoco.MjModel, rest_q: np.ndarray, damping: float = 0.03,
                 posture_weight: float = 0.02, iterations: int = 12):
        self.model = model
        self.data = mujoco.MjData(model)
        self.site_id = model.site("tcp").id
        self.qpos_adr = np.array([model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self.dof_adr = np.array([model.joint(n).dofadr[0] for n in JOINT_NAMES])
        self.rest_q = np.asarray(rest_q, dtype=float)
        self.damping = damping
        self.posture_weight = posture_weight
        self.iterations = iterations
        self._jacp = np.zeros((3, model.nv))
        self._jacr = np.zeros((3, model.nv))
        self._quat_err = np.zeros(4)
        self._quat_cur = np.zeros(4)
        self._quat_tgt = np.zeros(4)
        self._rot_err = np.zeros(3)

    def forward(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Tool position and rotation matrix at joint angles `q`."""
        self.data.qpos[self.qpos_adr] = q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self.site_id].copy(), self.data.site_xmat[self.site_id].reshape(3, 3).copy()

    def solve(self, target_pos: np.ndarray, target_mat: np.ndarray, q_init: np.ndarray) -> np.ndarray:
        """Joint angles (within limits) that bring the tool to the target pose, starting at q_init."""
        m, d = self.model, self.data
        q = np.clip(np.asarray(q_init, dtype=float), JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        mujoco.mju_mat2Quat(self._quat_tgt, np.ascontiguousarray(target_mat).reshape(9))
        lam2 = self.damping**2 + self.posture_weight**2
        for _ in range(self.iterations):
            d.qpos[self.qpos_adr] = q
            mujoco.mj_kinematics(m, d)
            mujoco.mj_comPos(m, d)
            pos_err = target_pos - d.site_xpos[self.site_id]
            mujoco.mju_mat2Quat(self._quat_cur, d.site_xmat[self.site_id])
            mujoco.mju_negQuat(self._quat_err, self._quat_cur)
            mujoco.mju_mulQuat(self._quat_err, self._quat_tgt, self._quat_err)
            mujoco.mju_quat2Vel(self._rot_err, self._quat_err, 1.0)
            err = np.concatenate([pos_err, self._rot_err])
            if np.linalg.norm(pos_err) < 1e-4 and np.linalg.norm(self._rot_err) < 1e-3:
                break
            mujoco.mj_jacSite(m, d, self._jacp, self._jacr, self.site_id)
            jac = np.vstack([self._jacp[:, self.dof_adr], self._jacr[:, self.dof_adr]])  # (6, 6)
            rhs = jac.T @ err + self.posture_weight**2 * (self.rest_q - q)
            dq = np.linalg.solve(jac.T @ jac + lam2 * np.eye(6), rhs)
            q = np.clip(q + dq, JOINT_LIMITS[:, 0], JOINT_LIMITS[:, 1])
        return q
