"""The LeRobot v3.0 importer on a small directory this test writes in that layout."""

import json

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from palm.data import EpisodeDataset, WindowSampler
from palm.data.lerobot import import_lerobot_v3, main

FPS = 10
LENGTHS = [5, 7]
COLORS = [(250, 10, 10), (10, 250, 10), (10, 10, 250), (250, 250, 10), (10, 250, 250), (250, 10, 250)]


def _color(ep: int, f: int) -> tuple[int, int, int]:
    return COLORS[(ep * 3 + f) % len(COLORS)]


def _write_v3(root):
    """Two episodes in one data file and one video file (the v3 multi-episode packing)."""
    (root / "meta/episodes/chunk-000").mkdir(parents=True)
    (root / "data/chunk-000").mkdir(parents=True)
    vid_dir = root / "videos/observation.images.top/chunk-000"
    vid_dir.mkdir(parents=True)
    info = {
        "codebase_version": "v3.0",
        "robot_type": "test_arm",
        "fps": FPS,
        "total_episodes": 2,
        "total_frames": sum(LENGTHS),
        "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
        "features": {
            "observation.images.top": {"dtype": "video", "shape": [32, 48, 3], "names": ["height", "width", "channels"]},
            "observation.images.wrist": {"dtype": "image", "shape": [16, 16, 3], "names": ["height", "width", "channels"]},
            "observation.state": {"dtype": "float32", "shape": [7]},
            "action": {"dtype": "float32", "shape": [7]},
            "timestamp": {"dtype": "float32", "shape": [1]},
            "frame_index": {"dtype": "int64", "shape": [1]},
            "episode_index": {"dtype": "int64", "shape": [1]},
            "index": {"dtype": "int64", "shape": [1]},
            "task_index": {"dtype": "int64", "shape": [1]},
        },
    }
    (root / "meta/info.json").write_text(json.dumps(info))
    pq.write_table(pa.table({"task_index": [0, 1], "task": ["stack the cups", "open the drawer"]}), root / "meta/tasks.parquet")
    writer = cv2.VideoWriter(str(vid_dir / "file-000.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (48, 32))
    assert writer.isOpened()
    cols = {k: [] for k in ("index", "episode_index", "frame_index", "timestamp", "task_index", "observation.state", "action", "observation.images.wrist")}
    ep_rows, cursor = [], 0
    for e, n in enumerate(LENGTHS):
        for f in range(n):
            rgb = np.full((32, 48, 3), _color(e, f), np.uint8)
            writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            wrist = np.full((16, 16, 3), 20 * f + e, np.uint8)
            cols["index"].append(cursor + f)
            cols["episode_index"].append(e)
            cols["frame_index"].append(f)
            cols["timestamp"].append(f / FPS)
            cols["task_index"].append(e)
            cols["observation.state"].append([float(e), float(f), 0, 0, 0, 0, f % 2])
            cols["action"].append([0.01 * f, 0, 0, 0, 0, 0, 1.0])
            cols["observation.images.wrist"].append({"bytes": cv2.imencode(".png", wrist)[1].tobytes(), "path": None})
        ep_rows.append({
            "episode_index": e, "tasks": [["stack the cups", "open the drawer"][e]], "length": n,
            "data/chunk_index": 0, "data/file_index": 0, "dataset_from_index": cursor, "dataset_to_index": cursor + n,
            "videos/observation.images.top/chunk_index": 0, "videos/observation.images.top/file_index": 0,
            "videos/observation.images.top/from_timestamp": cursor / FPS, "videos/observation.images.top/to_timestamp": (cursor + n) / FPS,
        })
        cursor += n
    writer.release()
    # rows shuffled on disk: the importer must select by index and order by frame_index
    order = np.random.default_rng(0).permutation(cursor)
    pq.write_table(pa.table({k: [v[i] for i in order] for k, v in cols.items()}), root / "data/chunk-000/file-000.parquet")
    pq.write_table(pa.Table.from_pylist(ep_rows), root / "meta/episodes/chunk-000/file-000.parquet")


def test_import_reads_tables_videos_and_images(tmp_path):
    src, out = tmp_path / "lr", tmp_path / "palm"
    _write_v3(src)
    import_lerobot_v3(src, out, {"base": "observation.images.top", "wrist": "observation.images.wrist"}, image_size=16)
    ds = EpisodeDataset(out)
    assert ds.lengths.tolist() == LENGTHS and ds.cameras == ["base", "wrist"]
    assert ds.meta["control_hz"] == FPS and ds.meta["source"]["robot_type"] == "test_arm"
    for e, n in enumerate(LENGTHS):
        ep = ds.load(e)
        assert ep.instruction == ["stack the cups", "open the drawer"][e]
        assert ep.state[:, 1].tolist() == list(range(n)) and (ep.state[:, 0] == e).all()
        np.testing.assert_allclose(ep.action[:, 0], 0.01 * np.arange(n), atol=1e-6)
        np.testing.assert_allclose(ep.progress, np.linspace(0, 1, n), atol=1e-6)
        assert ep.images["base"].shape == (n, 16, 16, 3)
        for f in range(n):  # mp4 is lossy: compare colours loosely
            np.testing.assert_allclose(ep.images["base"][f].reshape(-1, 3).mean(0), _color(e, f), atol=25)
            assert ep.images["wrist"][f, 0, 0, 0] == 20 * f + e
        assert not ds.episode(e).has_labels
    x = WindowSampler(ds)[LENGTHS[0] + 2]
    assert x["instruction"] == "open the drawer" and not x["has_labels"]


def test_import_errors_name_the_field(tmp_path):
    src = tmp_path / "lr"
    _write_v3(src)
    with pytest.raises(KeyError, match=r"cameras\['base'\]"):
        import_lerobot_v3(src, tmp_path / "o1", {"base": "observation.images.nope"})
    with pytest.raises(ValueError, match=r"observation.state: expected \(5, 7\)"):
        import_lerobot_v3(src, tmp_path / "o2", {"base": "observation.images.top"}, state_fn=lambda s: s[:, :6])
    info = json.loads((src / "meta/info.json").read_text())
    info["codebase_version"] = "v2.1"
    (src / "meta/info.json").write_text(json.dumps(info))
    with pytest.raises(ValueError, match="codebase_version"):
        import_lerobot_v3(src, tmp_path / "o3", {"base": "observation.images.top"})


def test_cli(tmp_path, capsys):
    src = tmp_path / "lr"
    _write_v3(src)
    assert main([str(src), str(tmp_path / "o"), "--camera", "base=observation.images.top"]) == 0
    assert EpisodeDataset(tmp_path / "o").episode(1).image_size == (32, 48)
