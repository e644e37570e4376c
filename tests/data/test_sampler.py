import pickle

import numpy as np
import pytest

from palm.data import EpisodeDataset, WindowSampler, write_dataset


@pytest.fixture
def ds(tmp_path, episode_factory):
    write_dataset(tmp_path, [episode_factory(T=10), episode_factory(T=6, labels=False)])
    return EpisodeDataset(tmp_path)


def test_length_and_locate(ds):
    s = WindowSampler(ds)
    assert len(s) == 16
    assert s.locate(0) == (0, 0) and s.locate(9) == (0, 9) and s.locate(10) == (1, 0) and s.locate(15) == (1, 5)
    with pytest.raises(IndexError):
        s.locate(16)


def test_contract_shapes_and_dtypes(ds):
    s = WindowSampler(ds, history=7, chunk=3, map_size=8, max_points=4)
    x = s[5]
    H, C, S, P = 7, 2, 8, 4
    assert x["images"]["base"].shape == (H, 16, 16, 3) and x["images"]["base"].dtype == np.uint8
    expect = {
        "state": ((H, 7), np.float32),
        "valid": ((H,), np.bool_),
        "actions": ((H, 3, 7), np.float32),
        "progress": ((H, 3), np.float32),
        "stage": ((H,), np.int64),
        "global_mask": ((H, C, S, S), np.float32),
        "local_heatmap": ((H, C, S, S), np.float32),
        "dynamic_mask": ((H, C, S, S), np.float32),
        "spatial_points": ((H, C, P, 2), np.float32),
        "spatial_valid": ((H, C, P), np.bool_),
        "future_frame": ((H, C, S, S, 3), np.uint8),
    }
    for k, (shape, dt) in expect.items():
        assert x[k].shape == shape and x[k].dtype == dt, k
    assert isinstance(x["instruction"], str)


def test_left_padding_repeats_first_step(ds):
    x = WindowSampler(ds)[2]  # t = 2: steps -4..2
    assert x["valid"].tolist() == [False] * 4 + [True] * 3
    assert x["frame_index"].tolist() == [0, 0, 0, 0, 0, 1, 2]
    assert x["state"][:, 0].tolist() == [0, 0, 0, 0, 0, 1, 2]
    assert x["images"]["base"][:, 0, 0, 0].tolist() == [0, 0, 0, 0, 0, 1, 2]
    assert x["images"]["wrist"][:, 0, 0, 0].tolist() == [100, 100, 100, 100, 100, 101, 102]
    # padded steps carry step 0's targets
    np.testing.assert_array_equal(x["actions"][0], x["actions"][4])


def test_action_chunk_and_end_padding(ds):
    x = WindowSampler(ds)[9]  # t = 9 = last step of episode 0 (T = 10)
    assert x["valid"].all()
    a = x["actions"]  # window steps 3..9
    assert a[0, :, 0].tolist() == [3, 4, 5]  # actions s..s+2
    # step 8: actions 8, 9 then past the end: zero motion, last gripper (9 % 2 = 1)
    assert a[5, :2, 0].tolist() == [8, 9]
    assert a[5, 2, :6].tolist() == [0] * 6 and a[5, 2, 6] == 1
    assert a[6, 1:, :6].tolist() == [[0] * 6] * 2 and a[6, 1:, 6].tolist() == [1, 1]


def test_progress_chunk_saturates_past_end_and_subtask(ds):
    x = WindowSampler(ds)[9]
    f = ds.episode(0)
    # window step 3 (stage 0, step 3): steps 3, 4 are stage 0; step 5 is stage 1 -> 1.0
    assert f.stage[[3, 4, 5]].tolist() == [0, 0, 1]
    np.testing.assert_allclose(x["progress"][0], [f.progress[3], f.progress[4], 1.0])
    # last window step: step 9 then past the end -> 1.0
    np.testing.assert_allclose(x["progress"][6], [f.progress[9], 1.0, 1.0])
    assert x["stage"].tolist() == [0, 0, 1, 1, 1, 1, 1]


def test_affordance_targets_are_at_t_plus_n(ds):
    s = WindowSampler(ds, map_size=16, max_points=3)
    x = s[4]  # window steps -2..4 -> 0,0,0,1,2,3,4 ; targets at +3 -> 3,3,3,4,5,6,7
    assert x["future_index"].tolist() == [3, 3, 3, 4, 5, 6, 7]
    for h, f in enumerate(x["future_index"]):
        # global mask of step f: one pixel at row f % 16, column 0
        assert x["global_mask"][h, 0, f % 16, 0] == 1 and x["global_mask"][h, 0].sum() == 1
        assert x["future_frame"][h, 0, 0, 0, 0] == f and x["future_frame"][h, 1, 0, 0, 0] == 100 + f
        # spatial point at x = f pixels in a 16-px image -> (f + 0.5) / 16
        assert x["spatial_points"][h, 0, 0, 0] == pytest.approx((f + 0.5) / 16)
    assert x["spatial_valid"][:, :, 0].all() and not x["spatial_valid"][:, :, 1:].any()
    assert x["dynamic_mask"][:, 0].max() == 0 and x["dynamic_mask"][:, 1].min() == 1
    assert x["local_heatmap"][0, 0, 2, 3] == pytest.approx(0.5, abs=1 / 255)
    # near the end, targets clamp to the last step
    assert s[9]["future_index"].tolist() == [6, 7, 8, 9, 9, 9, 9]


def test_map_resize(ds):
    x = WindowSampler(ds, map_size=4)[0]
    assert x["global_mask"].shape[-1] == 4
    # one pixel of 16x16 becomes 1/16 of a 4x4 cell
    assert x["global_mask"][0, 0].sum() == pytest.approx(1 / 16)


def test_too_many_points_names_max_points(tmp_path, episode_factory):
    ep = episode_factory(T=4)
    ep.labels["spatial_valid"][:] = True  # 3 valid points per camera
    write_dataset(tmp_path, [ep])
    assert WindowSampler(tmp_path, max_points=3)[0]["spatial_valid"].all()
    with pytest.raises(ValueError, match="max_points >= 3"):
        WindowSampler(tmp_path, max_points=2)[0]


def test_unlabeled_episode_gives_zero_targets_and_flag(ds):
    x = WindowSampler(ds)[12]
    assert not x["has_labels"] and x["episode"] == 1
    assert x["global_mask"].max() == 0 and not x["spatial_valid"].any()
    assert x["future_frame"].max() > 0  # the future frame exists without labels


def test_instruction_modes(ds):
    assert WindowSampler(ds)[1]["instruction"] == "pick the fruit"
    assert WindowSampler(ds)[8]["instruction"] == "place the fruit"
    assert WindowSampler(ds, instruction_mode="task")[8]["instruction"] == "put the fruit away"


def test_window_steps_are_stride_apart_with_the_left_pad(ds):
    x = WindowSampler(ds, stride=3)[8]  # t = 8 of episode 0: steps -10, -7, -4, -1, 2, 5, 8
    np.testing.assert_array_equal(x["frame_index"], [0, 0, 0, 0, 2, 5, 8])
    np.testing.assert_array_equal(x["valid"], [False] * 4 + [True] * 3)
    np.testing.assert_array_equal(x["state"][:, 0], [0, 0, 0, 0, 2, 5, 8])
    # each step's action chunk starts at that step: with stride = chunk they tile the window's span
    np.testing.assert_array_equal(x["actions"][4:, :, 0], [[2, 3, 4], [5, 6, 7], [8, 9, 0]])  # past the end: no motion


def test_each_window_step_carries_its_own_subtask_instruction(ds):
    x = WindowSampler(ds)[8]  # steps 2..8; the subtask changes at step 5
    assert x["step_instructions"] == ("pick the fruit",) * 3 + ("place the fruit",) * 4
    assert WindowSampler(ds, instruction_mode="task")[8]["step_instructions"] == ("put the fruit away",) * 7


def test_no_images_and_resize(ds):
    assert "images" not in WindowSampler(ds, load_images=False)[3]
    assert WindowSampler(ds, image_size=8)[3]["images"]["base"].shape == (7, 8, 8, 3)


def test_batch_and_pickle(ds):
    s = WindowSampler(ds)
    s[0]
    b = pickle.loads(pickle.dumps(s)).batch([0, 3, 12])
    assert b["actions"].shape == (3, 7, 3, 7) and b["images"]["wrist"].shape[0] == 3
    assert b["instruction"][2] == "pick the fruit"


def test_torch_dataloader(ds):
    torch = pytest.importorskip("torch")
    from palm.data.torch_dataset import WindowDataset

    s = WindowSampler(ds)
    s[0]  # the parent opens a file handle first: workers must not reuse it
    dl = torch.utils.data.DataLoader(WindowDataset(s), batch_size=4, shuffle=False, num_workers=2)
    batches = list(dl)
    b = batches[0]
    assert b["actions"].shape == (4, 7, 3, 7) and b["actions"].dtype == torch.float32
    assert b["valid"].dtype == torch.bool and len(b["instruction"]) == 4
    assert sum(len(x["episode"]) for x in batches) == len(s)
    np.testing.assert_array_equal(batches[3]["state"].numpy(), s.batch([12, 13, 14, 15])["state"])


def test_importing_palm_data_does_not_import_torch():
    import subprocess
    import sys

    code = "import sys, palm.data, palm.data.labels, palm.data.sampler; assert 'torch' not in sys.modules, 'torch imported'"
    subprocess.run([sys.executable, "-c", code], check=True)
