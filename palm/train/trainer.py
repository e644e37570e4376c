"""The PALM training loop: AdamW + cosine, bf16 autocast, cached frozen features, DDP, resume.

One process or many under `torchrun` (DDP; gloo on CPU, NCCL on GPU). Batches are a pure
function of (seed, step, rank), so a resumed run sees exactly the batches it would have seen.
Windows are gathered from the flat training arrays (`palm.data.arrays`) and the memory-mapped
feature cache in a few vectorized reads, one batch ahead of the model. With `val_episodes` the
dataset's last episodes are held out and scored open loop every `val_every` steps (reach
direction, gripper timing, progress); the best checkpoint is kept in `out/best`. With `ema_decay`
every checkpoint holds a moving average of the weights (`palm.train.weight_average`), the live
weights going on in the training state.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import torch.distributed as dist
import torch.nn.functional as F
from safetensors.torch import load_file
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from palm.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from palm.config import PALMConfig, preset
from palm.data.arrays import TrainingArrays, build_once
from palm.data.format import EpisodeDataset
from palm.data.labels import miss_rows
from palm.model.palm import EMBED_INIT_STD, PALM
from palm.model.text import build_text_encoder
from palm.model.vision import load_mae_into
from palm.train.config import TrainConfig, deep_merge, resolve_bf16
from palm.train.frame_store import build_frame_store, episode_offsets, open_frame_store, read_rows
from palm.train.image_cache import ImageCache
from palm.train.weight_average import WeightAverage
from palm_client.contract import ACTION_NAMES

STATE_FILE = "train_state.pt"
BEST_DIR = "best"
FINETUNE_TARGETS = ("global_mask", "local_heatmap", "spatial_points", "spatial_valid", "dynamic_mask")
EXPENSIVE_TARGETS = ("local_heatmap", "dynamic_mask")  # the transformer heads: every `heads_every`-th step
MAX_POINTS = 8  # spatial placement points per camera in a batch


def model_config(cfg: TrainConfig) -> PALMConfig:
    tree = deep_merge(preset(cfg.preset).model_dump(by_alias=True), cfg.model)
    if cfg.vision_weights:
        tree["vision"]["weights"] = cfg.vision_weights
    return PALMConfig.model_validate(tree)


def load_vision_weights(model: PALM, path: str) -> dict | None:
    """Our encoder file (safetensors) or the official MAE `.pth`; returns the checkpoint's vision source."""
    if path.endswith(".pth"):
        load_mae_into(model.vision, path)
        return {"kind": "mae", "path": str(Path(path).resolve()), "sha256": file_sha256(path)}
    model.vision.load_state_dict(load_file(path), strict=True)
    return None  # saved beside the checkpoint as vision_encoder.safetensors


def with_overrides(model: PALM, overrides: dict) -> PALM:
    """The model rebuilt with `overrides` of its config and its weights carried over (`init_from`
    with `model.*` overrides). Only these overrides may change a weight's shape: a shorter history keeps
    the newest positions' step embeddings, the ones a full window gives its newest steps; a longer one
    keeps them as its newest and starts each older position as the oldest trained one plus the fresh
    init's noise (std 0.02, seeded), so the older steps begin near what the model knows yet apart from
    it; and `predict_progress` drops the DiT's progress channel (false) or adds a fresh one (true, from a model trained
    without it: its input column as a fresh init's, its output row zero), or with `progress_decoder: head` a fresh
    progress head instead (the DiT unchanged). A new `vision.kind` (the same token shape) starts its encoder from
    scratch and carries everything else over."""
    cfg = PALMConfig.model_validate(deep_merge(model.cfg.model_dump(by_alias=True), overrides))
    new = PALM(cfg, with_heads=model.heads is not None)
    state = model.state_dict()
    new_encoder = cfg.vision.kind != model.cfg.vision.kind  # e.g. the tiny ViT -> cnn_keypoints: it starts untrained
    if new_encoder:
        state = {k: v for k, v in state.items() if not k.startswith("vision.")}
    trained = state["step_embed"]  # (T, D), oldest first
    if cfg.history > model.cfg.history:
        extra = cfg.history - model.cfg.history
        noise = torch.randn(extra, trained.shape[1], generator=torch.Generator().manual_seed(0)) * EMBED_INIT_STD
        state["step_embed"] = torch.cat([trained[:1] + noise.to(trained.dtype), trained])  # (T + extra, D)
    else:
        state["step_embed"] = trained[model.cfg.history - cfg.history :]  # (T', D): the newest T' positions
    target = new.state_dict()
    if new.y_dim != model.y_dim:  # the DiT's progress channel dropped (the ablation, a progress head) or added (learned late)
        # the fresh init's tensors with the trained action slice copied in: an added channel's input column starts as a
        # fresh init's (from a zero one the progress is learnt far slower: held-out MAE 0.50 after 200 steps against
        # 0.06, docs/fruit-tiny.md "v7's progress channel"), its output row at zero (adaLN-Zero)
        a = cfg.action_dim
        for key, dim in (("dit.y_in.weight", 1), ("dit.final.linear.weight", 0), ("dit.final.linear.bias", 0)):
            fresh = target[key].clone()  # (W, 7 [+ 1]) / (7 [+ 1], W) / (7 [+ 1],)
            fresh.narrow(dim, 0, a).copy_(state[key].narrow(dim, 0, a))
            state[key] = fresh
    for key, value in state.items():
        if key in target and target[key].shape != value.shape:
            raise ValueError(f"model: the overrides {sorted(overrides)} change the shape of weight {key} "
                             f"({tuple(value.shape)} in the init_from checkpoint, {tuple(target[key].shape)} now); "
                             "only model.history, model.predict_progress and model.progress_decoder may change a weight's shape "
                             "with init_from")
    missing, unexpected = new.load_state_dict(state, strict=False)
    if new_encoder:
        missing = [k for k in missing if not k.startswith("vision.")]
    if model.progress_head is None:  # a progress head added: it starts as a fresh init's
        missing = [k for k in missing if not k.startswith("progress_head.")]
    if new.progress_head is None:  # a progress head dropped
        unexpected = [k for k in unexpected if not k.startswith("progress_head.")]
    if missing or unexpected:
        raise ValueError(f"model: the overrides {sorted(overrides)} change the model's weights: missing {missing[:5]}, unexpected {unexpected[:5]}")
    return new


TURN_STEP = 0.15  # radians of yaw in one action step: the expert is turning the tool, beyond its per-subtask yaw noise (turn_repeat)
START_STEPS = 12  # validation's reach_cos_start: windows of an episode's first steps (the first reach)


def reach_cosine(actions: torch.Tensor, expert: torch.Tensor) -> float:
    """Mean cosine of the chunks' summed xy motion (b, chunk, 7) with the expert's, where the expert moves."""
    motion, expert_motion = actions[..., :2].sum(1), expert[..., :2].sum(1)  # (b, 2)
    moving = expert_motion.norm(dim=-1) > 1e-3
    return float(F.cosine_similarity(motion[moving], expert_motion[moving], dim=-1).mean()) if moving.any() else float("nan")


def turning_rows(arrays: TrainingArrays, rows: np.ndarray, chunk: int) -> np.ndarray:
    """rows (n,) dataset rows -> (n,) bool: the expert's action chunk from the row (within its episode) turns the
    tool, some |dyaw| step above TURN_STEP."""
    episode, _ = arrays.locate(rows)
    end = arrays.offsets[episode + 1]  # (n,) first row of the next episode
    yaw = np.abs(arrays.step_arrays["action"][:, ACTION_NAMES.index("dyaw")])  # (N,)
    turning = np.zeros(len(rows), bool)
    for k in range(chunk):
        inside = rows + k < end
        turning[inside] |= yaw[(rows + k)[inside]] > TURN_STEP
    return turning


class BatchPlan(torch.utils.data.Sampler):
    """Yields the index list of every step from `start`: epoch-wise permutations seeded by (seed, epoch)."""

    def __init__(self, n: int, batch: int, steps: int, seed: int, start: int = 0, rank: int = 0, world: int = 1):
        self.n, self.batch, self.steps, self.seed, self.start, self.rank, self.world = n, batch, steps, seed, start, rank, world
        self._perm: dict[int, torch.Tensor] = {}

    def _perm_of(self, epoch: int) -> torch.Tensor:
        if epoch not in self._perm:
            self._perm = {epoch: torch.randperm(self.n, generator=torch.Generator().manual_seed(self.seed * 7919 + epoch))}
        return self._perm[epoch]

    def __len__(self) -> int:
        return self.steps - self.start

    def __iter__(self):
        for step in range(self.start, self.steps):
            first = (step * self.world + self.rank) * self.batch
            yield [int(self._perm_of(p // self.n)[p % self.n]) for p in range(first, first + self.batch)]


class FeatureCache:
    """Frozen-encoder features of every frame of a dataset, computed once, memory-mapped from disk.
    A merged dataset copies the features of the recordings another cache in the folder holds under
    the same encoder (`palm.train.frame_store.build_frame_store`)."""

    def __init__(self, model: PALM, ds: EpisodeDataset, cameras: list[str], directory: Path, key: str, bf16: bool, rank: int = 0,
                 encoder: str = ""):
        """`encoder`: what fixes the features besides the frames (the vision weights' hash and the
        precision), so that only caches of the same encoder are copied from."""
        directory.mkdir(parents=True, exist_ok=True)
        self.offsets = episode_offsets(ds)
        shape = (len(cameras), model.cfg.vision.num_patches + 1, model.cfg.vision.width)
        path = directory / f"features-{key}.npy"
        if rank == 0:  # once, by one process, even when two runs share the cache
            tag = json.dumps({"features": encoder, "bf16": bf16, "cameras": cameras})
            build_once(path, lambda: build_frame_store(path, ds, self.offsets, shape, np.float16, tag,
                                                       self._filler(model, ds, cameras, bf16), "caching frozen features"))
        if dist.is_initialized():
            dist.barrier()
        self.store = open_frame_store(path, self.offsets, ds, "feature cache")

    @staticmethod
    def _filler(model: PALM, ds: EpisodeDataset, cameras: list[str], bf16: bool) -> Callable[[int, np.ndarray], None]:
        def fill(e: int, rows: np.ndarray) -> None:  # rows (s, C, 1 + P, Dv)
            f = ds.episode(e)
            for start in range(0, f.num_steps, 64):
                steps = np.arange(start, min(start + 64, f.num_steps))
                imgs = np.stack([f.images(cam, steps) for cam in cameras], axis=1)  # (s, C, H, W, 3)
                with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                    feats = model.vision_features(torch.from_numpy(imgs))
                rows[steps] = feats.float().numpy().astype(np.float16)
            ds.release(e)

        return fill

    def lookup(self, episode: torch.Tensor, frame_index: torch.Tensor) -> torch.Tensor:
        """episode (b,), frame_index (b, T) -> features (b, T, C, 1 + P, Dv) float32."""
        return read_rows(self.store, self.offsets, episode, frame_index, np.float32)


class StopRequest:
    """SIGTERM or SIGINT during `fit` asks the loop to stop after the step it is in: it saves a
    checkpoint there and returns, so a run ended from outside (a session's end, a pre-empted job,
    Ctrl-C) resumes from that very step. With DDP the ranks agree (any rank's request stops all)."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self):
        self.signum: int | None = None
        self._old = {}
        if threading.current_thread() is threading.main_thread():  # handlers live in the main thread only
            self._old = {s: signal.signal(s, self._on_signal) for s in self.SIGNALS}

    def _on_signal(self, signum, _frame) -> None:
        if self.signum is not None and signum == signal.SIGINT:  # a second Ctrl-C: stop now, no save
            raise KeyboardInterrupt
        self.signum = signum

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name if self.signum is not None else "request"

    def agreed(self, world: int) -> bool:
        if world == 1:
            return self.signum is not None
        flag = torch.tensor([0 if self.signum is None else 1])
        dist.all_reduce(flag, op=dist.ReduceOp.MAX)
        if flag.item() and self.signum is None:
            self.signum = signal.SIGTERM  # another rank was asked
        return bool(flag.item())

    def restore(self) -> None:
        for s, handler in self._old.items():
            signal.signal(s, handler)


class Trainer:
    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if cfg.device.startswith("cuda") else "gloo")
        self.device = torch.device(cfg.device)
        self.bf16 = resolve_bf16(cfg.bf16, cfg.device)  # "auto": only where the device has native bf16
        if self.rank == 0 and cfg.bf16 == "auto":
            print(f"bf16 autocast: {'on' if self.bf16 else 'off'} ({cfg.device} {'has' if self.bf16 else 'has no'} native bf16)")
        self.out = Path(cfg.out)
        self.ckpt_dir = self.out / "ckpt"
        self.out.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(cfg.seed)

        self.ds = EpisodeDataset(cfg.data)
        if cfg.init_from:
            self.model, meta = load_checkpoint(cfg.init_from, with_heads=True)
            if cfg.model:  # e.g. model.history=1: the checkpoint's config with these fields changed
                self.model = with_overrides(self.model, cfg.model)
            if self.rank == 0:  # what the run trains is the checkpoint's model unless model.* overrides it
                print(f"init_from {cfg.init_from}: history {self.model.cfg.history}, predict_progress "
                      f"{self.model.cfg.predict_progress}, instruction_mode {cfg.instruction_mode}")
            source = meta["encoders"]["vision"]
            self.vision_source = None if source.get("kind") == "file" else source  # a "file" encoder is re-saved beside ours
        else:
            mcfg = model_config(cfg)
            self.model = PALM(mcfg, with_heads=True)
            self.vision_source = load_vision_weights(self.model, cfg.vision_weights) if cfg.vision_weights else None
            stats = self.ds.stats()
            self.model.normalizer.set_stats(stats["action"]["min"], stats["action"]["max"],
                                            stats["state"]["mean"][: mcfg.pose_dim], stats["state"]["std"][: mcfg.pose_dim])
        self.mcfg = self.model.cfg
        self.model.to(self.device)
        self.text = build_text_encoder(self.mcfg.text)

        cache_dir = Path(cfg.cache_dir) if cfg.cache_dir else self.out
        if cfg.val_episodes >= len(self.ds):
            raise ValueError(f"val_episodes: {cfg.val_episodes} leaves no training episode (the dataset has {len(self.ds)})")
        arrays = dict(cameras=self.mcfg.cameras, map_size=self.mcfg.affordance.map_size, max_points=MAX_POINTS, workers=cfg.workers)
        if self.rank == 0:
            TrainingArrays(self.ds, cache_dir, **arrays)  # built once, by one process
        if dist.is_initialized():
            dist.barrier()
        self.arrays = TrainingArrays(self.ds, cache_dir, **arrays, progress=False)
        first_val = int(self.arrays.offsets[len(self.ds) - cfg.val_episodes])
        # episodes are contiguous rows: the last ones are held out; a deliberate miss is not imitated
        self.train_rows = np.setdiff1d(np.arange(first_val), self._miss_rows(len(self.ds) - cfg.val_episodes))
        if cfg.turn_repeat > 1:  # the turning windows drawn more often: their rows repeated in every epoch's permutation
            turns = self.train_rows[turning_rows(self.arrays, self.train_rows, self.mcfg.chunk)]
            if self.rank == 0:
                print(f"turning windows: {len(turns)} of {len(self.train_rows)} drawn {cfg.turn_repeat}x as often")
            self.train_rows = np.concatenate([self.train_rows, np.tile(turns, cfg.turn_repeat - 1)])
        self.val_rows = np.arange(first_val, len(self.arrays))
        # the held-out windows of the episodes' first steps (validation's reach_cos_start)
        self.val_start_rows = self.val_rows[self.arrays.locate(self.val_rows)[1] < START_STEPS][: cfg.val_windows]
        self.text_table = torch.stack([self.text.embed(t) for t in self.arrays.texts]).float()  # (K, Dt), one per distinct instruction
        self.features = self.images = None
        if cfg.cache_features and self.mcfg.vision.kind == "cnn_keypoints":  # trained end to end: cache its input frames
            key = hashlib.sha256(json.dumps([str(Path(cfg.data).resolve()), self.mcfg.cameras]).encode()).hexdigest()[:16]
            self.images = ImageCache(self.ds, self.mcfg.cameras, self.mcfg.vision.cnn_size, cache_dir, key, self.rank)
        elif cfg.cache_features:
            # features computed under bf16 autocast differ from fp32 ones: their own cache (fp32 keys unchanged)
            vision = self._vision_hash()

            def cache_key(data: str) -> str:
                parts = [str(Path(data).resolve()), vision, *(["bf16"] if self.bf16 else [])]
                return hashlib.sha256(json.dumps(parts).encode()).hexdigest()[:16]

            self.features = FeatureCache(self.model, self.ds, self.mcfg.cameras, cache_dir, cache_key(cfg.data), self.bf16,
                                         self.rank, encoder=vision)
        kept = self.out / BEST_DIR / "validation.json"
        self.best_score = json.loads(kept.read_text())["score"] if kept.is_file() else -math.inf  # survives a resume

        decay = [p for p in self.model.trainable_parameters() if p.dim() >= 2]
        no_decay = [p for p in self.model.trainable_parameters() if p.dim() < 2]
        self.opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
                                     lr=cfg.lr, betas=tuple(cfg.betas))
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, self.lr_factor)
        self.ema = WeightAverage(self.model, cfg.ema_decay, cfg.ema_power) if cfg.ema_decay else None
        self.step = 0
        if (self.ckpt_dir / STATE_FILE).is_file():
            self._resume()
        self.net = DistributedDataParallel(self.model, find_unused_parameters=True) if self.world > 1 else self.model

    def _miss_rows(self, episodes: int) -> np.ndarray:
        """Dataset rows of the first `episodes` whose windows would imitate a deliberate miss
        (palm-collect --miss-rate): its approach and its close (`palm.data.labels.miss_rows`)."""
        rows = [np.zeros(0, np.int64)]
        for e in range(episodes):
            entry = self.ds.entries[e]
            kinds = [k.get("kind") for k in entry.get("info", {}).get("expert_keyframes", [])]
            if entry.get("misses", kinds.count("miss_start")):
                rows.append(self.arrays.offsets[e] + miss_rows(self.ds.episode(e).keyframes(), self.mcfg.chunk))
                self.ds.release(e)
        dropped = np.concatenate(rows)
        if self.rank == 0 and len(dropped):
            print(f"recovery demonstrations: {len(dropped)} windows of deliberate misses are not imitated")
        return dropped

    def _vision_hash(self) -> str:
        h = hashlib.sha256()
        for k, v in sorted(self.model.vision.state_dict().items()):
            h.update(k.encode())
            h.update(v.float().cpu().numpy().tobytes())
        return h.hexdigest()

    def lr_factor(self, step: int) -> float:
        c = self.cfg
        if step < c.warmup_steps:
            return (step + 1) / c.warmup_steps
        frac = min(1.0, (step - c.warmup_steps) / max(1, c.steps - c.warmup_steps))
        return c.min_lr_ratio + (1 - c.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * frac))

    # batches ------------------------------------------------------------------------------------
    def model_batch(
        self, rows: np.ndarray, with_heads: bool = True, still: np.ndarray | None = None, lag: np.ndarray | None = None,
        progress_dropped: np.ndarray | None = None,
    ) -> dict[str, torch.Tensor]:
        """The windows ending at dataset rows `rows` (b,), as the model's batch (see `PALM.loss`).

        still (b,) bool: windows whose history is made still, as at an episode's first step (the
        padding repeats the newest frame, state and instruction); their past steps are not supervised.
        lag (b,) bool: windows shown as served before the switch (`TrainingArrays.batch`, switch_lag_steps).
        progress_dropped (b,) bool: windows without a progress target at any step (progress_dropout).
        """
        m = self.mcfg
        finetune = self.cfg.stage == "finetune"
        raw = self.arrays.batch(
            rows,
            m.history,
            m.history_stride,
            m.chunk,
            self.cfg.instruction_mode,
            lag=lag,
            lag_steps=self.cfg.switch_lag_steps,
            lag_progress=self.cfg.switch_lag_progress,
        )
        if still is not None and still.any():
            for k in ("frame_index", "state", "text_id"):  # (b, T, ...): every past step becomes the newest
                raw[k][still, :-1] = raw[k][still, -1:]
            raw["valid"][still, :-1] = False
        if progress_dropped is not None:
            raw["progress_known"][progress_dropped] = False
        b: dict[str, torch.Tensor] = {
            "text_emb": self.text_table[torch.from_numpy(raw["text_id"])],  # (b, T, Dt): each step's own instruction
            **{
                k: torch.from_numpy(np.ascontiguousarray(raw[k]))
                for k in ("state", "valid", "actions", "progress", "progress_known", "stage")
            },
        }
        if self.features is not None:
            b["vision_feats"] = self.features.lookup(raw["episode"], raw["frame_index"])  # (b, T, C, 1+P, Dv)
        elif self.images is not None:
            b["images"] = self.images.lookup(raw["episode"], raw["frame_index"])  # (b, T, C, s, s, 3)
        else:
            b["images"] = torch.from_numpy(self._window_images(raw["episode"], raw["frame_index"]))  # (b, T, C, H, W, 3)
        if not finetune or with_heads:  # the future frame feeds the Dynamic head (finetune) or the frame head (pretrain)
            b["future_frame"] = torch.from_numpy(raw["future_frame"]).float() / 255.0
        if finetune:
            for k in FINETUNE_TARGETS:
                if with_heads or k not in EXPENSIVE_TARGETS:
                    b[k] = torch.from_numpy(np.asarray(raw[k]))
            future = raw["future_index"][:, -1:]  # the frame at t+n of the newest step: the Global head's object-feature target
            if self.features is not None:
                b["future_vision_feats"] = self.features.lookup(raw["episode"], future)  # (b, 1, C, 1+P, Dv)
            elif self.images is not None:
                b["future_images"] = self.images.lookup(raw["episode"], future)  # (b, 1, C, s, s, 3)
        return {k: v.to(self.device) for k, v in b.items()}

    def _window_images(self, episode: np.ndarray, frame_index: np.ndarray) -> np.ndarray:
        """uint8 (b, T, C, H, W, 3) read from the episode files (training without the feature cache)."""
        return np.stack([np.stack([self.ds.episode(int(e)).images(c, fi) for c in self.mcfg.cameras], axis=1)
                         for e, fi in zip(episode, frame_index)])

    def _seeded_share(self, rate: float, n: int, step: int, *stream: int) -> np.ndarray | None:
        """(n,) bool, a share `rate` of one step's windows drawn from (seed, step, *stream): a resumed run draws the
        same windows; None at rate 0."""
        if rate <= 0:
            return None
        return np.random.default_rng([self.cfg.seed, step, *stream]).random(n) < rate

    def batches(self):
        """Batches from `self.step` on; the next one is gathered while the model works on this one."""
        plan = BatchPlan(len(self.train_rows), self.cfg.batch_size, self.cfg.steps, self.cfg.seed, self.step, self.rank, self.world)
        with ThreadPoolExecutor(1) as pool:
            pending = None
            for step, positions in zip(range(self.step, self.cfg.steps), plan):
                n = len(positions)
                still = self._seeded_share(self.cfg.history_dropout, n, step)
                lag = self._seeded_share(self.cfg.switch_lag_rate, n, step, 1)
                dropped = self._seeded_share(self.cfg.progress_dropout, n, step, 2)
                job = pool.submit(self.model_batch, self.train_rows[positions], (step + 1) % self.cfg.heads_every == 0, still, lag, dropped)
                if pending is not None:
                    yield pending.result()
                pending = job
            if pending is not None:
                yield pending.result()

    # checkpoints --------------------------------------------------------------------------------
    @property
    def served(self) -> PALM:
        """The weights every checkpoint, validation and closed loop uses: the average with `ema_decay`, else the live ones."""
        return self.ema.model if self.ema else self.model

    def save(self) -> Path:
        if self.rank != 0:
            return self.ckpt_dir
        save_checkpoint(self.served, self.ckpt_dir, self.text, train_config=self.cfg.model_dump(), vision_source=self.vision_source)
        state = {"step": self.step, "optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(), "torch_rng": torch.get_rng_state()}
        if self.ema:  # out/ckpt holds the average: the live weights go on from here
            state["live_model"] = self.model.state_dict()
        tmp = self.ckpt_dir / (STATE_FILE + ".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.ckpt_dir / STATE_FILE)
        return self.ckpt_dir

    def _resume(self) -> None:
        model, _ = load_checkpoint(self.ckpt_dir, with_heads=True)
        state = torch.load(self.ckpt_dir / STATE_FILE, map_location="cpu", weights_only=True)
        self.served.load_state_dict(model.state_dict())
        if self.ema:  # a run that saved without an average goes on from its weights, the average starting there
            self.model.load_state_dict(state.get("live_model", model.state_dict()))
        self.opt.load_state_dict(state["optimizer"])
        self.sched.load_state_dict(state["scheduler"])
        self.step = int(state["step"])
        # the schedule follows this run's config (a resumed run may extend `steps`)
        self.sched.last_epoch = self.step
        for group, base in zip(self.opt.param_groups, self.sched.base_lrs):
            group["lr"] = base * self.lr_factor(self.step)
        torch.set_rng_state(state["torch_rng"])
        if self.rank == 0:
            print(f"resumed from {self.ckpt_dir} at step {self.step}")

    # open-loop validation -----------------------------------------------------------------------
    def validate(self) -> dict[str, float]:
        """What the served policy answers on a fixed set of held-out windows, against the expert.

        reach_cos: cosine of the chunk's summed xy motion with the expert's (windows where the
        expert moves); gripper_acc: open/closed agreement of every chunk step; progress_mae and
        stage_acc at the newest step. reach_cos_start: reach_cos on the windows of the episodes'
        first `START_STEPS` steps, the first reach, where no motion is in the history to continue
        (what the closed loop starts from); reach_cos_first: on the very first step, the one only the
        images can answer (a policy that reads the reach direction off the state fails it). The DiT samples from fixed noise, as the server would.
        """
        if not len(self.val_rows):
            raise ValueError(f"val_episodes: validation needs held-out episodes, got {self.cfg.val_episodes} "
                             "(set val_episodes >= 1: the dataset's last episodes are held out)")
        n = min(self.cfg.val_windows, len(self.val_rows))
        rows = self.val_rows[np.linspace(0, len(self.val_rows) - 1, n).astype(np.int64)]
        pred, batch = self._predict(rows)
        expert = batch["actions"][:, -1].float()  # (n, chunk, 7)
        actions = pred["actions"].float()
        g = self.mcfg.pose_dim  # the gripper entry
        figures = {
            "reach_cos": reach_cosine(actions, expert),
            "gripper_acc": float(((actions[..., g] > 0.5) == (expert[..., g] > 0.5)).float().mean()),
            "stage_acc": float((pred["stage"] == batch["stage"][:, -1]).float().mean()),
        }
        if self.mcfg.predict_progress:
            figures["progress_mae"] = float((pred["progress"].float() - batch["progress"][:, -1].float()).abs().mean())
        if len(self.val_start_rows):
            pred, batch = self._predict(self.val_start_rows)
            figures["reach_cos_start"] = reach_cosine(pred["actions"].float(), batch["actions"][:, -1].float())
            first = self.arrays.locate(self.val_start_rows)[1] == 0
            if first.any():
                figures["reach_cos_first"] = reach_cosine(pred["actions"][first].float(), batch["actions"][first, -1].float())
        return figures

    def _predict(self, rows: np.ndarray) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
        """The model's answers for the windows ending at `rows`, sampled from fixed noise, and the batch."""
        batch = self.model_batch(rows, with_heads=False)
        m, was_training = self.served, self.served.training
        m.eval()
        with torch.no_grad(), torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            feats = batch["vision_feats"] if "vision_feats" in batch else m.vision_features(batch["images"].flatten(0, 1)).unflatten(0, batch["images"].shape[:2])
            out = m.window(batch["text_emb"], batch["state"], feats)
            noise = torch.randn(len(rows), m.cfg.chunk, m.y_dim, generator=torch.Generator().manual_seed(self.cfg.seed)).to(self.device)
            pred = m.sample_chunk(out, noise)
        m.train(was_training)
        return pred, batch

    def _keep_if_best(self, figures: dict[str, float]) -> bool:
        score = figures["reach_cos"] + figures["gripper_acc"] - figures.get("progress_mae", 0.0)
        if not score > self.best_score:
            return False
        self.best_score = score
        best = self.out / BEST_DIR
        save_checkpoint(self.served, best, self.text, train_config=self.cfg.model_dump(), vision_source=self.vision_source)
        (best / "validation.json").write_text(json.dumps({"step": self.step, "score": score, **figures}, indent=1))
        return True

    def closed_loop(self) -> float:
        """Avg. Len. of the checkpoint just saved on a few fixed seeds (palm-eval in its own process)."""
        out = self.out / "closed-loop" / f"step-{self.step:06d}"
        cmd = [sys.executable, "-m", "palm.eval.cli", "--ckpt", str(self.ckpt_dir), "--episodes", str(self.cfg.closed_loop_episodes),
               "--workers", str(self.cfg.closed_loop_workers), "--seed", str(self.cfg.closed_loop_seed), "--out", str(out), "--quiet", "--plots", "0"]
        if self.cfg.instruction_mode == "task" or not self.mcfg.predict_progress:
            cmd.append("--no-progress")
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        summary = json.loads((out / "results.json").read_text())
        avg_len = float(next(iter(summary["conditions"].values()))["avg_len"])
        best = self.out / "best-closed-loop"
        kept = best / "closed_loop.json"
        if not kept.is_file() or avg_len > json.loads(kept.read_text())["avg_len"]:
            shutil.copytree(self.ckpt_dir, best, dirs_exist_ok=True, ignore=shutil.ignore_patterns(STATE_FILE))
            kept.write_text(json.dumps({"step": self.step, "avg_len": avg_len, "episodes": self.cfg.closed_loop_episodes,
                                        "seed": self.cfg.closed_loop_seed}, indent=1))
        return avg_len

    # the loop -----------------------------------------------------------------------------------
    def fit(self) -> list[dict[str, float]]:
        cfg = self.cfg
        writer = None
        if self.rank == 0:
            from torch.utils.tensorboard import SummaryWriter

            writer = SummaryWriter(str(self.out / "tb"))
        history: list[dict[str, float]] = []
        bar = tqdm(total=cfg.steps, initial=self.step, desc=f"palm-train {cfg.stage}", unit="step", disable=self.rank != 0)
        start, seen = time.time(), 0
        self.model.train()
        stop = StopRequest()
        try:
            for batch in self.batches():
                info = self._train_step(batch, writer)
                history.append(info)
                seen += cfg.batch_size * self.world
                bar.update(1)
                bar.set_postfix({k: f"{info[k]:.3f}" for k in info if k not in ("lr", "grad_norm", "stage_acc")}
                                | {"samples/s": f"{seen / (time.time() - start):.1f}"})
                if stop.agreed(self.world) and self.step < cfg.steps:
                    self.save()
                    tqdm.write(f"palm-train: stopped by {stop.name} at step {self.step}; saved {self.ckpt_dir}; "
                               "re-run the same command to resume")
                    break
        finally:
            stop.restore()
        bar.close()
        if writer:
            writer.close()
        return history

    def _train_step(self, batch: dict[str, torch.Tensor], writer) -> dict[str, float]:
        """One optimizer step, then its checkpoint, validation and closed loop as scheduled; returns its figures."""
        cfg = self.cfg
        with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=self.bf16):
            loss, info = self.net(batch)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        info["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.model.trainable_parameters(), cfg.grad_clip))
        self.opt.step()
        self.sched.step()
        self.step += 1
        if self.ema:
            self.ema.update(self.model, self.step)
        info["lr"] = self.sched.get_last_lr()[0]
        if writer and (self.step % cfg.log_every == 0 or self.step == cfg.steps):
            for k, v in info.items():
                writer.add_scalar(f"train/{k}", v, self.step)
        if self.step % cfg.save_every == 0 or self.step == cfg.steps:
            self.save()
        if self.rank == 0 and cfg.val_every and cfg.val_episodes and (self.step % cfg.val_every == 0 or self.step == cfg.steps):
            figures = self.validate()
            best = self._keep_if_best(figures)
            if writer:
                for k, v in figures.items():
                    writer.add_scalar(f"val/{k}", v, self.step)
            tqdm.write(f"step {self.step} held-out " + " ".join(f"{k}={v:.3f}" for k, v in figures.items()) + ("  (best: saved to out/best)" if best else ""))
        if self.rank == 0 and cfg.closed_loop_every and self.step % cfg.closed_loop_every == 0:
            if self.step % cfg.save_every != 0 and self.step != cfg.steps:
                self.save()
            avg_len = self.closed_loop()
            if writer:
                writer.add_scalar("closed_loop/avg_len", avg_len, self.step)
            tqdm.write(f"step {self.step} closed loop: Avg. Len. {avg_len:.2f} on {cfg.closed_loop_episodes} fixed seeds")
        return info

