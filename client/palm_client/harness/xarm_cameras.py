"""Cameras of the real robot, assigned to the server's camera names by the driver's config.

Config (the `cameras:` block of the driver's YAML), one entry per metadata camera name:

    cameras:
      base:  {kind: realsense, serial: "123622270000", width: 640, height: 480, fps: 30}
      wrist: {kind: opencv, device: 0, width: 640, height: 480}

`kind: auto` (the default) takes pyrealsense2 when it is installed and a `serial` is given, else
OpenCV `VideoCapture` (`device` is an index or a path/URL). Every frame comes out RGB uint8,
centre-cropped to a square and resized to the size the server advertised.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import cv2
import numpy as np

from palm_client.codec import fit_image


class Camera(Protocol):
    name: str

    def read(self) -> tuple[np.ndarray, float]:
        """-> (RGB uint8 (H, W, 3), capture time in seconds on time.time()'s clock)."""

    def close(self) -> None: ...


def square_resize(img: np.ndarray, size: int) -> np.ndarray:
    """Centre-crop to a square (the policy's cameras are square), then resize to (size, size)."""
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"camera frame: expected (H, W, 3), got {img.shape}")
    return np.ascontiguousarray(fit_image(img, size, size, "crop"), dtype=np.uint8)


@dataclass
class CameraConfig:
    """One camera. kind: auto | realsense | opencv. serial: RealSense serial number.
    device: OpenCV index or path. width/height/fps: the capture mode asked of the device."""

    name: str
    kind: str = "auto"
    serial: str | None = None
    device: int | str = 0
    width: int = 640
    height: int = 480
    fps: int = 30

    @classmethod
    def from_dict(cls, name: str, d: dict) -> "CameraConfig":
        unknown = set(d) - (set(cls.__dataclass_fields__) - {"name"})
        if unknown:
            raise ValueError(f"cameras.{name}: unknown keys {sorted(unknown)}; expected some of "
                             f"kind, serial, device, width, height, fps")
        cfg = cls(name=name, **d)
        if cfg.kind not in ("auto", "realsense", "opencv"):
            raise ValueError(f"cameras.{name}.kind: expected auto, realsense or opencv, got {cfg.kind!r}")
        return cfg


class RealSenseCamera:
    """An Intel RealSense (the paper's D455) colour stream through pyrealsense2."""

    def __init__(self, cfg: CameraConfig):
        import pyrealsense2 as rs  # optional: only on robot PCs with the camera SDK

        self.name = cfg.name
        self._pipe = rs.pipeline()
        conf = rs.config()
        if cfg.serial:
            conf.enable_device(str(cfg.serial))
        conf.enable_stream(rs.stream.color, cfg.width, cfg.height, rs.format.rgb8, cfg.fps)
        self._pipe.start(conf)

    def read(self) -> tuple[np.ndarray, float]:
        frames = self._pipe.wait_for_frames()
        color = frames.get_color_frame()
        # RealSense timestamps are milliseconds on the host clock in global-time mode.
        return np.asanyarray(color.get_data()).copy(), color.get_timestamp() / 1000.0

    def close(self) -> None:
        self._pipe.stop()


class OpenCVCamera:
    """Any V4L2/UVC device, file or stream URL through cv2.VideoCapture."""

    def __init__(self, cfg: CameraConfig):
        self.name = cfg.name
        self._cap = cv2.VideoCapture(cfg.device)
        if not self._cap.isOpened():
            raise RuntimeError(f"cameras.{cfg.name}.device: cannot open {cfg.device!r} with OpenCV")
        self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, cfg.width)
        self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, cfg.height)
        self._cap.set(cv2.CAP_PROP_FPS, cfg.fps)

    def read(self) -> tuple[np.ndarray, float]:
        ok, bgr = self._cap.read()
        t = time.time()
        if not ok:
            raise RuntimeError(f"camera {self.name}: VideoCapture.read() returned no frame")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), t

    def close(self) -> None:
        self._cap.release()


def _have_realsense() -> bool:
    try:
        import pyrealsense2  # noqa: F401
    except ImportError:
        return False
    return True


def open_camera(cfg: CameraConfig) -> Camera:
    kind = cfg.kind
    if kind == "auto":
        kind = "realsense" if (cfg.serial and _have_realsense()) else "opencv"
    if kind == "realsense":
        if not _have_realsense():
            raise RuntimeError(f"cameras.{cfg.name}.kind: realsense asked for but pyrealsense2 is not installed "
                               "(pip install pyrealsense2, or use kind: opencv)")
        return RealSenseCamera(cfg)
    return OpenCVCamera(cfg)


class CameraRig:
    """All cameras of one robot, read together and sized for the server."""

    def __init__(self, cameras: dict[str, Camera], sizes: dict[str, int]):
        missing = set(sizes) - set(cameras)
        if missing:
            raise ValueError(f"cameras: the server expects {sorted(sizes)}, the config has no entry for {sorted(missing)}")
        self.cameras = {name: cameras[name] for name in sizes}
        self.sizes = sizes

    def read(self) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        images, stamps = {}, {}
        for name, cam in self.cameras.items():
            img, t = cam.read()
            images[name] = square_resize(img, self.sizes[name])
            stamps[name] = t
        return images, stamps

    def close(self) -> None:
        for cam in self.cameras.values():
            cam.close()
