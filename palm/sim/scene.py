"""The fruit-table scene as MJCF, generated in Python (no model files are downloaded).

World frame = robot base frame: origin at the arm's base on the table top, x forward, z up.

The arm follows the published xArm6 dimensions (UFACTORY xArm6 modified-DH parameters, mm):
d1 = 267, upper arm 53.5 forward + 284.5 up (a2 = 289.49), forearm a3 = 77.5 and d4 = 342.5,
wrist a5 = 76 and d6 = 97, and the xArm6 joint limits. In the zero pose every body frame is aligned
with the world, the upper arm points up, the forearm down and the flange down (xArm's zero pose,
flange at (0.207, 0, 0.112)). A parallel gripper hangs below the flange; its tool-centre site
`tcp` sits between the finger pads and is aligned with the world when the gripper points straight
down with the fingers opening along world y, so that pose reads as roll = pitch = yaw = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# ----------------------------------------------------------------------------- arm constants

# xArm6 joint limits (radians), from the xArm6 user manual.
JOINT_NAMES = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6")
JOINT_LIMITS = np.array(
    [
        [-2 * np.pi, 2 * np.pi],
        [np.deg2rad(-118.0), np.deg2rad(120.0)],
        [np.deg2rad(-225.0), np.deg2rad(11.0)],
        [-2 * np.pi, 2 * np.pi],
        [np.deg2rad(-97.0), np.deg2rad(180.0)],
        [-2 * np.pi, 2 * np.pi],
    ]
)
BASE_HEIGHT = 0.267  # d1
UPPER_ARM = (0.0535, 0.2845)  # (forward, up) from joint 2 to joint 3
FOREARM = (0.0775, -0.3425)  # (forward, down) from joint 3 to the wrist centre (joints 4, 5)
WRIST = (0.076, -0.097)  # (forward, down) from the wrist centre to the flange (joint 6)
TCP_OFFSET = 0.11  # flange to the centre of the finger pads, along the tool axis
FINGER_TRAVEL = 0.046  # per finger; the pads' gap goes from 0.008 (closed) to 0.1 (open)
PAD_GAP_CLOSED = 0.008

TABLE_HEIGHT = 0.75  # the table top is the world's z = 0; the floor sits below it
TABLE_TOP_COLOR = "0.62 0.45 0.30 1"

# ----------------------------------------------------------------------------- objects


@dataclass(frozen=True)
class FruitSpec:
    """A graspable fruit: a free body whose collision shape is `shape` with `size` (MuJoCo units)."""

    name: str
    shape: str  # "sphere", "capsule" (lies on its side, axis along the body's x), "box", "cylinder"
    size: tuple[float, ...]
    rgba: str
    mass: float

    @property
    def rest_height(self) -> float:
        """Height of the body centre when it rests on the table."""
        return {"box": self.size[-1], "cylinder": self.size[-1]}.get(self.shape, self.size[0])

    @property
    def footprint(self) -> float:
        """Radius of the disc the fruit covers on the table."""
        return self.size[0] + (self.size[1] if self.shape == "capsule" else 0.0)


@dataclass(frozen=True)
class ContainerSpec:
    """A static container. `kind` is "plate" (flat) or "bowl" (concave: a floor and a wall ring)."""

    name: str
    kind: str
    radius: float  # inner support radius: a fruit centre within it counts as on / in
    rim_height: float  # top of the rim above the table
    rgba: str

    @property
    def footprint(self) -> float:
        return self.radius + 0.012


FRUITS = (
    FruitSpec("pineapple", "capsule", (0.024, 0.036), "0.85 0.62 0.16 1", 0.12),
    FruitSpec("grape", "sphere", (0.019,), "0.42 0.12 0.48 1", 0.02),
    FruitSpec("orange", "sphere", (0.034,), "1.0 0.48 0.05 1", 0.10),
)
CONTAINERS = (
    ContainerSpec("white_plate", "plate", 0.075, 0.012, "0.96 0.96 0.94 1"),
    ContainerSpec("white_bowl", "bowl", 0.062, 0.05, "0.93 0.93 0.90 1"),
    ContainerSpec("blue_bowl", "bowl", 0.062, 0.05, "0.12 0.32 0.85 1"),
)
DISTRACTORS = (
    FruitSpec("distractor_cube", "box", (0.022, 0.022, 0.022), "0.85 0.1 0.1 1", 0.05),
    FruitSpec("distractor_can", "cylinder", (0.025, 0.04), "0.1 0.7 0.3 1", 0.08),
    FruitSpec("distractor_banana", "capsule", (0.015, 0.05), "0.95 0.9 0.2 1", 0.06),
)
FRUIT_BY_NAME = {f.name: f for f in FRUITS}
CONTAINER_BY_NAME = {c.name: c for c in CONTAINERS}
PLATE_THICKNESS = 0.012
BOWL_FLOOR = 0.008
BOWL_WALL_SEGMENTS = 16

# Distractors wait on the floor behind the base camera, out of every view, until they appear.
DISTRACTOR_PARK = np.array([-1.2, 0.0, -TABLE_HEIGHT])

# ----------------------------------------------------------------------------- cameras

BASE_CAMERA_POS = np.array([1.05, -0.38, 0.78])
BASE_CAMERA_TARGET = np.array([0.40, 0.0, 0.06])
BASE_CAMERA_FOVY = 42.0
WRIST_CAMERA_FOVY = 75.0


def _look_at_xyaxes(pos: np.ndarray, target: np.ndarray) -> str:
    """MJCF `xyaxes` for a camera at `pos` looking at `target` with world z as up."""
    forward = target - pos
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    return " ".join(f"{v:.5f}" for v in (*right, *up))


def _fmt(v) -> str:
    return " ".join(f"{float(x):.5f}" for x in np.atleast_1d(v))


# ----------------------------------------------------------------------------- MJCF pieces


def _arm_xml() -> str:
    ux, uz = UPPER_ARM
    fx, fz = FOREARM
    wx, wz = WRIST
    lim = [_fmt(r) for r in JOINT_LIMITS]
    pad_y = PAD_GAP_CLOSED / 2
    return f"""
    <body name="link_base" pos="0 0 0">
      <geom class="arm" type="cylinder" size="0.06 0.06" pos="0 0 0.06"/>
      <body name="link1" pos="0 0 {BASE_HEIGHT}" gravcomp="1">
        <inertial pos="0 0 -0.05" mass="2.0" diaginertia="0.01 0.01 0.01"/>
        <joint name="joint1" class="arm" axis="0 0 1" range="{lim[0]}"/>
        <geom class="arm" type="cylinder" size="0.05 0.1" pos="0 0 -0.1"/>
        <body name="link2" pos="0 0 0" gravcomp="1">
          <inertial pos="0.025 0 0.14" mass="1.7" diaginertia="0.02 0.02 0.005"/>
          <joint name="joint2" class="arm" axis="0 1 0" range="{lim[1]}"/>
          <geom class="arm" type="capsule" size="0.045" fromto="0 0 0 {ux} 0 {uz}"/>
          <body name="link3" pos="{ux} 0 {uz}" gravcomp="1">
            <inertial pos="0.03 0 -0.1" mass="1.4" diaginertia="0.015 0.015 0.004"/>
            <joint name="joint3" class="arm" axis="0 1 0" range="{lim[2]}"/>
            <geom class="arm" type="capsule" size="0.04" fromto="0 0 0 {fx} 0 0"/>
            <geom class="arm" type="capsule" size="0.037" fromto="{fx} 0 0 {fx} 0 {fz + 0.04}"/>
            <body name="link4" pos="{fx} 0 {fz}" gravcomp="1">
              <inertial pos="0 0 0.02" mass="1.0" diaginertia="0.004 0.004 0.002"/>
              <joint name="joint4" class="arm" axis="0 0 1" range="{lim[3]}"/>
              <geom class="arm" type="cylinder" size="0.036 0.03" pos="0 0 0.02"/>
              <body name="link5" pos="0 0 0" gravcomp="1">
                <inertial pos="0.03 0 -0.04" mass="0.9" diaginertia="0.003 0.003 0.002"/>
                <joint name="joint5" class="arm" axis="0 1 0" range="{lim[4]}"/>
                <geom class="arm" type="capsule" size="0.033" fromto="0 -0.035 0 0 0.035 0"/>
                <geom class="arm" type="capsule" size="0.03" fromto="0 0 0 {wx} 0 {wz + 0.02}"/>
                <body name="link6" pos="{wx} 0 {wz}" gravcomp="1">
                  <inertial pos="0 0 -0.04" mass="0.6" diaginertia="0.002 0.002 0.001"/>
                  <joint name="joint6" class="arm" axis="0 0 1" range="{lim[5]}"/>
                  <geom class="arm" type="cylinder" size="0.032 0.01" pos="0 0 -0.005"/>
                  <body name="hand" pos="0 0 0" gravcomp="1">
                    <geom class="hand" type="box" size="0.022 0.06 0.018" pos="0 0 -0.033"/>
                    <geom class="hand" type="cylinder" size="0.012 0.012" pos="-0.03 0 -0.03"
                          euler="0 1.5708 0" rgba="0.1 0.1 0.1 1"/>
                    <camera name="wrist" pos="-0.058 0 -0.04" fovy="{WRIST_CAMERA_FOVY}"
                            xyaxes="0 -1 0 0.966 0 0.259"/>
                    <site name="tcp" pos="0 0 {-TCP_OFFSET}" size="0.004" rgba="1 0 0 0"/>
                    <body name="finger_left" pos="0 {pad_y} 0" gravcomp="1">
                      <joint name="finger_left" class="finger" axis="0 1 0"/>
                      <geom class="finger" type="box" size="0.012 0.005 0.04" pos="0 0.008 -0.085"/>
                      <geom class="pad" type="box" size="0.012 0.003 0.016"
                            pos="0 0.003 {-TCP_OFFSET}"/>
                    </body>
                    <body name="finger_right" pos="0 {-pad_y} 0" gravcomp="1">
                      <joint name="finger_right" class="finger" axis="0 -1 0"/>
                      <geom class="finger" type="box" size="0.012 0.005 0.04" pos="0 -0.008 -0.085"/>
                      <geom class="pad" type="box" size="0.012 0.003 0.016"
                            pos="0 -0.003 {-TCP_OFFSET}"/>
                    </body>
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _fruit_xml(spec: FruitSpec, pos: np.ndarray, cls: str = "fruit") -> str:
    size = _fmt(spec.size)
    # a capsule lies on its side with its axis along the body's x; other shapes stand upright
    euler = ' euler="0 1.5708 0"' if spec.shape == "capsule" else ""
    extra = ""
    if spec.name == "pineapple":  # a crown of leaves at one end (visual only)
        r, h = spec.size
        for i, ang in enumerate((-0.7, 0.0, 0.7, 1.57)):
            extra += (
                f'<geom name="pineapple_leaf{i}" class="visual" type="ellipsoid" size="0.026 0.009 0.003"'
                f' pos="{h + r + 0.014:.4f} 0 0" euler="{ang} 0 0" rgba="0.18 0.52 0.16 1"/>'
            )
    if spec.name == "grape":
        extra = (
            '<geom class="visual" type="capsule" size="0.0025 0.006" pos="0 0 0.022"'
            ' rgba="0.3 0.5 0.15 1"/>'
        )
    look = ' material="pineapple_skin"' if spec.name == "pineapple" else f' rgba="{spec.rgba}"'
    return f"""
    <body name="{spec.name}" pos="{_fmt(pos)}">
      <freejoint name="{spec.name}"/>
      <geom name="{spec.name}" class="{cls}" type="{spec.shape}" size="{size}"{euler}{look}
            mass="{spec.mass}"/>
      {extra}
    </body>"""


def _container_xml(spec: ContainerSpec, pos: np.ndarray) -> str:
    if spec.kind == "plate":
        rim = f"""
      <geom class="visual" type="cylinder" size="{spec.radius + 0.012:.4f} 0.0015"
            pos="0 0 {PLATE_THICKNESS + 0.0005:.4f}" rgba="0.82 0.82 0.80 1"/>
      <geom class="visual" type="cylinder" size="{spec.radius - 0.01:.4f} 0.0015"
            pos="0 0 {PLATE_THICKNESS + 0.001:.4f}" rgba="{spec.rgba}"/>"""
        return f"""
    <body name="{spec.name}" pos="{_fmt(pos)}">
      <geom name="{spec.name}" class="container" type="cylinder"
            size="{spec.radius + 0.012:.4f} {PLATE_THICKNESS / 2:.4f}"
            pos="0 0 {PLATE_THICKNESS / 2:.4f}" rgba="{spec.rgba}"/>{rim}
    </body>"""
    walls = []
    n = BOWL_WALL_SEGMENTS
    wall_r = spec.radius + 0.006
    half_w = wall_r * np.tan(np.pi / n) + 0.002
    half_h = (spec.rim_height - BOWL_FLOOR) / 2
    for i in range(n):
        a = 2 * np.pi * i / n
        walls.append(
            f'<geom name="{spec.name}_wall{i}" class="container" type="box"'
            f' size="0.005 {half_w:.4f} {half_h:.4f}"'
            f' pos="{wall_r * np.cos(a):.4f} {wall_r * np.sin(a):.4f} {BOWL_FLOOR + half_h:.4f}"'
            f' euler="0 0 {a:.4f}" rgba="{spec.rgba}"/>'
        )
    inner_rgba = " ".join(f"{0.85 * float(c):.3f}" for c in spec.rgba.split()[:3]) + " 1"
    return f"""
    <body name="{spec.name}" pos="{_fmt(pos)}">
      <geom name="{spec.name}" class="container" type="cylinder"
            size="{wall_r:.4f} {BOWL_FLOOR / 2:.4f}" pos="0 0 {BOWL_FLOOR / 2:.4f}"
            rgba="{inner_rgba}"/>
      {"".join(walls)}
    </body>"""


def build_mjcf(offscreen_size: int = 128, fast_visual: bool = True) -> str:
    """The whole scene. Object positions are placeholders: the env places them at reset.

    fast_visual: a small offscreen buffer for the cameras side by side, no multisampling, no
    shadow map, coarser tessellation (what FrameRenderer is tuned for). False gives MuJoCo's
    default visual settings (the benchmark's baseline).
    """
    off_w = max(2 * offscreen_size, 256)
    off_h = max(offscreen_size, 128)
    if fast_visual:
        visual = (f'<global offwidth="{off_w}" offheight="{off_h}"/>\n'
                  '    <quality shadowsize="0" offsamples="0" numslices="16" numstacks="8"/>')
        shadows = "false"
    else:
        visual = f'<global offwidth="{max(off_w, 640)}" offheight="{max(off_h, 480)}"/>'
        shadows = "true"
    bx = _look_at_xyaxes(BASE_CAMERA_POS.copy(), BASE_CAMERA_TARGET.copy())
    fruits = "".join(_fruit_xml(f, np.array([0.4, 0.0, f.rest_height])) for f in FRUITS)
    containers = "".join(_container_xml(c, np.array([0.4, 0.0, 0.0])) for c in CONTAINERS)
    distractors = "".join(
        _fruit_xml(d, DISTRACTOR_PARK + [0, 0.3 * i, 0.05], cls="distractor")
        for i, d in enumerate(DISTRACTORS)
    )
    return f"""
<mujoco model="palm_fruit_table">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.002" integrator="implicitfast" cone="elliptic" impratio="10"/>
  <visual>
    {visual}
    <headlight ambient="0.25 0.25 0.25" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>
    <map znear="0.02" zfar="8"/>
  </visual>
  <statistic extent="1.0" center="0.4 0 0.1"/>
  <default>
    <default class="arm">
      <joint damping="8" armature="0.1"/>
      <geom contype="0" conaffinity="0" rgba="0.88 0.88 0.9 1"/>
      <position kp="1500" kv="60"/>
    </default>
    <default class="hand">
      <geom contype="1" conaffinity="1" rgba="0.25 0.25 0.28 1" friction="1 0.01 0.001"/>
    </default>
    <default class="finger">
      <joint type="slide" range="0 {FINGER_TRAVEL}" damping="20" armature="0.01"/>
      <geom contype="1" conaffinity="1" rgba="0.3 0.3 0.33 1" friction="1 0.01 0.001"/>
    </default>
    <default class="pad">
      <geom contype="1" conaffinity="1" rgba="0.12 0.12 0.12 1" friction="2.0 0.05 0.002"
            condim="6" solref="0.004 1" solimp="0.95 0.99 0.001"/>
    </default>
    <default class="fruit">
      <geom contype="1" conaffinity="1" condim="6" friction="1.5 0.02 0.004"
            solref="0.004 1" solimp="0.95 0.99 0.001"/>
    </default>
    <default class="distractor">
      <geom contype="1" conaffinity="1" condim="6" friction="1.0 0.02 0.004"/>
    </default>
    <default class="container">
      <geom contype="1" conaffinity="1" friction="1.0 0.01 0.004"/>
    </default>
    <default class="visual">
      <geom contype="0" conaffinity="0" group="1" mass="0"/>
    </default>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1="0.55 0.55 0.58" rgb2="0.5 0.5 0.53"
             width="64" height="64"/>
    <material name="floor" texture="grid" texrepeat="8 8"/>
    <texture name="pineapple_skin" type="2d" builtin="checker" rgb1="0.80 0.58 0.14" rgb2="0.55 0.36 0.08"
             width="32" height="32" mark="edge" markrgb="0.35 0.22 0.05"/>
    <material name="pineapple_skin" texture="pineapple_skin" texrepeat="5 5" texuniform="false"/>
  </asset>
  <worldbody>
    <light name="key" pos="0.3 -0.4 1.6" dir="0.1 0.25 -1" diffuse="0.65 0.65 0.62"
           specular="0.1 0.1 0.1" castshadow="{shadows}"/>
    <light name="fill" pos="1.2 0.6 1.2" dir="-0.6 -0.4 -0.7" diffuse="0.3 0.3 0.32"
           specular="0 0 0" castshadow="false"/>
    <geom name="floor" type="plane" size="4 4 0.1" pos="0 0 {-TABLE_HEIGHT}" material="floor"/>
    <geom name="table" type="box" size="0.55 0.6 {TABLE_HEIGHT / 2}" pos="0.35 0 {-TABLE_HEIGHT / 2}"
          rgba="{TABLE_TOP_COLOR}" friction="1 0.01 0.004"/>
    <camera name="base" pos="{_fmt(BASE_CAMERA_POS)}" xyaxes="{bx}" fovy="{BASE_CAMERA_FOVY}"/>
    {_arm_xml()}
    {fruits}
    {containers}
    {distractors}
  </worldbody>
  <equality>
    <joint joint1="finger_left" joint2="finger_right" polycoef="0 1 0 0 0"
           solref="0.005 1"/>
  </equality>
  <actuator>
    <position name="joint1" class="arm" joint="joint1" ctrlrange="{_fmt(JOINT_LIMITS[0])}"/>
    <position name="joint2" class="arm" joint="joint2" ctrlrange="{_fmt(JOINT_LIMITS[1])}"/>
    <position name="joint3" class="arm" joint="joint3" ctrlrange="{_fmt(JOINT_LIMITS[2])}"/>
    <position name="joint4" class="arm" joint="joint4" kp="600" kv="25"
              ctrlrange="{_fmt(JOINT_LIMITS[3])}"/>
    <position name="joint5" class="arm" joint="joint5" kp="600" kv="25"
              ctrlrange="{_fmt(JOINT_LIMITS[4])}"/>
    <position name="joint6" class="arm" joint="joint6" kp="300" kv="12"
              ctrlrange="{_fmt(JOINT_LIMITS[5])}"/>
    <position name="gripper" joint="finger_left" kp="400" kv="10" forcerange="-14 14"
              ctrlrange="0 {FINGER_TRAVEL}"/>
  </actuator>
</mujoco>
"""
