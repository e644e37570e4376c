"""Noise schedule and sampler: diffusers' DDPM (training) and DDIM (sampling), cosine schedule."""

from __future__ import annotations

from typing import Callable

import torch
from diffusers import DDIMScheduler, DDPMScheduler

from palm.config import DiTConfig


class ChunkDiffusion:
    """Adds noise for the epsilon objective and samples with `sampling_steps` DDIM steps."""

    def __init__(self, cfg: DiTConfig):
        common = dict(num_train_timesteps=cfg.train_timesteps, beta_schedule=cfg.schedule, prediction_type="epsilon", clip_sample=True, clip_sample_range=1.0)
        self.train_scheduler = DDPMScheduler(**common)
        # "trailing": the first sampling step is the last training timestep (T - 1), pure noise; the
        # default "leading" spacing starts at T - T/steps, where the cosine schedule still keeps signal
        self.sampler = DDIMScheduler(**common, set_alpha_to_one=True, steps_offset=0, timestep_spacing="trailing")
        self.sampler.set_timesteps(cfg.sampling_steps)
        self.train_timesteps = cfg.train_timesteps

    def add_noise(self, y: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """y (b, k, d) -> (noisy y, epsilon, timesteps (b,))."""
        t = torch.randint(0, self.train_timesteps, (y.shape[0],), device=y.device, generator=generator)
        eps = torch.randn(y.shape, device=y.device, generator=generator, dtype=y.dtype)
        return self.train_scheduler.add_noise(y, eps, t), eps, t

    def sample(self, noise: torch.Tensor, eps_model: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """Deterministic DDIM (eta 0) from the given initial noise (b, k, d); returns the clean sample in fp32."""
        y = noise.float()
        for t in self.sampler.timesteps:
            tt = torch.full((y.shape[0],), int(t), device=y.device, dtype=torch.long)
            eps = eps_model(y, tt).float()
            y = self.sampler.step(eps, int(t), y).prev_sample
        return y


def medoid_draw(y: torch.Tensor) -> torch.Tensor:
    """y (b, draws, chunk, d) -> (b, chunk, d): per window the draw with the least summed distance to the
    others. A sampled chunk can land anywhere in the learned distribution, and the mean of several (or
    noise 0) falls between its modes; the medoid is a draw itself, in the densest part of them."""
    flat = y.flatten(2).float()  # (b, draws, chunk*d)
    best = torch.cdist(flat, flat).sum(-1).argmin(-1)  # (b,)
    return y[torch.arange(y.shape[0], device=y.device), best]
