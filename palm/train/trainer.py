"""The PALM training loop: AdamW + cosine, bf16 autocast, cached frozen features, DDP, resume.

One process or many under `torchrun` (DDP; gloo on CPU, NCCL on GPU). Batches are a pure
function of (seed, step, rank), so a resumed run sees exactly the batches it would have seen.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from palm.checkpoint import file_sha256, load_checkpoint, save_checkpoint
from palm.config import PALMConfig, preset
from palm.data.format import EpisodeDataset
from palm.data.sampler import WindowSampler
from palm.data.torch_dataset import WindowDataset
from palm.model.palm import PALM
from palm.model.text import build_text_encoder
from palm.model.vision import load_mae_into
from palm.train.config import TrainConfig

STATE_FILE = "train_state.pt"
FINETUNE_TARGETS = ("global_mask", "local_heatmap", "spatial_points", "spatial_valid", "dynamic_mask", "future_frame")


def deep_merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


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
    """Frozen-encoder features of every frame of a dataset, computed once, memory-mapped from disk."""

    def __init__(self, model: PALM, ds: EpisodeDataset, cameras: list[str], directory: Path, key: str, bf16: bool, rank: int = 0):
        self.offsets = np.concatenate([[0], np.cumsum(ds.lengths)]).astype(np.int64)
        c, n, d = len(cameras), model.cfg.vision.num_patches + 1, model.cfg.vision.width
        path = directory / f"features-{key}.npy"
        if rank == 0 and not path.exists():
            tmp = path.with_suffix(".partial.npy")
            store = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float16, shape=(int(self.offsets[-1]), c, n, d))
            for e in tqdm(range(len(ds)), desc="caching frozen features", unit="episode"):
                f = ds.episode(e)
                for start in range(0, f.num_steps, 64):
                    steps = np.arange(start, min(start + 64, f.num_steps))
                    imgs = np.stack([f.images(cam, steps) for cam in cameras], axis=1)  # (s, C, H, W, 3)
                    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                        feats = model.vision_features(torch.from_numpy(imgs))
                    store[self.offsets[e] + steps] = feats.float().numpy().astype(np.float16)
            store.flush()
            del store
            os.replace(tmp, path)
        if dist.is_initialized():
            dist.barrier()
        self.store = np.load(path, mmap_mode="r")

    def lookup(self, episode: torch.Tensor, frame_index: torch.Tensor) -> torch.Tensor:
        """episode (b,), frame_index (b, T) -> features (b, T, C, 1 + P, Dv) float32."""
        rows = (torch.as_tensor(self.offsets)[episode][:, None] + frame_index).numpy()
        return torch.from_numpy(self.store[rows.reshape(-1)].astype(np.float32)).view(*rows.shape, *self.store.shape[1:])


class Trainer:
    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        if self.world > 1 and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if cfg.device.startswith("cuda") else "gloo")
        self.device = torch.device(cfg.device)
        self.out = Path(cfg.out)
        self.ckpt_dir = self.out / "ckpt"
        self.out.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(cfg.seed)

        self.ds = EpisodeDataset(cfg.data)
        if cfg.init_from:
            self.model, meta = load_checkpoint(cfg.init_from, with_heads=True)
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

        sampler = WindowSampler(self.ds, history=self.mcfg.history, chunk=self.mcfg.chunk, map_size=self.mcfg.affordance.map_size,
                                cameras=self.mcfg.cameras, load_images=not cfg.cache_features, instruction_mode=cfg.instruction_mode)
        self.windows = WindowDataset(sampler)
        self.features = None
        if cfg.cache_features:
            key = hashlib.sha256(json.dumps([str(Path(cfg.data).resolve()), self._vision_hash()]).encode()).hexdigest()[:16]
            self.features = FeatureCache(self.model, self.ds, self.mcfg.cameras, self.out, key, cfg.bf16, self.rank)

        decay = [p for p in self.model.trainable_parameters() if p.dim() >= 2]
        no_decay = [p for p in self.model.trainable_parameters() if p.dim() < 2]
        self.opt = torch.optim.AdamW([{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}],
                                     lr=cfg.lr, betas=tuple(cfg.betas))
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.opt, self.lr_factor)
        self.step = 0
        if (self.ckpt_dir / STATE_FILE).is_file():
            self._resume()
        self.net = DistributedDataParallel(self.model, find_unused_parameters=True) if self.world > 1 else self.model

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
    def to_model_batch(self, raw: dict[str, Any]) -> dict[str, torch.Tensor]:
        dev = self.device
        b: dict[str, torch.Tensor] = {
            "text_emb": torch.stack([self.text.embed(s) for s in raw["instruction"]]),
            "state": raw["state"], "valid": raw["valid"], "actions": raw["actions"],
            "progress": raw["progress"], "stage": raw["stage"],
        }
        if self.features is not None:
            b["vision_feats"] = self.features.lookup(raw["episode"], raw["frame_index"])
        else:
            b["images"] = torch.stack([raw["images"][c] for c in self.mcfg.cameras], dim=2)  # (b, T, C, H, W, 3)
        b["future_frame"] = raw["future_frame"].float() / 255.0
        if self.cfg.stage == "finetune":
            for k in FINETUNE_TARGETS[:-1]:
                b[k] = raw[k]
        return {k: v.to(dev) for k, v in b.items()}

    def loader(self) -> torch.utils.data.DataLoader:
        plan = BatchPlan(len(self.windows), self.cfg.batch_size, self.cfg.steps, self.cfg.seed, self.step, self.rank, self.world)
        # its own generator: creating the iterator must not consume the global RNG (resume exactness)
        return torch.utils.data.DataLoader(self.windows, batch_sampler=plan, num_workers=self.cfg.workers,
                                           generator=torch.Generator().manual_seed(self.cfg.seed + self.step),
                                           prefetch_factor=4 if self.cfg.workers else None)

    # checkpoints --------------------------------------------------------------------------------
    def save(self) -> Path:
        if self.rank != 0:
            return self.ckpt_dir
        save_checkpoint(self.model, self.ckpt_dir, self.text, train_config=self.cfg.model_dump(), vision_source=self.vision_source)
        state = {"step": self.step, "optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(), "torch_rng": torch.get_rng_state()}
        tmp = self.ckpt_dir / (STATE_FILE + ".tmp")
        torch.save(state, tmp)
        os.replace(tmp, self.ckpt_dir / STATE_FILE)
        return self.ckpt_dir

    def _resume(self) -> None:
        model, _ = load_checkpoint(self.ckpt_dir, with_heads=True)
        self.model.load_state_dict(model.state_dict())
        state = torch.load(self.ckpt_dir / STATE_FILE, map_location="cpu", weights_only=True)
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
        for raw in self.loader():
            batch = self.to_model_batch(raw)
            with torch.autocast(self.device.type, dtype=torch.bfloat16, enabled=cfg.bf16):
                loss, info = self.net(batch)
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            info["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.model.trainable_parameters(), cfg.grad_clip))
            self.opt.step()
            self.sched.step()
            self.step += 1
            seen += cfg.batch_size * self.world
            info["lr"] = self.sched.get_last_lr()[0]
            history.append(info)
            if writer and (self.step % cfg.log_every == 0 or self.step == cfg.steps):
                for k, v in info.items():
                    writer.add_scalar(f"train/{k}", v, self.step)
            bar.update(1)
            bar.set_postfix({k: f"{info[k]:.3f}" for k in info if k not in ("lr", "grad_norm", "stage_acc")} | {"samples/s": f"{seen / (time.time() - start):.1f}"})
            if self.step % cfg.save_every == 0 or self.step == cfg.steps:
                self.save()
        bar.close()
        if writer:
            writer.close()
        return history

