"""Safety layer of the xArm driver: every target the policy asks for passes through here.

All limits are on by default and configurable (the `safety:` block of the driver's YAML config).
Units are the project's: metres and radians in the robot base frame, gripper in {0 open, 1 closed}.
The filter is pure numpy so a test can drive it with any action and read which clamp engaged.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

# ------------------------------------------------------------------------------------------------
# Limits
# ------------------------------------------------------------------------------------------------


@dataclass
class SafetyLimits:
    """Hard limits the driver enforces on every command, whatever the policy says.

    workspace_min / workspace_max: the end-effector box (metres, base frame) no target may leave.
    max_translation_m: the largest end-effector move in one control step (norm of dx, dy, dz).
    max_rotation_rad: the largest change of each of roll, pitch, yaw in one control step.
    gripper_min / gripper_max: the allowed range of the gripper command in the project's units
        (0 = open, 1 = closed); a policy value outside it is clamped.
    act_timeout_s: the watchdog's deadline: the loop feeds it at the start of every control step,
        so a step that does not complete within this many seconds (a late Act reply, a server
        that is gone, a stalled loop) stops the arm. Keep it above the control period plus the
        normal Act round trip.
    """

    workspace_min: tuple[float, float, float] = (0.15, -0.40, 0.02)
    workspace_max: tuple[float, float, float] = (0.70, 0.40, 0.55)
    max_translation_m: float = 0.02
    max_rotation_rad: float = 0.10
    gripper_min: float = 0.0
    gripper_max: float = 1.0
    act_timeout_s: float = 1.0

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.workspace_min, float), np.asarray(self.workspace_max, float)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError(f"safety.workspace_min/max: expected 3 values each, got {lo.shape} and {hi.shape}")
        if not np.all(lo < hi):
            raise ValueError(f"safety.workspace_min: expected < workspace_max per axis, got {lo} vs {hi}")
        for name in ("max_translation_m", "max_rotation_rad", "act_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"safety.{name}: expected > 0, got {getattr(self, name)}")
        if not 0.0 <= self.gripper_min <= self.gripper_max <= 1.0:
            raise ValueError(
                f"safety.gripper_min/max: expected 0 <= min <= max <= 1, got {self.gripper_min}, {self.gripper_max}")

    @classmethod
    def from_dict(cls, d: dict | None) -> "SafetyLimits":
        d = dict(d or {})
        unknown = set(d) - set(cls.__dataclass_fields__)
        if unknown:
            raise ValueError(f"safety: unknown keys {sorted(unknown)}; expected some of {sorted(cls.__dataclass_fields__)}")
        for key in ("workspace_min", "workspace_max"):
            if key in d:
                d[key] = tuple(float(v) for v in d[key])
        return cls(**d)


@dataclass
class SafeCommand:
    """The command that actually goes to the arm, and which clamps changed it."""

    pose: np.ndarray  # (6,) target x, y, z, roll, pitch, yaw (m, rad)
    gripper: float  # target in [gripper_min, gripper_max]
    clamps: list[str] = field(default_factory=list)  # names of the clamps that engaged


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap radians to (-pi, pi]."""
    return np.pi - np.mod(np.pi - np.asarray(a, float), 2 * np.pi)


class SafetyFilter:
    """Turns (current pose, policy action) into a bounded absolute target."""

    def __init__(self, limits: SafetyLimits):
        self.limits = limits

    def apply(self, pose: np.ndarray, action: np.ndarray) -> SafeCommand:
        """pose: (6,) current end-effector pose; action: (7,) delta + gripper (contracts.md)."""
        lim = self.limits
        pose = np.asarray(pose, np.float64)
        action = np.asarray(action, np.float64)
        if action.shape != (7,):
            raise ValueError(f"action: expected shape (7,), got {action.shape}")
        if pose.shape != (6,):
            raise ValueError(f"pose: expected shape (6,), got {pose.shape}")
        clamps: list[str] = []
        if not np.all(np.isfinite(action)):
            # A NaN from the wire must never reach the arm: the driver stops on this error.
            raise ValueError(f"action: expected finite values, got {action.tolist()}")

        dpos = action[:3].copy()
        norm = float(np.linalg.norm(dpos))
        if norm > lim.max_translation_m:
            dpos *= lim.max_translation_m / norm
            clamps.append("max_translation")
        drot = action[3:6].copy()
        if np.any(np.abs(drot) > lim.max_rotation_rad):
            drot = np.clip(drot, -lim.max_rotation_rad, lim.max_rotation_rad)
            clamps.append("max_rotation")

        target_pos = pose[:3] + dpos
        boxed = np.clip(target_pos, lim.workspace_min, lim.workspace_max)
        if not np.allclose(boxed, target_pos):
            clamps.append("workspace")
            # From a pose outside the box, approach it at the step limit rather than jump into it.
            step = boxed - pose[:3]
            if np.linalg.norm(step) > lim.max_translation_m:
                boxed = pose[:3] + step * (lim.max_translation_m / np.linalg.norm(step))
        target_rot = wrap_angle(pose[3:6] + drot)

        grip = float(action[6])
        if grip < lim.gripper_min or grip > lim.gripper_max:
            clamps.append("gripper")
            grip = min(max(grip, lim.gripper_min), lim.gripper_max)
        return SafeCommand(pose=np.concatenate([boxed, target_rot]), gripper=grip, clamps=clamps)


# ------------------------------------------------------------------------------------------------
# Watchdog
# ------------------------------------------------------------------------------------------------


class Watchdog:
    """Stops the arm when the control loop is not fed in time.

    The loop calls `feed()` at the start of every control step. A daemon thread checks the age of
    the last feed; past `timeout_s` it calls `on_trip(reason)` once (the driver's stop-motion) and
    sets `tripped`. It runs beside the loop, so it fires even while the loop is blocked in a call
    to a server that went away.
    """

    def __init__(self, timeout_s: float, on_trip: Callable[[str], None], poll_s: float = 0.01):
        self.timeout_s = float(timeout_s)
        self._on_trip = on_trip
        self._poll_s = poll_s
        self._last = time.monotonic()
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self.tripped = threading.Event()
        self.reason = ""
        self._thread = threading.Thread(target=self._run, name="xarm-watchdog", daemon=True)

    def start(self) -> "Watchdog":
        self.feed()
        self._thread.start()
        return self

    def feed(self) -> None:
        with self._lock:
            self._last = time.monotonic()

    def trip(self, reason: str) -> None:
        """Trip now (also used by the loop itself when an Act fails outright)."""
        with self._lock:
            if self.tripped.is_set():
                return
            self.reason = reason
            self.tripped.set()
        self._on_trip(reason)

    def _run(self) -> None:
        while not self._stop.wait(self._poll_s):
            with self._lock:
                age = time.monotonic() - self._last
            if age > self.timeout_s:
                self.trip(f"watchdog: no Act result for {age:.2f} s (limit {self.timeout_s:.2f} s)")
                return

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1.0)
