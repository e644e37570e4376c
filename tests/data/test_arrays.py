"""The fast path (`TrainingArrays`) gives the windows `WindowSampler` gives, for every rule."""

import numpy as np
import pytest

from palm.data import EpisodeDataset, WindowSampler, write_dataset
from palm.data.arrays import TARGETS, TrainingArrays


@pytest.fixture
def ds(tmp_path, episode_factory):
    write_dataset(tmp_path / "data", [episode_factory(T=10), episode_factory(T=6, labels=False), episode_factory(T=23)])
    return EpisodeDataset(tmp_path / "data")


@pytest.mark.parametrize("stride", [1, 3])
@pytest.mark.parametrize("mode", ["subtask", "task"])
def test_batches_equal_the_samplers_windows(ds, tmp_path, stride, mode):
    arrays = TrainingArrays(ds, tmp_path / "cache", map_size=8, max_points=4, progress=False)
    sampler = WindowSampler(
        ds, history=7, chunk=3, stride=stride, map_size=8, max_points=4, load_images=False, instruction_mode=mode
    )
    index = np.array(
        [0, 4, 9, 10, 15, 16, 30, 38, 2]
    )  # starts, ends, pads, an unlabelled episode, repeats in any order
    got = arrays.batch(index, history=7, stride=stride, chunk=3, instruction_mode=mode)
    for row, i in enumerate(index):
        want = sampler[int(i)]
        for k in ("state", "valid", "actions", "progress", "stage", "frame_index", "future_index"):
            np.testing.assert_array_equal(got[k][row], want[k], err_msg=k)
        assert got["episode"][row] == want["episode"] and got["has_labels"][row] == want["has_labels"]
        assert tuple(arrays.texts[j] for j in got["text_id"][row]) == want["step_instructions"]
        for k in TARGETS:  # the newest step's targets (float16 storage)
            assert got[k].shape[1] == 1
            np.testing.assert_allclose(
                got[k][row, 0].astype(np.float32), want[k][-1].astype(np.float32), atol=1e-3, err_msg=k
            )


def test_built_once_and_reopened(ds, tmp_path):
    a = TrainingArrays(ds, tmp_path / "cache", map_size=8, max_points=4, progress=False)
    stamp = (a.dir / "state.npy").stat().st_mtime_ns
    b = TrainingArrays(ds, tmp_path / "cache", map_size=8, max_points=4, progress=False)
    assert (b.dir / "state.npy").stat().st_mtime_ns == stamp and len(b) == 39
    c = TrainingArrays(ds, tmp_path / "cache", map_size=4, max_points=4, progress=False)
    assert c.dir != a.dir  # other sizes: other arrays


def test_parallel_build_equals_serial(ds, tmp_path):
    one = TrainingArrays(ds, tmp_path / "one", map_size=8, max_points=4, workers=1, progress=False)
    two = TrainingArrays(ds, tmp_path / "two", map_size=8, max_points=4, workers=2, progress=False)
    for k in TARGETS:
        np.testing.assert_array_equal(np.asarray(one.a[k]), np.asarray(two.a[k]), err_msg=k)


def test_build_once_builds_in_one_process_and_takes_over_a_dead_builders_lock(tmp_path):
    from palm.data.arrays import build_once

    done, calls = tmp_path / "x.npy", []
    (tmp_path / "x.npy.lock").write_text("999999999")  # a builder that no longer exists
    build_once(done, lambda: (calls.append(1), done.write_text("ok")), poll_s=0.01)
    build_once(done, lambda: calls.append(2), poll_s=0.01)  # already built: nothing to do
    assert calls == [1] and done.read_text() == "ok" and not (tmp_path / "x.npy.lock").exists()


def test_lag_windows_carry_the_previous_instruction_done_where_the_server_has_not_switched_yet(ds, tmp_path):
    """Episodes of 10, 6 and 23 steps (rows 0-9, 10-15, 16-38), each with two subtasks: the second
    starts at t = 5, 3 and 11 (rows 5, 13 and 27)."""
    arrays = TrainingArrays(ds, tmp_path / "cache", map_size=8, max_points=4, progress=False)
    pick, place = arrays.texts.index("pick the fruit"), arrays.texts.index("place the fruit")
    index = np.array([5, 6, 7, 4, 13, 16, 27, 28])
    lag = np.array([True, True, True, True, True, True, True, False])
    plain = arrays.batch(index, history=7, stride=1, chunk=3, targets=False)
    got = arrays.batch(index, history=7, stride=1, chunk=3, targets=False, lag=lag, lag_steps=2)
    late = np.array(
        [True, True, False, False, True, False, True, False]
    )  # the first 2 steps of a second subtask, drawn
    for row in range(len(index)):
        first_subtask_steps = plain["text_id"][row] == pick
        if late[row]:  # every step is served under "pick", and the steps past the switch count as done
            assert (got["text_id"][row] == pick).all()
            np.testing.assert_array_equal(got["progress"][row][~first_subtask_steps], 1.0)
            np.testing.assert_array_equal(
                got["progress"][row][first_subtask_steps], plain["progress"][row][first_subtask_steps]
            )
            assert (plain["text_id"][row][-1] == place) and (plain["progress"][row][-1] < 1).any()
        else:
            np.testing.assert_array_equal(got["text_id"][row], plain["text_id"][row])
            np.testing.assert_array_equal(got["progress"][row], plain["progress"][row])
    for k in ("state", "actions", "stage", "valid", "frame_index"):  # the expert's actions and the true stage stay
        np.testing.assert_array_equal(got[k], plain[k], err_msg=k)
    assert got["progress_known"].all() and plain["progress_known"].all()
    free = arrays.batch(
        index, history=7, stride=1, chunk=3, targets=False, lag=lag, lag_steps=2, lag_progress="unsupervised"
    )
    np.testing.assert_array_equal(free["text_id"], got["text_id"])
    # without a progress target exactly where the lag moved the instruction past the switch
    np.testing.assert_array_equal(~free["progress_known"], got["text_id"] != plain["text_id"])
    assert (~free["progress_known"]).any()
    whole = arrays.batch(
        index, history=7, stride=1, chunk=3, instruction_mode="task", targets=False, lag=lag, lag_steps=2
    )
    assert (whole["text_id"] == arrays.task_text[whole["episode"]][:, None]).all()  # no subtasks, nothing to lag
