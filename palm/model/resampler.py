"""Perceiver Resampler (Flamingo style): a fixed set of learned latents distils a view's tokens."""

from __future__ import annotations

import torch
from torch import nn

from palm.config import ResamplerConfig
from palm.model.layers import MLP, CrossAttention


class ResamplerLayer(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        self.norm_x = nn.LayerNorm(width)
        self.norm_latents = nn.LayerNorm(width)
        self.attn = CrossAttention(width, heads)
        self.norm_ff = nn.LayerNorm(width)
        self.ff = MLP(width, 4 * width)

    def forward(self, latents: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        lat = self.norm_latents(latents)
        kv = torch.cat([self.norm_x(x), lat], dim=1)  # (b, n + l, d): latents also attend to themselves
        latents = latents + self.attn(lat, kv)
        return latents + self.ff(self.norm_ff(latents))


class PerceiverResampler(nn.Module):
    """(b, n_tokens, in_width) [+ condition (b, cond_width)] -> (b, num_latents, width).

    With `cfg.conditioned`, a projection of the condition (the step's instruction and state) is
    added to every learned latent, so the queries can look for what the instruction names.
    """

    def __init__(self, cfg: ResamplerConfig, in_width: int, cond_width: int | None = None):
        super().__init__()
        self.input_proj = nn.Identity() if in_width == cfg.width else nn.Linear(in_width, cfg.width)
        self.latents = nn.Parameter(torch.randn(cfg.num_latents, cfg.width) * 0.02)
        self.cond_proj = nn.Linear(cond_width, cfg.width) if cfg.conditioned and cond_width else None
        self.layers = nn.ModuleList(ResamplerLayer(cfg.width, cfg.heads) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        x = self.input_proj(x)
        latents = self.latents.expand(x.shape[0], -1, -1)  # (b, l, d)
        if self.cond_proj is not None:
            if cond is None:
                raise ValueError(
                    "cond: this resampler is conditioned (resampler.conditioned); pass the step's condition"
                )
            latents = latents + self.cond_proj(cond.to(latents.dtype))[:, None]  # (b, l, d)
        for layer in self.layers:
            latents = layer(latents, x)
        return self.norm(latents)
