"""Action and state statistics stored as buffers inside the model, so they travel with the weights."""

from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    """Actions: per-dimension min/max -> [-1, 1]. Pose part of the state: mean/std.

    Defaults are the identity; `fit` sets them from training data.
    """

    def __init__(self, action_dim: int, pose_dim: int):
        super().__init__()
        self.register_buffer("action_min", -torch.ones(action_dim))
        self.register_buffer("action_max", torch.ones(action_dim))
        self.register_buffer("pose_mean", torch.zeros(pose_dim))
        self.register_buffer("pose_std", torch.ones(pose_dim))

    @torch.no_grad()
    def fit(self, actions: torch.Tensor, poses: torch.Tensor) -> None:
        """actions (n, action_dim), poses (n, pose_dim)."""
        self.set_stats(actions.min(0).values, actions.max(0).values, poses.mean(0), poses.std(0))

    @torch.no_grad()
    def set_stats(self, action_min, action_max, pose_mean, pose_std) -> None:
        """From precomputed statistics (e.g. `EpisodeDataset.stats()`); degenerate spans are widened."""
        lo, hi = torch.as_tensor(action_min, dtype=torch.float32), torch.as_tensor(action_max, dtype=torch.float32)
        span = (hi - lo).clamp_min(1e-4)
        mid = (hi + lo) / 2
        self.action_min.copy_(mid - span / 2)
        self.action_max.copy_(mid + span / 2)
        self.pose_mean.copy_(torch.as_tensor(pose_mean, dtype=torch.float32))
        self.pose_std.copy_(torch.as_tensor(pose_std, dtype=torch.float32).clamp_min(1e-3))

    def normalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return 2 * (a - self.action_min) / (self.action_max - self.action_min) - 1

    def unnormalize_action(self, a: torch.Tensor) -> torch.Tensor:
        return (a.clamp(-1, 1) + 1) / 2 * (self.action_max - self.action_min) + self.action_min

    def normalize_pose(self, p: torch.Tensor) -> torch.Tensor:
        return (p - self.pose_mean) / self.pose_std
