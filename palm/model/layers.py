"""Shared transformer building blocks: SDPA attention, MLP, pre-norm block, 2-D sin-cos positions."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


class Attention(nn.Module):
    """Multi-head self-attention through `scaled_dot_product_attention`.

    Parameter names (`qkv`, `proj`) follow timm, so MAE ViT weights load into it unchanged.
    """

    def __init__(self, width: int, heads: int, dropout: float = 0.0):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(width, 3 * width)
        self.proj = nn.Linear(width, width)
        self.dropout = dropout

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        b, n, d = x.shape
        qkv = self.qkv(x).view(b, n, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)  # (3, b, h, n, dh)
        drop = self.dropout if self.training else 0.0
        y = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2], attn_mask=mask, dropout_p=drop)
        return self.proj(y.transpose(1, 2).reshape(b, n, d))  # (b, n, d)


class CrossAttention(nn.Module):
    """Queries attend to a separate key/value sequence.

    With few queries over a long context (a resampler's latents over a frame's tokens) the keys and
    values of every context token cost most of the work. Then the projections move to the query
    side instead, which is the same function: q.(W_k c + b_k) = (W_k^T q).c + q.b_k, where q.b_k is
    the same for every key and cancels in the softmax, and sum_j p_j (W_v c_j + b_v) =
    W_v (sum_j p_j c_j) + b_v. No (b, m, 2d) key/value tensor is made; `query_side` picks the
    cheaper order by counting multiply-adds.
    """

    def __init__(self, width: int, heads: int, kv_width: int | None = None):
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(kv_width or width, 2 * width)
        self.proj = nn.Linear(width, width)

    def query_side(self, n: int, m: int) -> bool:
        """Whether projecting the n queries into the context's space costs less than projecting the
        m context tokens into keys and values."""
        d, d_in = self.q.out_features, self.kv.in_features
        return 2 * n * d * d_in + 2 * self.heads * n * m * d_in < 2 * m * d * d_in + 2 * n * m * d

    def forward(self, x: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        m = context.shape[1]
        q = self.q(x).view(b, n, self.heads, d // self.heads).transpose(1, 2)  # (b, h, n, dh)
        if self.query_side(n, m):
            y = self._query_side(q, context)
        else:
            kv = self.kv(context).view(b, m, 2, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)  # (2, b, h, m, dh)
            y = F.scaled_dot_product_attention(q, kv[0], kv[1])
        return self.proj(y.transpose(1, 2).reshape(b, n, d))

    def _query_side(self, q: torch.Tensor, context: torch.Tensor) -> torch.Tensor:
        """q (b, h, n, dh), context (b, m, d_in) -> the attention output (b, h, n, dh), keys and values never made."""
        h, dh = q.shape[1], q.shape[3]
        w_k, w_v = self.kv.weight.view(2, h, dh, -1).to(q.dtype)  # (h, dh, d_in) each
        b_v = self.kv.bias.view(2, h, 1, dh)[1].to(q.dtype)  # (h, 1, dh); the key bias cancels in the softmax
        context = context.to(q.dtype)  # once: under autocast q is bf16 while the context may be fp32
        q_in = torch.einsum("bhnk,hke->bhne", q, w_k) * dh**-0.5  # (b, h, n, d_in): queries in the context's space
        scores = torch.einsum("bhne,bme->bhnm", q_in, context)  # (b, h, n, m)
        pooled = torch.einsum("bhnm,bme->bhne", scores.softmax(-1), context)  # (b, h, n, d_in)
        return torch.einsum("bhne,hke->bhnk", pooled, w_v) + b_v  # (b, h, n, dh)


class MLP(nn.Module):
    """Two-layer GELU MLP (timm names `fc1`, `fc2`)."""

    def __init__(self, width: int, hidden: int, out: int | None = None):
        super().__init__()
        self.fc1 = nn.Linear(width, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, out or width)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class Block(nn.Module):
    """Pre-norm transformer block (GPT-2 / ViT layout; timm names `norm1`, `attn`, `norm2`, `mlp`)."""

    def __init__(self, width: int, heads: int, mlp_ratio: float = 4.0, dropout: float = 0.0, eps: float = 1e-6):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, eps=eps)
        self.attn = Attention(width, heads, dropout)
        self.norm2 = nn.LayerNorm(width, eps=eps)
        self.mlp = MLP(width, int(width * mlp_ratio))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), mask)
        return x + self.mlp(self.norm2(x))


def sincos_2d(width: int, grid: int) -> torch.Tensor:
    """Fixed 2-D sine-cosine position table, (grid*grid, width), row-major like the patch order."""
    if width % 4 != 0:
        raise ValueError(f"sincos_2d: width {width} must be divisible by 4")
    quarter = width // 4
    omega = 1.0 / (10000 ** (np.arange(quarter, dtype=np.float64) / quarter))
    ys, xs = np.meshgrid(np.arange(grid, dtype=np.float64), np.arange(grid, dtype=np.float64), indexing="ij")

    def embed(pos: np.ndarray) -> np.ndarray:
        out = np.outer(pos.reshape(-1), omega)  # (g*g, quarter)
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)  # (g*g, width/2)

    table = np.concatenate([embed(ys), embed(xs)], axis=1)  # (g*g, width)
    return torch.from_numpy(table).float()


def timestep_embedding(t: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of (fractional) diffusion timesteps, (b,) -> (b, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]  # (b, half)
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb
