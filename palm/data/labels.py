"""Label makers: the paper's supervision targets as plain numpy functions.

They take what an annotator (or the simulator's ground truth) gives and return training targets,
so the same code labels simulator episodes and real data:

- `progress_from_keyframes`: progress from keyframe anchors with linear interpolation (paper,
  appendix "Progress Labels"); `stage_progress` does it per subtask of a long-horizon episode.
- `gaussian_heatmap`: contact points -> a Gaussian contact-likelihood map (GLOVER++ style targets
  of the Local head).
- `moving_tracks` / `dynamic_mask_from_tracks`: point tracks in CoTracker's layout, (T, N, 2) xy
  pixels + visibility (T, N) -> cumulative displacement over the short history, a threshold,
  the moving tracks rasterized at t+n (the Dynamic head's region).
- `project_points`, `normalize_points`, `resize_map`, `resize_image`: geometry and the resize
  from the stored resolution to the map size the model predicts.

Pixel coordinates are (x, y) = (column, row), with pixel centres at integer coordinates, the
convention of CoTracker and OpenCV.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

# ---------------------------------------------------------------------------------------------
# Progress
# ---------------------------------------------------------------------------------------------


# Fixed semantic progress anchors at the expert's keyframes (paper, appendix "Progress Labels"):
# progress is 0 on a subtask's first step, this value at its keyframe, 1 on its last step.
PROGRESS_ANCHORS = {"grasp_contact": 0.6, "release": 0.7}
# A deliberate miss (palm-collect --miss-rate): progress climbs to this value as the gripper closes
# beside the fruit, then falls back to 0 on the step the expert, seeing the hand empty, starts again.
MISS_PROGRESS = 0.5


def progress_from_keyframes(num_steps: int, anchors: Sequence[tuple[int, float]], fallbacks: bool = False) -> np.ndarray:
    """Progress per step from keyframe anchors `(step, value)`, linear in between.

    Steps before the first anchor take its value, steps after the last anchor take the last value.
    Anchor values must lie in [0, 1] and must not decrease with the step, unless `fallbacks`
    (a failed attempt, after which progress starts again).

    >>> progress_from_keyframes(5, [(0, 0.0), (4, 1.0)]).tolist()
    [0.0, 0.25, 0.5, 0.75, 1.0]
    """
    if num_steps <= 0:
        raise ValueError(f"num_steps: expected a positive int, got {num_steps}")
    if not anchors:
        raise ValueError("anchors: expected at least one (step, value) pair, got none")
    steps = np.array([int(s) for s, _ in anchors], dtype=np.int64)
    values = np.array([float(v) for _, v in anchors], dtype=np.float64)
    if steps.min() < 0 or steps.max() >= num_steps:
        raise ValueError(f"anchors: steps must lie in [0, {num_steps - 1}], got {steps.tolist()}")
    if np.any(np.diff(steps) <= 0):
        raise ValueError(f"anchors: steps must be strictly increasing, got {steps.tolist()}")
    if values.min() < 0.0 or values.max() > 1.0:
        raise ValueError(f"anchors: values must lie in [0, 1], got {values.tolist()}")
    if not fallbacks and np.any(np.diff(values) < 0):
        raise ValueError(f"anchors: values must not decrease, got {values.tolist()}")
    return np.interp(np.arange(num_steps), steps, values).astype(np.float32)


def stage_progress(
    num_steps: int,
    subtask_ends: Sequence[int],
    anchors: Sequence[Sequence[tuple[int, float]]] | None = None,
    fallbacks: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """Subtask index and within-subtask progress for a multi-subtask episode.

    Subtask k covers the steps `(subtask_ends[k-1], subtask_ends[k]]` (the first starts at step 0):
    it starts at progress 0 on its first step and reaches 1 on the step it is completed. `anchors[k]`
    adds interior keyframes `(step, value)` of subtask k (e.g. grasp contact), in absolute steps;
    with `fallbacks` their values may fall (a failed attempt: see `progress_from_keyframes`).
    Steps after the last subtask's end stay in the last subtask at progress 1.

    Returns `(stage int64 (T,), progress float32 (T,))`.
    """
    ends = [int(e) for e in subtask_ends]
    if not ends:
        raise ValueError("subtask_ends: expected at least one subtask end step, got none")
    if any(b <= a for a, b in zip(ends, ends[1:])) or ends[0] < 0 or ends[-1] >= num_steps:
        raise ValueError(f"subtask_ends: expected strictly increasing steps in [0, {num_steps - 1}], got {ends}")
    if anchors is not None and len(anchors) != len(ends):
        raise ValueError(f"anchors: expected one list per subtask ({len(ends)}), got {len(anchors)}")
    stage = np.full(num_steps, len(ends) - 1, dtype=np.int64)
    progress = np.ones(num_steps, dtype=np.float32)
    start = 0
    for k, end in enumerate(ends):
        stage[start : end + 1] = k
        interior = [(int(s), float(v)) for s, v in (anchors[k] if anchors is not None else [])]
        for s, _ in interior:
            if not start < s < end:
                raise ValueError(f"anchors[{k}]: step {s} lies outside subtask {k}'s open interval ({start}, {end})")
        pts = [(0, 0.0)] + [(s - start, v) for s, v in interior] + [(end - start, 1.0)] if end > start else [(0, 1.0)]
        progress[start : end + 1] = progress_from_keyframes(end - start + 1, pts, fallbacks)
        start = end + 1
    return stage, progress


def subtask_anchors(keyframes: list[dict], ends: list[int]) -> list[list[tuple[int, float]]]:
    """The interior progress anchors `(step, value)` of each subtask from the expert's keyframes.

    The successful attempt's last grasp contact or release gets its `PROGRESS_ANCHORS` value. A
    deliberate miss that was seen to fail gets `MISS_PROGRESS` at its close and 0 at its retry, so
    progress falls back when the hand comes up empty. Only keyframes strictly inside their
    subtask count (`stage_progress` pins its first and last step to 0 and 1).
    """
    starts = [0] + [e + 1 for e in ends[:-1]]
    anchors: list[list[tuple[int, float]]] = []
    for s, (start, end) in enumerate(zip(starts, ends)):
        kfs = [(int(k["step"]), k["kind"]) for k in keyframes if int(k["subtask"]) == s and start < int(k["step"]) < end]
        points: dict[int, float] = {}
        last_retry = -1
        for step, kind in kfs:
            if kind == "retry":
                closes = [c for c, k in kfs if k == "miss_close" and last_retry < c < step]
                if closes:
                    points[closes[-1]] = MISS_PROGRESS
                points[step] = 0.0
                last_retry = step
        functional = [(c, k) for c, k in kfs if k in PROGRESS_ANCHORS and c > last_retry]
        if functional:  # the last one: a re-pick inside a place subtask anchors on its release
            points[functional[-1][0]] = PROGRESS_ANCHORS[functional[-1][1]]
        anchors.append(sorted(points.items()))
    return anchors


# ---------------------------------------------------------------------------------------------
# Local: contact heatmaps
# ---------------------------------------------------------------------------------------------


def gaussian_heatmap(
    points: np.ndarray,
    size: tuple[int, int],
    sigma: float,
    valid: np.ndarray | None = None,
) -> np.ndarray:
    """Contact-likelihood map: one isotropic Gaussian of std `sigma` pixels per contact point.

    `points` is (K, 2) xy pixels, `size` is (height, width). Overlapping Gaussians combine by
    maximum, so the map peaks at 1 on each point and stays in [0, 1]; no valid point gives zeros.
    Points outside the image still contribute their tails (a contact just off-frame is a target).
    """
    h, w = int(size[0]), int(size[1])
    if sigma <= 0:
        raise ValueError(f"sigma: expected > 0 pixels, got {sigma}")
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    if valid is not None:
        valid = np.asarray(valid, dtype=bool).reshape(-1)
        if valid.shape[0] != pts.shape[0]:
            raise ValueError(f"valid: expected ({pts.shape[0]},) to match points, got {valid.shape}")
        pts = pts[valid]
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    heat = np.zeros((h, w), dtype=np.float32)
    if len(pts) == 0:
        return heat
    ys = np.arange(h, dtype=np.float64)[:, None]
    xs = np.arange(w, dtype=np.float64)[None, :]
    for x, y in pts:
        g = np.exp(-((xs - x) ** 2 + (ys - y) ** 2) / (2.0 * sigma**2))
        np.maximum(heat, g.astype(np.float32), out=heat)
    return heat


# ---------------------------------------------------------------------------------------------
# Dynamic: masks from point tracks
# ---------------------------------------------------------------------------------------------


def _check_tracks(tracks: np.ndarray, visible: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tracks = np.asarray(tracks, dtype=np.float64)
    visible = np.asarray(visible, dtype=bool)
    if tracks.ndim != 3 or tracks.shape[2] != 2:
        raise ValueError(f"tracks: expected (T, N, 2) xy pixels, got {tracks.shape}")
    if visible.shape != tracks.shape[:2]:
        raise ValueError(f"visible: expected {tracks.shape[:2]} to match tracks, got {visible.shape}")
    return tracks, visible


def moving_tracks(tracks: np.ndarray, visible: np.ndarray, start: int, end: int, threshold: float) -> np.ndarray:
    """Which tracks moved: cumulative displacement over steps `start..end` above `threshold` pixels.

    The displacement sums |p[k+1] - p[k]| over consecutive steps where the point is visible at
    both ends, so tracker jitter on occluded points does not count. Returns bool (N,).
    """
    tracks, visible = _check_tracks(tracks, visible)
    if not 0 <= start <= end < tracks.shape[0]:
        raise ValueError(f"start, end: expected 0 <= start <= end < {tracks.shape[0]}, got {start}, {end}")
    seg = tracks[start : end + 1]
    vis = visible[start : end + 1]
    step = np.linalg.norm(np.diff(seg, axis=0), axis=2)  # (end - start, N)
    both = vis[1:] & vis[:-1]
    cum = np.where(both, step, 0.0).sum(axis=0)
    return cum > threshold


def rasterize_points(points: np.ndarray, size: tuple[int, int], radius: float) -> np.ndarray:
    """uint8 {0, 1} mask of filled disks of `radius` pixels around each (x, y) point."""
    h, w = int(size[0]), int(size[1])
    mask = np.zeros((h, w), dtype=np.uint8)
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    r = max(int(round(radius)), 0)
    for x, y in pts:
        if not (np.isfinite(x) and np.isfinite(y)):
            continue
        cx, cy = int(round(x)), int(round(y))
        if -r <= cx < w + r and -r <= cy < h + r:
            cv2.circle(mask, (cx, cy), r, 1, thickness=-1)
    return mask


def dynamic_mask_from_tracks(
    tracks: np.ndarray,
    visible: np.ndarray,
    t: int,
    n: int,
    delta: int,
    threshold: float,
    size: tuple[int, int],
    radius: float,
) -> np.ndarray:
    """The paper's dynamic region at t+n: tracks queried at t-delta that moved, drawn at t+n.

    Cumulative displacement runs over the window `[t-delta, t+n]` (clamped to the episode);
    tracks above `threshold` pixels that are visible at t+n are rasterized as disks of `radius`
    pixels (about half the query grid spacing, so a moving surface fills in). Returns uint8 (h, w).
    """
    tracks, visible = _check_tracks(tracks, visible)
    last = tracks.shape[0] - 1
    start, end = max(t - delta, 0), min(t + n, last)
    if start > end:
        raise ValueError(f"t: {t} lies outside the tracks' {last + 1} steps")
    moved = moving_tracks(tracks, visible, start, end, threshold) & visible[end]
    return rasterize_points(tracks[end][moved], size, radius)


def dynamic_masks_for_frames(
    tracks: np.ndarray,
    visible: np.ndarray,
    n: int,
    delta: int,
    threshold: float,
    size: tuple[int, int],
    radius: float,
) -> np.ndarray:
    """Dynamic mask of every frame k as a t+n target: the window is `[k-n-delta, k]`. (T, h, w) uint8."""
    tracks, visible = _check_tracks(tracks, visible)
    T = tracks.shape[0]
    out = np.zeros((T, int(size[0]), int(size[1])), dtype=np.uint8)
    step = np.linalg.norm(np.diff(tracks, axis=0), axis=2)  # (T-1, N)
    step = np.where(visible[1:] & visible[:-1], step, 0.0)
    cum = np.concatenate([np.zeros((1, tracks.shape[1])), np.cumsum(step, axis=0)])  # (T, N)
    for k in range(T):
        start = max(k - n - delta, 0)
        moved = ((cum[k] - cum[start]) > threshold) & visible[k]
        out[k] = rasterize_points(tracks[k][moved], size, radius)
    return out


# ---------------------------------------------------------------------------------------------
# Geometry and resizing
# ---------------------------------------------------------------------------------------------


def project_points(points: np.ndarray, intrinsics: np.ndarray, world_to_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pinhole projection of world points (N, 3) into xy pixels (N, 2), plus in-front flags (N,).

    `world_to_camera` (4, 4) maps world to an OpenCV camera frame (x right, y down, z forward);
    `intrinsics` is the 3x3 K. Points behind the camera get NaN coordinates.
    """
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    K = np.asarray(intrinsics, dtype=np.float64)
    M = np.asarray(world_to_camera, dtype=np.float64)
    if K.shape != (3, 3) or M.shape != (4, 4):
        raise ValueError(f"intrinsics, world_to_camera: expected (3, 3) and (4, 4), got {K.shape} and {M.shape}")
    cam = pts @ M[:3, :3].T + M[:3, 3]
    front = cam[:, 2] > 1e-9
    uvw = cam @ K.T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    uv[~front] = np.nan
    return uv, front


def normalize_points(points: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """xy pixels -> [0, 1] coordinates: x / width, y / height (pixel edges at 0 and 1)."""
    h, w = int(size[0]), int(size[1])
    pts = np.asarray(points, dtype=np.float32)
    return ((pts + 0.5) / np.array([w, h], dtype=np.float32)).astype(np.float32)


def resize_map(m: np.ndarray, size: int) -> np.ndarray:
    """Resize a 2-D map (mask or heatmap) to (size, size) float32 by area averaging.

    A binary mask becomes its per-cell coverage in [0, 1], so a small object (the grape) stays
    visible at 32x32 instead of vanishing under nearest-neighbour sampling.
    """
    m = np.asarray(m)
    if m.ndim != 2:
        raise ValueError(f"m: expected a 2-D map, got shape {m.shape}")
    m = m.astype(np.float32)
    if m.shape == (size, size):
        return m
    interp = cv2.INTER_AREA if m.shape[0] >= size and m.shape[1] >= size else cv2.INTER_LINEAR
    return cv2.resize(m, (size, size), interpolation=interp).astype(np.float32)


def resize_image(img: np.ndarray, size: int) -> np.ndarray:
    """Resize an (h, w, 3) uint8 image to (size, size, 3) uint8 by area averaging."""
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f"img: expected (h, w, 3) uint8, got {img.shape} {img.dtype}")
    if img.shape[:2] == (size, size):
        return img
    interp = cv2.INTER_AREA if img.shape[0] >= size and img.shape[1] >= size else cv2.INTER_LINEAR
    return cv2.resize(img, (size, size), interpolation=interp)


def resize_stack(arr: np.ndarray, size: int) -> np.ndarray:
    """Resize a stack of maps (N, h, w) or images (N, h, w, 3) to (size, size) in one OpenCV call.

    Same interpolation as `resize_map` / `resize_image` (area when shrinking); keeps the dtype.
    """
    arr = np.asarray(arr)
    if arr.ndim not in (3, 4):
        raise ValueError(f"arr: expected (N, h, w) or (N, h, w, c), got shape {arr.shape}")
    n, h, w = arr.shape[:3]
    if (h, w) == (size, size) or n == 0:
        return arr.copy() if n else np.zeros((0, size, size, *arr.shape[3:]), arr.dtype)
    chans = arr.shape[3] if arr.ndim == 4 else 1
    flat = np.moveaxis(arr.reshape(n, h, w, chans), 0, 2).reshape(h, w, n * chans)  # (h, w, n*c)
    interp = cv2.INTER_AREA if h >= size and w >= size else cv2.INTER_LINEAR
    out = []
    for lo in range(0, n * chans, 128):  # the python binding of cv2.resize fails above ~254 channels
        part = cv2.resize(np.ascontiguousarray(flat[:, :, lo : lo + 128]), (size, size), interpolation=interp)
        out.append(part.reshape(size, size, -1))
    res = np.concatenate(out, axis=2).reshape(size, size, n, chans)
    res = np.moveaxis(res, 2, 0)  # (n, size, size, c)
    return res.reshape(n, size, size) if arr.ndim == 3 else res


# ---------------------------------------------------------------------------------------------
# Recovery demonstrations
# ---------------------------------------------------------------------------------------------


def miss_rows(keyframes: dict[str, np.ndarray], chunk: int) -> np.ndarray:
    """Steps whose window must not be imitated: a deliberate miss's approach and close.

    A window ending at step t is trained on the actions t .. t + chunk - 1, so the `chunk - 1`
    steps before a miss starts are dropped too. Returns sorted int64 steps (empty without misses).
    """
    starts, lifts = keyframes.get("miss_start", np.zeros(0, np.int64)), keyframes.get("miss_lift", np.zeros(0, np.int64))
    if len(starts) != len(lifts):
        raise ValueError(f"keyframes: expected one miss_lift per miss_start, got {len(lifts)} and {len(starts)}")
    rows = [np.arange(max(int(a) - chunk + 1, 0), int(b)) for a, b in zip(starts, lifts)]
    return np.unique(np.concatenate(rows)).astype(np.int64) if rows else np.zeros(0, np.int64)
