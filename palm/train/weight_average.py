"""An exponential moving average of the model's weights: what a diffusion policy is served with.

Closed-loop scores of neighbouring checkpoints of one run differ far more than their held-out losses
do (docs/training-history.md: a DAgger fine-tune's steps 400 and 600 scored 0.45 and 0.85); the
average over the last few hundred steps is the standard remedy (Diffusion Policy serves its EMA).
The decay warms up as 1 - (1 + step) ** -power, capped at `max_decay`, so the average starts at the
initial weights and forgets them within a few hundred steps.
"""

from __future__ import annotations

import copy

import torch
from torch import nn


class WeightAverage:
    """A copy of `model` whose floating-point weights trail the live ones; buffers are copied as they are."""

    def __init__(self, model: nn.Module, max_decay: float, power: float = 0.75):
        if not 0.0 < max_decay < 1.0:
            raise ValueError(f"ema_decay: expected a number in (0, 1), got {max_decay!r}")
        if power <= 0:
            raise ValueError(f"ema_power: expected a positive number, got {power!r}")
        self.max_decay, self.power = max_decay, power
        self.model = copy.deepcopy(model).eval().requires_grad_(False)

    def decay(self, step: int) -> float:
        """The weight of the average at optimizer step `step` (1 = the first step's update)."""
        return min(self.max_decay, 1.0 - (1.0 + step) ** -self.power)

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        """Move the average towards `model`'s weights after optimizer step `step`."""
        keep = self.decay(step)
        for avg, live in zip(self.model.parameters(), model.parameters(), strict=True):
            if live.requires_grad:
                avg.lerp_(live.detach(), 1.0 - keep)
        for avg, live in zip(self.model.buffers(), model.buffers(), strict=True):
            avg.copy_(live)
