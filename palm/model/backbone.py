"""GPT-2-style backbone over the history window, and PALM's structured attention mask."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from palm.config import BackboneConfig
from palm.model.layers import Block

GROUPS = ("global", "local", "spatial", "dynamic")


@dataclass(frozen=True)
class StepLayout:
    """Token bookkeeping of one window step: context, four affordance groups, action-progress queries."""

    context: int
    per_group: int
    action: int

    @property
    def groups(self) -> int:
        return len(GROUPS)

    @property
    def per_step(self) -> int:
        return self.context + self.groups * self.per_group + self.action

    def group_slice(self, g: int) -> slice:
        start = self.context + g * self.per_group
        return slice(start, start + self.per_group)

    @property
    def affordance_slice(self) -> slice:
        return slice(self.context, self.context + self.groups * self.per_group)

    @property
    def action_slice(self) -> slice:
        start = self.context + self.groups * self.per_group
        return slice(start, start + self.action)


def structured_attention_mask(steps: int, layout: StepLayout) -> torch.Tensor:
    """Boolean (L, L) mask, True where row may attend to column; L = steps * layout.per_step.

    - context rows see the context of every step <= t (both directions within a step), never a query;
    - each affordance group at step t sees context <= t and its own tokens of step t only;
    - action-progress queries at step t see context <= t, the affordance queries of step t and
      themselves.
    Every row sees at least its own step's context, so no row is fully masked.
    """
    n = layout.per_step
    kind = torch.empty(n, dtype=torch.long)  # 0 context, 1..4 affordance groups, 5 action
    kind[: layout.context] = 0
    for g in range(layout.groups):
        kind[layout.group_slice(g)] = g + 1
    kind[layout.action_slice] = layout.groups + 1
    kinds = kind.repeat(steps)  # (L,)
    step = torch.arange(steps).repeat_interleave(n)  # (L,)

    row_k, col_k = kinds[:, None], kinds[None, :]
    row_t, col_t = step[:, None], step[None, :]
    col_is_ctx = col_k == 0
    same_step = row_t == col_t
    sees_ctx = col_is_ctx & (col_t <= row_t)
    is_aff_row = (row_k >= 1) & (row_k <= layout.groups)
    own_group = is_aff_row & (col_k == row_k) & same_step
    is_act_row = row_k == layout.groups + 1
    act_sees = is_act_row & same_step & (col_k >= 1)  # affordance queries and own action queries of step t
    return sees_ctx | own_group | act_sees


class Backbone(nn.Module):
    """GPT-2 layout: pre-norm blocks, final LayerNorm, scaled init of the residual projections."""

    def __init__(self, cfg: BackboneConfig):
        super().__init__()
        self.blocks = nn.ModuleList(Block(cfg.width, cfg.heads, 4.0, cfg.dropout, eps=1e-5) for _ in range(cfg.depth))
        self.norm = nn.LayerNorm(cfg.width)
        self.apply(self._init)
        for name, p in self.named_parameters():
            if name.endswith("attn.proj.weight") or name.endswith("mlp.fc2.weight"):
                nn.init.normal_(p, std=0.02 / math.sqrt(2 * cfg.depth))

    @staticmethod
    def _init(m: nn.Module) -> None:
        if isinstance(m, nn.Linear):
            nn.init.normal_(m.weight, std=0.02)
            nn.init.zeros_(m.bias)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        for blk in self.blocks:
            x = blk(x, mask)
        return self.norm(x)  # (b, L, d)
