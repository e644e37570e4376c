"""A virtual xArm: the fruit-table simulator's arm behind the subset of `XArmAPI` the driver uses.

It speaks the SDK's conventions exactly: millimetres and degrees unless is_radian is given,
return codes (0 ok, -2 NOT_READY when motion is not enabled or the arm is stopped, 51
MODE_IS_NOT_CORRECT when servo commands arrive outside mode 1), `(code, value)` tuples from the
getters, the G2 gripper in mm (0..84) and the classic gripper in pulses (0..850). Each accepted
`set_servo_cartesian` advances the physics by one simulator control step (0.1 s), so the driver's
closed loop runs against real contacts, IK and joint limits: run the driver with
`arm.servo_hz` equal to the control rate, as `python -m palm.sim.xarm_virtual` does: palm-xarm
itself (the client's real driver, its flags and its config) on this arm and its cameras.

    python -m palm.sim.xarm_virtual --server grpc://127.0.0.1:50051 --config xarm.yaml --instruction "..."

(with `arm: {ip: virtual}` in xarm.yaml). The driver lives in the torch-free client, which never
imports palm; this module, on the palm side, hands it the simulated arm.

Every call is recorded in `calls` (name, args, kwargs), which is how tests see what was sent.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

NOT_READY = -2
MODE_IS_NOT_CORRECT = 51
G2_MAX_MM = 84.0
PULSE_OPEN = 850.0


class VirtualXArm:
    """XArmAPI subset on a `palm.sim.env.FruitTableEnv`."""

    def __init__(self, env: Any = None, is_radian: bool = False, image_size: int = 128, seed: int = 0):
        if env is None:
            from palm.sim.env import FruitTableEnv

            env = FruitTableEnv(image_size=image_size)
            env.reset(seed=seed)
        self.env = env
        self.default_is_radian = is_radian
        self.calls: list[tuple[str, tuple, dict]] = []
        self.connected = True
        self.mode = 0
        self.state = 4  # stopped until motion_enable + set_state(0)
        self._enabled = False
        self._gripper_enabled = False
        self._gripper_closed = bool(env.gripper_closed)
        self._lock = threading.Lock()  # the watchdog thread may call set_state(4) mid-step
        self.obs = {"images": env.images(), "state": env.state()}
        self._finger_qadr = [env.model.joint(n).qposadr[0] for n in ("finger_left", "finger_right")]

    def _log(self, name: str, *args, **kwargs) -> None:
        self.calls.append((name, args, kwargs))

    # ------------------------------------------------------------------ connection and state
    def connect(self, port=None, **kwargs) -> None:
        self._log("connect", port)
        self.connected = True

    def disconnect(self) -> None:
        self._log("disconnect")
        self.connected = False

    def clean_error(self) -> int:
        self._log("clean_error")
        return 0

    def clean_warn(self) -> int:
        self._log("clean_warn")
        return 0

    def motion_enable(self, enable=True, servo_id=None) -> int:
        self._log("motion_enable", enable=enable)
        self._enabled = bool(enable)
        return 0

    def set_mode(self, mode=0, detection_param=0) -> int:
        self._log("set_mode", mode)
        self.mode = int(mode)
        return 0

    def set_state(self, state=0) -> int:
        self._log("set_state", state)
        with self._lock:
            if state == 0 and not self._enabled:
                return NOT_READY
            self.state = int(state)
        return 0

    def get_state(self) -> tuple[int, int]:
        return 0, self.state

    def emergency_stop(self) -> int:
        self._log("emergency_stop")
        self.state = 4
        return 0

    @property
    def moved(self) -> int:
        """How many servo targets were executed (physics steps taken)."""
        return sum(1 for c in self.calls if c[0] == "set_servo_cartesian")

    # ------------------------------------------------------------------ pose
    def get_position(self, is_radian=None) -> tuple[int, list[float]]:
        rad = self.default_is_radian if is_radian is None else is_radian
        pos, rpy = self.env.tcp_pose()
        ang = rpy if rad else np.rad2deg(rpy)
        return 0, [*(pos * 1000.0).tolist(), *np.asarray(ang).tolist()]

    def set_servo_cartesian(
        self, mvpose, speed=None, mvacc=None, mvtime=0, is_radian=None, is_tool_coord=False, **kwargs
    ) -> int:
        self._log("set_servo_cartesian", list(mvpose), is_radian=is_radian)
        with self._lock:
            if not self.connected or not self._enabled or self.state != 0:
                return NOT_READY
            if self.mode != 1:
                return MODE_IS_NOT_CORRECT
            if is_tool_coord:
                raise NotImplementedError("VirtualXArm.set_servo_cartesian: is_tool_coord=True is not modelled")
            rad = self.default_is_radian if is_radian is None else is_radian
            target = np.asarray(mvpose, np.float64)
            pos = target[:3] / 1000.0
            rpy = target[3:6] if rad else np.deg2rad(target[3:6])
            env = self.env
            drot = (rpy - env.target_rpy + np.pi) % (2 * np.pi) - np.pi
            action = np.concatenate([pos - env.target_pos, drot, [float(self._gripper_closed)]])
            self.obs, _, _, _, self.info = env.step(action)
        return 0

    # ------------------------------------------------------------------ gripper
    def set_gripper_enable(self, enable, **kwargs) -> int:
        self._log("set_gripper_enable", enable)
        self._gripper_enabled = bool(enable)
        return 0

    def set_gripper_mode(self, mode, **kwargs) -> int:
        self._log("set_gripper_mode", mode)
        return 0

    def set_gripper_speed(self, speed, **kwargs) -> int:
        self._log("set_gripper_speed", speed)
        return 0

    def _set_closed(self, frac_open: float) -> int:
        if not self._gripper_enabled:
            return NOT_READY
        # The sim's gripper is binary (position servo to open or closed), as the policy's command.
        self._gripper_closed = frac_open < 0.5
        return 0

    def set_gripper_g2_position(self, pos, speed=100, force=50, wait=False, timeout=None, **kwargs) -> int:
        self._log("set_gripper_g2_position", pos, speed=speed, wait=wait)
        return self._set_closed(min(max(float(pos), 0.0), G2_MAX_MM) / G2_MAX_MM)

    def set_gripper_position(self, pos, wait=False, speed=None, auto_enable=False, timeout=None, **kwargs) -> int:
        self._log("set_gripper_position", pos, wait=wait)
        return self._set_closed(min(max(float(pos), 0.0), PULSE_OPEN) / PULSE_OPEN)

    def _opening(self) -> float:
        """Measured finger opening as a fraction of the full travel."""
        from palm.sim.scene import FINGER_TRAVEL

        q = self.env.data.qpos[self._finger_qadr]
        return float(np.clip(np.mean(q) / FINGER_TRAVEL, 0.0, 1.0))

    def get_gripper_g2_position(self, **kwargs) -> tuple[int, float]:
        return 0, self._opening() * G2_MAX_MM

    def get_gripper_position(self, **kwargs) -> tuple[int, float]:
        return 0, self._opening() * PULSE_OPEN


class VirtualCamera:
    """A camera of the simulator, read from the virtual arm's latest observation."""

    def __init__(self, arm: VirtualXArm, name: str):
        self.arm = arm
        self.name = name

    def read(self) -> tuple[np.ndarray, float]:
        import time

        return self.arm.obs["images"][self.name].copy(), time.time()

    def close(self) -> None:
        pass


def make_virtual_arm(sizes: dict[str, int], seed: int) -> tuple[VirtualXArm, dict[str, VirtualCamera]]:
    """palm-xarm's `virtual` hook: the arm and one camera per server camera."""
    api = VirtualXArm(image_size=max(sizes.values()), seed=seed)
    return api, {name: VirtualCamera(api, name) for name in sizes}


def main(argv: list[str] | None = None) -> int:
    from palm_client.harness import xarm_driver

    return xarm_driver.main(argv, virtual=make_virtual_arm)


if __name__ == "__main__":
    raise SystemExit(main())
