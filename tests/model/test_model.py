import numpy as np
import pytest
import torch

from palm.checkpoint import load_checkpoint, save_checkpoint
from palm.config import preset
from palm.model.palm import PALM
from palm.model.text import HashTextEncoder
from palm.policy import PALMPolicy

from palm.testing import micro_config, random_batch, random_obs


def test_training_step_overfits_every_head(micro_cfg):
    torch.manual_seed(0)
    model = PALM(micro_cfg)
    batch = random_batch(micro_cfg)
    opt = torch.optim.AdamW(model.trainable_parameters(), lr=2e-3)
    torch.manual_seed(1)
    _, first = model.loss(batch)
    for _ in range(40):
        loss, info = model.loss(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    torch.manual_seed(1)
    _, last = model.loss(batch)
    for name in ("total", "action", "stage", "global", "local", "spatial", "dynamic"):
        assert last[name] < first[name], (name, first[name], last[name])


def test_pretrain_batch_uses_the_frame_head(micro_cfg):
    model = PALM(micro_cfg)
    batch = {k: v for k, v in random_batch(micro_cfg).items() if k not in ("global_mask", "local_heatmap", "spatial_points", "spatial_valid", "dynamic_mask")}
    _, info = model.loss(batch)
    assert "frame" in info and "global" not in info and "dynamic" not in info


def test_global_term_adds_the_object_feature_when_the_future_frames_are_given(micro_cfg):
    torch.manual_seed(0)
    model = PALM(micro_cfg)
    batch = random_batch(micro_cfg)
    _, with_feature = model.loss(batch)
    _, mask_only = model.loss({k: v for k, v in batch.items() if k != "future_images"})
    assert with_feature["global"] > mask_only["global"]  # + cosine distance of the pooled object feature


def test_frozen_encoder_gets_no_gradient(micro_cfg):
    model = PALM(micro_cfg)
    loss, _ = model.loss(random_batch(micro_cfg))
    loss.backward()
    assert all(p.grad is None for p in model.vision.parameters())
    assert model.dit.y_in.weight.grad is not None


def _policy(cfg, use_cache=True, seed=0):
    torch.manual_seed(seed)
    return PALMPolicy(PALM(cfg, with_heads=False), HashTextEncoder(cfg.text.dim), use_cache=use_cache)


def test_step_shapes_and_ranges(micro_cfg):
    pol = _policy(micro_cfg)
    ep = pol.new_episode("pick up the grape", seed=3)
    res = pol.step(ep, *random_obs(micro_cfg, np.random.default_rng(0)))
    assert res.actions.shape == (3, 7) and res.actions.dtype == np.float32
    assert res.progress.shape == (3,) and ((res.progress >= 0) & (res.progress <= 1)).all()
    assert res.stage_probs.shape == (micro_cfg.max_stages,) and abs(res.stage_probs.sum() - 1) < 1e-5
    assert set(res.timings_ms) == {"encode", "backbone", "sampling"}


def test_cached_step_equals_uncached_full_window(micro_cfg):
    cached, uncached = _policy(micro_cfg, True), _policy(micro_cfg, False)
    a, b = cached.new_episode("put the orange in the blue bowl", 7), uncached.new_episode("put the orange in the blue bowl", 7)
    rng = np.random.default_rng(1)
    for _ in range(10):  # past the history length, so the ring buffer wraps
        obs = random_obs(micro_cfg, rng)
        ra, rb = cached.step(a, *obs), uncached.step(b, *obs)
        np.testing.assert_allclose(ra.actions, rb.actions, atol=1e-5)
        np.testing.assert_allclose(ra.progress, rb.progress, atol=1e-5)
        np.testing.assert_allclose(ra.stage_probs, rb.stage_probs, atol=1e-5)


def test_step_batch_equals_single_steps_and_reruns_repeat(micro_cfg):
    pol = _policy(micro_cfg)
    rng = np.random.default_rng(2)
    seeds = [0, 1, 2, 3]
    batch_eps = [pol.new_episode(f"task {s}", s) for s in seeds]
    single_eps = [pol.new_episode(f"task {s}", s) for s in seeds]
    for _ in range(8):
        obs = [random_obs(micro_cfg, rng) for _ in seeds]
        batched = pol.step_batch(batch_eps, [o[0] for o in obs], [o[1] for o in obs])
        singles = [pol.step(ep, *o) for ep, o in zip(single_eps, obs)]
        for x, y in zip(batched, singles):
            np.testing.assert_allclose(x.actions, y.actions, atol=1e-5)
            np.testing.assert_allclose(x.progress, y.progress, atol=1e-5)
    # different seeds give different noise, hence different actions
    assert not np.allclose(batched[0].actions, batched[1].actions)


def test_save_load_round_trip_gives_identical_outputs(micro_cfg, tmp_path):
    torch.manual_seed(0)
    model = PALM(micro_cfg)
    model.normalizer.fit(torch.randn(50, 7), torch.randn(50, 6))
    save_checkpoint(model, tmp_path / "ckpt", HashTextEncoder(micro_cfg.text.dim))
    loaded, meta = load_checkpoint(tmp_path / "ckpt")
    assert meta["config"]["preset"] == "micro" and loaded.heads is None
    for k, v in model.serving_state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k]), k
    p1 = PALMPolicy(model.eval(), HashTextEncoder(micro_cfg.text.dim))
    p2 = PALMPolicy.from_checkpoint(tmp_path / "ckpt")
    rng = np.random.default_rng(3)
    e1, e2 = p1.new_episode("x", 5), p2.new_episode("x", 5)
    for _ in range(3):
        obs = random_obs(micro_cfg, rng)
        np.testing.assert_array_equal(p1.step(e1, *obs).actions, p2.step(e2, *obs).actions)
    assert len(p2.spec.checkpoint_hash) == 64


def test_bf16_export_serves_close_to_the_original(micro_cfg, tmp_path):
    from palm.checkpoint import export_for_serving

    torch.manual_seed(0)
    save_checkpoint(PALM(micro_cfg), tmp_path / "train", HashTextEncoder(micro_cfg.text.dim))
    out = export_for_serving(tmp_path / "train", tmp_path / "serve")
    assert not (out / "heads.safetensors").exists()
    assert (out / "model.safetensors").stat().st_size < 0.6 * (tmp_path / "train" / "model.safetensors").stat().st_size
    a, b = PALMPolicy.from_checkpoint(tmp_path / "train"), PALMPolicy.from_checkpoint(out)
    ea, eb = a.new_episode("x", 1), b.new_episode("x", 1)
    obs = random_obs(micro_cfg, np.random.default_rng(0))
    ra, rb = a.step(ea, *obs), b.step(eb, *obs)
    assert np.abs(ra.actions - rb.actions).max() < 0.05 * (np.abs(ra.actions).max() + 1e-3) + 1e-3
    noisy = export_for_serving(tmp_path / "train", tmp_path / "noisy", sample_noise_scale=0.25)
    assert PALMPolicy.from_checkpoint(noisy).cfg.dit.sample_noise_scale == 0.25
    assert a.cfg.dit.sample_noise_scale == micro_cfg.dit.sample_noise_scale  # the source is unchanged
    with pytest.raises(ValueError, match="sample_noise_scale"):
        export_for_serving(tmp_path / "train", tmp_path / "bad", sample_noise_scale=2.0)
    ruled = export_for_serving(tmp_path / "train", tmp_path / "ruled", switch={"progress_confirm_acts": 1, "min_subtask_steps": None})
    assert PALMPolicy.from_checkpoint(ruled).spec.switch == {**a.spec.switch, "progress_confirm_acts": 1}
    assert a.spec.switch == micro_cfg.switch.model_dump()  # the source keeps its rule


def test_checkpoint_export_flags_name_a_bad_switch_value(micro_cfg, tmp_path, capsys):
    from palm.checkpoint import main

    save_checkpoint(PALM(micro_cfg), tmp_path / "train", HashTextEncoder(micro_cfg.text.dim))
    bad = (("--progress-confirm-acts", "0"), ("--done-confirm-acts", "0"), ("--progress-threshold", "1.5"), ("--noise-scale", "2"),
           ("--sample-draws", "0"))
    for flag, value in bad:
        with pytest.raises(SystemExit):
            main([str(tmp_path / "train"), str(tmp_path / "out"), flag, value])
        assert f"error: {flag}:" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    main([str(tmp_path / "train"), str(tmp_path / "out"), "--progress-threshold", "0.8", "--min-subtask-steps", "4",
          "--done-confirm-acts", "2"])
    rule = PALMPolicy.from_checkpoint(tmp_path / "out").spec.switch
    assert (rule["progress_threshold"], rule["min_subtask_steps"], rule["done_confirm_acts"]) == (0.8, 4, 2)


def test_the_served_instruction_mode_is_the_one_the_model_was_trained_on(micro_cfg, tmp_path):
    """A checkpoint's training record says which instruction its text token carried; the policy serves that one
    (palm-serve advertises it and, for "task", never switches the instruction); an export keeps it."""
    from palm.checkpoint import export_for_serving
    from palm.data.policy_driver import PolicyDriver

    model, text = PALM(micro_cfg), HashTextEncoder(micro_cfg.text.dim)
    save_checkpoint(model, tmp_path / "task", text, train_config={"instruction_mode": "task"})
    save_checkpoint(model, tmp_path / "plain", text)  # no training record: the subtask's instruction, as before
    assert PALMPolicy.from_checkpoint(tmp_path / "task").spec.instruction_mode == "task"
    assert PALMPolicy.from_checkpoint(tmp_path / "plain").spec.instruction_mode == "subtask"
    assert PALMPolicy.from_checkpoint(export_for_serving(tmp_path / "task", tmp_path / "serve")).spec.instruction_mode == "task"
    info = {"instruction": "put the fruits away", "subtask_instruction": "pick up the pineapple"}
    assert PolicyDriver(tmp_path / "task").instruction(info) == "put the fruits away"  # what DAgger collection tells it
    assert PolicyDriver(tmp_path / "plain").instruction(info) == "pick up the pineapple"
    save_checkpoint(model, tmp_path / "bad", text, train_config={"instruction_mode": "sub" * 40})
    with pytest.raises(ValueError, match=r"train\.instruction_mode: expected one of subtask, task, got 'subsub"):
        PALMPolicy.from_checkpoint(tmp_path / "bad")


def test_tampered_vision_file_is_refused(micro_cfg, tmp_path):
    save_checkpoint(PALM(micro_cfg), tmp_path / "c", HashTextEncoder(micro_cfg.text.dim))
    with open(tmp_path / "c" / "vision_encoder.safetensors", "r+b") as f:
        f.seek(-4, 2)
        f.write(b"\x00\x01\x02\x03")
    with pytest.raises(ValueError, match="sha256"):
        load_checkpoint(tmp_path / "c")


def test_no_progress_ablation_predicts_actions_only():
    cfg = micro_config(predict_progress=False)
    pol = _policy(cfg)
    res = pol.step(pol.new_episode("x", 0), *random_obs(cfg, np.random.default_rng(0)))
    assert pol.model.y_dim == 7 and (res.progress == 0).all()


def test_a_progress_head_decodes_the_progress_and_the_dit_the_actions_alone(tmp_path):
    from palm.checkpoint import export_for_serving

    cfg = micro_config(progress_decoder="head")
    torch.manual_seed(0)
    model = PALM(cfg)
    assert model.y_dim == cfg.action_dim and model.progress_head is not None
    batch = random_batch(cfg)

    def loss(b):
        torch.manual_seed(0)  # the same noise draws and timesteps
        return model.loss(b)

    total, info = loss(batch)
    assert info["progress"] > 0
    moved = {**batch, "progress": 1 - batch["progress"]}
    assert loss(moved)[1]["progress"] != info["progress"]
    unknown = {"progress_known": torch.zeros_like(batch["valid"])}
    assert loss({**batch, **unknown})[1]["progress"] == 0 == loss({**moved, **unknown})[1]["progress"]
    # the progress term reaches the action-progress queries through the backbone, and not the DiT
    model.zero_grad()
    (loss(moved)[0] - total).backward()
    assert model.progress_head.fc2.weight.grad.abs().sum() > 0 and model.action_queries.grad.abs().sum() > 0
    assert model.dit.y_in.weight.grad is None or not model.dit.y_in.weight.grad.any()
    # served: the head's progress, in [0, 1], from the checkpoint as saved
    save_checkpoint(model, tmp_path / "c", HashTextEncoder(cfg.text.dim))
    pol = PALMPolicy.from_checkpoint(export_for_serving(tmp_path / "c", tmp_path / "serve"))
    stored = {k: v.to(torch.bfloat16).float() for k, v in model.progress_head.state_dict().items()}  # export stores bf16
    torch.testing.assert_close({k: v.float() for k, v in pol.model.progress_head.state_dict().items()}, stored)
    ep = pol.new_episode("put the pineapple on the plate", 0)
    res = pol.step(ep, *random_obs(cfg, np.random.default_rng(0)))
    assert res.actions.shape == (3, 7) and res.progress.shape == (3,) and ((res.progress >= 0) & (res.progress <= 1)).all()
    with torch.no_grad():
        pol.model.progress_head.fc2.bias.add_(0.5)
    again = pol.step(pol.new_episode("put the pineapple on the plate", 0), *random_obs(cfg, np.random.default_rng(0)))
    np.testing.assert_array_equal(again.actions, res.actions)  # the actions do not read the head
    assert not np.array_equal(again.progress, res.progress)


@pytest.mark.parametrize("name", ["tiny", "paper"])
def test_preset_output_shapes(name):
    """Both presets build and step (paper: random frozen ViT-B and a hash text encoder)."""
    cfg = preset(name)
    if name == "paper":
        cfg = cfg.model_copy(update={"text": cfg.text.model_copy(update={"kind": "hash"})})
    torch.manual_seed(0)
    model = PALM(cfg, with_heads=False)
    n_ctx = 2 + 2 * (cfg.resampler.num_latents + 1)
    assert model.layout.context == n_ctx and model.attn_mask.shape[0] == cfg.history * cfg.tokens_per_step
    pol = PALMPolicy(model, HashTextEncoder(cfg.text.dim))
    ep = pol.new_episode("put the pineapple on the white plate", 0)
    res = pol.step(ep, *random_obs(cfg, np.random.default_rng(0)))
    assert res.actions.shape == (3, 7) and res.progress.shape == (3,)
    size = cfg.vision.image_size
    feats = model.vision_features(torch.zeros(1, 2, size, size, 3, dtype=torch.uint8))
    assert feats.shape == (1, 2, cfg.vision.num_patches + 1, cfg.vision.width)


def test_random_init_paper_without_clip_says_it_uses_the_hash_text_encoder(caplog):
    """palm-serve --preset paper --random-init has no CLIP directory: the swap is logged and named."""
    import logging

    from palm.config import preset
    from palm.policy import PALMPolicy

    small = preset("tiny").model_copy(update={"preset": "paper", "text": preset("paper").text})
    assert small.text.kind == "clip" and small.text.path is None
    with caplog.at_level(logging.WARNING, logger="palm.policy"):
        pol = PALMPolicy.random_init("paper", config=small)
    assert pol.spec.model_name == "palm-paper-random-hash-text"
    assert any("event=text_encoder_swap" in r.getMessage() and "test-only" in r.getMessage() for r in caplog.records)


def test_export_with_heads_keeps_them_for_continued_training(micro_cfg, tmp_path):
    from palm.checkpoint import export_for_serving

    torch.manual_seed(0)
    trained = PALM(micro_cfg, with_heads=True)
    save_checkpoint(trained, tmp_path / "train", HashTextEncoder(micro_cfg.text.dim), with_heads=True)
    out = export_for_serving(tmp_path / "train", tmp_path / "carry", with_heads=True)
    assert (out / "heads.safetensors").stat().st_size < 0.6 * (tmp_path / "train" / "heads.safetensors").stat().st_size
    carried, _ = load_checkpoint(out, with_heads=True)
    for name, p in trained.heads.state_dict().items():  # bf16 storage: the heads come back within its rounding
        torch.testing.assert_close(carried.heads.state_dict()[name], p, rtol=1e-2, atol=1e-3)


def test_zero_noise_scale_samples_the_same_chunk_from_any_noise(micro_cfg, tmp_path):
    pol = _policy(micro_cfg)
    rng = np.random.default_rng(4)
    obs = [random_obs(micro_cfg, rng) for _ in range(2)]
    sampled = [pol.step(pol.new_episode("x", s), *obs[0]).actions for s in (0, 1)]
    assert not np.allclose(*sampled)  # scale 1: two seeds, two draws
    pol.set_noise_scale(0.0)
    first, second = (pol.step(pol.new_episode("x", s), *obs[0]).actions for s in (0, 1))
    np.testing.assert_allclose(first, second, atol=1e-6)  # scale 0: the seed no longer matters
    with pytest.raises(ValueError, match="noise_scale: 2.0 is outside"):
        pol.set_noise_scale(2.0)
    # the scale is part of the checkpoint's config, so a checkpoint serves with its own
    model = PALM(micro_cfg.model_copy(update={"dit": micro_cfg.dit.model_copy(update={"sample_noise_scale": 0.0})}))
    save_checkpoint(model, tmp_path / "ckpt", HashTextEncoder(micro_cfg.text.dim))
    assert PALMPolicy.from_checkpoint(tmp_path / "ckpt").cfg.dit.sample_noise_scale == 0.0


def test_an_episode_noise_scale_serves_as_the_model_scale_would_and_leaves_the_others(micro_cfg):
    """The stall rule's per-episode noise: an episode sampled at scale s in a batch gets the chunk a
    model with dit.sample_noise_scale = s gives it, and its batch neighbours keep the model's own."""
    pol = _policy(micro_cfg)
    obs = [random_obs(micro_cfg, np.random.default_rng(5)) for _ in range(2)]
    eps = [pol.new_episode("x", s) for s in (0, 1)]
    pol.set_episode_noise_scale(eps[0], 0.0)  # (a random micro model saturates its chunks at any scale above 0)
    batched = pol.step_batch(eps, [o[0] for o in obs], [o[1] for o in obs])
    own = pol.step(pol.new_episode("x", 1), *obs[1]).actions  # the model's scale (1)
    pol.set_noise_scale(0.0)
    scaled = pol.step(pol.new_episode("x", 0), *obs[0]).actions
    np.testing.assert_allclose(batched[0].actions, scaled, atol=1e-5)
    np.testing.assert_allclose(batched[1].actions, own, atol=1e-5)
    pol.set_noise_scale(1.0)
    assert not np.allclose(batched[0].actions, pol.step(pol.new_episode("x", 0), *obs[0]).actions)  # the scale mattered
    with pytest.raises(ValueError, match="noise_scale: 1.5 is outside"):
        pol.set_episode_noise_scale(eps[0], 1.5)


def test_medoid_draw_keeps_the_draw_nearest_the_others():
    from palm.model.diffusion import medoid_draw

    # window 0: four draws near 0 and an outlier at 5; window 1: the middle one of a line
    y = torch.tensor([[0.1, 0.0, -0.2, 5.0, 0.05], [3.0, 1.0, 2.0, 0.0, 4.0]])[..., None, None].expand(2, 5, 3, 2)  # (b, draws, chunk, d)
    picked = medoid_draw(y)  # (b, chunk, d)
    torch.testing.assert_close(picked, torch.stack([y[0, 4], y[1, 2]]))
    # the mean of the draws is not one of them: the medoid is
    assert not any(torch.equal(y[0].mean(0), d) for d in y[0])


def test_sample_draws_serve_the_medoid_of_the_draws_of_the_seeded_noise(micro_cfg, tmp_path):
    from palm.checkpoint import export_for_serving

    pol = _policy(micro_cfg)
    obs = random_obs(micro_cfg, np.random.default_rng(4))
    ep = pol.new_episode("x", 3)
    seeded = torch.Generator().manual_seed(3 * 1_000_003)  # the episode's first Act
    torch.testing.assert_close(pol._noise(ep), torch.randn(micro_cfg.chunk, pol.model.y_dim, generator=seeded), rtol=0, atol=0)
    pol.set_sample_draws(6)
    noise = pol._noise(ep)  # (draws, chunk, y_dim): the episode's seeded draws
    assert noise.shape == (6, micro_cfg.chunk, pol.model.y_dim)
    served = pol.step(ep, *obs).actions
    np.testing.assert_array_equal(pol.step(pol.new_episode("x", 3), *obs).actions, served)  # a rerun serves the same
    # the served chunk is one of the six the DiT samples from those noises one at a time
    pol.set_sample_draws(1)
    singles = []
    for d in noise:
        pol._noise = lambda ep, d=d: d
        singles.append(pol.step(pol.new_episode("x", 3), *obs).actions)
    assert min(np.abs(served - s).max() for s in singles) < 1e-5
    assert max(np.abs(served - s).max() for s in singles) > 1e-3  # and the draws differ
    with pytest.raises(ValueError, match="sample_draws: 0 is outside"):
        pol.set_sample_draws(0)
    # the export carries it, as it does the noise scale
    save_checkpoint(PALM(micro_cfg), tmp_path / "train", HashTextEncoder(micro_cfg.text.dim))
    drawn = export_for_serving(tmp_path / "train", tmp_path / "drawn", sample_draws=8)
    assert PALMPolicy.from_checkpoint(drawn).cfg.dit.sample_draws == 8


def test_train_draws_give_the_dit_k_noisy_copies_of_every_target(micro_cfg):
    cfg = micro_cfg.model_copy(update={"dit": micro_cfg.dit.model_copy(update={"train_draws": 3})})
    torch.manual_seed(0)
    model = PALM(cfg)
    batch = random_batch(cfg, b=2)
    seen = []
    model.dit.register_forward_hook(lambda mod, args, out: seen.append((args[0].shape[0], args[1].clone())))
    loss, info = model.loss(batch)
    b, t = batch["state"].shape[:2]
    assert seen[0][0] == 3 * b * t and len(set(seen[0][1].tolist())) > 1  # k copies, each with its own timestep
    loss.backward()
    assert np.isfinite(info["action"]) and model.dit.final.linear.weight.grad.abs().sum() > 0  # (adaLN-Zero: only the last layer at init)


def test_hidden_pose_entries_do_not_reach_the_policy_and_survive_a_checkpoint(tmp_path):
    torch.manual_seed(0)
    model = PALM(micro_config(hidden_pose=[0, 1]))
    model.normalizer.fit(torch.randn(50, 7), torch.randn(50, 6))
    save_checkpoint(model, tmp_path / "ckpt", HashTextEncoder(16))
    policy = PALMPolicy.from_checkpoint(tmp_path / "ckpt")
    assert policy.model.cfg.hidden_pose == [0, 1]
    rng = np.random.default_rng(0)
    images, state = random_obs(policy.model.cfg, rng)

    def chunk(moved: int) -> np.ndarray:
        s = state.copy()
        s[moved] += 0.3
        ep = policy.new_episode("x", 1)
        return policy.step(ep, images, s).actions

    ep = policy.new_episode("x", 1)
    plain = policy.step(ep, images, state).actions
    np.testing.assert_array_equal(chunk(0), plain)  # x and y are not seen
    np.testing.assert_array_equal(chunk(1), plain)
    token = policy.model.state_token
    base = torch.from_numpy(state)
    for moved, seen in ((0, False), (1, False), (2, True), (5, True)):
        s = base.clone()
        s[moved] += 0.3
        assert torch.equal(token(s), token(base)) != seen, moved  # z and the angles are seen


@pytest.mark.parametrize("hidden", [[6], [-1], [0, 0]])
def test_hidden_pose_refuses_entries_outside_the_pose(hidden):
    with pytest.raises(ValueError, match=r"hidden_pose: expected distinct pose indices in \[0, 6\)"):
        micro_config(hidden_pose=hidden)
