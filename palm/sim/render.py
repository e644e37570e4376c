"""The frame path: every camera in one GL context, one offscreen buffer, one read per step.

`mujoco.Renderer` costs about 40 ms a frame under EGL software rendering here, whatever the size,
mostly because of its large multisampled offscreen buffer and the shadow/reflection passes. This
renderer keeps one `MjrContext` with a small offscreen buffer (`offsamples=0`, no shadow map, set
in the MJCF), draws the cameras side by side into viewports of that buffer, and reads the
whole strip back with one `mjr_readPixels` into a reused array. Segmentation (body ids) and depth
use the same path on request.
"""

from __future__ import annotations

import os

os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):  # PyOpenGL needs the same headless platform
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from palm_client.usage import UsageError  # noqa: E402

GL_HELP = (
    "install the system GL libraries (Debian/Ubuntu: apt-get install libegl1 libgl1; Mesa renders on the CPU) "
    "or choose another backend: MUJOCO_GL=egl (headless, default), osmesa (libosmesa6) or glfw (a display)"
)


class GLUnavailable(UsageError):
    """No OpenGL context for offscreen rendering: one line naming the packages and MUJOCO_GL choices."""

    def __init__(self, cause: BaseException):
        backend = os.environ.get("MUJOCO_GL", "egl")
        reason = (str(cause).strip().splitlines() or [type(cause).__name__])[0][:160]
        super().__init__(
            f"MUJOCO_GL={backend}", f"cannot render offscreen ({type(cause).__name__}: {reason}); {GL_HELP}"
        )


# Scene flags that cost time and do not read at 128 px.
_OFF_FLAGS = (mujoco.mjtRndFlag.mjRND_SHADOW, mujoco.mjtRndFlag.mjRND_REFLECTION, mujoco.mjtRndFlag.mjRND_SKYBOX)


def _gl_context_class():
    """The GL backend named by MUJOCO_GL (egl by default), even if mujoco was imported first."""
    backend = os.environ.get("MUJOCO_GL", "egl").lower()
    if backend == "egl":
        from mujoco.egl import GLContext
    elif backend == "osmesa":
        from mujoco.osmesa import GLContext
    elif backend == "glfw":
        from mujoco.glfw import GLContext
    else:
        raise UsageError("MUJOCO_GL", f"expected egl, osmesa or glfw, got {backend!r}")
    return GLContext


class FrameRenderer:
    """Renders the named cameras of one model at `size` x `size` into a shared strip buffer.

    rgb(data) -> {camera: (H, W, 3) uint8}; segmentation(data) -> {camera: (H, W) int32 body id,
    -1 for background}; depth(data) -> {camera: (H, W) float32 metres along the view axis}.
    Returned arrays are views of buffers reused by the next call: copy them to keep them.
    """

    def __init__(self, model: mujoco.MjModel, cameras: tuple[str, ...], size: int):
        need_w, need_h = size * len(cameras), size
        if model.vis.global_.offwidth < need_w or model.vis.global_.offheight < need_h:
            model.vis.global_.offwidth = max(model.vis.global_.offwidth, need_w)
            model.vis.global_.offheight = max(model.vis.global_.offheight, need_h)
        self.model = model
        self.cameras = tuple(cameras)
        self.size = size
        try:
            self._gl = _gl_context_class()(model.vis.global_.offwidth, model.vis.global_.offheight)
            self._gl.make_current()
            self._con = mujoco.MjrContext(model, mujoco.mjtFontScale.mjFONTSCALE_100)
        except UsageError:
            raise
        except Exception as exc:  # ImportError, RuntimeError, mujoco.FatalError, PyOpenGL's errors
            raise GLUnavailable(exc) from exc
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self._scene = mujoco.MjvScene(model, maxgeom=2000)
        for flag in _OFF_FLAGS:
            self._scene.flags[flag] = 0
        self.option = mujoco.MjvOption()
        self._pert = mujoco.MjvPerturb()
        self._cams = []
        for name in self.cameras:
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FIXED
            cam.fixedcamid = model.camera(name).id
            self._cams.append(cam)
        self._viewports = [mujoco.MjrRect(i * size, 0, size, size) for i in range(len(cameras))]
        self._strip = mujoco.MjrRect(0, 0, need_w, need_h)
        self._rgb = np.empty((need_h, need_w, 3), dtype=np.uint8)
        self._seg = np.empty((need_h, need_w, 3), dtype=np.uint8)
        self._depth = np.empty((need_h, need_w), dtype=np.float32)
        self._seg_ids = np.empty((need_h, need_w), dtype=np.int32)

    # ------------------------------------------------------------------ drawing

    def _draw(self, data: mujoco.MjData, segment: bool) -> None:
        self._gl.make_current()
        self._scene.flags[mujoco.mjtRndFlag.mjRND_SEGMENT] = int(segment)
        self._scene.flags[mujoco.mjtRndFlag.mjRND_IDCOLOR] = int(segment)
        for cam, viewport in zip(self._cams, self._viewports):
            mujoco.mjv_updateScene(
                self.model, data, self.option, self._pert, cam, mujoco.mjtCatBit.mjCAT_ALL, self._scene
            )
            mujoco.mjr_render(viewport, self._scene, self._con)
        if segment:  # geom index in the scene -> body id, for the scene as drawn (same each camera)
            self._geom_body = self._scene_body_ids()

    def _scene_body_ids(self) -> np.ndarray:
        ngeom = self._scene.ngeom
        out = np.full(ngeom + 1, -1, dtype=np.int32)
        for i in range(ngeom):
            g = self._scene.geoms[i]
            if g.objtype == mujoco.mjtObj.mjOBJ_GEOM:
                out[i] = self.model.geom_bodyid[g.objid]
        return out

    def _split(self, strip: np.ndarray) -> dict[str, np.ndarray]:
        s = self.size
        flipped = strip[::-1]  # OpenGL rows start at the bottom
        return {name: flipped[:, i * s : (i + 1) * s] for i, name in enumerate(self.cameras)}

    # ------------------------------------------------------------------ public

    def rgb(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        self._draw(data, segment=False)
        mujoco.mjr_readPixels(self._rgb, None, self._strip, self._con)
        return self._split(self._rgb)

    def segmentation(self, data: mujoco.MjData) -> dict[str, np.ndarray]:
        return self.segmentation_depth(data)[0]

    def segmentation_depth(self, data: mujoco.MjData) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
        """Body ids (-1: background) and linear depth from one segmentation pass."""
        self._draw(data, segment=True)
        mujoco.mjr_readPixels(self._seg, self._depth, self._strip, self._con)
        seg = self._seg.astype(np.int32)
        geom_index = seg[..., 0] + seg[..., 1] * 256 + seg[..., 2] * 65536 - 1  # -1: background
        geom_index = np.where(
            (geom_index < 0) | (geom_index >= len(self._geom_body) - 1), len(self._geom_body) - 1, geom_index
        )
        np.take(self._geom_body, geom_index, out=self._seg_ids)
        return self._split(self._seg_ids), self._split(self._linear_depth(self._depth))

    def _linear_depth(self, raw: np.ndarray) -> np.ndarray:
        extent = self.model.stat.extent
        near = self.model.vis.map.znear * extent
        far = self.model.vis.map.zfar * extent
        return near / (1.0 - raw * (1.0 - near / far))

    def close(self) -> None:
        if self._gl is not None:
            self._con.free()
            self._gl.free()
            self._gl = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # interpreter shutdown: GL may already be gone
            pass
