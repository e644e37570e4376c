"""The xArm6 behind the SDK's `XArmAPI`, in the project's units (metres, radians, gripper 0/1).

The SDK speaks millimetres and degrees (every call passes is_radian=False explicitly); it is
imported only when `connect_xarm` reaches a real arm.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np

from palm_client.contract import gripper_closed
from palm_client.harness.xarm_config import ArmConfig
from palm_client.usage import UsageError

MM = 1000.0


class XArmError(RuntimeError):
    pass


def _check(call: str, ret: Any) -> Any:
    """SDK calls return a code, or (code, value); code 0 is success."""
    code, value = (ret[0], ret[1]) if isinstance(ret, tuple) else (ret, None)
    if code != 0:
        raise XArmError(f"xArm {call}: SDK returned code {code} (expected 0); see the SDK's API code table")
    return value


class XArmRobot:
    """The subset of `xarm.wrapper.XArmAPI` the driver uses, in metres / radians / {0, 1}.

    `api` is an XArmAPI (or the virtual one in tests). With dry_run, motion commands are printed
    (and recorded in `dry_commands`) instead of sent; the pose then follows the commanded targets.
    """

    MOTION_CALLS = (
        "motion_enable",
        "set_mode",
        "set_state",
        "set_servo_cartesian",
        "set_gripper_position",
        "set_gripper_g2_position",
        "set_gripper_enable",
        "set_gripper_mode",
        "set_gripper_speed",
        "emergency_stop",
    )

    def __init__(self, api: Any, cfg: ArmConfig, dry_run: bool = False, echo: Callable[[str], None] = print):
        self.api = api
        self.cfg = cfg
        self.dry_run = dry_run
        self.echo = echo
        self.dry_commands: list[tuple[str, tuple, dict]] = []
        self._dry_pose: np.ndarray | None = None
        self._gripper_state = 0.0
        self._last_gripper_cmd: float | None = None
        self.stopped = False

    # -- plumbing
    def _motion(self, name: str, *args, **kwargs) -> Any:
        if self.dry_run:
            self.dry_commands.append((name, args, kwargs))
            shown = ", ".join(
                [
                    *(
                        f"{a!r}" if not isinstance(a, list) else "[" + ", ".join(f"{v:.2f}" for v in a) + "]"
                        for a in args
                    ),
                    *(f"{k}={v!r}" for k, v in kwargs.items()),
                ]
            )
            self.echo(f"[dry-run] arm.{name}({shown})")
            return 0
        return _check(name, getattr(self.api, name)(*args, **kwargs))

    # -- setup and teardown
    def start(self) -> None:
        """Clear errors, enable motion, enter Cartesian servo mode, enable the gripper."""
        if not self.dry_run:
            _check("clean_error", self.api.clean_error())
        self._motion("motion_enable", enable=True)
        self._motion("set_mode", 1)  # servo motion mode: set_servo_cartesian needs it
        self._motion("set_state", 0)
        self._motion("set_gripper_enable", True)
        if self.cfg.gripper == "pulse":
            self._motion("set_gripper_mode", 0)
            self._motion("set_gripper_speed", self.cfg.gripper_speed)
        self.stopped = False

    def stop(self) -> None:
        """Stop motion now (state 4). Safe to call from the watchdog thread, and more than once."""
        self.stopped = True
        try:
            self._motion("set_state", 4)
        except Exception as e:  # noqa: BLE001 - stopping must not raise over the original error
            self.echo(f"palm-xarm: set_state(4) failed: {e}")

    def disconnect(self) -> None:
        try:
            self.api.disconnect()
        except Exception as e:  # noqa: BLE001 - teardown: report, do not mask the run's outcome
            self.echo(f"palm-xarm: disconnect failed: {e}")

    # -- reading
    def pose(self) -> np.ndarray:
        """(6,) x, y, z (m), roll, pitch, yaw (rad)."""
        if self.dry_run and self._dry_pose is not None:
            return self._dry_pose.copy()
        p = np.asarray(_check("get_position", self.api.get_position(is_radian=False))[:6], np.float64)
        pose = np.concatenate([p[:3] / MM, np.deg2rad(p[3:6])])
        if self.dry_run:
            self._dry_pose = pose.copy()
        return pose

    def gripper(self) -> float:
        """Gripper state in policy units, 0 open / 1 closed: the last command once one was sent
        (as in the simulator and LIBERO: a gripper closed on a fruit stops half way and must still
        read as closed), before that the measured position thresholded half way."""
        if self._last_gripper_cmd is not None:
            return self._gripper_state
        call = "get_gripper_g2_position" if self.cfg.gripper == "g2" else "get_gripper_position"
        pos = float(_check(call, getattr(self.api, call)()))
        frac = (pos - self.cfg.gripper_open) / (self.cfg.gripper_closed - self.cfg.gripper_open)
        return float(gripper_closed(frac))

    def state(self) -> np.ndarray:
        return np.concatenate([self.pose(), [self.gripper()]]).astype(np.float32)

    # -- commanding
    def servo(self, pose: np.ndarray) -> None:
        mv = [float(v) for v in np.concatenate([pose[:3] * MM, np.rad2deg(pose[3:6])])]
        self._motion("set_servo_cartesian", mv, is_radian=False)
        if self.dry_run:
            self._dry_pose = np.asarray(pose, np.float64).copy()

    def set_gripper(self, closed: float) -> None:
        """closed in [0, 1]; sent only when it changes (the gripper has its own controller)."""
        if self._last_gripper_cmd is not None and abs(closed - self._last_gripper_cmd) < 1e-6:
            return
        self._last_gripper_cmd = closed
        pos = self.cfg.gripper_open + closed * (self.cfg.gripper_closed - self.cfg.gripper_open)
        if self.cfg.gripper == "g2":
            self._motion("set_gripper_g2_position", float(pos), speed=self.cfg.gripper_speed, wait=False)
        else:
            self._motion("set_gripper_position", float(pos), wait=False)
        self._gripper_state = float(gripper_closed(closed))


def connect_xarm(ip: str) -> Any:
    try:
        from xarm.wrapper import XArmAPI
    except ImportError as e:
        raise UsageError(
            "arm.ip", "the xArm SDK is not installed: pip install xarm-python-sdk (or pip install 'palm-client[xarm]')"
        ) from e
    return XArmAPI(ip, is_radian=False)
