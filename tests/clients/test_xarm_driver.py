"""palm-xarm's real code path against the virtual xArm (the fruit-table arm behind the XArmAPI
subset) and a real `palm-serve --preset tiny --random-init` on loopback."""

from __future__ import annotations

import os
import signal
import time

import cv2
import numpy as np
import pytest
import yaml

from palm_client import PolicyClient
from palm_client.harness import xarm_driver
from palm_client.harness.xarm_cameras import CameraConfig, CameraRig, OpenCVCamera, square_resize
from palm_client.harness.xarm_driver import DriverConfig, XArmDriver, XArmRobot
from palm_client.harness.xarm_safety import SafetyLimits
from palm_client.harness.xarm_log import StepLog, read_step_log
from palm.sim import xarm_virtual
from palm.sim.xarm_virtual import VirtualCamera, VirtualXArm

INSTRUCTION = "Put the pineapple on the white plate, the grape on the white bowl, and the orange on the blue bowl."
MOTION = set(XArmRobot.MOTION_CALLS)


def make_driver(url, tmp_path, safety=None, dry_run=False, seed=0, camera_hook=None):
    client = PolicyClient.connect(url, timeout_s=5.0, retries=0)
    api = VirtualXArm(image_size=128, seed=seed)
    cfg = DriverConfig(safety=safety or SafetyLimits(), log_dir=str(tmp_path / "log"))
    cfg.arm.servo_hz = client.metadata["control_hz"]  # one servo target per sim step
    cams = {n: VirtualCamera(api, n) for n in ("base", "wrist")}
    if camera_hook is not None:
        cams["base"] = camera_hook(cams["base"])
    rig = CameraRig(cams, {c["name"]: c["height"] for c in client.metadata["cameras"]})
    robot = XArmRobot(api, cfg.arm, dry_run=dry_run, echo=lambda s: None)
    return XArmDriver(client, robot, rig, cfg, echo=lambda s: None), api, client


def test_full_episode_closed_loop_and_log(palm_serve, tmp_path):
    driver, api, client = make_driver(palm_serve["grpc"], tmp_path)
    start = np.array(api.get_position()[1])
    report = driver.run(INSTRUCTION, max_steps=12, seed=3)
    client.close()
    assert report.outcome == "max_steps", report.reason
    assert report.steps == 12 and report.acts == 4  # chunks of 3
    # the SDK saw exactly the start-up sequence, 12 servo targets in mm/deg, then the stop
    names = [c[0] for c in api.calls]
    assert names[:4] == ["clean_error", "motion_enable", "set_mode", "set_state"]
    assert api.calls[2][1] == (1,) and api.calls[3][1] == (0,)
    assert names.count("set_servo_cartesian") == 12 and names[-1] == "set_state" and api.calls[-1][1] == (4,)
    assert all(c[2]["is_radian"] is False for c in api.calls if c[0] == "set_servo_cartesian")
    assert api.state == 4
    # the arm really moved (physics), within the per-step limit
    end = np.array(api.get_position()[1])
    assert np.linalg.norm(end[:3] - start[:3]) > 0.1  # mm
    # the log: the client's own numpy + JSON episode
    assert sorted(p.name for p in (tmp_path / "log").iterdir()) == ["episode_000000.json", "episode_000000.npz"]
    arrays, meta = read_step_log(tmp_path / "log" / "episode_000000.npz")
    assert arrays["state"].shape == (12, 7) and arrays["images_base"].shape == (12, 128, 128, 3)
    assert np.all(np.linalg.norm(arrays["action"][:, :3], axis=1) <= SafetyLimits().max_translation_m + 1e-6)
    info = meta["info"]
    assert info["outcome"] == "max_steps" and len(info["steps"]) == 12
    assert sum(s["act_rtt_ms"] is not None for s in info["steps"]) == 4
    assert set(info["steps"][0]["obs_time"]) == {"base", "wrist"}


def test_every_clamp_engages_in_the_closed_loop(palm_serve, tmp_path):
    """Limits far tighter than any random-init action: each clamp engages and the real (simulated)
    arm stays inside the box and within the per-step motion limit."""
    api0 = VirtualXArm(image_size=16, seed=5)
    pos = np.array(api0.get_position()[1][:3]) / 1000.0
    box_lo, box_hi = pos - [0.004, 0.004, 0.003], pos + [0.004, 0.004, 0.003]
    safety = SafetyLimits(workspace_min=tuple(box_lo), workspace_max=tuple(box_hi), max_translation_m=0.002,
                          max_rotation_rad=1e-4, gripper_min=0.2, gripper_max=0.3)
    driver, api, client = make_driver(palm_serve["grpc"], tmp_path, safety=safety, seed=5)
    poses = []
    orig = api.set_servo_cartesian

    def traced(mvpose, **kw):
        code = orig(mvpose, **kw)
        poses.append(np.array(api.get_position()[1]))
        return code

    api.set_servo_cartesian = traced
    report = driver.run(INSTRUCTION, max_steps=24, seed=1)
    client.close()
    assert report.outcome == "max_steps", report.reason
    assert {"max_translation", "max_rotation", "gripper", "workspace"} <= set(report.clamps), report.clamps
    sent = np.array([c[1][0] for c in api.calls if c[0] == "set_servo_cartesian"])
    assert np.all(sent[:, :3] / 1000 >= box_lo - 1e-9) and np.all(sent[:, :3] / 1000 <= box_hi + 1e-9)
    measured = np.array(poses)[:, :3] / 1000
    before = np.vstack([pos, measured[:-1]])  # the pose the driver read before each target
    assert np.linalg.norm(sent[:, :3] / 1000 - before, axis=1).max() <= 0.002 + 1e-6  # per-step limit (state is float32)
    assert np.all(measured >= box_lo - 0.003) and np.all(measured <= box_hi + 0.003)  # tracking error only
    grips = [c[1][0] for c in api.calls if c[0] == "set_gripper_g2_position"]
    assert grips and all(84 * 0.7 - 1e-6 <= g <= 84 * 0.8 + 1e-6 for g in grips)  # 0.2..0.3 closed


class ServerFailsAt:
    """A camera that, on its n-th read (mid-episode), kills the server process (gone: connection
    refused) or freezes it with SIGSTOP (alive but silent: the Act hangs)."""

    def __init__(self, cam, proc, n, how):
        self.cam, self.proc, self.n, self.how, self.reads = cam, proc, n, how, 0
        self.name = cam.name
        self.failed_at = None

    def read(self):
        self.reads += 1
        if self.reads == self.n:
            self.failed_at = time.monotonic()
            if self.how == "kill":
                self.proc.kill()
                self.proc.wait()
            else:
                os.kill(self.proc.pid, signal.SIGSTOP)
        return self.cam.read()

    def close(self):
        pass


@pytest.mark.parametrize("how", ["kill", "freeze"])
def test_watchdog_stops_the_arm_when_the_server_is_lost(tmp_path, palm_serve_factory, how):
    stop_times = []
    with palm_serve_factory() as (proc, urls):
        safety = SafetyLimits(act_timeout_s=1.0)
        hook = {}
        driver, api, client = make_driver(urls["grpc"], tmp_path, safety=safety,
                                          camera_hook=lambda cam: hook.setdefault("cam", ServerFailsAt(cam, proc, 8, how)))
        orig_set_state = api.set_state

        def timed_set_state(state=0):
            if state == 4:
                stop_times.append(time.monotonic())
            return orig_set_state(state)

        api.set_state = timed_set_state
        # The loop runs in this thread (the sim's EGL context belongs to it); the camera fails the
        # server at step 8, during the Act of step 7 (the 3rd chunk's first step is step 7, 0-based 6).
        t0 = time.monotonic()
        report = driver.run(INSTRUCTION, max_steps=200, seed=0)
        elapsed = time.monotonic() - t0
        client.close()
        if how == "freeze":
            os.kill(proc.pid, signal.SIGCONT)
    assert elapsed < 60, "the driver did not stop after the server was lost"
    assert report.steps < 12  # it stopped at the first Act after the failure
    assert api.state == 4 and stop_times
    first_stop = next(i for i, c in enumerate(api.calls) if c[0] == "set_state" and c[1] == (4,))
    assert not [c for c in api.calls[first_stop:] if c[0] == "set_servo_cartesian"], "a servo target after the stop"
    assert [c[0] for c in api.calls].count("set_servo_cartesian") == report.steps
    if how == "kill":  # refused at once: the error path stops the arm
        assert report.outcome in ("error", "watchdog"), report
    else:  # the Act hangs (client timeout 5 s): the watchdog stops the arm after ~1 s
        assert report.outcome == "watchdog", report
        assert "no Act result" in report.reason
        assert stop_times[0] - hook["cam"].failed_at < 3.0  # well before the client's 5 s timeout


def test_episode_ends_when_the_server_says_done(tmp_path, palm_serve_factory):
    """phi = 0: the first Act completes the only subtask; the driver plays that chunk out and ends."""
    with palm_serve_factory("--progress-threshold", "0", "--min-subtask-steps", "1", "--progress-confirm-acts", "1") as (_, urls):
        driver, api, client = make_driver(urls["grpc"], tmp_path)
        report = driver.run(INSTRUCTION, max_steps=50)
        client.close()
    assert report.outcome == "done" and report.steps == 3 and report.acts == 1, report
    assert api.state == 4


def test_dry_run_sends_nothing(palm_serve, tmp_path, capsys):
    driver, api, client = make_driver(palm_serve["grpc"], tmp_path, dry_run=True)
    printed = []
    driver.robot.echo = printed.append
    before = np.array(api.get_position()[1])
    report = driver.run(INSTRUCTION, max_steps=6)
    client.close()
    assert report.outcome == "max_steps" and report.steps == 6
    assert not [c for c in api.calls if c[0] in MOTION], api.calls
    np.testing.assert_allclose(api.get_position()[1], before, atol=1e-6)  # the arm never moved
    servo = [c for c in driver.robot.dry_commands if c[0] == "set_servo_cartesian"]
    assert len(servo) == 6
    assert sum("[dry-run] arm.set_servo_cartesian(" in line for line in printed) == 6
    assert any("set_state(4)" in line for line in printed)


def test_cli_help_and_example_config(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        xarm_driver.main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "--dry-run" in out and "watchdog" in out
    assert xarm_driver.main(["--print-config"]) == 0
    cfg = DriverConfig.from_dict(yaml.safe_load(capsys.readouterr().out))
    assert cfg.arm.gripper == "g2" and set(cfg.cameras) == {"base", "wrist"}
    with pytest.raises(ValueError, match="arm.gripper"):
        DriverConfig.from_dict({"arm": {"gripper": "vacuum"}})
    with pytest.raises(ValueError, match="cameras.base.kind"):
        DriverConfig.from_dict({"cameras": {"base": {"kind": "kinect"}}})


def test_cli_dry_run_on_the_virtual_arm(palm_serve, tmp_path, capsys):
    cfg = tmp_path / "xarm.yaml"
    cfg.write_text(yaml.safe_dump({"arm": {"ip": "virtual"}, "log_dir": str(tmp_path / "log")}))
    argv = ["--server", palm_serve["zmq"], "--config", str(cfg), "--instruction", INSTRUCTION, "--max-steps", "6",
            "--dry-run"]
    assert xarm_driver.main(argv) == 2  # the client alone has no simulator: it says where the virtual arm is
    assert "palm-xarm: arm.ip: virtual is the fruit-table simulator's arm: run python -m palm.sim.xarm_virtual" in (
        capsys.readouterr().err)
    code = xarm_virtual.main(argv)
    out = capsys.readouterr().out
    assert code == 0, out
    assert "palm-xarm: max_steps after 6 steps (2 Acts)" in out
    assert out.count("[dry-run] arm.set_servo_cartesian(") == 6


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 130)])
def test_cli_ctrl_c_and_sigterm_stop_cleanly(palm_serve, tmp_path, sig, code):
    """palm-xarm as its own process on the virtual arm: Ctrl-C (or SIGTERM) mid-episode stops
    motion, ends the episode, writes the log and exits 130."""
    import subprocess
    import sys

    cfg = tmp_path / "xarm.yaml"
    cfg.write_text(yaml.safe_dump({"arm": {"ip": "virtual"}, "log_dir": str(tmp_path / "log")}))
    cmd = [sys.executable, "-m", "palm.sim.xarm_virtual"]
    proc = subprocess.Popen(cmd + ["--server", palm_serve["grpc"], "--config", str(cfg), "--instruction",
                                   INSTRUCTION, "--max-steps", "10000"],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"})
    try:
        first = proc.stdout.readline()
        assert "palm-xarm: virtual at 10 Hz" in first, first
        time.sleep(2.0)  # some steps in
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == code, out
    assert "motion stopped (set_state(4))" in out and "interrupted" in out, out
    arrays, meta = read_step_log(tmp_path / "log" / "episode_000000.npz")
    assert meta["info"]["outcome"] == "interrupted" and len(arrays["state"]) > 0


def test_opencv_camera_fallback_reads_a_real_capture(tmp_path):
    path = tmp_path / "cam.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (160, 120))
    for i in range(5):
        frame = np.zeros((120, 160, 3), np.uint8)
        frame[:, :, 2] = 200  # red in BGR
        vw.write(frame)
    vw.release()
    cam = OpenCVCamera(CameraConfig(name="base", kind="opencv", device=str(path), width=160, height=120))
    img, t = cam.read()
    cam.close()
    assert img.shape == (120, 160, 3) and t > 0
    assert img[..., 0].mean() > 150 and img[..., 2].mean() < 50  # converted to RGB
    sq = square_resize(img, 128)
    assert sq.shape == (128, 128, 3) and sq.dtype == np.uint8
    with pytest.raises(RuntimeError, match="cameras.wrist.device"):
        OpenCVCamera(CameraConfig(name="wrist", kind="opencv", device=str(tmp_path / "none.avi")))


def test_step_log_is_numpy_and_json(tmp_path):
    """The robot client's own log format: episode_NNNNNN.npz + .json, nothing of palm needed."""
    import json

    log = StepLog("pick up the grape", ["base", "wrist"])
    for t in range(3):
        img = np.full((16, 16, 3), t, np.uint8)
        log.add({"base": img, "wrist": img}, np.zeros(7, np.float32), np.full(7, 0.01), np.full(7, 0.5), 0, 0.1 * t,
                "pick up the grape", {"t": float(t), "obs_time": {"base": 1.0, "wrist": 1.0}, "act_rtt_ms": None,
                                      "clamps": [], "seq": 0})
    path = log.write(tmp_path, {"outcome": "max_steps"})
    assert path.name == "episode_000000.npz"
    z = np.load(path)
    assert z["images_base"].shape == (3, 16, 16, 3) and z["action"].shape == (3, 7)
    np.testing.assert_allclose(z["progress"], [0, 0.1, 0.2], atol=1e-6)
    meta = json.loads((tmp_path / "episode_000000.json").read_text())
    assert meta["info"]["outcome"] == "max_steps" and len(meta["info"]["steps"]) == 3
    assert meta["info"]["policy_action"][0] == [0.5] * 7


class CallTrace:
    """Forwards every method call to the virtual arm and records (name, args, kwargs)."""

    def __init__(self, api):
        self._api, self.trace = api, []

    def __getattr__(self, name):
        attr = getattr(self._api, name)
        if not callable(attr):
            return attr

        def call(*args, **kwargs):
            self.trace.append((name, args, kwargs))
            return attr(*args, **kwargs)

        return call


def test_driver_calls_bind_to_the_real_xarm_sdk(palm_serve, tmp_path):
    """Every call the driver makes (getters included) binds to xarm-python-sdk's XArmAPI signature."""
    import inspect

    sdk = pytest.importorskip("xarm.wrapper", reason="xarm-python-sdk not installed (pip install xarm-python-sdk)")
    driver, api, client = make_driver(palm_serve["grpc"], tmp_path)
    traced = CallTrace(api)
    driver.robot.api = traced
    driver.robot.cfg.gripper = "pulse"  # exercise the classic gripper's calls too
    driver.robot.cfg.gripper_open, driver.robot.cfg.gripper_closed = 850.0, 0.0
    report = driver.run(INSTRUCTION, max_steps=6)
    driver.robot.disconnect()
    client.close()
    assert report.outcome == "max_steps", report.reason
    driver.robot.cfg.gripper = "g2"
    driver.robot._last_gripper_cmd = None
    driver.robot.gripper()
    driver.robot.set_gripper(1.0)
    used = {name for name, _, _ in traced.trace}
    assert {"get_position", "set_servo_cartesian", "set_state", "set_mode", "motion_enable",
            "set_gripper_position", "set_gripper_g2_position", "get_gripper_g2_position", "disconnect"} <= used
    for name, args, kwargs in traced.trace:
        real = getattr(sdk.XArmAPI, name, None)
        assert real is not None, f"XArmAPI has no method {name}"
        inspect.signature(real).bind(None, *args, **kwargs)  # raises TypeError on a mismatch
    pos_calls = [kw for n, _, kw in traced.trace if n == "get_position"]
    assert pos_calls and all(kw == {"is_radian": False} for kw in pos_calls)  # mm + degrees, explicitly
