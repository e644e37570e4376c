import json

import h5py
import numpy as np
import pytest

from palm.data import EpisodeDataset, write_dataset
from palm.data.format import FORMAT, write_episode


def test_round_trip_keeps_every_field(tmp_path, episode_factory):
    eps = [episode_factory(T=10, seed=3), episode_factory(T=6, seed=4, labels=False)]
    eps[0].labels["local_heatmap"][:, :, 5, 5] = 0.25
    eps[0].tracks = {"base": (np.random.default_rng(0).uniform(0, 16, (10, 4, 2)), np.ones((10, 4), bool))}
    write_dataset(tmp_path, eps, meta={"sim": "test"})
    ds = EpisodeDataset(tmp_path)
    assert len(ds) == 2 and ds.lengths.tolist() == [10, 6] and ds.meta["sim"] == "test"
    assert ds.meta["num_steps"] == 16 and ds.cameras == ["base", "wrist"]
    back = ds.load(0)
    src = eps[0]
    for c in src.images:
        np.testing.assert_array_equal(back.images[c], src.images[c])
    for k in ("state", "action", "stage", "progress"):
        np.testing.assert_array_equal(getattr(back, k), getattr(src, k))
    assert back.instruction == src.instruction and back.subtasks == src.subtasks
    assert back.seed == 3 and back.variant == {"objects": 1}
    np.testing.assert_array_equal(back.labels["global_mask"], src.labels["global_mask"])
    np.testing.assert_array_equal(back.labels["spatial_points"], src.labels["spatial_points"])
    np.testing.assert_array_equal(back.labels["spatial_valid"], src.labels["spatial_valid"])
    # heatmaps are quantized to 1/255
    np.testing.assert_allclose(back.labels["local_heatmap"], src.labels["local_heatmap"], atol=0.5 / 255)
    np.testing.assert_array_equal(back.keyframes["grasp_contact"], [2])
    np.testing.assert_allclose(back.tracks["base"][0], src.tracks["base"][0], atol=0.01)
    f = ds.episode(0)
    assert f.subtask_instruction(0) == "pick the fruit" and f.subtask_instruction(9) == "place the fruit"
    assert not ds.episode(1).has_labels and ds.load(1).labels == {}


def test_files_are_plain_hdf5_with_documented_keys(tmp_path, episode_factory):
    write_dataset(tmp_path, [episode_factory(T=4)])
    index = json.loads((tmp_path / "dataset.json").read_text())
    assert index["format"] == FORMAT and index["episodes"][0]["file"] == "episodes/episode_000000.h5"
    with h5py.File(tmp_path / "episodes/episode_000000.h5", "r") as f:
        assert f["images/base"].shape == (4, 16, 16, 3) and f["images/base"].chunks == (1, 16, 16, 3)
        assert f["images/base"].compression == "gzip"
        assert f["labels/global_mask"].dtype == np.uint8
        assert json.loads(f.attrs["subtasks"]) == ["pick the fruit", "place the fruit"]


def test_written_once(tmp_path, episode_factory):
    write_episode(tmp_path, episode_factory(T=3), 0)
    with pytest.raises(FileExistsError, match="written once"):
        write_episode(tmp_path, episode_factory(T=3), 0)


def test_validation_names_the_field(tmp_path, episode_factory):
    make_episode = episode_factory
    ep = make_episode(T=5)
    ep.action = ep.action[:, :6]
    with pytest.raises(ValueError, match=r"action: expected shape \(5, 7\)"):
        write_episode(tmp_path, ep, 0)
    ep = make_episode(T=5)
    ep.images["wrist"] = ep.images["wrist"].astype(np.float32)
    with pytest.raises(ValueError, match=r"images\['wrist'\]: expected \(5, H, W, 3\) uint8"):
        write_episode(tmp_path, ep, 1)
    ep = make_episode(T=5)
    ep.progress[2] = 1.5
    with pytest.raises(ValueError, match=r"progress: expected values in \[0, 1\]"):
        write_episode(tmp_path, ep, 2)


def test_missing_index_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="dataset.json"):
        EpisodeDataset(tmp_path)


def test_stats(tmp_path, episode_factory):
    write_dataset(tmp_path, [episode_factory(T=4), episode_factory(T=2)])
    st = EpisodeDataset(tmp_path).stats()
    assert st["state"]["max"][0] == 3 and st["state"]["min"][0] == 0
    assert st["action"]["mean"][0] == pytest.approx((0 + 1 + 2 + 3 + 0 + 1) / 6)
