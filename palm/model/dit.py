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

    def forward(self, x: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        """x (b, chunk, w); mod = adaLN(c) (b, 6w), computed by the caller (see DiT.modulations)."""
        s1, sc1, g1, s2, sc2, g2 = mod.chunk(6, dim=-1)
        x = x + g1[:, None] * self.attn(modulate(self.norm1(x), s1, sc1))
        return x + g2[:, None] * self.mlp(modulate(self.norm2(x), s2, sc2))


class FinalLayer(nn.Module):
    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.adaLN = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.linear = nn.Linear(width, out_dim)

    def forward(self, x: torch.Tensor, mod: torch.Tensor) -> torch.Tensor:
        shift, scale = mod.chunk(2, dim=-1)  # mod = adaLN(c) (b, 2w)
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

    def _adaln(self, c: torch.Tensor) -> list[torch.Tensor]:
        """The condition (n, w) through every block's adaLN and the final one's: [(n, 6w)..., (n, 2w)]."""
        return [blk.adaLN(c) for blk in self.blocks] + [self.final.adaLN(c)]

    def modulations(self, cond: torch.Tensor, timesteps: list[int]) -> list[list[torch.Tensor]]:
        """Every sampling step's adaLN modulations at once: one matmul per layer for all the steps.

        At inference the condition is fixed and the timesteps are known up front, so the adaLN
        weights (a third of the DiT's) are read once per chunk instead of once per denoising step
        (at batch 1 the DiT is bound by reading its weights). Returns, per timestep, the `mods` for
        `forward`.
        """
        b, n = cond.shape[0], len(timesteps)
        t = torch.tensor(timesteps, device=cond.device).repeat_interleave(b)  # (n*b,)
        c = cond.repeat(n, 1) + self.t_mlp(timestep_embedding(t, self.width))  # (n*b, w)
        layers = self._adaln(c)
        return [[m[i * b:(i + 1) * b] for m in layers] for i in range(n)]

    def forward(self, y: torch.Tensor, t: torch.Tensor, cond: torch.Tensor, tokens: torch.Tensor,
                mods: list[torch.Tensor] | None = None) -> torch.Tensor:
        """`mods`: this step's precomputed modulations (`modulations`); given, `t` and `cond` are not read."""
        if mods is None:
            mods = self._adaln(cond + self.t_mlp(timestep_embedding(t, self.width)))  # c: (b, w)
        x = self.y_in(y) + self.pos + tokens  # (b, chunk, w)
        for blk, mod in zip(self.blocks, mods):
            x = blk(x, mod)
        return self.final(x, mods[-1])  # (b, chunk, y_dim)
