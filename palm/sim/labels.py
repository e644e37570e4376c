"""Ground-truth labels from the simulator: what the paper makes with annotators.

Pixel convention everywhere: (u, v) = (column, row) in continuous image coordinates, origin at the
top-left corner of the image, so pixel (row, col) covers [col, col+1) x [row, row+1). Images are
the renderer's (H, W) at the env's `image_size`.
"""

from __future__ import annotations

import mujoco
import numpy as np

from palm.data.labels import stage_progress, subtask_anchors  # the training labels' own path
from palm.sim.scene import CONTAINER_BY_NAME, CONTAINERS, DISTRACTORS, FRUITS, PLATE_THICKNESS, BOWL_FLOOR

POINTS_PER_BODY = 16
TRACKED_BODIES = tuple(
    [f.name for f in FRUITS] + [c.name for c in CONTAINERS] + [d.name for d in DISTRACTORS]
    + ["hand", "finger_left", "finger_right", "link1", "link2", "link3", "link4", "link5", "link6"]
)
PLACEMENT_POINTS = 8
DEPTH_TOLERANCE = 0.01  # metres: a tracked point counts as visible when it is the surface seen



# ----------------------------------------------------------------------------- cameras


def camera_intrinsics(model: mujoco.MjModel, camera: str, size: int) -> np.ndarray:
    """(3, 3) pinhole matrix for a square image of `size` from the camera's vertical fovy."""
    fovy = np.deg2rad(model.cam_fovy[model.camera(camera).id])
    f = 0.5 * size / np.tan(0.5 * fovy)
    return np.array([[f, 0.0, 0.5 * size], [0.0, f, 0.5 * size], [0.0, 0.0, 1.0]])


def project(model: mujoco.MjModel, data: mujoco.MjData, camera: str, points: np.ndarray,
            size: int) -> tuple[np.ndarray, np.ndarray]:
    """World points (N, 3) -> pixels (N, 2) float32 (u, v) and depth (N,) along the view axis.

    MuJoCo cameras look along their -z axis with +y up; image rows grow downwards.
    """
    cid = model.camera(camera).id
    rot = data.cam_xmat[cid].reshape(3, 3)
    local = (np.asarray(points, dtype=np.float64).reshape(-1, 3) - data.cam_xpos[cid]) @ rot  # (N, 3)
    depth = -local[:, 2]
    k = camera_intrinsics(model, camera, size)
    safe = np.where(depth > 1e-6, depth, 1e-6)
    u = k[0, 2] + k[0, 0] * local[:, 0] / safe
    v = k[1, 2] - k[1, 1] * local[:, 1] / safe
    return np.stack([u, v], axis=1).astype(np.float32), depth.astype(np.float32)


# ----------------------------------------------------------------------------- tracked points


def _surface_samples(gtype: int, size: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points on a primitive's surface, in the geom's frame."""
    if gtype == mujoco.mjtGeom.mjGEOM_SPHERE or gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        radii = size if gtype == mujoco.mjtGeom.mjGEOM_ELLIPSOID else np.full(3, size[0])
        return v * radii
    if gtype == mujoco.mjtGeom.mjGEOM_CAPSULE or gtype == mujoco.mjtGeom.mjGEOM_CYLINDER:
        r, h = size[0], size[1]
        ang = rng.uniform(0, 2 * np.pi, n)
        z = rng.uniform(-h, h, n)
        return np.stack([r * np.cos(ang), r * np.sin(ang), z], axis=1)
    # box: a point on a random face, faces weighted by area
    half = size[:3]
    areas = np.array([half[1] * half[2], half[0] * half[2], half[0] * half[1]]).repeat(2)
    faces = rng.choice(6, size=n, p=areas / areas.sum())
    pts = rng.uniform(-1, 1, (n, 3)) * half
    axis, sign = faces // 2, np.where(faces % 2 == 0, 1.0, -1.0)
    pts[np.arange(n), axis] = sign * half[axis]
    return pts


class TrackPoints:
    """A fixed set of surface points on every tracked body, in body frames (seeded, same each run)."""

    def __init__(self, model: mujoco.MjModel, per_body: int = POINTS_PER_BODY):
        rng = np.random.default_rng(0)
        bodies, local = [], []
        for b, name in enumerate(TRACKED_BODIES):
            bid = model.body(name).id
            geoms = [g for g in range(model.ngeom) if model.geom_bodyid[g] == bid
                     and model.geom_group[g] <= 2 and model.geom_rgba[g, 3] > 0]
            area = np.array([np.prod(model.geom_size[g][:2] + 1e-3) for g in geoms])
            pick = rng.choice(len(geoms), size=per_body, p=area / area.sum())
            for g in pick:
                p = _surface_samples(model.geom_type[geoms[g]], model.geom_size[geoms[g]], 1, rng)[0]
                mat = np.zeros(9)
                mujoco.mju_quat2Mat(mat, model.geom_quat[geoms[g]])
                local.append(model.geom_pos[geoms[g]] + mat.reshape(3, 3) @ p)
                bodies.append(bid)
        self.body_ids = np.array(bodies)  # (N,)
        self.body_names = [model.body(int(b)).name for b in self.body_ids]
        self.local = np.array(local)  # (N, 3) in body frames

    def world(self, data: mujoco.MjData) -> np.ndarray:
        """(N, 3) world positions now."""
        mats = data.xmat[self.body_ids].reshape(-1, 3, 3)
        return data.xpos[self.body_ids] + np.einsum("nij,nj->ni", mats, self.local)


# ----------------------------------------------------------------------------- per step


def placement_candidates(data: mujoco.MjData, container_body: int, container: str) -> np.ndarray:
    """(PLACEMENT_POINTS, 3) points on the container's support surface: its centre and a ring."""
    spec = CONTAINER_BY_NAME[container]
    top = PLATE_THICKNESS if spec.kind == "plate" else BOWL_FLOOR
    ring = 0.55 * spec.radius
    ang = np.linspace(0, 2 * np.pi, PLACEMENT_POINTS - 1, endpoint=False)
    local = np.concatenate([[[0.0, 0.0, top]], np.stack([ring * np.cos(ang), ring * np.sin(ang),
                                                         np.full_like(ang, top)], axis=1)])
    return data.xpos[container_body] + local @ data.xmat[container_body].reshape(3, 3).T


def gripper_contacts(env, fruit: str) -> np.ndarray:
    """(K, 3) world positions of the contacts between the gripper and the fruit (K may be 0)."""
    fb = env.index.body[fruit]
    bid = env.model.geom_bodyid
    pts = [env.data.contact[i].pos.copy() for i in range(env.data.ncon)
           if {bid[env.data.contact[i].geom1], bid[env.data.contact[i].geom2]} & env.index.gripper_bodies
           and fb in (bid[env.data.contact[i].geom1], bid[env.data.contact[i].geom2])]
    return np.array(pts, dtype=np.float64).reshape(-1, 3)


def ground_truth(env) -> dict:
    """Everything the data pipeline labels for this step, as plain numpy.

    Keys (C = the cameras, H = W = env.image_size, N = tracked points, K = contacts, M = 8):
      subtask_index int, subtask_instruction str, target_object str, goal_container str
      "cameras": {camera: {
          "target_mask" (H, W) bool, "goal_mask" (H, W) bool, "segmentation" (H, W) int32 body id,
          "contact_px" (K, 2) float32, "placement_px" (M, 2) float32,
          "track_px" (N, 2) float32, "track_visible" (N,) bool}}
      "contact_world" (K, 3), "placement_world" (M, 3), "track_world" (N, 3),
      "track_body" (N,) int32 body ids (names: env.tracks.body_names)
    The goal container of a pick subtask is the container its fruit goes to next.
    """
    variant = env.variant
    idx = min(env.subtask_index, len(variant.subtasks) - 1)
    sub = variant.subtasks[idx]
    goal = dict(variant.assignment)[sub.obj]
    target_body, goal_body = env.index.body[sub.obj], env.index.body[goal]
    model, data, size = env.model, env.data, env.image_size
    seg, depth = env.renderer.segmentation_depth(data)
    seg = {k: v.copy() for k, v in seg.items()}
    contacts = gripper_contacts(env, sub.obj)
    placement = placement_candidates(data, goal_body, goal)
    tracks = env.tracks.world(data)
    cams = {}
    for cam in seg:
        track_px, track_depth = project(model, data, cam, tracks, size)
        col = np.floor(track_px[:, 0]).astype(int)
        row = np.floor(track_px[:, 1]).astype(int)
        inside = (col >= 0) & (col < size) & (row >= 0) & (row < size) & (track_depth > 0)
        c, r = np.clip(col, 0, size - 1), np.clip(row, 0, size - 1)
        visible = inside & (seg[cam][r, c] == env.tracks.body_ids) & (
            np.abs(depth[cam][r, c] - track_depth) < DEPTH_TOLERANCE)
        cams[cam] = {
            "target_mask": seg[cam] == target_body,
            "goal_mask": seg[cam] == goal_body,
            "segmentation": seg[cam],
            "contact_px": project(model, data, cam, contacts, size)[0],
            "placement_px": project(model, data, cam, placement, size)[0],
            "track_px": track_px,
            "track_visible": visible,
        }
    return {
        "subtask_index": int(env.subtask_index),
        "subtask_instruction": sub.instruction if env.subtask_index < len(variant.subtasks) else "",
        "target_object": sub.obj,
        "goal_container": goal,
        "cameras": cams,
        "contact_world": contacts.astype(np.float32),
        "placement_world": placement.astype(np.float32),
        "track_world": tracks.astype(np.float32),
        "track_body": env.tracks.body_ids.astype(np.int32),
    }


def stack_tracks(steps: list[dict], camera: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-step ground truths -> CoTracker layout: tracks (T, N, 2) float32, visibility (T, N) bool."""
    tracks = np.stack([s["cameras"][camera]["track_px"] for s in steps])
    vis = np.stack([s["cameras"][camera]["track_visible"] for s in steps])
    return tracks, vis


# ----------------------------------------------------------------------------- progress


def progress_labels(subtask_index: np.ndarray, keyframes: list[dict]) -> np.ndarray:
    """Per-step progress in [0, 1] within each subtask: the training labels of the same episode.

    subtask_index (T,) is the subtask being worked on at each step (0, 1, ... in order); keyframes
    are dicts with "step", "kind" and "subtask", as the expert records them. The labels are
    palm-collect's own (`palm.data.labels.subtask_anchors` and `stage_progress`): 0 at a subtask's
    first step, PROGRESS_ANCHORS[kind] at its last grasp contact or release, 1 at its last step,
    linear in between; a deliberate miss climbs to MISS_PROGRESS and falls back to 0 at its retry.
    """
    subtask_index = np.asarray(subtask_index)
    if subtask_index.ndim != 1 or len(subtask_index) == 0:
        raise ValueError(f"subtask_index: expected a non-empty (T,) array, got shape {subtask_index.shape}")
    if subtask_index[0] != 0 or np.any(np.diff(subtask_index) < 0) or np.any(np.diff(subtask_index) > 1):
        raise ValueError("subtask_index: expected subtasks 0, 1, ... in order, each on at least one step")
    ends = [int(np.flatnonzero(subtask_index == s)[-1]) for s in range(int(subtask_index[-1]) + 1)]
    _, progress = stage_progress(len(subtask_index), ends, subtask_anchors(keyframes, ends), fallbacks=True)
    return progress
