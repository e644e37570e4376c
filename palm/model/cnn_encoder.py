"""The `cnn_keypoints` image encoder: a small CNN with spatial-softmax keypoints, trained end to end.

The standard image pathway of image behaviour cloning (a conv stack at 64 px, random-shift
augmentation, optionally random lighting, spatial-softmax keypoints), shaped like the ViT's output
so the rest of PALM is unchanged: (b, 1 + P, Dv) tokens, where the first token is the keypoints'
embedding (the CLS slot, which `PALM.frame_tokens` passes to the backbone beside the resampler's
latents) and the P = g*g others are the 8x downsampled feature map with 2-D sin-cos positions (the
"patch" tokens the resampler and the Local and Dynamic heads read).

Input: uint8 frames at `vision.image_size` (what clients send), area-downsampled to
`vision.cnn_size` and rounded to uint8 (`area_downsample`, which the trainer's image cache uses
too, so training and serving see the same pixels).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from palm.config import CNN_STRIDES, VisionConfig
from palm.model.layers import sincos_2d
from palm.model.vision import ViTEncoder


def area_downsample(images: torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (b, H, W, 3) -> uint8 (b, size, size, 3): the mean of each (H/size)^2 block, rounded."""
    b, h, w, c = images.shape
    if h == size and w == size:
        return images
    if h != w or h % size != 0:
        raise ValueError(
            f"images: expected square frames whose side is a multiple of vision.cnn_size {size}, got {h}x{w}"
        )
    f = h // size
    blocks = images.reshape(b, size, f, size, f, c).float()  # (b, s, f, s, f, 3)
    return blocks.mean(dim=(2, 4)).round_().to(torch.uint8)


def random_shift(x: torch.Tensor, pad: int) -> torch.Tensor:
    """(n, c, s, s) -> (n, c, s, s): each image shifted by a random whole-pixel offset in [-pad, pad]
    per axis, the border repeated (replicate padding, then a random s x s crop)."""
    n, _, s, _ = x.shape
    padded = F.pad(x, (pad, pad, pad, pad), mode="replicate")  # (n, c, s + 2p, s + 2p)
    offset = torch.randint(0, 2 * pad + 1, (2, n, 1), device=x.device)
    idx = torch.arange(s, device=x.device)
    rows, cols = offset[0] + idx, offset[1] + idx  # (n, s) each
    crop = padded[
        torch.arange(n, device=x.device)[:, None, None], :, rows[:, :, None], cols[:, None, :]
    ]  # (n, s, s, c)
    return crop.permute(0, 3, 1, 2)


def random_lighting(x: torch.Tensor, rate: float, gain: tuple[float, float], tint: float) -> torch.Tensor:
    """(n, 3, s, s) in [0, 1] -> the same, a `rate` share of the images relit: every channel times one
    gain (log-uniform in `gain`) times its own tint (uniform in [tint, 1]), clipped to [0, 1]."""
    n = x.shape[0]
    lo, hi = math.log(gain[0]), math.log(gain[1])
    level = torch.empty(n, 1, 1, 1, device=x.device).uniform_(lo, hi).exp_()  # (n, 1, 1, 1)
    colour = torch.empty(n, 3, 1, 1, device=x.device).uniform_(tint, 1.0)  # (n, 3, 1, 1)
    relit = torch.rand(n, 1, 1, 1, device=x.device) < rate
    factor = torch.where(relit, level * colour, torch.ones_like(colour))
    return (x * factor).clamp_(0.0, 1.0)


def spatial_softmax(maps: torch.Tensor, temperature: torch.Tensor) -> torch.Tensor:
    """(n, K, h, w) -> (n, K, 2): each channel's softmax-weighted mean (x, y) position in [-1, 1]."""
    n, k, h, w = maps.shape
    weights = torch.softmax(maps.flatten(2).float() / temperature, dim=-1).view(n, k, h, w)
    ys = torch.linspace(-1, 1, h, device=maps.device)
    xs = torch.linspace(-1, 1, w, device=maps.device)
    x = (weights.sum(2) * xs).sum(-1)  # (n, K)
    y = (weights.sum(3) * ys).sum(-1)
    return torch.stack([x, y], dim=-1)


def _conv(c_in: int, c_out: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, 3, stride, 1), nn.GroupNorm(8, c_out), nn.ReLU(inplace=True))


class KeypointCNN(nn.Module):
    """uint8 frames (b, H, W, 3) -> tokens (b, 1 + g*g, width): [keypoint embedding; feature map]."""

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.cfg = cfg
        c1, c2, c3, c4 = cfg.cnn_channels
        s1, s2, s3, s4 = CNN_STRIDES
        # 64 -> 32 -> 16 -> 16 (the keypoints read this map) -> 8 (the patch tokens)
        self.stem = nn.Sequential(_conv(3, c1, s1), _conv(c1, c2, s2), _conv(c2, c3, s3))
        self.down = _conv(c3, c4, s4)
        self.keypoint_maps = nn.Conv2d(c3, cfg.keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))
        self.keypoint_embed = nn.Sequential(
            nn.Linear(2 * cfg.keypoints, cfg.width), nn.GELU(), nn.Linear(cfg.width, cfg.width)
        )
        self.patch_proj = nn.Linear(c4, cfg.width)
        self.register_buffer("pos", sincos_2d(cfg.width, cfg.grid), persistent=False)  # (g*g, width)
        self.norm = nn.LayerNorm(cfg.width)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (b, H, W, 3) -> float (b, 3, s, s) in [-0.5, 0.5], randomly relit and shifted in training."""
        x = area_downsample(images, self.cfg.cnn_size).permute(0, 3, 1, 2).float().div_(255.0)  # (b, 3, s, s)
        if self.training and self.cfg.random_lighting > 0:
            x = random_lighting(x, self.cfg.random_lighting, self.cfg.lighting_gain, self.cfg.lighting_tint)
        x = x.sub_(0.5)
        if self.training and self.cfg.random_shift > 0:
            x = random_shift(x, self.cfg.random_shift)
        return x

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = self.stem(self.preprocess(images))  # (b, c3, s/4, s/4)
        points = spatial_softmax(self.keypoint_maps(x), self.log_temperature.exp())  # (b, K, 2)
        cls = self.keypoint_embed(points.flatten(1).to(x.dtype))[:, None]  # (b, 1, width)
        grid = self.down(x).flatten(2).transpose(1, 2)  # (b, g*g, c4)
        patches = self.patch_proj(grid) + self.pos.to(grid.dtype)  # (b, g*g, width)
        return self.norm(torch.cat([cls, patches], dim=1))  # (b, 1 + g*g, width)


def make_image_encoder(cfg: VisionConfig) -> nn.Module:
    """The encoder `vision.kind` names: a ViT (mae_vit, tiny_vit) or the keypoint CNN."""
    if cfg.kind == "cnn_keypoints":
        return KeypointCNN(cfg)
    return ViTEncoder(cfg)
