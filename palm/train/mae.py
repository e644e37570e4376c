"""MAE pre-training of the `tiny` image encoder on simulator frames.

The paper's encoder is an MAE-pretrained ViT-B kept frozen. On a 2-core CPU we follow the same
recipe at small scale: pre-train a small ViT with the masked-autoencoder objective (75% of
patches hidden, pixel-normalised reconstruction of the hidden ones), then freeze it.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file
from torch import nn
from tqdm import tqdm

from palm.config import VisionConfig
from palm.data.format import EpisodeDataset
from palm.model.layers import Block, sincos_2d
from palm.model.vision import ViTEncoder
from palm.train.config import MAEConfig


class MAE(nn.Module):
    def __init__(self, vision: VisionConfig, cfg: MAEConfig):
        super().__init__()
        self.encoder = ViTEncoder(vision.model_copy(update={"frozen": False}))
        self.mask_ratio = cfg.mask_ratio
        p, g = vision.patch_size, vision.grid
        self.patch, self.grid = p, g
        self.dec_embed = nn.Linear(vision.width, cfg.decoder_width)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, cfg.decoder_width))
        self.register_buffer("dec_pos", sincos_2d(cfg.decoder_width, g)[None], persistent=False)  # (1, n, w)
        self.dec_blocks = nn.ModuleList(Block(cfg.decoder_width, max(1, cfg.decoder_width // 32)) for _ in range(cfg.decoder_depth))
        self.dec_norm = nn.LayerNorm(cfg.decoder_width)
        self.dec_pred = nn.Linear(cfg.decoder_width, p * p * 3)
        nn.init.normal_(self.mask_token, std=0.02)

    def patchify(self, x: torch.Tensor) -> torch.Tensor:
        b, p, g = x.shape[0], self.patch, self.grid
        return x.view(b, 3, g, p, g, p).permute(0, 2, 4, 3, 5, 1).reshape(b, g * g, p * p * 3)  # (b, n, p*p*3)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (b, H, W, 3) -> reconstruction loss on the masked patches."""
        enc = self.encoder
        x = enc.preprocess(images)  # (b, 3, H, W)
        target = self.patchify(x)
        target = (target - target.mean(-1, keepdim=True)) / (target.var(-1, keepdim=True) + 1e-6).sqrt()
        tokens = enc.patch_embed(x) + enc.pos_embed[:, 1:]  # (b, n, d)
        b, n, d = tokens.shape
        keep = max(1, int(round(n * (1 - self.mask_ratio))))
        order = torch.rand(b, n, device=x.device).argsort(1)
        kept = order[:, :keep]  # (b, keep)
        visible = torch.gather(tokens, 1, kept[..., None].expand(-1, -1, d))
        cls = (enc.cls_token + enc.pos_embed[:, :1]).expand(b, -1, -1)
        h = torch.cat([cls, visible], 1)
        for blk in enc.blocks:
            h = blk(h)
        h = self.dec_embed(enc.norm(h))[:, 1:]  # (b, keep, w)
        full = self.mask_token.to(h.dtype).expand(b, n, -1).clone()
        full.scatter_(1, kept[..., None].expand(-1, -1, full.shape[-1]), h)
        y = full + self.dec_pos
        for blk in self.dec_blocks:
            y = blk(y)
        pred = self.dec_pred(self.dec_norm(y))  # (b, n, p*p*3)
        masked = torch.ones(b, n, device=x.device)
        masked.scatter_(1, kept, 0.0)
        per_patch = ((pred.float() - target) ** 2).mean(-1)
        return (per_patch * masked).sum() / masked.sum()


def load_frames(data: str, max_frames: int, size: int, seed: int) -> np.ndarray:
    """A random subset of frames of every camera, uint8 (N, size, size, 3), held in memory."""
    ds = EpisodeDataset(data)
    rng = np.random.default_rng(seed)
    per_ep = max(1, max_frames // max(1, len(ds) * len(ds.cameras)))
    frames = []
    for i in range(len(ds)):
        f = ds.episode(i)
        steps = np.sort(rng.choice(f.num_steps, size=min(per_ep, f.num_steps), replace=False))
        for cam in ds.cameras:
            imgs = f.images(cam, steps)
            if imgs.shape[1] != size:
                raise ValueError(f"vision.image_size: dataset frames are {imgs.shape[1]}px, the encoder expects {size}px")
            frames.append(imgs)
    return np.concatenate(frames)


def pretrain_mae(data: str, vision: VisionConfig, cfg: MAEConfig, out: str | Path, seed: int = 0, bf16: bool = True) -> Path:
    """Train, then write the encoder alone (timm key names) to `out` as safetensors."""
    torch.manual_seed(seed)
    frames = torch.from_numpy(load_frames(data, cfg.max_frames, vision.image_size, seed))
    model = MAE(vision, cfg)
    decay = [p for p in model.parameters() if p.requires_grad and p.dim() >= 2]
    no_decay = [p for p in model.parameters() if p.requires_grad and p.dim() < 2]
    opt = torch.optim.AdamW([{"params": decay, "weight_decay": 0.05}, {"params": no_decay, "weight_decay": 0.0}], lr=cfg.lr, betas=(0.9, 0.95))
    warm = max(1, cfg.steps // 20)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: min(1.0, (s + 1) / warm) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / cfg.steps))))
    g = torch.Generator().manual_seed(seed)
    bar = tqdm(range(cfg.steps), desc="mae", unit="step")
    start = time.time()
    for step in bar:
        idx = torch.randint(0, len(frames), (cfg.batch_size,), generator=g)
        batch = frames[idx]
        if torch.rand(1, generator=g).item() < 0.5:  # flips are the only augmentation MAE needs
            batch = batch.flip(2)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = model(batch)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        if step % 10 == 0:
            bar.set_postfix(loss=f"{loss.item():.4f}", fps=f"{(step + 1) * cfg.batch_size / (time.time() - start):.0f}")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.encoder.state_dict().items()}, str(out))
    return out
