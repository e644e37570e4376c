"""Image encoder: a plain ViT with timm/MAE key names, and the loader for the official MAE weights.

The same class serves the `paper` preset (ViT-B/16, MAE weights, frozen) and the `tiny` preset
(a small ViT that we pre-train with an MAE objective on simulator frames, then freeze).
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

from palm.config import VisionConfig
from palm.model.layers import Block, sincos_2d

# ImageNet statistics, used by MAE pre-training; inputs are uint8 RGB.
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class PatchEmbed(nn.Module):
    def __init__(self, patch: int, width: int):
        super().__init__()
        self.proj = nn.Conv2d(3, width, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)  # (b, 3, H, W) -> (b, n_patches, d)


class ViTEncoder(nn.Module):
    """ViT encoder returning CLS + patch tokens, (b, 1 + n_patches, width).

    Positions are MAE's fixed 2-D sin-cos table (stored as `pos_embed`, as in the official file).
    """

    def __init__(self, cfg: VisionConfig):
        super().__init__()
        self.cfg = cfg
        self.patch_embed = PatchEmbed(cfg.patch_size, cfg.width)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, cfg.width))
        pos = torch.cat([torch.zeros(1, cfg.width), sincos_2d(cfg.width, cfg.grid)], dim=0)  # (1 + n, d)
        self.pos_embed = nn.Parameter(pos[None], requires_grad=False)
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads, cfg.mlp_ratio) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width, eps=1e-6)
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        nn.init.normal_(self.cls_token, std=0.02)

    def preprocess(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (b, H, W, 3) -> normalized float (b, 3, H, W)."""
        x = images.permute(0, 3, 1, 2).float().div_(255.0)  # (b, 3, H, W)
        return (x - self.mean) / self.std

    def forward_tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Normalized float images (b, 3, H, W) -> (b, 1 + n, d)."""
        x = self.patch_embed(x) + self.pos_embed[:, 1:]  # (b, n, d)
        cls = (self.cls_token + self.pos_embed[:, :1]).expand(x.shape[0], -1, -1)
        x = torch.cat([cls, x], dim=1)  # (b, 1 + n, d)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        return self.forward_tokens(self.preprocess(images))


# ------------------------------------------------------------------------------------------
# Official MAE weights
# ------------------------------------------------------------------------------------------

def mae_encoder_keys(depth: int = 12) -> set[str]:
    """The exact key set of the encoder in `mae_pretrain_vit_base.pth` (timm names)."""
    keys = {"cls_token", "pos_embed", "patch_embed.proj.weight", "patch_embed.proj.bias", "norm.weight", "norm.bias"}
    for i in range(depth):
        for name in ("norm1", "norm2"):
            keys |= {f"blocks.{i}.{name}.weight", f"blocks.{i}.{name}.bias"}
        for name in ("attn.qkv", "attn.proj", "mlp.fc1", "mlp.fc2"):
            keys |= {f"blocks.{i}.{name}.weight", f"blocks.{i}.{name}.bias"}
    return keys


def load_mae_state_dict(path: str | Path, depth: int = 12) -> dict[str, torch.Tensor]:
    """Read the official MAE checkpoint safely and check its key set exactly.

    The file is a dict with key `model`; `torch.load(weights_only=True)` never runs pickled code.
    A missing or extra key raises, so a decoder-bearing or fine-tuned file cannot load silently.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"vision.weights: MAE checkpoint not found at {path}")
    blob = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(blob, dict) or "model" not in blob:
        raise ValueError(f"vision.weights: {path} is not an MAE checkpoint (expected a dict with key 'model')")
    state = blob["model"]
    expected = mae_encoder_keys(depth)
    missing, extra = sorted(expected - set(state)), sorted(set(state) - expected)
    if missing or extra:
        raise ValueError(
            f"vision.weights: {path} does not hold exactly the MAE ViT encoder: "
            f"missing {missing[:5]}{'...' if len(missing) > 5 else ''} ({len(missing)}), "
            f"extra {extra[:5]}{'...' if len(extra) > 5 else ''} ({len(extra)})"
        )
    return state


def load_mae_into(encoder: ViTEncoder, path: str | Path) -> None:
    state = load_mae_state_dict(path, encoder.cfg.depth)
    expected_pos = tuple(encoder.pos_embed.shape)
    if tuple(state["pos_embed"].shape) != expected_pos:
        raise ValueError(f"vision.weights: pos_embed is {tuple(state['pos_embed'].shape)}, expected {expected_pos} for image_size {encoder.cfg.image_size}")
    encoder.load_state_dict(state, strict=True)
