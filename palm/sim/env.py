"""FruitTableEnv: the paper's fruit-into-containers task as a gymnasium.Env.

Control runs at 10 Hz: each `step` integrates 50 physics substeps of 2 ms. The action moves a
commanded tool pose (clipped per step and to a workspace box); IK turns it into joint targets.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import mujoco
import numpy as np

from palm.sim import labels
from palm.sim.arm import ArmIK, mat_to_rpy, rpy_to_mat
from palm.sim.scene import (CONTAINER_BY_NAME, CONTAINERS, DISTRACTOR_PARK, DISTRACTORS,
                            FINGER_TRAVEL, FRUIT_BY_NAME, FRUITS, JOINT_NAMES, build_mjcf)
from palm.sim.task import (PAPER_VARIANT, STABLE_STEPS, SceneIndex, TaskVariant, pick_done,
                           place_done, variant_from_name)
from palm_client.contract import CAMERA_NAMES, CONTROL_HZ, GRIPPER_INDEX, IMAGE_SIZE, gripper_closed

CAMERAS = CAMERA_NAMES
PHYSICS_DT = 0.002
SUBSTEPS = int(round(1.0 / CONTROL_HZ / PHYSICS_DT))

# Per-step action limits and the box the tool centre stays in (metres, radians, base frame).
MAX_DELTA_POS = 0.05
MAX_DELTA_ROT = 0.25
WORKSPACE_LOW = np.array([0.15, -0.45, 0.005])
WORKSPACE_HIGH = np.array([0.70, 0.45, 0.45])
ROLL_PITCH_LIMIT = 0.6
YAW_LIMIT = np.pi
# The commanded tool position may lead the measured one by at most this much (a full step and
# 3 cm): pressing on the table or a container does not wind up a target deep inside it.
MAX_TARGET_LEAD = MAX_DELTA_POS + 0.03

# Where objects are placed at reset (object centres) and the home pose of the tool.
OBJECT_AREA_LOW = np.array([0.30, -0.30])
OBJECT_AREA_HIGH = np.array([0.58, 0.30])
OBJECT_GAP = 0.025
GRIPPER_CLEARANCE = 0.03  # extra room around a fruit for the open fingers
HOME_TCP = np.array([0.36, 0.0, 0.25])

@dataclass
class ScheduledEvent:
    """A perturbation that happened: kind, control step, and what it changed."""

    kind: str
    step: int
    detail: dict


class FruitTableEnv(gym.Env):
    """The fruit table. Observation: {"images": {"base", "wrist"}, "state" (7,), "joints" (6,)}.

    render_images=False drops "images" from the observation (fast expert roll-outs); `render()`
    and `ground_truth()` still render on demand.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": int(CONTROL_HZ)}

    def __init__(self, image_size: int = IMAGE_SIZE, render_images: bool = True,
                 variant: str | TaskVariant = "paper", max_steps: int = 400,
                 render_mode: str | None = "rgb_array"):
        if image_size < 16:
            raise ValueError(f"image_size: expected >= 16, got {image_size}")
        self.image_size = int(image_size)
        self.render_images = bool(render_images)
        self.variant_spec = variant
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.image_size))
        self.data = mujoco.MjData(self.model)
        self.index = SceneIndex(self.model)
        self._light_defaults = (self.model.light_diffuse.copy(), self.model.vis.headlight.diffuse.copy(),
                                self.model.vis.headlight.ambient.copy())
        self._arm_qadr = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self._arm_dadr = np.array([self.model.joint(n).dofadr[0] for n in JOINT_NAMES])
        self._finger_qadr = [self.model.joint(n).qposadr[0] for n in ("finger_left", "finger_right")]
        self.ik = ArmIK(self.model, rest_q=np.zeros(6))
        self.ik.iterations = 300
        self.home_q = self.ik.solve(HOME_TCP, np.eye(3), np.array([0, 0.0, -1.0, 0, 1.0, 0]))
        self.ik.iterations = 12
        self.ik.rest_q = self.home_q.copy()
        self._renderer = None
        self.tracks = labels.TrackPoints(self.model)
        lim = np.array([MAX_DELTA_POS] * 3 + [MAX_DELTA_ROT] * 3 + [1.0], dtype=np.float32)
        self.action_space = gym.spaces.Box(-lim, lim, dtype=np.float32)
        self.action_space.low[6] = 0.0
        obs = {
            "state": gym.spaces.Box(np.array([-1, -1, -1, -np.pi, -np.pi, -np.pi, 0], np.float32),
                                    np.array([1, 1, 1, np.pi, np.pi, np.pi, 1], np.float32), dtype=np.float32),
            "joints": gym.spaces.Box(-2 * np.pi, 2 * np.pi, (6,), np.float32),
        }
        if self.render_images:
            shape = (self.image_size, self.image_size, 3)
            obs["images"] = gym.spaces.Dict({c: gym.spaces.Box(0, 255, shape, np.uint8) for c in CAMERAS})
        self.observation_space = gym.spaces.Dict(obs)
        self.variant: TaskVariant = PAPER_VARIANT
        self.events: list[ScheduledEvent] = []
        self.reset(seed=0)

    # ------------------------------------------------------------------ episode

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        options = options or {}
        self.seed_value = 0 if seed is None else int(seed)
        self.rng = np.random.default_rng(self.seed_value)
        variant = options.get("variant", self.variant_spec)
        self.variant = variant if isinstance(variant, TaskVariant) else variant_from_name(variant, self.seed_value)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        from palm.sim.perturb import set_lighting  # perturb.py builds on this module

        set_lighting(self, "default")
        self._place_objects()
        for i, spec in enumerate(DISTRACTORS):
            self._set_free_pose(spec.name, DISTRACTOR_PARK + [0, 0.3 * i, spec.rest_height], 0.0)
        home_tcp = HOME_TCP + self.rng.uniform([-0.03, -0.05, -0.02], [0.03, 0.05, 0.02])
        q = self.ik.solve(home_tcp, np.eye(3), self.home_q)
        d.qpos[self._arm_qadr] = q
        d.qpos[self._finger_qadr] = FINGER_TRAVEL
        d.ctrl[:6] = q
        d.ctrl[6] = FINGER_TRAVEL
        mujoco.mj_forward(m, d)
        for _ in range(100):  # let the fruits settle on the table
            mujoco.mj_step(m, d)
        self.target_pos, self.target_rpy = self.tcp_pose()
        self.gripper_closed = False
        self.step_count = 0
        self.subtask_index = 0
        self._stable = 0
        self.events = []
        self.completion_steps: list[int] = []
        return self._observation(), self._info()

    def _place_objects(self) -> None:
        """Containers and fruits at random non-overlapping spots, pineapple at a random yaw."""
        items = [(c.name, c.footprint) for c in CONTAINERS] + [
            (f.name, f.footprint + GRIPPER_CLEARANCE) for f in FRUITS]
        for _attempt in range(1000):
            placed: list[tuple[str, np.ndarray, float]] = []
            for name, radius in items:
                for _ in range(100):
                    xy = self.rng.uniform(OBJECT_AREA_LOW, OBJECT_AREA_HIGH)
                    if all(np.linalg.norm(xy - p) > radius + r + OBJECT_GAP for _, p, r in placed):
                        placed.append((name, xy, radius))
                        break
                else:
                    break
            if len(placed) == len(items):
                break
        else:
            raise RuntimeError("could not place the objects without overlap")
        for name, xy, _ in placed:
            if name in CONTAINER_BY_NAME:
                self.model.body_pos[self.index.body[name]] = [xy[0], xy[1], 0.0]
            else:
                yaw = float(self.rng.uniform(-np.pi, np.pi))
                self._set_free_pose(name, [xy[0], xy[1], FRUIT_BY_NAME[name].rest_height + 0.001], yaw)

    def set_object_pose(self, body: str, pos, yaw: float = 0.0) -> None:
        """Teleport a free body (fruit or distractor) to `pos` at `yaw`, at rest (constructed states)."""
        self._set_free_pose(body, pos, yaw)
        mujoco.mj_forward(self.model, self.data)

    def settle(self, steps: int = 5) -> None:
        """Hold the arm still for a few control steps (the gripper keeps its command)."""
        hold = np.zeros(7)
        hold[6] = float(self.gripper_closed)
        for _ in range(steps):
            self.step(hold)

    def _set_free_pose(self, body: str, pos, yaw: float) -> None:
        jnt = self.model.body(body).jntadr[0]
        qadr, dadr = self.model.jnt_qposadr[jnt], self.model.jnt_dofadr[jnt]
        self.data.qpos[qadr:qadr + 3] = pos
        self.data.qpos[qadr + 3:qadr + 7] = [np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]
        self.data.qvel[dadr:dadr + 6] = 0.0

    # ------------------------------------------------------------------ stepping

    def step(self, action):
        a = np.asarray(action, dtype=np.float64).reshape(-1)
        if a.shape != (7,) or not np.all(np.isfinite(a)):
            raise ValueError(f"action: expected 7 finite floats (dxyz, drpy, gripper), got {a!r}")
        dpos = np.clip(a[:3], -MAX_DELTA_POS, MAX_DELTA_POS)
        drot = np.clip(a[3:6], -MAX_DELTA_ROT, MAX_DELTA_ROT)
        self.gripper_closed = gripper_closed(a[GRIPPER_INDEX])
        measured_pos, _ = self.tcp_pose()
        target = np.clip(self.target_pos + dpos, WORKSPACE_LOW, WORKSPACE_HIGH)
        self.target_pos = measured_pos + np.clip(target - measured_pos, -MAX_TARGET_LEAD, MAX_TARGET_LEAD)
        rpy = self.target_rpy + drot
        rpy[:2] = np.clip(rpy[:2], -ROLL_PITCH_LIMIT, ROLL_PITCH_LIMIT)
        rpy[2] = np.clip(rpy[2], -YAW_LIMIT, YAW_LIMIT)
        self.target_rpy = rpy
        q = self.ik.solve(self.target_pos, rpy_to_mat(rpy), self.data.ctrl[:6])
        self.data.ctrl[:6] = q
        self.data.ctrl[6] = 0.0 if self.gripper_closed else FINGER_TRAVEL
        for _ in range(SUBSTEPS):
            mujoco.mj_step(self.model, self.data)
        self.step_count += 1
        completed_now = self._update_subtask()
        obs = self._observation()
        info = self._info()
        info["subtask_completed_now"] = completed_now
        terminated = info["success"]
        truncated = self.step_count >= self.max_steps and not terminated
        return obs, float(completed_now), terminated, truncated, info

    def _update_subtask(self) -> bool:
        if self.subtask_index >= len(self.variant.subtasks):
            return False
        sub = self.variant.subtasks[self.subtask_index]
        if sub.kind == "pick":
            ok = pick_done(self.index, self.data, sub.obj)
            self._stable = STABLE_STEPS if ok else 0
        else:
            ok = place_done(self.index, self.data, sub.obj, sub.container, not self.gripper_closed)
            self._stable = self._stable + 1 if ok else 0
        if self._stable >= STABLE_STEPS:
            self.subtask_index += 1
            self._stable = 0
            self.completion_steps.append(self.step_count)
            return True
        return False

    def check_subtask(self, subtask_index: int) -> bool:
        """The detector of one subtask on the current state (no stability counting)."""
        sub = self.variant.subtasks[subtask_index]
        if sub.kind == "pick":
            return pick_done(self.index, self.data, sub.obj)
        return place_done(self.index, self.data, sub.obj, sub.container, not self.gripper_closed)

    # ------------------------------------------------------------------ observation

    def tcp_pose(self) -> tuple[np.ndarray, np.ndarray]:
        sid = self.index.tcp_site
        return self.data.site_xpos[sid].copy(), mat_to_rpy(self.data.site_xmat[sid].reshape(3, 3))

    def state(self) -> np.ndarray:
        pos, rpy = self.tcp_pose()
        return np.concatenate([pos, rpy, [float(self.gripper_closed)]]).astype(np.float32)

    def joints(self) -> np.ndarray:
        return self.data.qpos[self._arm_qadr].astype(np.float32)

    @property
    def renderer(self):
        if self._renderer is None:
            from palm.sim.render import FrameRenderer

            self._renderer = FrameRenderer(self.model, CAMERAS, self.image_size)
        return self._renderer

    def images(self) -> dict[str, np.ndarray]:
        """Both cameras, (H, W, 3) uint8 each, fresh copies."""
        return {k: v.copy() for k, v in self.renderer.rgb(self.data).items()}

    def observe(self) -> dict:
        """The observation of the current state (after a perturbation, without stepping)."""
        return self._observation()

    def _observation(self) -> dict:
        obs = {"state": self.state(), "joints": self.joints()}
        if self.render_images:
            obs["images"] = self.images()
        return obs

    @property
    def subtask(self):
        if self.subtask_index < len(self.variant.subtasks):
            return self.variant.subtasks[self.subtask_index]
        return None

    def _info(self) -> dict:
        sub = self.subtask
        return {
            "subtask_index": self.subtask_index,
            "subtask_count": len(self.variant.subtasks),
            "subtask_instruction": sub.instruction if sub else "",
            "subtasks_completed": self.subtask_index,
            "success": self.subtask_index >= len(self.variant.subtasks),
            "instruction": self.variant.instruction,
            "step": self.step_count,
        }

    def render(self):
        """Both cameras side by side, (S, 2 S, 3) uint8, rendered now."""
        images = self.images()
        return np.concatenate([images[c] for c in CAMERAS], axis=1)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # ------------------------------------------------------------------ privileged state

    def body_pose(self, body: str) -> tuple[np.ndarray, float]:
        """World position and yaw of a body (the expert's privileged view)."""
        bid = self.model.body(body).id
        mat = self.data.xmat[bid].reshape(3, 3)
        return self.data.xpos[bid].copy(), float(np.arctan2(mat[1, 0], mat[0, 0]))

    def object_axis(self, fruit: str) -> np.ndarray:
        """Unit axis of an elongated fruit's collision capsule, in the world."""
        return self.data.geom_xmat[self.model.geom(fruit).id].reshape(3, 3)[:, 2].copy()

    # ------------------------------------------------------------------ labels

    def ground_truth(self) -> dict:
        """This step's labels as plain numpy; see palm/sim/README.md and `labels.ground_truth`."""
        return labels.ground_truth(self)
