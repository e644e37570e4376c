import hashlib
import json
import os
import subprocess
import sys

from pathlib import Path

import numpy as np
import pytest
import torch

from palm.checkpoint import load_checkpoint
from palm.model.cnn_encoder import area_downsample
from palm.train.config import TrainConfig, load_train_config
from palm.train.trainer import Trainer
from palm.testing import micro_model_for_images, micro_train_config


_config = micro_train_config


def test_config_file_and_overrides(tmp_path):
    path = tmp_path / "train.yaml"
    path.write_text("data: /data/x\nsteps: 10\nmodel:\n  backbone:\n    depth: 2\n")
    cfg = load_train_config(str(path), ["steps=20", "model.backbone.width=64", "lr=3e-4"])
    assert cfg.steps == 20 and cfg.lr == 3e-4 and cfg.model == {"backbone": {"depth": 2, "width": 64}}
    with pytest.raises(ValueError, match="key=value"):
        load_train_config(str(path), ["steps"])
    with pytest.raises(ValueError, match="stepz"):
        load_train_config(str(path), ["stepz=3"])


def test_a_config_extends_another_and_states_only_what_it_changes(tmp_path):
    (tmp_path / "base.yaml").write_text("data: /data/x\nsteps: 10\nmodel:\n  history: 1\n  dit:\n    train_draws: 4\n")
    (tmp_path / "variants").mkdir()
    (tmp_path / "variants" / "ablation.yaml").write_text(
        "extends: ../base.yaml\nmodel:\n  predict_progress: false\n  dit:\n    train_draws: 2\ninstruction_mode: task\n")
    cfg = load_train_config(str(tmp_path / "variants" / "ablation.yaml"), ["steps=20"])
    assert cfg.data == "/data/x" and cfg.steps == 20 and cfg.instruction_mode == "task"
    assert cfg.model == {"history": 1, "dit": {"train_draws": 2}, "predict_progress": False}
    (tmp_path / "loop.yaml").write_text("extends: loop.yaml\nsteps: 3\n")
    with pytest.raises(ValueError, match="extends itself"):
        load_train_config(str(tmp_path / "loop.yaml"), [])
    (tmp_path / "orphan.yaml").write_text("extends: missing.yaml\n")
    with pytest.raises(FileNotFoundError, match="missing.yaml .extended by"):
        load_train_config(str(tmp_path / "orphan.yaml"), [])
    # the shipped variants: the ablation is its recipe's config with the progress channel off
    repo = Path(__file__).resolve().parents[2] / "configs"
    for variant, recipe in (("fruit-tiny-h1-no-progress", "fruit-tiny-h1"), ("fruit-tiny-cnn-no-progress", "fruit-tiny-cnn")):
        a, b = load_train_config(str(repo / f"{variant}.yaml"), []), load_train_config(str(repo / f"{recipe}.yaml"), [])
        assert a.model == {**b.model, "predict_progress": False} and a.instruction_mode == "task"
        assert a.model_dump(exclude={"model", "out", "instruction_mode"}) == b.model_dump(exclude={"model", "out", "instruction_mode"})


def test_finetune_and_pretrain_steps_write_a_checkpoint(expert_dataset, tmp_path):
    for stage in ("pretrain", "finetune"):
        tr = Trainer(_config(expert_dataset, tmp_path / stage, stage=stage, steps=2))
        hist = tr.fit()
        assert len(hist) == 2 and all(np.isfinite(h["total"]) for h in hist)
        assert ("frame" in hist[0]) == (stage == "pretrain") and ("global" in hist[0]) == (stage == "finetune")
        meta = json.loads((tmp_path / stage / "ckpt" / "config.json").read_text())
        assert meta["train"]["stage"] == stage and meta["encoders"]["vision"]["kind"] == "file"
    assert (tmp_path / "finetune" / "tb").is_dir()


def test_resume_continues_from_the_same_step_with_the_same_loss(expert_dataset, tmp_path):
    straight = Trainer(_config(expert_dataset, tmp_path / "a", steps=4)).fit()
    first = Trainer(_config(expert_dataset, tmp_path / "b", steps=2)).fit()
    resumed_trainer = Trainer(_config(expert_dataset, tmp_path / "b", steps=4))
    assert resumed_trainer.step == 2
    resumed = resumed_trainer.fit()
    assert len(resumed) == 2
    for a, b in zip(straight[:2], first):
        assert a["total"] == pytest.approx(b["total"], rel=1e-5)
    for a, b in zip(straight[2:], resumed):
        assert a["total"] == pytest.approx(b["total"], rel=1e-4)


def test_held_out_validation_keeps_the_best_and_heads_run_every_nth_step(expert_dataset, tmp_path):
    tr = Trainer(_config(expert_dataset, tmp_path / "v", steps=4, val_episodes=1, val_every=2, val_windows=16, heads_every=2))
    assert len(tr.train_rows) + len(tr.val_rows) == len(tr.arrays) and tr.val_rows.min() > tr.train_rows.max()
    hist = tr.fit()
    assert ["local" in h for h in hist] == [False, True, False, True]  # the expensive heads on every 2nd step
    assert all("global" in h for h in hist)
    kept = json.loads((tmp_path / "v" / "best" / "validation.json").read_text())
    assert kept["step"] in (2, 4) and -1 <= kept["reach_cos"] <= 1 and 0 <= kept["gripper_acc"] <= 1 and kept["progress_mae"] >= 0
    assert (tmp_path / "v" / "best" / "model.safetensors").is_file()
    with pytest.raises(ValueError, match="val_episodes"):
        Trainer(_config(expert_dataset, tmp_path / "w", val_episodes=2))
    with pytest.raises(ValueError, match="val_episodes: validation needs held-out episodes, got 0"):
        Trainer(_config(expert_dataset, tmp_path / "n")).validate()  # none held out: a clear error, not a reshape


def test_closed_loop_evaluation_keeps_the_best_checkpoint(expert_dataset, tmp_path):
    tr = Trainer(_config(expert_dataset, tmp_path / "c", steps=2, save_every=2, closed_loop_every=2, closed_loop_episodes=1))
    tr.fit()
    kept = json.loads((tmp_path / "c" / "best-closed-loop" / "closed_loop.json").read_text())
    assert kept["step"] == 2 and 0 <= kept["avg_len"] <= 6 and kept["episodes"] == 1
    assert (tmp_path / "c" / "closed-loop" / "step-000002" / "results.json").is_file()
    assert (tmp_path / "c" / "best-closed-loop" / "model.safetensors").is_file()
    assert not (tmp_path / "c" / "best-closed-loop" / "train_state.pt").exists()


def test_ddp_two_gloo_processes(expert_dataset, tmp_path):
    cfg = tmp_path / "ddp.json"
    cfg.write_text(json.dumps({"data": str(expert_dataset), "out": str(tmp_path / "ddp"), "model": micro_model_for_images(128),
                               "steps": 3, "batch_size": 2, "warmup_steps": 1, "workers": 0, "save_every": 3}))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
                           "-m", "palm.train.cli", "policy", "--config", str(cfg)], env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "step 3" in proc.stdout
    assert (tmp_path / "ddp" / "ckpt" / "model.safetensors").is_file()


def test_trained_checkpoint_is_served(expert_dataset, tmp_path):
    """palm-train writes a checkpoint that palm-serve loads and answers Acts with."""
    Trainer(_config(expert_dataset, tmp_path / "run", steps=2)).fit()
    from palm_client import PolicyClient
    from palm_client.serve_process import ServeProcess

    with ServeProcess(["--ckpt", str(tmp_path / "run" / "ckpt"), "--zmq-port", "0"]) as srv:
        client = PolicyClient.connect(srv.url)
        cams = {c["name"]: c for c in client.metadata["cameras"]}
        ep = client.reset("pick up the pineapple")
        images = {name: np.zeros((c["height"], c["width"], 3), np.uint8) for name, c in cams.items()}
        res = ep.act(images, np.zeros(7, np.float32))
        assert res.actions.shape == (3, 7) and np.isfinite(res.actions).all()
        client.close()


def test_sigterm_saves_the_step_it_stopped_at_and_a_rerun_resumes_there(expert_dataset, tmp_path):
    """A run ended from outside (a session's end, a pre-empted job) loses nothing: it saves where it stands."""
    import re
    import signal
    import threading
    import time

    import torch

    cfg = tmp_path / "long.json"
    cfg.write_text(json.dumps({"data": str(expert_dataset), "out": str(tmp_path / "run"), "model": micro_model_for_images(128),
                               "steps": 100000, "batch_size": 2, "warmup_steps": 1, "workers": 0, "save_every": 100000}))
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "palm.train.cli", "policy", "--config", str(cfg)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(iter(proc.stderr.readline, "")), daemon=True)
    reader.start()
    try:
        deadline = time.monotonic() + 300
        while not any(re.search(r"\b[2-9]\d*/100000\b", line) for line in list(err)) and time.monotonic() < deadline:
            time.sleep(0.2)  # until a few steps are done
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=300)
    finally:
        proc.kill()
    reader.join(5)
    assert proc.returncode == 0, "".join(err)[-3000:]
    stopped = re.search(r"stopped by SIGTERM at step (\d+)", out)
    assert stopped, out[-2000:]
    state = torch.load(tmp_path / "run" / "ckpt" / "train_state.pt", weights_only=True)
    assert state["step"] == int(stopped.group(1)) >= 2
    resumed = Trainer(TrainConfig.model_validate({**json.loads(cfg.read_text()), "steps": state["step"] + 1}))
    assert resumed.step == state["step"]


def test_frozen_feature_cache_matches_the_encoder_and_has_its_own_file_per_precision(expert_dataset, tmp_path):
    """The cached features are the frozen encoder's output for each frame; bf16-autocast features live
    in their own file (an fp32 run never reads them), fp32 ones keep the key earlier runs wrote."""
    import torch

    cache = tmp_path / "cache"
    fp32 = Trainer(_config(expert_dataset, tmp_path / "a", cache_features=True, cache_dir=str(cache), bf16=False))
    bf16 = Trainer(_config(expert_dataset, tmp_path / "b", cache_features=True, cache_dir=str(cache), bf16=True))
    files = sorted(p.name for p in cache.glob("features-*.npy"))
    assert len(files) == 2
    legacy = [str(expert_dataset.resolve()), fp32._vision_hash()]
    assert f"features-{hashlib.sha256(json.dumps(legacy).encode()).hexdigest()[:16]}.npy" in files
    ep = fp32.ds.episode(0)
    steps = np.arange(3)
    imgs = np.stack([ep.images(cam, steps) for cam in fp32.mcfg.cameras], axis=1)
    with torch.no_grad():
        want = fp32.model.vision_features(torch.from_numpy(imgs)).float()
    got = fp32.features.lookup(torch.tensor([0]), torch.from_numpy(steps)[None])[0]
    torch.testing.assert_close(got, want, atol=2e-3, rtol=2e-3)  # stored in float16
    assert bf16.features.store.shape == fp32.features.store.shape


def test_windows_of_a_deliberate_miss_are_not_imitated(tmp_path):
    from palm.data.labels import miss_rows

    data = tmp_path / "misses"
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    subprocess.run([sys.executable, "-m", "palm.data.collect", "--episodes", "1", "--out", str(data), "--seed", "7",
                    "--image-size", "64", "--miss-rate", "1", "--no-progress-bar"], check=True, env=env, capture_output=True, timeout=300)
    tr = Trainer(_config(data, tmp_path / "run", model=micro_model_for_images(64), steps=1, cache_features=False))
    dropped = miss_rows(tr.ds.episode(0).keyframes(), tr.mcfg.chunk)
    assert len(dropped) >= 3 * 8  # three misses, each an approach of several steps
    assert tr.train_rows.tolist() == sorted(set(range(len(tr.arrays))) - set(dropped.tolist()))
    assert np.isfinite(tr.fit()[0]["total"])


def test_a_merged_dataset_copies_its_sources_cached_features(expert_dataset, tmp_path, capsys):
    from palm.data.merge import merge_datasets

    cache = tmp_path / "cache"
    first = Trainer(_config(expert_dataset, tmp_path / "a", steps=1, cache_dir=str(cache)))
    merge_datasets(tmp_path / "merged", [expert_dataset, expert_dataset])
    capsys.readouterr()
    merged = Trainer(_config(tmp_path / "merged", tmp_path / "b", steps=1, cache_dir=str(cache)))
    assert "4 of 4 episodes copied from caches of the same recordings" in capsys.readouterr().out
    n = first.features.store.shape[0]
    assert merged.features.store.shape[0] == 2 * n
    np.testing.assert_array_equal(merged.features.store[:n], first.features.store)
    np.testing.assert_array_equal(merged.features.store[n:], first.features.store)


def test_a_merged_dataset_copies_the_cached_frames_of_its_recordings_and_no_other(expert_dataset, tmp_path, capsys):
    """The image cache of a merge copies the frames of every recording another cache holds (here: a
    merge of the original and a copy of it), and encodes again what was re-recorded (the copy's files
    rewritten with other frames) even though the path and the row count match."""
    import shutil

    from palm.data.merge import merge_datasets

    cnn = {"history": 1, "vision": {"kind": "cnn_keypoints", "frozen": False, "cnn_size": 64, "cnn_channels": [8, 8, 8, 8], "keypoints": 4}}

    def trainer(data, out):
        return Trainer(_config(data, tmp_path / out, model=cnn, steps=1, cache_features=True, cache_dir=str(tmp_path / "cache")))

    copy = tmp_path / "copy"
    shutil.copytree(expert_dataset, copy)
    first, second = trainer(expert_dataset, "a"), trainer(copy, "b")
    np.testing.assert_array_equal(first.images.store, second.images.store)
    merge_datasets(tmp_path / "merged", [expert_dataset, copy])
    capsys.readouterr()
    merged = trainer(tmp_path / "merged", "c")
    assert "caching 64px frames: 4 of 4 episodes copied from caches of the same recordings" in capsys.readouterr().out
    n = first.images.store.shape[0]
    np.testing.assert_array_equal(merged.images.store, np.concatenate([first.images.store, second.images.store]))

    import h5py

    for path in sorted((copy / "episodes").iterdir()):  # the copy re-recorded: other frames in the same files
        with h5py.File(path.resolve(), "r+") as f:
            for camera in f["images"].values():
                camera[...] = 255 - camera[...]
    merge_datasets(tmp_path / "merged2", [expert_dataset, copy])
    capsys.readouterr()
    again = trainer(tmp_path / "merged2", "d")
    assert "2 of 4 episodes copied" in capsys.readouterr().out
    np.testing.assert_array_equal(again.images.store[:n], first.images.store)
    assert not np.array_equal(again.images.store[n:], second.images.store)


def test_a_stale_feature_cache_is_refused_with_what_to_do(expert_dataset, tmp_path):
    import shutil

    data = tmp_path / "data"
    shutil.copytree(expert_dataset, data)
    Trainer(_config(data, tmp_path / "a", steps=1, cache_dir=str(tmp_path / "cache")))
    index = json.loads((data / "dataset.json").read_text())
    index["episodes"] = index["episodes"][:1]  # the dataset changes under the same path
    (data / "dataset.json").write_text(json.dumps(index))
    with pytest.raises(ValueError, match="the dataset changed since it was cached; delete the file"):
        Trainer(_config(data, tmp_path / "b", steps=1, cache_dir=str(tmp_path / "cache")))


def test_history_dropout_makes_the_history_still_and_validation_reports_the_first_reach(expert_dataset, tmp_path):
    tr = Trainer(_config(expert_dataset, tmp_path / "h", steps=2, val_episodes=1, val_windows=16, history_dropout=0.5))
    rows = tr.train_rows[[40, 60]]
    plain = tr.model_batch(rows, with_heads=False)
    still = tr.model_batch(rows, with_heads=False, still=np.array([True, False]))
    T = still["state"].shape[1]
    assert plain["valid"][0, :-1].all() and not still["valid"][0, :-1].any() and still["valid"][0, -1]
    for k in ("state", "vision_feats", "text_emb"):  # every past step of the still window is its newest step
        assert torch.equal(still[k][0], still[k][0, -1:].expand_as(still[k][0])), k
        assert torch.equal(still[k][1], plain[k][1]), k  # the other window is untouched
        assert torch.equal(still[k][0, -1], plain[k][0, -1]), k
    assert T > 1 and torch.equal(still["actions"], plain["actions"])
    figures = tr.validate()
    assert -1 <= figures["reach_cos_start"] <= 1 and -1 <= figures["reach_cos_first"] <= 1
    assert np.isfinite(tr.fit()[0]["total"])


def test_switch_lag_windows_reach_the_model_under_the_previous_instruction(expert_dataset, tmp_path):
    tr = Trainer(_config(expert_dataset, tmp_path / "lag", steps=2, switch_lag_rate=0.5, switch_lag_steps=3))
    a = tr.arrays
    starts = tr.train_rows[(a.steps_into_subtask[tr.train_rows] == 0) & (a.previous_text[tr.train_rows] >= 0)]
    rows = np.array([starts[0], starts[0]])
    plain = tr.model_batch(rows, with_heads=False)
    late = tr.model_batch(rows, with_heads=False, lag=np.array([True, False]))
    previous = tr.text_table[int(a.previous_text[rows[0]])]
    assert torch.equal(late["text_emb"][0, -1], previous) and not torch.equal(plain["text_emb"][0, -1], previous)
    assert (late["progress"][0, -1] == 1).all() and not (plain["progress"][0, -1] == 1).all()
    for k in ("text_emb", "progress"):
        assert torch.equal(late[k][1], plain[k][1]), k  # the window not drawn is untouched
    assert torch.equal(late["actions"], plain["actions"])
    assert np.isfinite(tr.fit()[0]["total"])


def _model_whose_dit_reads_y(tr: Trainer) -> tuple:
    """The trainer's model in eval mode with its DiT moved off adaLN-Zero's start (where its output ignores the noised
    chunk y), and a batch of four training windows."""
    batch = tr.model_batch(tr.train_rows[:4], with_heads=False)
    model = tr.model.eval()
    with torch.no_grad():
        for p in model.dit.parameters():
            p.add_(0.02 * torch.randn_like(p))
    return model, batch


def test_a_step_without_a_progress_target_trains_its_actions_only(expert_dataset, tmp_path):
    tr = Trainer(_config(expert_dataset, tmp_path / "free", steps=1, switch_lag_rate=1.0, switch_lag_steps=3,
                         switch_lag_progress="unsupervised"))
    assert np.isfinite(tr.fit()[0]["total"])
    model, batch = _model_whose_dit_reads_y(tr)

    def loss(b):
        torch.manual_seed(0)  # the same noise draws and timesteps
        return model.loss(b)[0]

    known = dict(batch, progress_known=torch.ones_like(batch["valid"]))
    unknown = dict(batch, progress_known=torch.zeros_like(batch["valid"]))
    moved = {**batch, "progress": 1 - batch["progress"]}
    with torch.no_grad():
        assert not torch.equal(loss(known), loss({**moved, "progress_known": known["progress_known"]}))
        torch.testing.assert_close(loss(unknown), loss({**moved, "progress_known": unknown["progress_known"]}))
        other = {**unknown, "actions": batch["actions"] + 0.5}
        assert not torch.equal(loss(unknown), loss(other))  # the actions still count


def test_progress_dropout_takes_the_progress_target_from_a_seeded_share_of_the_windows(expert_dataset, tmp_path):
    tr = Trainer(_config(expert_dataset, tmp_path / "dropout", steps=3, batch_size=64, progress_dropout=0.5))
    rows = tr.train_rows[:4]
    dropped = np.array([True, False, True, False])
    known = tr.model_batch(rows, with_heads=False, progress_dropped=dropped)["progress_known"]  # (b, T)
    assert not known[torch.from_numpy(dropped)].any() and known[torch.from_numpy(~dropped)].all()
    shares = [float((~batch["progress_known"][:, -1]).float().mean()) for batch in tr.batches()]
    assert len(shares) == 3 and all(0.3 < share < 0.7 for share in shares), shares
    assert shares == [float((~batch["progress_known"][:, -1]).float().mean()) for batch in tr.batches()]  # seeded
    assert np.isfinite(tr.fit()[0]["total"])


def test_the_progress_weight_scales_the_progress_channel_of_the_dit_loss(expert_dataset, tmp_path):
    model, batch = _model_whose_dit_reads_y(Trainer(_config(expert_dataset, tmp_path / "weighted", steps=1)))

    def loss(weight):
        model.cfg.loss.progress = weight
        torch.manual_seed(0)  # the same noise draws and timesteps
        with torch.no_grad():
            return float(model.loss(batch)[1]["action"])

    a = model.cfg.action_dim
    actions_only, joint = loss(0.0), loss(1.0)  # the mean over the action channels, over all a + 1
    progress = (a + 1) * joint - a * actions_only  # the progress channel's squared error
    assert progress > 0
    assert loss(0.2) == pytest.approx((a * actions_only + 0.2 * progress) / (a + 0.2), rel=1e-5)


def test_init_from_with_a_shorter_or_longer_history_or_progress_on_or_off_carries_the_weights_over(expert_dataset, tmp_path):
    Trainer(_config(expert_dataset, tmp_path / "full", steps=1)).fit()
    source = Trainer(_config(expert_dataset, tmp_path / "unused", init_from=str(tmp_path / "full" / "ckpt"))).model
    short = Trainer(_config(expert_dataset, tmp_path / "short", init_from=str(tmp_path / "full" / "ckpt"), model={"history": 1}, steps=1))
    assert short.model.cfg.history == 1 and source.cfg.history > 1
    torch.testing.assert_close(short.model.step_embed, source.step_embed[-1:])  # the newest position
    torch.testing.assert_close(short.model.dit.state_dict(), source.dit.state_dict())
    assert np.isfinite(short.fit()[0]["total"])
    assert json.loads((tmp_path / "short" / "ckpt" / "config.json").read_text())["config"]["history"] == 1
    ablation = Trainer(_config(expert_dataset, tmp_path / "ablation", init_from=str(tmp_path / "full" / "ckpt"),
                               model={"predict_progress": False}, instruction_mode="task", steps=1))
    torch.testing.assert_close(ablation.model.dit.final.linear.weight, source.dit.final.linear.weight[: source.cfg.action_dim])
    assert ablation.model.y_dim == source.cfg.action_dim and np.isfinite(ablation.fit()[0]["total"])
    # and back: progress learned from a model trained without it, a fresh channel (its input a fresh init's, output zero)
    late = Trainer(_config(expert_dataset, tmp_path / "late", init_from=str(tmp_path / "ablation" / "ckpt"), steps=1))
    a, trained = source.cfg.action_dim, ablation.model.dit
    assert late.model.cfg.predict_progress and late.model.y_dim == a + 1
    torch.testing.assert_close(late.model.dit.final.linear.weight[:a], trained.final.linear.weight)
    torch.testing.assert_close(late.model.dit.y_in.weight[:, :a], trained.y_in.weight)
    assert not late.model.dit.final.linear.weight[a:].any() and not late.model.dit.final.linear.bias[a:].any()
    assert late.model.dit.y_in.weight[:, a:].abs().sum() > 0  # the progress loss reaches it from the first step
    assert np.isfinite(late.fit()[0]["total"])
    # or a fresh progress head, the ablation's DiT as it is
    head = Trainer(_config(expert_dataset, tmp_path / "head", init_from=str(tmp_path / "ablation" / "ckpt"),
                           model={"predict_progress": True, "progress_decoder": "head"}, steps=1))
    torch.testing.assert_close(head.model.dit.state_dict(), trained.state_dict())
    assert head.model.progress_head is not None and head.model.y_dim == a
    history = head.fit()
    assert np.isfinite(history[0]["total"]) and history[0]["progress"] > 0
    # and from the head back to the DiT's channel: the head dropped
    dit = Trainer(_config(expert_dataset, tmp_path / "dit", init_from=str(tmp_path / "head" / "ckpt"), model={"progress_decoder": "dit"}))
    assert dit.model.progress_head is None and dit.model.y_dim == a + 1
    with pytest.raises(ValueError, match=r"backbone\.|history"):
        Trainer(_config(expert_dataset, tmp_path / "wide", init_from=str(tmp_path / "full" / "ckpt"), model={"backbone": {"width": 64}}))
    longer = Trainer(_config(expert_dataset, tmp_path / "longer", init_from=str(tmp_path / "short" / "ckpt"), model={"history": 3}, steps=1))
    embed = longer.model.step_embed.detach()  # (3, D): two new older positions, then the trained one
    torch.testing.assert_close(embed[-1:], short.model.step_embed.detach())
    assert not torch.equal(embed[0], embed[1])  # the older positions start apart from each other ...
    assert (embed[:2] - embed[-1]).abs().max() < 0.2  # ... near the trained one (noise of std 0.02)
    assert np.isfinite(longer.fit()[0]["total"])


def test_init_from_with_the_keypoint_cnn_trains_it_from_the_image_cache(expert_dataset, tmp_path):
    Trainer(_config(expert_dataset, tmp_path / "full", steps=1)).fit()
    source = Trainer(_config(expert_dataset, tmp_path / "unused", init_from=str(tmp_path / "full" / "ckpt"))).model
    cnn = {"history": 1, "vision": {"kind": "cnn_keypoints", "frozen": False, "cnn_size": 64, "cnn_channels": [8, 8, 8, 8], "keypoints": 4}}
    tr = Trainer(_config(expert_dataset, tmp_path / "cnn", init_from=str(tmp_path / "full" / "ckpt"), model=cnn, steps=2,
                         cache_features=True, cache_dir=str(tmp_path / "cache")))
    torch.testing.assert_close(tr.model.dit.state_dict(), source.dit.state_dict())  # all but the encoder carried over
    assert tr.features is None and len(list((tmp_path / "cache").glob("images-64px-*.npy"))) == 1
    batch = tr.model_batch(tr.train_rows[:3])
    assert batch["images"].shape == (3, 1, 2, 64, 64, 3) and batch["future_images"].shape == (3, 1, 2, 64, 64, 3)
    frame = torch.from_numpy(np.ascontiguousarray(tr.ds.episode(0).images(tr.mcfg.cameras[0], np.array([0]))))
    assert torch.equal(tr.images.lookup(np.array([0]), np.array([[0]]))[0, 0, 0], area_downsample(frame, 64)[0])
    assert all(np.isfinite(h["total"]) for h in tr.fit())
    meta = json.loads((tmp_path / "cnn" / "ckpt" / "config.json").read_text())
    assert meta["encoders"]["vision"]["kind"] == "trainable" and meta["config"]["vision"]["kind"] == "cnn_keypoints"
    served, _ = load_checkpoint(tmp_path / "cnn" / "ckpt")
    torch.testing.assert_close(served.vision.state_dict(), tr.model.vision.state_dict())


def test_every_shipped_config_loads_and_the_cnn_stages_chain():
    repo = Path(__file__).resolve().parents[2] / "configs"
    loaded = {p.stem: load_train_config(str(p), []) for p in sorted(repo.glob("*.yaml"))}
    assert len(loaded) >= 8
    # each stage of the keypoint-CNN recipe starts from the one before it
    before = {"hidden-xy": "", "detours": "-hidden-xy", "dagger": "-detours", "dagger2": "-dagger", "lag": "-dagger", "lag-actions": "-dagger",
              "history2": "-dagger", "history2-800": "-history2", "turn-within": "-history2-800",
              "turn-within-repeat": "-turn-within", "turn-within-repeat3": "-turn-within",
              "turn-descend-dagger": "-turn-within-repeat3"}
    for stage, earlier in before.items():
        later = loaded[f"fruit-tiny-cnn-{stage}"]
        assert Path(later.init_from).parent == Path(loaded[f"fruit-tiny-cnn{earlier}"].out), stage
        assert later.model["hidden_pose"] == [0, 1] and later.model["vision"]["kind"] == "cnn_keypoints"
    # "PALM (no progress)": every stage of the shipped recipe (not dagger2, lag, turn-within-repeat) again, in its own chain
    for stage in ["", *(f"-{s}" for s in before if s not in ("dagger2", "lag", "lag-actions", "turn-within-repeat"))]:
        full, ablation = loaded[f"fruit-tiny-cnn{stage}"], loaded[f"fruit-tiny-cnn{stage}-no-progress"]
        assert ablation.instruction_mode == "task" and ablation.model["predict_progress"] is False
        assert ablation.out != full.out
        if stage:
            earlier = before[stage[1:]]
            assert Path(ablation.init_from).parent == Path(loaded[f"fruit-tiny-cnn{earlier}-no-progress"].out), stage
            assert Path(ablation.init_from).name == Path(full.init_from).name, stage  # best or ckpt, as the recipe
        same = {"out", "init_from", "instruction_mode", "model", "data"}
        assert ablation.model_dump(exclude=same) == full.model_dump(exclude=same), stage
        # the same data, but for the DAgger episodes, which the ablation's own policy drives
        own_dagger = stage in ("-dagger", "-history2", "-history2-800")
        assert ablation.data == (full.data + "-no-progress" if own_dagger else full.data), stage
        assert {k: v for k, v in ablation.model.items() if k != "predict_progress"} == full.model, stage
    # stage 10 of the whole-task chain: from its stage 9, with the progress target added or not, nothing else apart
    task, task_ablation = loaded["fruit-tiny-cnn-task-progress"], loaded["fruit-tiny-cnn-task-no-progress"]
    stage9 = loaded["fruit-tiny-cnn-turn-descend-dagger-no-progress"]
    for config, progress in ((task, True), (task_ablation, False)):
        assert Path(config.init_from) == Path(stage9.out) / "ckpt" and config.data == stage9.data
        assert config.instruction_mode == "task" and config.model["predict_progress"] is progress and config.steps == 400
    assert task.model_dump(exclude={"out", "model"}) == task_ablation.model_dump(exclude={"out", "model"})


def _recipe_in(tmp_path, committed):
    """A copy of the recipe script beside the real configs, with only the named stage copies committed."""
    repo = Path(__file__).resolve().parents[2]
    (tmp_path / "scripts").mkdir()
    (tmp_path / "scripts" / "cnn_recipe.sh").write_text((repo / "scripts" / "cnn_recipe.sh").read_text())
    (tmp_path / "configs").symlink_to(repo / "configs")
    for name in committed:
        (tmp_path / "training" / name).mkdir(parents=True)
    return lambda *flags: subprocess.run(
        ["bash", "scripts/cnn_recipe.sh", "--dry-run", *flags], cwd=tmp_path, capture_output=True, text=True
    )


@pytest.mark.parametrize("flags", [[], ["--no-progress"], ["--subtask"]])
def test_the_recipe_script_names_the_stage_configs_in_their_chain(flags, tmp_path):
    repo = Path(__file__).resolve().parents[2]
    script = _recipe_in(tmp_path, [])(*flags)  # on a copy: datasets and runs of this checkout would be skipped
    assert script.returncode == 0, script.stderr
    lines = script.stdout.splitlines()
    configs = [line.split("--config ")[1] for line in lines if line.startswith("+ palm-train policy")]
    assert all((repo / c).is_file() for c in configs)
    whole_task = flags != ["--subtask"]  # the shipped form and its ablation: stages 1-9 on the whole-task instruction
    # stage 10 of the whole-task chain adds the progress target (the shipped form) or goes on without it (the ablation)
    stage10 = {(): ["configs/fruit-tiny-cnn-task-progress.yaml"], ("--no-progress",): ["configs/fruit-tiny-cnn-task-no-progress.yaml"]}
    assert configs[9:] == stage10.get(tuple(flags), [])
    assert len(configs[:9]) == 9 and all(c.endswith("-no-progress.yaml") == whole_task for c in configs[:9])
    for earlier, later in zip(configs, configs[1:]):  # each stage trains from the one the script ran before it
        init = load_train_config(str(repo / later), []).init_from
        assert Path(init).parent == Path(load_train_config(str(repo / earlier), []).out)
    merged = [line.split("--out ")[1].split()[0] for line in lines if line.startswith("+ python -m palm.data.merge")]
    # stage 4 trains on the DAgger mix, and so do stages 5 and 6 (the two-observation window); stages 7 and 8 on the
    # mix with the turning demonstrations, stage 9 on the one with the DAgger episodes stage 8 drives; both of the
    # later mixes hold the chain's first DAgger episodes
    assert [load_train_config(str(repo / c), []).data for c in configs[3:6]] == [merged[-3]] * 3
    assert [load_train_config(str(repo / c), []).data for c in configs[6:8]] == [merged[-2]] * 2
    assert load_train_config(str(repo / configs[8]), []).data == merged[-1]
    for turn_mix in merged[-2:]:
        turn_merge = next(line for line in lines if f"--out {turn_mix} " in line)
        assert f"data/fruit-dagger200{'-no-progress' if whole_task else ''} " in turn_merge
    assert [load_train_config(str(repo / c), []).turn_repeat for c in configs[7:9]] == [3, 3]
    first, second = [line.split("--detour-policy ")[1].split()[0] for line in lines if "--detour-policy" in line]
    assert Path(first).parent == Path(load_train_config(str(repo / configs[1]), []).out)  # driven by its own stage 2
    # stage 9's DAgger episodes are driven by the subtask chain's stage 8, in the whole-task chain by its committed copy
    subtask_stage8 = load_train_config(str(repo / "configs/fruit-tiny-cnn-turn-within-repeat3.yaml"), []).out
    assert second == ("training/fruit-tiny-cnn-turn-within-repeat3" if whole_task else f"{subtask_stage8}/ckpt")
    export = next(line for line in lines if line.startswith("+ python -m palm.checkpoint"))
    # the switch rule: on the subtask instruction one confirming Act, on the whole-task one (a count) two; none without progress
    rule = {(): " --progress-confirm-acts 2 --done-confirm-acts 2", ("--subtask",): " --progress-confirm-acts 1 --done-confirm-acts 2"}
    assert "--noise-scale 0.5" in export and ("--progress-threshold" in export) == (flags != ["--no-progress"])
    assert export.endswith(rule.get(tuple(flags), "--noise-scale 0.5"))
    assert export.split()[4] == f"{load_train_config(str(repo / configs[-1]), []).out}/ckpt"  # the last stage's


def test_the_recipe_goes_on_from_a_committed_stage(tmp_path):
    recipe = _recipe_in(tmp_path, ["fruit-tiny-cnn-hidden-xy-no-progress"])
    script = recipe("--no-progress", "--from-stage", "3")
    assert script.returncode == 0, script.stderr
    lines = script.stdout.splitlines()
    configs = [line.split("--config ")[1] for line in lines if line.startswith("+ palm-train policy")]
    stages = ("detours", "dagger", "history2", "history2-800", "turn-within", "turn-within-repeat3", "turn-descend-dagger")
    assert configs == [*(f"configs/fruit-tiny-cnn-{stage}-no-progress.yaml" for stage in stages), "configs/fruit-tiny-cnn-task-no-progress.yaml"]
    copied = [line for line in lines if line.startswith("+ cp -r")]
    assert copied == [
        f"+ cp -r training/fruit-tiny-cnn-hidden-xy-no-progress runs/fruit-tiny-cnn-hidden-xy-no-progress/{kind}"
        for kind in ("best", "ckpt")
    ]
    # the copy lands before stage 3 trains from it and before the DAgger episodes it drives
    first_train = next(i for i, line in enumerate(lines) if line.startswith("+ palm-train"))
    assert max(lines.index(line) for line in copied) < first_train
    # the data are collected as always: the later merges read them
    assert any("--out data/fruit1000" in line for line in lines)


def test_the_recipe_refuses_a_stage_whose_weights_are_nowhere(tmp_path):
    recipe = _recipe_in(tmp_path, [])
    script = recipe("--no-progress", "--from-stage", "3")
    assert script.returncode == 2
    assert "training/fruit-tiny-cnn-hidden-xy-no-progress" in script.stderr and "palm-train" not in script.stdout
    for bad in (["--from-stage", "11"], ["--from-stage"]):
        script = recipe(*bad)
        assert script.returncode == 2 and "--from-stage expects a stage number 1-10" in script.stderr, bad
    script = recipe("--subtask", "--from-stage", "10")
    assert script.returncode == 2 and "--subtask has nine stages" in script.stderr


@pytest.mark.parametrize(
    "name",
    [
        "fruit-tiny-next",
        "fruit-tiny-cnn-dagger",
        "fruit-tiny-cnn-hidden-xy-no-progress",
        "fruit-tiny-cnn-detours-no-progress",
        "fruit-tiny-cnn-dagger-no-progress",
        "fruit-tiny-cnn-lighting",
        "fruit-tiny-cnn-history2",
        "fruit-tiny-cnn-history2-800",
        "fruit-tiny-cnn-history2-800-no-progress",
        "fruit-tiny-cnn-turn-within-repeat3",
        "fruit-tiny-cnn-turn-within-repeat3-no-progress",
        "fruit-tiny-cnn-turn-descend-dagger",
        "fruit-tiny-cnn-turn-descend-dagger-no-progress",
        "fruit-tiny-cnn-task-progress",
        "fruit-tiny-cnn-task-no-progress",
    ],
)
def test_the_checkpoints_carried_in_training_load_and_answer(name):
    from palm.policy import PALMPolicy
    from palm.testing import random_obs

    ckpt = Path(__file__).resolve().parents[2] / "training" / name
    model, _ = load_checkpoint(ckpt, with_heads=True)  # a copy to continue training from
    assert model.heads is not None
    policy = PALMPolicy.from_checkpoint(ckpt)
    answer = policy.step(policy.new_episode("pick up the pineapple", seed=0), *random_obs(policy.cfg, np.random.default_rng(0)))
    assert answer.actions.shape == (policy.cfg.chunk, policy.cfg.action_dim) and np.isfinite(answer.actions).all()


def test_turn_repeat_draws_the_windows_where_the_expert_turns_more_often(expert_dataset, tmp_path):
    from palm.train.trainer import TURN_STEP, turning_rows

    plain = Trainer(_config(expert_dataset, tmp_path / "plain", steps=1))
    a = plain.arrays
    turning = turning_rows(a, plain.train_rows, plain.mcfg.chunk)
    yaw = np.abs(a.step_arrays["action"][:, 5])
    for row, turns in zip(plain.train_rows, turning):  # some step of the row's chunk, inside its episode, turns
        episode, _ = a.locate(np.array([row]))
        chunk = np.arange(row, min(row + plain.mcfg.chunk, a.offsets[episode[0] + 1]))
        assert turns == bool((yaw[chunk] > TURN_STEP).any())
    assert 0 < turning.sum() < len(turning)  # real demonstrations: the pineapple's turns, and straight moves
    tr = Trainer(_config(expert_dataset, tmp_path / "repeat", steps=1, turn_repeat=3))
    rows, counts = np.unique(tr.train_rows, return_counts=True)
    assert np.array_equal(rows, plain.train_rows)
    assert np.array_equal(counts, np.where(turning, 3, 1))
    assert np.isfinite(tr.fit()[0]["total"])
