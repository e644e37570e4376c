"""The layout probe: ridge + R2 on synthetic data, layouts re-created from the simulator's reset."""

import numpy as np
import pytest
import torch

from palm.data.format import Episode, EpisodeDataset, write_dataset
from palm.model.palm import PALM
from palm.model.probe import (
    first_frame_features,
    first_frame_layouts,
    first_frame_pineapple_yaws,
    fit_ridge,
    loo_mse,
    predict_ridge,
    probe,
    r2_score,
)
from palm.testing import micro_config


def test_ridge_reads_a_linear_signal_from_many_features_and_not_from_noise():
    rng = np.random.default_rng(0)
    n, p = 150, 2000
    latent = rng.normal(size=(n, 4))  # like a layout: a few numbers spread over many token features
    x = latent @ rng.normal(size=(4, p)) + rng.normal(size=(n, p))
    y = latent @ rng.normal(size=(4, 2))
    res = probe({"signal": x, "noise": rng.normal(size=(n, p))}, y.reshape(n, 1, 2), fit_sizes=[100], held_out=50)
    assert res["signal"][100]["r2"] > 0.8
    assert res["noise"][100]["r2"] < 0.1
    assert r2_score(y, np.repeat(y.mean(0, keepdims=True), n, 0)) == pytest.approx(0.0)


def test_ridge_leave_one_out_choice_fits_exactly_when_noise_free():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(40, 10))
    y = x @ rng.normal(size=(10, 3))
    fit = fit_ridge(x, y)
    assert fit["ridge"] <= 1e-3  # the smallest strengths win when there is no noise
    assert np.abs(predict_ridge(fit, x) - y).max() < 1e-2


def test_closed_form_leave_one_out_equals_refitting_without_each_row():
    rng = np.random.default_rng(2)
    n, p, lam = 30, 80, 0.7
    z = rng.normal(size=(n, p))
    z -= z.mean(0)
    y = rng.normal(size=(n, 2))
    s, u = np.linalg.eigh(z @ z.T / p)
    brute = []
    for i in range(n):
        keep = np.arange(n) != i
        zt, yt = z[keep] - z[keep].mean(0), y[keep] - y[keep].mean(0)
        alpha = np.linalg.solve(zt @ zt.T / p + lam * np.eye(n - 1), yt)
        pred = ((z[i] - z[keep].mean(0)) @ zt.T / p) @ alpha + y[keep].mean(0)
        brute.append(((y[i] - pred) ** 2).mean())
    assert loo_mse(np.clip(s, 0, None), u, y - y.mean(0), lam) == pytest.approx(np.mean(brute), rel=1e-9)


def _sim_episode(state0: np.ndarray, seed: int, size: int) -> Episode:
    rng = np.random.default_rng(seed)
    state = np.repeat(state0[None].astype(np.float32), 2, 0)
    return Episode(
        instruction="put the grape on the white bowl",
        images={c: rng.integers(0, 256, (2, size, size, 3), dtype=np.uint8) for c in ("base", "wrist")},
        state=state, action=np.zeros((2, 7), np.float32), stage=np.zeros(2, np.int64),
        progress=np.array([0.0, 1.0], np.float32), subtasks=["put the grape on the white bowl"],
        seed=seed, variant={"name": "paper"},
    )


def test_layouts_come_from_the_episode_seed_and_a_changed_simulator_is_refused(tmp_path):
    from palm.sim import FruitTableEnv
    from palm.sim.scene import FRUITS

    env = FruitTableEnv(image_size=16, render_images=False)
    truth, states = [], []
    for seed in (3, 4):
        env.reset(seed=seed, options={"variant": "paper"})
        truth.append([env.body_pose(f.name)[0][:2] for f in FRUITS])
        states.append(env.state())
    wrong = states[1].copy()
    wrong[0] += 0.01
    write_dataset(tmp_path / "ds", [_sim_episode(states[0], 3, 32), _sim_episode(states[1], 4, 32), _sim_episode(wrong, 4, 32)])
    ds = EpisodeDataset(tmp_path / "ds")
    xy = first_frame_layouts(ds, [0, 1])
    assert xy.shape == (2, len(FRUITS), 2) and np.allclose(xy, np.array(truth))
    assert not np.allclose(xy[0], xy[1])  # another seed, another layout
    with pytest.raises(ValueError, match="another simulator version"):
        first_frame_layouts(ds, [2])
    # the pineapple's axis modulo pi, as the expert's grasp yaw, on the unit circle
    from palm.sim.expert import capsule_grasp_yaw

    yaws = first_frame_pineapple_yaws(ds, [0, 1])
    assert yaws.shape == (2, 1, 2) and np.allclose(np.linalg.norm(yaws, axis=-1), 1.0)
    for row, seed in enumerate((3, 4)):
        env.reset(seed=seed, options={"variant": "paper"})
        y = capsule_grasp_yaw(env.object_axis("pineapple"))
        assert np.allclose(yaws[row, 0], [np.sin(2 * y), np.cos(2 * y)])
    with pytest.raises(ValueError, match="another simulator version"):
        first_frame_pineapple_yaws(ds, [2])

    model = PALM(micro_config(), with_heads=False).eval()
    feats = first_frame_features(model, ds, [0, 1, 2], batch=2)
    cfg = model.cfg
    assert feats["encoder tokens"].shape == (3, 2 * (1 + cfg.vision.num_patches) * cfg.vision.width)
    assert feats["frame tokens"].shape == (3, 2 * (cfg.resampler.num_latents + 1) * cfg.backbone.width)
    assert np.array_equal(np.concatenate([feats["frame tokens, base"], feats["frame tokens, wrist"]], 1), feats["frame tokens"])
    with torch.inference_mode():
        img = torch.from_numpy(np.stack([ds.episode(1).images(c, [0])[0] for c in cfg.cameras]))[None]
        assert np.allclose(feats["encoder tokens"][1], model.vision_features(img).flatten(1).numpy(), atol=1e-5)


def test_cli_answers_a_missing_dataset_in_one_line(tmp_path, capsys):
    from palm.model.probe import main

    assert main(["--data", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m palm.model.probe: --data: ") and "not a palm episode dataset" in err and "\n" not in err


def test_the_turn_target_is_read_at_the_first_step_above_the_pineapple(tmp_path):
    from palm.model.probe import pineapple_turns
    from palm.sim import FruitTableEnv
    from palm.sim.expert import capsule_grasp_yaw

    env = FruitTableEnv(image_size=16, render_images=False)
    env.reset(seed=3, options={"variant": "paper"})
    start = env.state()
    (x, y, _), _ = env.body_pose("pineapple")
    grasp = capsule_grasp_yaw(env.object_axis("pineapple"))
    ep = _sim_episode(start, 3, 32)
    path = [start.copy() for _ in range(5)]  # the start; far; above at 15 cm, turned 0.3; above, turned on; lower
    path[1][:3] = [x + 0.10, y, 0.15]
    path[2][:3], path[2][5] = [x + 0.02, y - 0.01, 0.15], 0.3
    path[3][:3], path[3][5] = [x, y, 0.15], grasp
    path[4][:3] = [x, y, 0.05]
    rng = np.random.default_rng(0)
    ep.state = np.stack(path).astype(np.float32)
    ep.images = {c: rng.integers(0, 256, (5, 32, 32, 3), dtype=np.uint8) for c in ("base", "wrist")}
    ep.action, ep.stage = np.zeros((5, 7), np.float32), np.zeros(5, np.int64)
    ep.progress = np.linspace(0, 1, 5).astype(np.float32)
    never = _sim_episode(start, 3, 32)  # stays at the start: never above the pineapple
    write_dataset(tmp_path / "ds", [ep, never])
    ds = EpisodeDataset(tmp_path / "ds")
    turns, steps = pineapple_turns(ds, [0])
    assert steps == [2]
    d = grasp - 0.3
    assert np.allclose(turns[0, 0], [np.sin(2 * d), np.cos(2 * d)], atol=1e-6)
    with pytest.raises(ValueError, match="never comes within"):
        pineapple_turns(ds, [1])

    model = PALM(micro_config(), with_heads=False).eval()
    feats = first_frame_features(model, ds, [0, 0], steps=[0, 2])
    with torch.inference_mode():
        img = torch.from_numpy(np.stack([ds.episode(0).images(c, [2])[0] for c in model.cfg.cameras]))[None]
        assert np.allclose(feats["encoder tokens"][1], model.vision_features(img).flatten(1).numpy(), atol=1e-5)
    assert not np.allclose(feats["encoder tokens"][0], feats["encoder tokens"][1])
