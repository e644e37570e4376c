"""python -m palm.data.merge: datasets merged by links, read back like one dataset."""

import json

import numpy as np
import pytest

from palm.data import EpisodeDataset
from palm.data.format import write_dataset
from palm.data.merge import main, merge_datasets

from .conftest import make_episode


@pytest.fixture()
def two_datasets(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    write_dataset(a, [make_episode(T=6, seed=0), make_episode(T=8, seed=1)], {"image_size": 16, "control_hz": 10.0})
    write_dataset(b, [make_episode(T=10, seed=2)], {"image_size": 16, "control_hz": 10.0})
    return a, b


def test_merged_episodes_read_back_in_order(two_datasets, tmp_path):
    a, b = two_datasets
    merge_datasets(tmp_path / "m", [b, a])
    m = EpisodeDataset(tmp_path / "m")
    assert len(m) == 3 and m.lengths.tolist() == [10, 6, 8] and m.meta["num_steps"] == 24
    assert [e["index"] for e in m.entries] == [0, 1, 2]
    assert m.entries[0]["source"] == str(b.resolve()) and [s["episodes"] for s in m.meta["merged_from"]] == [1, 2]
    src = EpisodeDataset(a)
    np.testing.assert_array_equal(
        m.episode(2).images("base", np.arange(8)), src.episode(1).images("base", np.arange(8))
    )
    np.testing.assert_array_equal(m.episode(1).action, src.episode(0).action)
    assert (tmp_path / "m" / "episodes" / "episode_000000.h5").is_symlink()


def test_sources_must_agree_and_the_output_is_written_once(two_datasets, tmp_path):
    a, b = two_datasets
    meta = json.loads((b / "dataset.json").read_text())
    meta["image_size"] = 32
    (b / "dataset.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="image_size: expected 16"):
        merge_datasets(tmp_path / "m", [a, b])
    merge_datasets(tmp_path / "m2", [a])
    with pytest.raises(FileExistsError, match="already there"):
        merge_datasets(tmp_path / "m2", [a])


def test_cli_errors_name_the_argument(two_datasets, tmp_path, capsys):
    a, _ = two_datasets
    assert main(["--out", str(tmp_path / "m"), str(a)]) == 0
    assert "2 episodes, 14 steps from 1 source(s)" in capsys.readouterr().out
    assert main(["--out", str(tmp_path / "m3"), str(tmp_path / "missing")]) == 2
    err = capsys.readouterr().err
    assert "sources" in err and "not a palm episode dataset" in err and "Traceback" not in err
