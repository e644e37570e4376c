"""palm-xarm: drive a UFACTORY xArm6 (Gripper G2, two cameras) from a PALM policy server.

Each control step (at the server's advertised control rate) reads the cameras and the arm's
end-effector pose and gripper, asks the server for an action chunk when the last one is used up,
passes the next action through the safety filter and streams it to the arm as Cartesian servo
targets (`set_mode(1)`, `set_servo_cartesian`, interpolated at `arm.servo_hz`), plus a gripper
target. Every step is logged (observation timestamps, policy and executed actions, progress,
subtask) as numpy + JSON (palm_client/harness/xarm_log.py), a format the client owns.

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
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from palm_client import ChunkExecutor
from palm_client.contract import CONTROL_HZ
from palm_client.harness.xarm_cameras import CameraRig, open_camera
from palm_client.harness.xarm_config import EXAMPLE_CONFIG, DriverConfig
from palm_client.harness.xarm_log import StepLog
from palm_client.harness.xarm_robot import XArmError, XArmRobot, connect_xarm
from palm_client.harness.xarm_safety import SafeCommand, SafetyFilter, Watchdog
from palm_client.security import add_connection_args, connect_from_args
from palm_client.usage import ArgumentParser, UsageError, at_least, run_cli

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

    def __init__(
        self, client: Any, robot: XArmRobot, rig: CameraRig, cfg: DriverConfig, echo: Callable[[str], None] = print
    ):
        self.client = client
        self.robot = robot
        self.rig = rig
        self.cfg = cfg
        self.filter = SafetyFilter(cfg.safety)
        self.echo = echo
        meta = client.metadata
        self.control_hz = float(cfg.control_hz or meta.get("control_hz") or CONTROL_HZ)
        # a stop asked from outside (Ctrl-C, SIGTERM): the loop ends at its next servo target,
        # never in the middle of a call, so no lock or socket is left half-used
        self.stop_requested = threading.Event()
        self.stop_reason = ""

    def request_stop(self, reason: str) -> None:
        self.stop_reason = reason
        self.stop_requested.set()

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
            next_tick = time.monotonic()
            while report.steps < max_steps:
                if self.stop_requested.is_set():
                    report.outcome, report.reason = "interrupted", self.stop_reason
                    break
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
                report.acts = executor.acts
                progress = executor.progress
                pose = state[:6].astype(np.float64)
                cmd = self.filter.apply(pose, action)
                for c in cmd.clamps:
                    report.clamps[c] = report.clamps.get(c, 0) + 1
                self._execute(pose, cmd, next_tick, period, n_servo)
                executed = np.concatenate([cmd.pose[:3] - pose[:3], cmd.pose[3:] - pose[3:], [cmd.gripper]])
                executed[3:6] = (executed[3:6] + np.pi) % (2 * np.pi) - np.pi
                log.add(
                    images,
                    state,
                    executed,
                    action,
                    int(res.subtask_index),
                    progress,
                    res.subtask_instruction or instruction,
                    {
                        "t": time.time(),
                        "obs_time": stamps,
                        "act_rtt_ms": rtt,
                        "clamps": cmd.clamps,
                        "seq": int(res.seq),
                    },
                )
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
                path = log.write(
                    self.cfg.log_dir,
                    {
                        "outcome": report.outcome,
                        "reason": report.reason,
                        "control_hz": self.control_hz,
                        "dry_run": self.robot.dry_run,
                    },
                )
                report.log_path = str(path) if path else None
        return report

    def _execute(self, pose: np.ndarray, cmd: SafeCommand, tick: float, period: float, n_servo: int) -> None:
        """Stream the step's target as n_servo interpolated servo targets across the period."""
        self.robot.set_gripper(cmd.gripper)
        drot = (cmd.pose[3:] - pose[3:] + np.pi) % (2 * np.pi) - np.pi
        for k in range(1, n_servo + 1):
            if self.stop_requested.is_set():
                return  # the loop ends the episode before its next step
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
    p = ArgumentParser(
        prog="palm-xarm",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description=__doc__,
        epilog="""examples:
  palm-xarm --print-config > xarm.yaml                      # then edit ip, camera serials, box
  palm-xarm --config xarm.yaml --server grpc://gpu-box:50051 --dry-run \\
      --instruction "Put the pineapple on the white plate, the grape on the white bowl, and the orange on the \
blue bowl."
  palm-xarm --config xarm.yaml --server zmq://gpu-box:5555 --max-steps 900 --instruction "..."

Exit status: 0 when the episode ended (server done or --max-steps), 4 when the watchdog stopped
the arm, 3 on another error, 2 on a usage error (a bad flag or config), 130 on Ctrl-C. The arm is
stopped (set_state(4)) and disconnected in every case.""",
    )
    p.add_argument("--server", help="policy server URL: grpc://HOST:PORT or zmq://HOST:PORT, or replicas H1:P1,H2:P2")
    add_connection_args(p)
    p.add_argument("--config", help="YAML config (arm, cameras, safety, log_dir); see --print-config")
    p.add_argument("--instruction", help="the task instruction sent with Reset")
    p.add_argument(
        "--subtask",
        action="append",
        default=None,
        help="subtask instruction, in order (repeatable; default: the server's own split)",
    )
    p.add_argument(
        "--max-steps", type=at_least(1), default=600, help="control steps before the episode ends (default 600)"
    )
    p.add_argument("--seed", type=int, default=0, help="episode seed for the policy's sampling noise (default 0)")
    p.add_argument("--ip", help="override arm.ip from the config")
    p.add_argument("--dry-run", action="store_true", help="run the loop, print arm commands, send none")
    p.add_argument("--no-log", action="store_true", help="do not write the episode log")
    p.add_argument("--print-config", action="store_true", help="print an example config and exit")
    return p


EXIT_CODES = {"done": 0, "max_steps": 0, "watchdog": 4, "error": 3, "interrupted": 130}  # 2: a usage error


STOP_SIGNALS = {signal.SIGINT: "Ctrl-C", signal.SIGTERM: "SIGTERM"}


def install_stop_handlers(driver: XArmDriver) -> dict[int, Any]:
    """Ctrl-C and SIGTERM (systemd, docker stop) ask `driver` to stop at its next servo target; a
    second one raises KeyboardInterrupt at once. Returns the old handlers (for `signal.signal`)."""

    def on_signal(signum, _frame) -> None:
        if driver.stop_requested.is_set():  # asked twice: do not wait for the loop
            raise KeyboardInterrupt(STOP_SIGNALS[signum])
        driver.request_stop(STOP_SIGNALS[signum])

    if threading.current_thread() is not threading.main_thread():  # handlers live in the main thread only
        return {}
    return {s: signal.signal(s, on_signal) for s in STOP_SIGNALS}


VirtualArm = Callable[[dict[str, int], int], tuple[Any, dict[str, Any]]]  # (camera sizes, seed) -> (api, cameras)


def main(argv: list[str] | None = None, virtual: VirtualArm | None = None) -> int:
    """palm-xarm. `virtual` builds the simulated arm and cameras for `arm.ip: virtual`; the fruit
    table lives on the palm side, so `python -m palm.sim.xarm_virtual` passes it in."""
    return run_cli("palm-xarm", lambda a: drive(a, virtual), argv)


def drive(argv: list[str] | None, virtual: VirtualArm | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.print_config:
        print(EXAMPLE_CONFIG, end="")
        return 0
    for name in ("server", "config", "instruction"):
        if getattr(args, name) is None:
            raise UsageError(f"--{name}", "required, not given (see palm-xarm --help)")
    if not Path(args.config).is_file():
        raise UsageError("--config", f"no such file {args.config!r} (palm-xarm --print-config writes an example)")
    try:
        cfg = DriverConfig.load(args.config)
    except ValueError as e:
        raise UsageError("--config", f"{args.config}: {e}") from None
    if args.ip:
        cfg.arm.ip = args.ip
    if args.no_log:
        cfg.log_dir = None
    if cfg.arm.ip == "virtual" and virtual is None:
        raise UsageError(
            "arm.ip",
            "virtual is the fruit-table simulator's arm: run python -m palm.sim.xarm_virtual "
            "with the same flags (it needs the palm package)",
        )
    # A late chunk is a stale chunk: no retries, and a timeout just above the watchdog's.
    client = connect_from_args(
        args, args.server, 0.0, prog="palm-xarm", timeout_s=2 * cfg.safety.act_timeout_s, retries=0
    )
    sizes = {c["name"]: int(c["height"]) for c in client.metadata["cameras"]}
    cams = {}
    robot = None
    old_handlers: dict[int, Any] = {}
    try:
        if cfg.arm.ip == "virtual":
            # A full dry rehearsal of the real path. One servo target per control step = one sim step.
            api, cams = virtual(sizes, args.seed)
            cfg.arm.servo_hz = cfg.control_hz or float(client.metadata.get("control_hz") or CONTROL_HZ)
        else:
            for name in sizes:
                if name not in cfg.cameras:
                    raise UsageError(
                        f"cameras.{name}", f"the server expects a camera named {name!r}; add it to {args.config}"
                    )
                cams[name] = open_camera(cfg.cameras[name])
            api = connect_xarm(cfg.arm.ip)
        rig = CameraRig(cams, sizes)
        robot = XArmRobot(api, cfg.arm, dry_run=args.dry_run)
        driver = XArmDriver(client, robot, rig, cfg)
        old_handlers = install_stop_handlers(driver)
        print(
            f"palm-xarm: {cfg.arm.ip} at {driver.control_hz:g} Hz, server {args.server}"
            f"{' (dry run)' if args.dry_run else ''}",
            flush=True,
        )
        report = driver.run(args.instruction, args.max_steps, seed=args.seed, subtasks=args.subtask)
    finally:
        for sig, handler in old_handlers.items():
            signal.signal(sig, handler)
        for cam in cams.values():
            cam.close()
        if robot is not None:
            robot.disconnect()
        client.close()
    clamps = ", ".join(f"{k} x{v}" for k, v in sorted(report.clamps.items())) or "none"
    print(
        f"palm-xarm: {report.outcome} after {report.steps} steps ({report.acts} Acts); clamps: {clamps}; "
        f"overruns: {report.overruns}{'; ' + report.reason if report.reason else ''}"
        f"{'; log ' + report.log_path if report.log_path else ''}"
    )
    return EXIT_CODES.get(report.outcome, EXIT_CODES["error"])


if __name__ == "__main__":
    sys.exit(main())
