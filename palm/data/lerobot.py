"""Import a LeRobot v3.0 dataset directory into our episode format, with pyarrow and OpenCV only.

The LeRobot v3.0 layout (what this reader expects; see huggingface/lerobot, LeRobotDataset v3.0):

    meta/info.json                      codebase_version "v3.0", fps, features, path templates
    meta/tasks.parquet                  task_index, task (the task string)
    meta/episodes/chunk-XXX/file-YYY.parquet
                                        one row per episode: episode_index, tasks, length,
                                        data/chunk_index, data/file_index, dataset_from_index,
                                        dataset_to_index, videos/<key>/chunk_index,
                                        videos/<key>/file_index, videos/<key>/from_timestamp,
                                        videos/<key>/to_timestamp
    data/chunk-XXX/file-YYY.parquet     frames of many episodes: index, episode_index,
                                        frame_index, timestamp, task_index, observation.state,
                                        action, and "image" features as {bytes, path} structs
    videos/<key>/chunk-XXX/file-YYY.mp4 frames of many episodes of one camera, concatenated

Imported episodes carry no affordance labels (`has_labels` false: the pre-training stage predicts
whole future frames for them). Each episode is one subtask (its task string) with progress rising
linearly from 0 on the first frame to 1 on the last (two keyframe anchors), unless a keyframe
table is given. Also runs as `python -m palm.data.lerobot SRC OUT --camera base=KEY ...`.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pyarrow.parquet as pq

from palm.data.format import Episode, write_episode, write_index
from palm.data.labels import progress_from_keyframes, resize_image

DEFAULT_DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
DEFAULT_VIDEO_PATH = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"


class LeRobotV3:
    """Read-only view of a LeRobot v3.0 directory."""

    def __init__(self, root: str | Path):
        self.root = Path(root)
        info_path = self.root / "meta" / "info.json"
        if not info_path.is_file():
            raise FileNotFoundError(f"{info_path}: not a LeRobot dataset (no meta/info.json)")
        self.info: dict[str, Any] = json.loads(info_path.read_text())
        version = str(self.info.get("codebase_version", ""))
        if not version.startswith("v3"):
            raise ValueError(f"{info_path}: codebase_version: expected 'v3.x', got {version!r} (v2 datasets keep one file per episode; convert them with lerobot first)")
        self.fps = float(self.info["fps"])
        self.features: dict[str, Any] = self.info["features"]
        self.data_path = self.info.get("data_path") or DEFAULT_DATA_PATH
        self.video_path = self.info.get("video_path") or DEFAULT_VIDEO_PATH
        files = sorted((self.root / "meta" / "episodes").glob("chunk-*/file-*.parquet"))
        if not files:
            raise FileNotFoundError(f"{self.root / 'meta' / 'episodes'}: no chunk-*/file-*.parquet episode tables")
        rows: list[dict[str, Any]] = []
        for p in files:
            rows.extend(pq.read_table(p).to_pylist())
        self.episodes = sorted(rows, key=lambda r: int(r["episode_index"]))
        self.tasks = self._read_tasks()
        self._tables: dict[Path, Any] = {}

    def _read_tasks(self) -> dict[int, str]:
        p = self.root / "meta" / "tasks.parquet"
        if not p.is_file():
            return {}
        t = pq.read_table(p).to_pydict()
        key = "task" if "task" in t else "__index_level_0__"
        if key not in t or "task_index" not in t:
            raise ValueError(f"{p}: expected columns task_index and task, got {sorted(t)}")
        return {int(i): str(s) for i, s in zip(t["task_index"], t[key])}

    def image_keys(self) -> list[str]:
        return [k for k, v in self.features.items() if v.get("dtype") in ("video", "image")]

    def _table(self, rel: str) -> Any:
        path = self.root / rel
        if path not in self._tables:
            if not path.is_file():
                raise FileNotFoundError(f"{path}: data file named by the episode table is missing")
            self._tables = {path: pq.read_table(path)}  # keep one file in memory at a time
        return self._tables[path]

    def frames(self, ep: Mapping[str, Any]) -> dict[str, Any]:
        """The episode's rows of its data file, as a dict of columns (python lists)."""
        rel = self.data_path.format(chunk_index=int(ep["data/chunk_index"]), file_index=int(ep["data/file_index"]),
                                    episode_chunk=int(ep["data/chunk_index"]), episode_index=int(ep["episode_index"]))
        table = self._table(rel)
        cols = table.column_names
        if "index" in cols and "dataset_from_index" in ep:
            idx = np.asarray(table.column("index").to_numpy())
            rows = np.nonzero((idx >= int(ep["dataset_from_index"])) & (idx < int(ep["dataset_to_index"])))[0]
        else:
            rows = np.nonzero(np.asarray(table.column("episode_index").to_numpy()) == int(ep["episode_index"]))[0]
        sub = table.take(rows)
        if "frame_index" in cols:
            sub = sub.take(np.argsort(np.asarray(sub.column("frame_index").to_numpy()), kind="stable"))
        return sub.to_pydict()

    def video_frames(self, ep: Mapping[str, Any], key: str, timestamps: list[float]) -> np.ndarray:
        """RGB frames of camera `key` at the episode's timestamps (decoded sequentially with OpenCV)."""
        chunk, file = int(ep[f"videos/{key}/chunk_index"]), int(ep[f"videos/{key}/file_index"])
        path = self.root / self.video_path.format(video_key=key, chunk_index=chunk, file_index=file,
                                                   episode_chunk=chunk, episode_index=int(ep["episode_index"]))
        if not path.is_file():
            raise FileNotFoundError(f"{path}: video named by the episode table is missing")
        start = float(ep.get(f"videos/{key}/from_timestamp", 0.0))
        want = [int(round((start + float(ts)) * self.fps)) for ts in timestamps]
        cap = cv2.VideoCapture(str(path))
        if not cap.isOpened():
            raise ValueError(f"{path}: OpenCV cannot open this video (codec {self.features[key].get('info', {}).get('video.codec', '?')})")
        try:
            first = min(want)
            cap.set(cv2.CAP_PROP_POS_FRAMES, first)
            got: dict[int, np.ndarray] = {}
            k = first
            while k <= max(want):
                ok, bgr = cap.read()
                if not ok:
                    raise ValueError(f"{path}: video ended at frame {k}, episode {ep['episode_index']} needs frame {max(want)}")
                got[k] = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
                k += 1
        finally:
            cap.release()
        return np.stack([got[w] for w in want])


def _image_column(values: list[Any], key: str) -> np.ndarray:
    out = []
    for v in values:
        data = v.get("bytes") if isinstance(v, dict) else v
        if data is None:
            raise ValueError(f"{key}: image cell holds no bytes (path-only images are not supported)")
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{key}: image bytes do not decode as PNG/JPEG")
        out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    return np.stack(out)


def _vector(cols: Mapping[str, Any], key: str, dim: int, fn: Callable[[np.ndarray], np.ndarray] | None) -> np.ndarray:
    if key not in cols:
        raise KeyError(f"{key}: not a column of the data file; columns: {sorted(cols)}")
    arr = np.asarray(cols[key], dtype=np.float32)
    if fn is not None:
        arr = np.asarray(fn(arr), dtype=np.float32)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{key}: expected ({len(arr)}, {dim}) after conversion (x y z roll pitch yaw gripper), got {arr.shape}; pass a converter")
    return arr


def import_lerobot_v3(
    src: str | Path,
    out: str | Path,
    cameras: Mapping[str, str],
    image_size: int | None = None,
    state_key: str = "observation.state",
    action_key: str = "action",
    state_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    action_fn: Callable[[np.ndarray], np.ndarray] | None = None,
    episodes: list[int] | None = None,
    compression: str = "gzip",
) -> Path:
    """Convert a LeRobot v3.0 directory into a palm episode dataset at `out`; returns dataset.json.

    `cameras` maps our camera names to LeRobot image keys, e.g. {"base": "observation.images.top"}.
    State and action must be 7-D in our layout (see docs/contracts.md) after `state_fn`/`action_fn`.
    """
    lr = LeRobotV3(src)
    for ours, key in cameras.items():
        if key not in lr.image_keys():
            raise KeyError(f"cameras[{ours!r}]: {key!r} is not an image/video feature; features with images: {lr.image_keys()}")
    entries = []
    wanted = None if episodes is None else set(int(e) for e in episodes)
    for k, ep in enumerate(r for r in lr.episodes if wanted is None or int(r["episode_index"]) in wanted):
        cols = lr.frames(ep)
        T = len(cols[state_key]) if state_key in cols else 0
        if T == 0:
            raise ValueError(f"episode {ep['episode_index']}: no frames found in its data file")
        timestamps = [float(x) for x in cols.get("timestamp", np.arange(T) / lr.fps)]
        images = {}
        for ours, key in cameras.items():
            imgs = lr.video_frames(ep, key, timestamps) if lr.features[key]["dtype"] == "video" else _image_column(cols[key], key)
            if image_size is not None:
                imgs = np.stack([resize_image(_center_square(im), image_size) for im in imgs])
            images[ours] = imgs
        task = _episode_task(ep, cols, lr.tasks)
        episode = Episode(
            instruction=task,
            images=images,
            state=_vector(cols, state_key, 7, state_fn),
            action=_vector(cols, action_key, 7, action_fn),
            stage=np.zeros(T, np.int64),
            progress=progress_from_keyframes(T, [(0, 0.0), (T - 1, 1.0)] if T > 1 else [(0, 1.0)]),
            subtasks=[task],
            seed=None,
            variant={"source": "lerobot_v3", "episode_index": int(ep["episode_index"])},
            info={"source": str(Path(src).resolve()), "fps": lr.fps},
        )
        entries.append(write_episode(out, episode, k, compression))
    meta = {"cameras": list(cameras), "control_hz": lr.fps, "source": {"kind": "lerobot_v3", "path": str(Path(src).resolve()),
            "codebase_version": lr.info.get("codebase_version"), "robot_type": lr.info.get("robot_type"), "cameras": dict(cameras)}}
    return write_index(out, entries, meta)


def _center_square(img: np.ndarray) -> np.ndarray:
    h, w = img.shape[:2]
    s = min(h, w)
    y, x = (h - s) // 2, (w - s) // 2
    return img[y : y + s, x : x + s]


def _episode_task(ep: Mapping[str, Any], cols: Mapping[str, Any], tasks: Mapping[int, str]) -> str:
    names = ep.get("tasks")
    if isinstance(names, list) and names:
        return str(names[0])
    if "task_index" in cols and cols["task_index"]:
        ti = int(cols["task_index"][0])
        if ti in tasks:
            return tasks[ti]
    raise ValueError(f"episode {ep.get('episode_index')}: no task string (episode 'tasks' and meta/tasks.parquet are both empty)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m palm.data.lerobot",
        description="Convert a LeRobot v3.0 dataset directory into a palm episode dataset (no lerobot package needed). "
        "Episodes come without affordance labels; progress rises linearly over each episode.",
    )
    p.add_argument("src", help="LeRobot v3.0 dataset root (holds meta/info.json)")
    p.add_argument("out", help="output directory for the palm dataset (dataset.json + episodes/)")
    p.add_argument("--camera", action="append", required=True, metavar="OURS=KEY",
                   help="map a palm camera to a LeRobot image key, e.g. base=observation.images.top (repeat per camera)")
    p.add_argument("--image-size", type=int, default=None, help="center-crop to square and resize to this side (default: keep)")
    p.add_argument("--state-key", default="observation.state", help="7-D state column (x y z roll pitch yaw gripper)")
    p.add_argument("--action-key", default="action", help="7-D action column (dx dy dz droll dpitch dyaw gripper)")
    a = p.parse_args(argv)
    cams = dict(c.split("=", 1) for c in a.camera)
    path = import_lerobot_v3(a.src, a.out, cams, a.image_size, a.state_key, a.action_key)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
