"""Diffusion Transformer over the action-progress chunk, with adaLN-Zero conditioning."""

from __future__ import annotations

import torch
from torch import nn

from palm.config import DiTConfig
from palm.model.layers import MLP, Attention, timestep_embedding


def modulate(x: torch.Tensor, shift: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class DiTBlock(nn.Module):
    """Self-attention + MLP, each modulated (shift, scale, gate) by the condition vector."""

    def __init__(self, width: int, heads: int):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.attn = Attention(width, heads)
        self.norm2 = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.mlp = MLP(width, 4 * width)
        self.adaLN = nn.Sequential(nn.SiLU(), nn.Linear(width, 6 * width))

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        s1, sc1, g1, s2, sc2, g2 = self.adaLN(c).chunk(6, dim=-1)
        x = x + g1[:, None] * self.attn(modulate(self.norm1(x), s1, sc1))
        return x + g2[:, None] * self.mlp(modulate(self.norm2(x), s2, sc2))


class FinalLayer(nn.Module):
    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.adaLN = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.linear = nn.Linear(width, out_dim)

    def forward(self, x: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        shift, scale = self.adaLN(c).chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))


class DiT(nn.Module):
    """epsilon_theta(y_noisy, t_d | action-progress queries, stage embedding).

    y: (b, chunk, y_dim) with y_dim = action_dim (+ 1 progress). Token i of the chunk also
    receives action-progress query i; the pooled queries, the stage embedding and the diffusion
    time form the adaLN condition.
    """

    def __init__(self, cfg: DiTConfig, y_dim: int, chunk: int, query_width: int):
        super().__init__()
        w = cfg.width
        self.width = w
        self.y_in = nn.Linear(y_dim, w)
        self.pos = nn.Parameter(torch.zeros(1, chunk, w))
        self.query_in = nn.Linear(query_width, w)
        self.query_pool = nn.Linear(chunk * query_width, w)
        self.t_mlp = nn.Sequential(nn.Linear(w, w), nn.SiLU(), nn.Linear(w, w))
        self.blocks = nn.ModuleList(DiTBlock(w, cfg.heads) for _ in range(cfg.depth))
        self.final = FinalLayer(w, y_dim)
        self._init()

    def _init(self) -> None:
        def basic(m: nn.Module) -> None:
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

        self.apply(basic)
        nn.init.normal_(self.pos, std=0.02)
        for blk in self.blocks:  # adaLN-Zero: every modulation starts at zero, each block is the identity
            nn.init.zeros_(blk.adaLN[-1].weight)
            nn.init.zeros_(blk.adaLN[-1].bias)
        nn.init.zeros_(self.final.adaLN[-1].weight)
        nn.init.zeros_(self.final.adaLN[-1].bias)
        nn.init.zeros_(self.final.linear.weight)
        nn.init.zeros_(self.final.linear.bias)

    def condition(self, queries: torch.Tensor, stage_emb: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Timestep-independent part of the condition, computed once per sample: (b, w), (b, chunk, w)."""
        return self.query_pool(queries.flatten(1)) + stage_emb, self.query_in(queries)

    def forward(self, y: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, tokens: torch.Tensor) -> torch.Tensor:
        c = cond + self.t_mlp(timestep_embedding(t, self.width))  # (b, w)
        x = self.y_in(y) + self.pos + tokens  # (b, chunk, w)
        for blk in self.blocks:
            x = blk(x, c)
        return self.final(x, c)  # (b, chunk, y_dim)
