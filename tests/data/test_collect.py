"""palm-collect on the real simulator and scripted expert (small images, few episodes)."""

import json

import numpy as np
import pytest

pytest.importorskip("mujoco")

from palm.checkpoint import DEFAULT_CHECKPOINT
from palm.data import EpisodeDataset, WindowSampler
from palm.data.collect import PROGRESS_ANCHORS, main, opencv_camera, pick_variant
from palm.data.labels import project_points


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("collect") / "ds"
    assert main(["--episodes", "2", "--workers", "2", "--out", str(out), "--seed", "5", "--image-size", "64",
                 "--variant", "paper:0.5,chain1:0.5", "--no-progress-bar"]) == 0
    return EpisodeDataset(out)


def test_metadata_records_seeds_variants_and_throughput(dataset):
    m = dataset.meta
    assert m["created_by"] == "palm-collect" and m["cameras"] == ["base", "wrist"] and m["image_size"] == 64
    seeds = sorted(e["seed"] for e in m["episodes"])
    failed = m["collection"]["failed_seeds"]
    assert len(seeds) == 2 and not set(seeds) & set(failed) and seeds[0] >= 5
    assert set(seeds) | set(failed) == set(range(5, 5 + len(seeds) + len(failed)))  # slot k -> seed 5 + k
    for e in m["episodes"]:
        assert e["variant"]["name"] == pick_variant("paper:0.5,chain1:0.5", e["seed"])
        assert e["variant"]["assignment"] and e["info"]["subtasks_completed"] == len(e["subtasks"])
    c = m["collection"]
    assert c["episodes"] == 2 and c["steps_per_s"] > 0 and c["progress_anchors"] == PROGRESS_ANCHORS


def test_labels_are_consistent_with_the_episode(dataset):
    for i in range(len(dataset)):
        f = dataset.episode(i)
        T = f.num_steps
        steps = np.arange(T)
        n_sub = len(f.subtasks)
        assert f.stage[0] == 0 and f.stage[-1] == n_sub - 1 and np.all(np.diff(f.stage) >= 0)
        ends = f.keyframes()["subtask_end"]
        assert len(ends) == n_sub and np.all(f.progress[ends] == 1.0)
        # progress rises within each subtask and hits the anchors at the keyframes
        for s in range(n_sub):
            p = f.progress[f.stage == s]
            assert p[0] == 0.0 and np.all(np.diff(p) >= 0)
        starts = np.concatenate([[0], ends[:-1] + 1])
        last_kf = {}
        for kf in f.info["expert_keyframes"]:
            if starts[kf["subtask"]] < kf["step"] < ends[kf["subtask"]]:
                last_kf[kf["subtask"]] = kf
        assert len(last_kf) == n_sub  # every subtask has its keyframe (grasp contact or release)
        for kf in last_kf.values():
            assert f.progress[kf["step"]] == pytest.approx(PROGRESS_ANCHORS[kf["kind"]], abs=1e-6)
        gm = f.label("global_mask", steps)
        assert gm[:, 0].reshape(T, -1).max(1).mean() > 0.9  # the base camera sees the target nearly always
        heat = f.label("local_heatmap", steps)
        g = f.keyframes()["grasp_contact"][0]
        assert heat[:g, 0].max() > 0.5  # before the first grasp: the upcoming contact is the target
        assert f.label("spatial_valid", steps)[:, 0].mean() > 0.5
        dyn = f.label("dynamic_mask", steps)
        assert dyn[0].max() == 0 and dyn[:, 0].max() == 1  # nothing moved at step 0; the arm moves later
        np.testing.assert_array_equal(f.action[-1, :6], 0)  # terminal frame: zero motion


def test_sampler_reads_collected_data(dataset):
    s = WindowSampler(dataset, map_size=16)
    x = s[len(s) - 1]
    assert x["images"]["base"].shape == (7, 64, 64, 3) and x["global_mask"].shape == (7, 2, 16, 16)
    assert x["has_labels"] and x["valid"].all()


def test_opencv_camera_matches_the_sim_projection():
    from palm.sim.env import FruitTableEnv
    from palm.sim.labels import project

    env = FruitTableEnv(image_size=64, render_images=False)
    env.reset(seed=3)
    pts = np.array([[0.4, 0.0, 0.02], [0.5, 0.1, 0.1], [0.3, -0.2, 0.0]])
    for cam in ("base", "wrist"):
        K, M = opencv_camera(env, cam)
        ours, front = project_points(pts, K, M)
        sim, depth = project(env.model, env.data, cam, pts, 64)
        np.testing.assert_allclose(ours[front], sim[front] - 0.5, atol=1e-3)
        assert (front == (depth > 0)).all()
    env.close()


def test_refuses_to_overwrite(dataset, capsys):
    assert main(["--episodes", "1", "--out", str(dataset.root), "--no-progress-bar"]) == 2
    assert "written once" in capsys.readouterr().err


def test_help_reads_like_documentation(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    text = capsys.readouterr().out
    assert "--episodes" in text and "--workers" in text and "seed + k" in text and "README" in text


def test_variant_spec_errors_name_the_flag():
    with pytest.raises(ValueError, match="--variant"):
        pick_variant("paper,bogus", 0)
    assert json.dumps(pick_variant("random", 1)) == '"random"'


def test_recovery_demonstrations_record_their_misses(tmp_path):
    from palm.data.collect import MISS_PROGRESS

    out = tmp_path / "misses"
    assert main(["--episodes", "1", "--out", str(out), "--seed", "3", "--image-size", "64", "--miss-rate", "1",
                 "--no-progress-bar"]) == 0
    ds = EpisodeDataset(out)
    assert ds.meta["collection"]["miss_rate"] == 1.0 and ds.entries[0]["misses"] == 3
    f = ds.episode(0)
    kf = f.keyframes()
    assert len(kf["miss_start"]) == len(kf["miss_close"]) == len(kf["miss_lift"]) == len(kf["retry"]) == 3
    progress = f.progress
    for close, retry in zip(kf["miss_close"], kf["retry"]):
        assert progress[close] == pytest.approx(MISS_PROGRESS) and progress[retry] == 0.0  # it falls back


def test_miss_rate_errors_name_the_flag(tmp_path, capsys):
    assert main(["--episodes", "1", "--out", str(tmp_path / "x"), "--miss-rate", "2"]) == 2
    assert "--miss-rate" in capsys.readouterr().err


def _moves_against_the_label(f) -> int:
    """Steps where the arm moved >= 2 cm over the next 3 steps against the recorded action's xy."""
    state, action = np.asarray(f.state), np.asarray(f.action)
    n = 0
    for t in range(len(state) - 3):
        moved, label = state[t + 3, :2] - state[t, :2], action[t, :2]
        if np.linalg.norm(moved) >= 0.02 and np.linalg.norm(label) > 1e-3:
            n += int(moved @ label / (np.linalg.norm(moved) * np.linalg.norm(label)) < -0.5)
    return n


def test_detours_drive_the_arm_off_the_path_and_record_the_way_back(tmp_path):
    out, plain = tmp_path / "detours", tmp_path / "plain"
    common = ["--episodes", "1", "--seed", "3", "--image-size", "64", "--no-progress-bar"]
    assert main([*common, "--out", str(out), "--detour-rate", "0.1"]) == 0
    assert main([*common, "--out", str(plain)]) == 0
    ds, ref = EpisodeDataset(out), EpisodeDataset(plain)
    assert ds.meta["collection"]["detour_rate"] == 0.1 and ds.entries[0]["info"]["detour_steps"] > 0
    assert ref.entries[0]["info"]["detour_steps"] == 0
    assert ds.episode(0).subtasks == ref.episode(0).subtasks  # the same task, completed
    assert _moves_against_the_label(ds.episode(0)) >= 3 and _moves_against_the_label(ref.episode(0)) == 0
    assert ds.meta["collection"]["detour_turn"] is False and ds.meta["collection"]["nearest_yaw"] is False
    assert ds.meta["collection"]["turn_within"] is None and ds.meta["collection"]["turn_descending"] is False


def test_turning_detours_the_nearest_yaw_and_the_descending_turn_are_recorded(tmp_path):
    out = tmp_path / "turns"
    argv = ["--episodes", "1", "--seed", "3", "--image-size", "64", "--no-progress-bar", "--out", str(out),
            "--detour-rate", "0.2", "--detour-turn", "--nearest-yaw", "--turn-within", "0.04", "--turn-descending"]
    assert main(argv) == 0
    ds = EpisodeDataset(out)
    assert ds.meta["collection"]["detour_turn"] is True and ds.meta["collection"]["nearest_yaw"] is True
    assert ds.meta["collection"]["turn_within"] == 0.04 and ds.meta["collection"]["turn_descending"] is True
    assert ds.entries[0]["info"]["detour_steps"] > 0 and len(ds.episode(0).subtasks) == 6


def test_detour_rate_errors_name_the_flag(tmp_path, capsys):
    assert main(["--episodes", "1", "--out", str(tmp_path / "x"), "--detour-rate", "-0.5"]) == 2
    assert "--detour-rate" in capsys.readouterr().err


SHIPPED = str(DEFAULT_CHECKPOINT)


def test_a_policy_drives_the_detours_and_the_labels_stay_the_experts(tmp_path):
    out = tmp_path / "dagger"
    argv = ["--episodes", "1", "--seed", "3", "--no-progress-bar", "--out", str(out), "--detour-rate", "0.2",
            "--detour-max-steps", "9", "--detour-policy", SHIPPED]
    assert main(argv) == 0
    ds = EpisodeDataset(out)
    assert ds.meta["collection"]["detour_policy"] == SHIPPED and ds.meta["collection"]["detour_max_steps"] == 9
    assert ds.entries[0]["info"]["detour_steps"] > 0 and _moves_against_the_label(ds.episode(0)) > 0


def test_the_policy_driver_acts_every_stride_as_a_client_would():
    from palm.data.policy_driver import PolicyDriver
    from palm.policy import PALMPolicy
    from palm.sim.env import FruitTableEnv

    render_env = FruitTableEnv(image_size=128, render_images=True)

    driver, reference = PolicyDriver(SHIPPED), PALMPolicy.from_checkpoint(SHIPPED)
    obs, info = render_env.reset(seed=5)
    driver.reset(5, info["subtask_instruction"])
    ep = reference.new_episode(info["subtask_instruction"], seed=5)
    for _ in range(2):  # two Acts, `stride` actions each
        expected = reference.step(ep, obs["images"], obs["state"]).actions
        for k in range(driver.stride):
            driver.observe(obs, info["subtask_instruction"])
            np.testing.assert_array_equal(driver.action(), expected[k])
            obs, _, _, _, info = render_env.step(driver.action())
    render_env.close()


def test_the_policy_driver_tells_a_model_without_progress_the_whole_task(tmp_path):
    from palm.checkpoint import save_checkpoint
    from palm.data.policy_driver import PolicyDriver
    from palm.model.palm import PALM
    from palm.sim.env import FruitTableEnv
    from palm.testing import micro_config

    cfg = micro_config()
    cfg.predict_progress = False
    ablation = PolicyDriver(str(save_checkpoint(PALM(cfg, with_heads=False), tmp_path / "ckpt")))
    env = FruitTableEnv(image_size=32, render_images=False)
    _, info = env.reset(seed=5)
    env.close()
    assert info["instruction"] != info["subtask_instruction"]
    assert ablation.instruction(info) == info["instruction"]
    assert PolicyDriver(SHIPPED).instruction(info) == info["instruction"]  # v7 is trained on the whole-task instruction


def test_detour_policy_errors_name_the_flag(tmp_path, capsys):
    base = ["--episodes", "1", "--detour-rate", "0.1"]
    assert main([*base, "--out", str(tmp_path / "a"), "--detour-policy", str(tmp_path)]) == 2
    assert "--detour-policy: expected a checkpoint directory" in capsys.readouterr().err
    assert main([*base, "--out", str(tmp_path / "b"), "--detour-policy", SHIPPED, "--image-size", "64"]) == 2
    err = capsys.readouterr().err
    assert "--detour-policy: " in err and "takes 128 px frames" in err and "64 px (--image-size)" in err
