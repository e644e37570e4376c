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
        # per sampling step (t, alpha_bar_t, alpha_bar_prev), read off the scheduler once: `ddim_step`
        # runs the step in five tensor ops, where the scheduler's own step costs 0.1 ms of Python each
        alphas, gap = self.sampler.alphas_cumprod, cfg.train_timesteps // cfg.sampling_steps
        final = float(self.sampler.final_alpha_cumprod)
        self.schedule = [(int(t), float(alphas[int(t)]), float(alphas[int(t) - gap]) if int(t) >= gap else final)
                         for t in self.sampler.timesteps]

    def add_noise(self, y: torch.Tensor, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """y (b, k, d) -> (noisy y, epsilon, timesteps (b,))."""
        t = torch.randint(0, self.train_timesteps, (y.shape[0],), device=y.device, generator=generator)
        eps = torch.randn(y.shape, device=y.device, generator=generator, dtype=y.dtype)
        return self.train_scheduler.add_noise(y, eps, t), eps, t

    def sample(self, noise: torch.Tensor, eps_model: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]) -> torch.Tensor:
        """Deterministic DDIM (eta 0) from the given initial noise (b, k, d); returns the clean sample in fp32."""
        y = noise.float()
        for t, alpha, alpha_prev in self.schedule:
            tt = torch.full((y.shape[0],), t, device=y.device, dtype=torch.long)
            y = ddim_step(y, eps_model(y, tt).float(), alpha, alpha_prev)
        return y


def ddim_step(y: torch.Tensor, eps: torch.Tensor, alpha: float, alpha_prev: float) -> torch.Tensor:
    """One deterministic DDIM step (eta 0) from cumulative alphas: y_t and its predicted noise -> y_prev
    (what diffusers' DDIMScheduler.step gives with clip_sample on, range 1, epsilon prediction)."""
    x0 = ((y - (1 - alpha) ** 0.5 * eps) / alpha**0.5).clamp(-1, 1)  # the predicted clean sample, clipped
    return alpha_prev**0.5 * x0 + (1 - alpha_prev) ** 0.5 * eps


def medoid_draw(y: torch.Tensor) -> torch.Tensor:
    """y (b, draws, chunk, d) -> (b, chunk, d): per window the draw with the least summed distance to the
    others. A sampled chunk can land anywhere in the learned distribution, and the mean of several (or
    noise 0) falls between its modes; the medoid is a draw itself, in the densest part of them."""
    flat = y.flatten(2).float()  # (b, draws, chunk*d)
    best = torch.cdist(flat, flat).sum(-1).argmin(-1)  # (b,)
    return y[torch.arange(y.shape[0], device=y.device), best]
