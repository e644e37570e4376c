"""palm-xarm's configuration: the arm, its cameras, the safety limits and the log directory, read
from one YAML (or JSON) file; `EXAMPLE_CONFIG` is what `palm-xarm --print-config` prints."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from palm_client.harness.xarm_cameras import CameraConfig
from palm_client.harness.xarm_safety import SafetyLimits
from palm_client.usage import UsageError


@dataclass
class ArmConfig:
    """The arm and its gripper.

    ip: the controller's address. gripper: "g2" (xArm Gripper G2: set_gripper_g2_position, mm)
    or "pulse" (the classic xArm gripper: set_gripper_position, 0..850 pulses). gripper_open /
    gripper_closed: the SDK positions for the policy's 0 (open) and 1 (closed). gripper_speed:
    G2 mm/s or pulse r/min. servo_hz: rate of the interpolated set_servo_cartesian stream.
    """

    ip: str = "192.168.1.185"
    gripper: str = "g2"
    gripper_open: float = 84.0
    gripper_closed: float = 0.0
    gripper_speed: float = 100.0
    servo_hz: float = 100.0

    def __post_init__(self) -> None:
        if self.gripper not in ("g2", "pulse"):
            raise ValueError(f"arm.gripper: expected 'g2' or 'pulse', got {self.gripper!r}")
        if not self.servo_hz > 0:
            raise ValueError(f"arm.servo_hz: expected > 0, got {self.servo_hz}")
        if self.gripper_open == self.gripper_closed:
            raise ValueError("arm.gripper_open / gripper_closed: expected two different positions")


@dataclass
class DriverConfig:
    """The whole driver config (YAML, see `palm-xarm --print-config`)."""

    arm: ArmConfig = field(default_factory=ArmConfig)
    cameras: dict[str, CameraConfig] = field(default_factory=dict)
    safety: SafetyLimits = field(default_factory=SafetyLimits)
    log_dir: str | None = "runs/xarm"
    control_hz: float | None = None  # None: the server's advertised rate

    @classmethod
    def from_dict(cls, d: dict) -> "DriverConfig":
        d = dict(d or {})
        unknown = set(d) - {"arm", "cameras", "safety", "log_dir", "control_hz"}
        if unknown:
            raise ValueError(
                f"config: unknown keys {sorted(unknown)}; expected arm, cameras, safety, log_dir, control_hz"
            )
        arm = d.get("arm") or {}
        bad = set(arm) - set(ArmConfig.__dataclass_fields__)
        if bad:
            raise ValueError(
                f"arm: unknown keys {sorted(bad)}; expected some of {sorted(ArmConfig.__dataclass_fields__)}"
            )
        cams = {name: CameraConfig.from_dict(name, c or {}) for name, c in (d.get("cameras") or {}).items()}
        return cls(
            arm=ArmConfig(**arm),
            cameras=cams,
            safety=SafetyLimits.from_dict(d.get("safety")),
            log_dir=d.get("log_dir", "runs/xarm"),
            control_hz=d.get("control_hz"),
        )

    @classmethod
    def load(cls, path: str | Path) -> "DriverConfig":
        """YAML (needs pyyaml, which the main package has; a client-only install may not) or JSON."""
        text = Path(path).read_text()
        if str(path).endswith(".json"):
            return cls.from_dict(json.loads(text) or {})
        try:
            import yaml
        except ImportError:
            raise UsageError(
                "--config", f"reading {path} needs pyyaml (pip install pyyaml), or give a .json config"
            ) from None
        return cls.from_dict(yaml.safe_load(text) or {})


EXAMPLE_CONFIG = """\
# palm-xarm config. Units: metres, radians, seconds, except the SDK's gripper positions.
arm:
  ip: 192.168.1.185          # the xArm controller
  gripper: g2                # g2 (Gripper G2, mm) or pulse (classic gripper, 0..850)
  gripper_open: 84           # SDK position for policy gripper 0 (open)
  gripper_closed: 0          # SDK position for policy gripper 1 (closed)
  gripper_speed: 100
  servo_hz: 100              # set_servo_cartesian stream rate (interpolated between steps)
cameras:                     # one entry per camera the server advertises
  base:  {kind: auto, serial: "000000000000", width: 640, height: 480, fps: 30}   # eye-on-base D455
  wrist: {kind: auto, serial: "111111111111", width: 640, height: 480, fps: 30}   # eye-in-hand D455
  # or OpenCV: {kind: opencv, device: 0}
safety:
  workspace_min: [0.15, -0.40, 0.02]   # end-effector box, base frame
  workspace_max: [0.70, 0.40, 0.55]
  max_translation_m: 0.02              # per control step
  max_rotation_rad: 0.10               # per control step, each of roll/pitch/yaw
  gripper_min: 0.0                     # policy units, 0 open .. 1 closed
  gripper_max: 1.0
  act_timeout_s: 1.0                   # watchdog: stop the arm when no Act result for this long
log_dir: runs/xarm                     # episode logs (palm.data format); null to disable
control_hz: null                       # null: the server's advertised control rate
"""
