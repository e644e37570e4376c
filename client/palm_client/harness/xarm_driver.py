"""palm-xarm: drive a UFACTORY xArm6 (Gripper G2, two cameras) from a PALM policy server.

Each control step (at the server's advertised control rate) reads the cameras and the arm's
end-effector pose and gripper, asks the server for an action chunk when the last one is used up,
passes the next action through the safety filter and streams it to the arm as Cartesian servo
targets (`set_mode(1)`, `set_servo_cartesian`, interpolated at `arm.servo_hz`), plus a gripper
target. Every step is logged (observation timestamps, policy and executed actions, progress,
subtask) to the project's episode format, so real runs can become training data.

Safety, all on by default, all in the config's `safety:` block: a workspace box, a maximum
translation and rotation per step, gripper limits, a watchdog that stops the arm when no Act
result arrives in time (late reply, server gone), and a clean stop on Ctrl-C or any exception
(stop motion, then disconnect). `--dry-run` runs the whole loop and prints the arm commands
instead of sending them (the arm is only read).

The SDK (`pip install xarm-python-sdk`, or the `xarm` extra) is imported only when the driver
connects to a real arm. Units on the SDK side are the SDK's defaults, millimetres and degrees
(every call passes is_radian=False explicitly); on the policy side metres and radians.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from palm_client import ChunkExecutor
from palm_client.contract import CONTROL_HZ, gripper_closed
from palm_client.harness.xarm_cameras import CameraConfig, CameraRig, open_camera
from palm_client.harness.xarm_safety import SafeCommand, SafetyFilter, SafetyLimits, Watchdog

MM = 1000.0

# ------------------------------------------------------------------------------------------------
# Config
# ------------------------------------------------------------------------------------------------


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
            raise ValueError(f"config: unknown keys {sorted(unknown)}; expected arm, cameras, safety, log_dir, control_hz")
        arm = d.get("arm") or {}
        bad = set(arm) - set(ArmConfig.__dataclass_fields__)
        if bad:
            raise ValueError(f"arm: unknown keys {sorted(bad)}; expected some of {sorted(ArmConfig.__dataclass_fields__)}")
        cams = {name: CameraConfig.from_dict(name, c or {}) for name, c in (d.get("cameras") or {}).items()}
        return cls(arm=ArmConfig(**arm), cameras=cams, safety=SafetyLimits.from_dict(d.get("safety")),
                   log_dir=d.get("log_dir", "runs/xarm"), control_hz=d.get("control_hz"))

    @classmethod
    def load(cls, path: str | Path) -> "DriverConfig":
        """YAML (needs pyyaml, which the main package has; a client-only install may not) or JSON."""
        text = Path(path).read_text()
        if str(path).endswith(".json"):
            return cls.from_dict(json.loads(text) or {})
        try:
            import yaml
        except ImportError:
            raise SystemExit(f"palm-xarm: reading {path} needs pyyaml (pip install pyyaml), or give a .json config") from None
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


# ------------------------------------------------------------------------------------------------
# The arm, in the project's units
# ------------------------------------------------------------------------------------------------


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

    MOTION_CALLS = ("motion_enable", "set_mode", "set_state", "set_servo_cartesian",
                    "set_gripper_position", "set_gripper_g2_position", "set_gripper_enable", "set_gripper_mode",
                    "set_gripper_speed", "emergency_stop")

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
            shown = ", ".join([*(f"{a!r}" if not isinstance(a, list) else "[" + ", ".join(f"{v:.2f}" for v in a) + "]"
                                 for a in args), *(f"{k}={v!r}" for k, v in kwargs.items())])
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
        raise SystemExit("palm-xarm: the xArm SDK is not installed: pip install xarm-python-sdk "
                         "(or pip install 'palm-client[xarm]')") from e
    return XArmAPI(ip, is_radian=False)


# ------------------------------------------------------------------------------------------------
# Episode log
# ------------------------------------------------------------------------------------------------


class StepLog:
    """Every step of one run, written as one episode of the project's dataset format.

    Uses palm.data.format (HDF5) when `palm` is importable; on a torch-free robot PC without it,
    writes `episode_NNNNNN.npz` (the same arrays) plus `episode_NNNNNN.json` (everything else).
    """

    def __init__(self, instruction: str, cameras: list[str]):
        self.instruction = instruction
        self.images: dict[str, list[np.ndarray]] = {c: [] for c in cameras}
        self.rows: dict[str, list] = {k: [] for k in ("state", "action", "policy_action", "stage", "progress")}
        self.steps: list[dict] = []
        self.subtasks: list[str] = []

    def add(self, images, state, action, policy_action, stage, progress, subtask, meta: dict) -> None:
        for c, img in images.items():
            self.images[c].append(img)
        for k, v in (("state", state), ("action", action), ("policy_action", policy_action),
                     ("stage", stage), ("progress", progress)):
            self.rows[k].append(v)
        while len(self.subtasks) <= stage:
            self.subtasks.append(subtask if len(self.subtasks) == stage else "")
        self.steps.append(meta)

    def __len__(self) -> int:
        return len(self.steps)

    def write(self, root: str | Path, info: dict) -> Path | None:
        if not self.steps:
            return None
        root = Path(root)
        root.mkdir(parents=True, exist_ok=True)
        arrays = {
            "state": np.asarray(self.rows["state"], np.float32),
            "action": np.asarray(self.rows["action"], np.float32),
            "stage": np.asarray(self.rows["stage"], np.int64),
            "progress": np.clip(np.asarray(self.rows["progress"], np.float32), 0, 1),
        }
        images = {c: np.stack(v).astype(np.uint8) for c, v in self.images.items()}
        info = {**info, "source": "palm-xarm", "policy_action": np.asarray(self.rows["policy_action"]).tolist(),
                "steps": self.steps}
        subtasks = [s or self.instruction for s in self.subtasks]
        try:
            from palm.data import format as fmt
        except ImportError:
            fmt = None
        if fmt is not None:
            index_path = root / fmt.INDEX_FILE
            entries = json.loads(index_path.read_text())["episodes"] if index_path.exists() else []
            idx = 1 + max((e["index"] for e in entries), default=-1)
            ep = fmt.Episode(instruction=self.instruction, images=images, subtasks=subtasks, info=info, **arrays)
            entries.append(fmt.write_episode(root, ep, idx))
            fmt.write_index(root, entries, {"cameras": list(images), "source": "palm-xarm"})
            return root / fmt.episode_filename(idx)
        idx = len(list(root.glob("episode_*.npz")))
        path = root / f"episode_{idx:06d}.npz"
        np.savez_compressed(path, **arrays, **{f"images_{c}": v for c, v in images.items()})
        (root / f"episode_{idx:06d}.json").write_text(json.dumps(
            {"instruction": self.instruction, "subtasks": subtasks, "info": info}, default=float))
        return path


# ------------------------------------------------------------------------------------------------
# The control loop
# ------------------------------------------------------------------------------------------------


@dataclass
class RunReport:
    steps: int = 0
    acts: int = 0
    outcome: str = "running"  # done | max_steps | watchdog | interrupted | error
    reason: str = ""
    clamps: dict[str, int] = field(default_factory=dict)
    log_path: str | None = None
    overruns: int = 0  # control steps that took longer than the period


class XArmDriver:
    """One policy-driven episode on one arm: the loop, the safety filter, the watchdog, the log."""

    def __init__(self, client: Any, robot: XArmRobot, rig: CameraRig, cfg: DriverConfig,
                 echo: Callable[[str], None] = print):
        self.client = client
        self.robot = robot
        self.rig = rig
        self.cfg = cfg
        self.filter = SafetyFilter(cfg.safety)
        self.echo = echo
        meta = client.metadata
        self.control_hz = float(cfg.control_hz or meta.get("control_hz") or CONTROL_HZ)

    def _stop_from_watchdog(self, reason: str) -> None:
        self.echo(f"palm-xarm: {reason}: stopping the arm")
        self.robot.stop()

    def run(self, instruction: str, max_steps: int, seed: int = 0, subtasks: list[str] | None = None) -> RunReport:
        report = RunReport()
        period = 1.0 / self.control_hz
        n_servo = max(1, int(round(self.cfg.arm.servo_hz / self.control_hz)))
        log = StepLog(instruction, list(self.rig.sizes))
        watchdog = Watchdog(self.cfg.safety.act_timeout_s, self._stop_from_watchdog)
        ep = None
        try:
            self.robot.start()
            ep = self.client.reset(instruction, subtasks=subtasks, seed=seed)
            watchdog.start()
            executor = ChunkExecutor(ep, replan="chunk", control_hz=self.control_hz)
            k = 0  # index of this step's action within the current chunk
            next_tick = time.monotonic()
            while report.steps < max_steps:
                if watchdog.tripped.is_set():
                    report.outcome, report.reason = "watchdog", watchdog.reason
                    break
                watchdog.feed()  # the loop is alive; only a stall or a late Act lets it expire
                images, stamps = self.rig.read()
                state = self.robot.state()
                acting = executor.needs_act()
                t = time.perf_counter()
                action = executor.step(images, state).astype(np.float64)
                rtt = 1000.0 * (time.perf_counter() - t) if acting else None
                if watchdog.tripped.is_set():  # the reply came, but too late: the arm is stopped
                    report.outcome, report.reason = "watchdog", watchdog.reason
                    break
                res = executor.last
                k = 0 if acting else k + 1
                report.acts = executor.acts
                progress = float(np.asarray(res.progress)[min(k, len(res.progress) - 1)])
                pose = state[:6].astype(np.float64)
                cmd = self.filter.apply(pose, action)
                for c in cmd.clamps:
                    report.clamps[c] = report.clamps.get(c, 0) + 1
                self._execute(pose, cmd, next_tick, period, n_servo)
                executed = np.concatenate([cmd.pose[:3] - pose[:3], cmd.pose[3:] - pose[3:], [cmd.gripper]])
                executed[3:6] = (executed[3:6] + np.pi) % (2 * np.pi) - np.pi
                log.add(images, state, executed, action, int(res.subtask_index), progress,
                        res.subtask_instruction or instruction,
                        {"t": time.time(), "obs_time": stamps, "act_rtt_ms": rtt, "clamps": cmd.clamps,
                         "seq": int(res.seq)})
                report.steps += 1
                next_tick += period
                now = time.monotonic()
                if now > next_tick:
                    report.overruns += 1
                    next_tick = now
                if res.episode_done and executor.needs_act():
                    report.outcome = "done"
                    break
            else:
                report.outcome = "max_steps"
        except KeyboardInterrupt:
            report.outcome, report.reason = "interrupted", "Ctrl-C"
        except Exception as e:  # noqa: BLE001 - any failure: stop the arm first, then report
            if watchdog.tripped.is_set():
                report.outcome, report.reason = "watchdog", f"{watchdog.reason}; then {type(e).__name__}: {e}"
            else:
                report.outcome, report.reason = "error", f"{type(e).__name__}: {e}"
        finally:
            watchdog.close()
            self.robot.stop()  # stop motion first ...
            self.echo(f"palm-xarm: motion stopped (set_state(4)) after {report.steps} steps: {report.outcome}")
            if ep is not None:
                try:
                    ep.end()
                except Exception:  # noqa: BLE001 - the server may be gone; the arm is stopped already
                    pass
            if self.cfg.log_dir:
                path = log.write(self.cfg.log_dir, {"outcome": report.outcome, "reason": report.reason,
                                                    "control_hz": self.control_hz, "dry_run": self.robot.dry_run})
                report.log_path = str(path) if path else None
        return report

    def _execute(self, pose: np.ndarray, cmd: SafeCommand, tick: float, period: float, n_servo: int) -> None:
        """Stream the step's target as n_servo interpolated servo targets across the period."""
        self.robot.set_gripper(cmd.gripper)
        drot = (cmd.pose[3:] - pose[3:] + np.pi) % (2 * np.pi) - np.pi
        for k in range(1, n_servo + 1):
            if self.robot.stopped:
                raise XArmError("arm stopped during the step (watchdog)")
            a = k / n_servo
            target = np.concatenate([pose[:3] + a * (cmd.pose[:3] - pose[:3]), pose[3:] + a * drot])
            self.robot.servo(target)
            delay = tick + a * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)


# ------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="palm-xarm", formatter_class=argparse.RawDescriptionHelpFormatter, description=__doc__,
        epilog="""examples:
  palm-xarm --print-config > xarm.yaml                      # then edit ip, camera serials, box
  palm-xarm --config xarm.yaml --server grpc://gpu-box:50051 --dry-run \\
      --instruction "Put the pineapple on the white plate, the grape on the white bowl, and the orange on the blue bowl."
  palm-xarm --config xarm.yaml --server zmq://gpu-box:5555 --max-steps 900 --instruction "..."

Exit status: 0 when the episode ended (server done or --max-steps), 2 when the watchdog stopped
the arm, 3 on another error, 130 on Ctrl-C. The arm is stopped (set_state(4)) and disconnected in
every case.""")
    p.add_argument("--server", help="policy server URL: grpc://HOST:PORT or zmq://HOST:PORT")
    p.add_argument("--config", help="YAML config (arm, cameras, safety, log_dir); see --print-config")
    p.add_argument("--instruction", help="the task instruction sent with Reset")
    p.add_argument("--subtask", action="append", default=None,
                   help="subtask instruction, in order (repeatable; default: the server's own split)")
    p.add_argument("--max-steps", type=int, default=600, help="control steps before the episode ends (default 600)")
    p.add_argument("--seed", type=int, default=0, help="episode seed for the policy's sampling noise (default 0)")
    p.add_argument("--ip", help="override arm.ip from the config")
    p.add_argument("--dry-run", action="store_true", help="run the loop, print arm commands, send none")
    p.add_argument("--no-log", action="store_true", help="do not write the episode log")
    p.add_argument("--print-config", action="store_true", help="print an example config and exit")
    return p


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.print_config:
        print(EXAMPLE_CONFIG, end="")
        return 0
    for name in ("server", "config", "instruction"):
        if getattr(args, name) is None:
            raise SystemExit(f"palm-xarm: --{name} is required (see --help)")
    if not Path(args.config).is_file():
        raise SystemExit(f"palm-xarm: --config: no such file {args.config!r} (palm-xarm --print-config writes an example)")
    try:
        cfg = DriverConfig.load(args.config)
    except ValueError as e:
        raise SystemExit(f"palm-xarm: {args.config}: {e}") from None
    if args.ip:
        cfg.arm.ip = args.ip
    if args.no_log:
        cfg.log_dir = None

    from palm_client import PolicyClient, errors

    # A late chunk is a stale chunk: no retries, and a timeout just above the watchdog's.
    try:
        client = PolicyClient.connect(args.server, timeout_s=2 * cfg.safety.act_timeout_s, retries=0)
    except errors.PolicyError as e:
        raise SystemExit(f"palm-xarm: cannot use the server at {args.server}: {e}") from None
    sizes = {c["name"]: int(c["height"]) for c in client.metadata["cameras"]}
    cams = {}
    robot = None
    try:
        if cfg.arm.ip == "virtual":
            # The fruit-table simulator's arm and cameras (needs `palm` installed): a full dry
            # rehearsal of the real path. One servo target per control step = one sim step.
            from palm_client.harness.xarm_virtual import VirtualCamera, VirtualXArm

            api = VirtualXArm(image_size=max(sizes.values()), seed=args.seed)
            cams = {name: VirtualCamera(api, name) for name in sizes}
            cfg.arm.servo_hz = cfg.control_hz or float(client.metadata.get("control_hz") or CONTROL_HZ)
        else:
            for name in sizes:
                if name not in cfg.cameras:
                    raise SystemExit(f"cameras.{name}: the server expects a camera named {name!r}; add it to {args.config}")
                cams[name] = open_camera(cfg.cameras[name])
            api = connect_xarm(cfg.arm.ip)
        rig = CameraRig(cams, sizes)
        robot = XArmRobot(api, cfg.arm, dry_run=args.dry_run)
        # SIGTERM (systemd, docker stop) takes the same clean-stop path as Ctrl-C.
        signal.signal(signal.SIGTERM, _raise_interrupt)
        driver = XArmDriver(client, robot, rig, cfg)
        print(f"palm-xarm: {cfg.arm.ip} at {driver.control_hz:g} Hz, server {args.server}"
              f"{' (dry run)' if args.dry_run else ''}", flush=True)
        report = driver.run(args.instruction, args.max_steps, seed=args.seed, subtasks=args.subtask)
    finally:
        for cam in cams.values():
            cam.close()
        if robot is not None:
            robot.disconnect()
        client.close()
    clamps = ", ".join(f"{k} x{v}" for k, v in sorted(report.clamps.items())) or "none"
    print(f"palm-xarm: {report.outcome} after {report.steps} steps ({report.acts} Acts); clamps: {clamps}; "
          f"overruns: {report.overruns}{'; ' + report.reason if report.reason else ''}"
          f"{'; log ' + report.log_path if report.log_path else ''}")
    return {"done": 0, "max_steps": 0, "watchdog": 2, "interrupted": 130}.get(report.outcome, 3)


if __name__ == "__main__":
    sys.exit(main())
