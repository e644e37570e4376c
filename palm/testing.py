"""Toy-sized configs and random inputs for tests and quick experiments (no weights, no files)."""

from __future__ import annotations

import numpy as np
import torch

from palm.config import AffordanceConfig, BackboneConfig, DiTConfig, PALMConfig, ResamplerConfig, TextConfig, VisionConfig


def micro_config(**overrides) -> PALMConfig:
    """The architecture at toy sizes: fast enough for unit tests on 2 cores."""
    cfg = dict(
        preset="micro",
        vision=VisionConfig(kind="tiny_vit", image_size=32, patch_size=8, width=32, depth=1, heads=2),
        text=TextConfig(kind="hash", dim=16),
        resampler=ResamplerConfig(width=32, depth=1, heads=2, num_latents=2),
        backbone=BackboneConfig(width=32, depth=2, heads=2),
        affordance=AffordanceConfig(queries_per_group=1, decoder_width=32, decoder_depth=1, decoder_heads=2, map_size=8, num_candidates=4, dynamic_latent=4),
        dit=DiTConfig(width=32, depth=2, heads=2, train_timesteps=50, sampling_steps=10),
    )
    cfg.update(overrides)
    return PALMConfig(**cfg)


def random_batch(cfg: PALMConfig, b: int = 2, seed: int = 0) -> dict:
    g = torch.Generator().manual_seed(seed)
    t, c, s, h = cfg.history, len(cfg.cameras), cfg.affordance.map_size, cfg.vision.image_size
    return dict(
        text_emb=torch.randn(b, cfg.text.dim, generator=g),
        state=torch.rand(b, t, 7, generator=g),
        valid=torch.ones(b, t, dtype=torch.bool),
        actions=torch.rand(b, t, cfg.chunk, 7, generator=g) * 2 - 1,
        progress=torch.rand(b, t, cfg.chunk, generator=g),
        stage=torch.randint(0, 3, (b, t), generator=g),
        images=torch.randint(0, 256, (b, t, c, h, h, 3), generator=g, dtype=torch.uint8),
        global_mask=(torch.rand(b, t, c, s, s, generator=g) > 0.8).float(),
        local_heatmap=torch.rand(b, t, c, s, s, generator=g),
        spatial_points=torch.rand(b, t, c, 3, 2, generator=g),
        spatial_valid=torch.ones(b, t, c, 3, dtype=torch.bool),
        dynamic_mask=(torch.rand(b, t, c, s, s, generator=g) > 0.5).float(),
        future_frame=torch.rand(b, t, c, s, s, 3, generator=g),
        future_images=torch.randint(0, 256, (b, t, c, h, h, 3), generator=g, dtype=torch.uint8),
    )


def random_obs(cfg: PALMConfig, rng: np.random.Generator) -> tuple[dict, np.ndarray]:
    h = cfg.vision.image_size
    images = {cam: rng.integers(0, 256, (h, h, 3), dtype=np.uint8) for cam in cfg.cameras}
    return images, rng.random(7).astype(np.float32)


def micro_model_for_images(image_size: int = 128) -> dict:
    """`TrainConfig.model` overrides: the micro architecture at a dataset's image size (patch grid 8)."""
    cfg = micro_config(
        vision=VisionConfig(kind="tiny_vit", image_size=image_size, patch_size=image_size // 8, width=32, depth=1, heads=2),
        affordance=AffordanceConfig(queries_per_group=1, decoder_width=32, decoder_depth=1, decoder_heads=2, map_size=16, num_candidates=4, dynamic_latent=4),
    )
    return cfg.model_dump(by_alias=True, exclude={"preset"})


def micro_train_config(data, out, **overrides):
    """A `TrainConfig` of a few steps of the micro model on the dataset at `data` (128 px frames),
    checkpointing every 2 steps into `out`; `overrides` replace any field."""
    from palm.train.config import TrainConfig

    base = dict(data=str(data), out=str(out), model=micro_model_for_images(128), steps=4, batch_size=4,
                warmup_steps=1, save_every=2, workers=0, log_every=1)
    base.update(overrides)
    return TrainConfig.model_validate(base)
