"""What the server computes for an episode equals what training computes for the same recorded frames.

The policy adds one observation per Act and the client Acts every `history_stride` ticks; the
sampler builds windows `history_stride` steps apart with each step's own instruction. Both paths
must give the same window, hence the same actions for the same noise.
"""

import numpy as np
import pytest
import torch

from palm.config import ResamplerConfig, VisionConfig
from palm.model.diffusion import ChunkDiffusion, ddim_step
from palm.model.palm import PALM
from palm.model.text import HashTextEncoder
from palm.policy import PALMPolicy
from palm.testing import micro_config


def _recorded_episode(cfg, ticks: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    h = cfg.vision.image_size
    images = rng.integers(0, 256, (ticks, len(cfg.cameras), h, h, 3), dtype=np.uint8)
    states = rng.random((ticks, 7)).astype(np.float32)
    return images, states


CNN = VisionConfig(
    kind="cnn_keypoints", image_size=64, cnn_size=32, width=32, heads=2, frozen=False, cnn_channels=[8] * 4, keypoints=4
)


# the micro window; configs/fruit-tiny-h1.yaml's one step; configs/fruit-tiny-cnn.yaml's one step and keypoint CNN
@pytest.mark.parametrize("history,vision", [(None, None), (1, None), (1, CNN)])
def test_served_window_equals_the_training_window_across_a_subtask_switch(history, vision):
    torch.manual_seed(0)
    cfg = micro_config(
        history_stride=3,
        resampler=ResamplerConfig(width=32, depth=1, heads=2, num_latents=2, conditioned=True),
        **({"history": history} if history else {}),
        **({"vision": vision} if vision else {}),
    )
    model = PALM(cfg, with_heads=False).eval()
    text = HashTextEncoder(cfg.text.dim)
    policy = PALMPolicy(model, text)
    stride, H = cfg.history_stride, cfg.history
    images, states = _recorded_episode(cfg, ticks=28)
    instruction_at = lambda tick: "pick up the grape" if tick < 12 else "place it in the white bowl"  # noqa: E731
    ep = policy.new_episode(instruction_at(0), seed=5)
    for tick in range(0, 28, stride):  # the client's Acts
        if instruction_at(tick) != ep.instruction:
            policy.set_instruction(ep, instruction_at(tick))  # the server's tracker switched
        noise = policy._noise(ep)
        served = policy.step(ep, {c: images[tick, j] for j, c in enumerate(cfg.cameras)}, states[tick])
        # the training path: the sampler's window rule on the recorded frames
        steps = np.clip(tick - stride * np.arange(H - 1, -1, -1), 0, None)  # (H,)
        text_emb = torch.stack([text.embed(instruction_at(int(s))) for s in steps])[None]  # (1, H, Dt)
        with torch.no_grad():
            feats = model.vision_features(torch.from_numpy(images[steps]))[None]  # (1, H, C, 1+P, Dv)
            out = model.window(text_emb, torch.from_numpy(states[steps])[None], feats)
            trained = model.sample_chunk(out, noise[None])
        np.testing.assert_allclose(served.actions, trained["actions"][0].numpy(), atol=1e-5, err_msg=f"tick {tick}")
        np.testing.assert_allclose(served.progress, trained["progress"][0].numpy(), atol=1e-5, err_msg=f"tick {tick}")


def test_the_window_condition_reaches_the_conditioned_resampler():
    torch.manual_seed(0)
    cfg = micro_config(resampler=ResamplerConfig(width=32, depth=1, heads=2, num_latents=2, conditioned=True))
    model = PALM(cfg, with_heads=False).eval()
    feats = torch.randn(1, len(cfg.cameras), cfg.vision.num_patches + 1, cfg.vision.width)
    a = model.frame_tokens(feats, torch.zeros(1, cfg.backbone.width))
    b = model.frame_tokens(feats, torch.ones(1, cfg.backbone.width))
    assert not torch.allclose(a, b)


def test_sampling_starts_at_the_last_training_timestep():
    cfg = micro_config().dit
    d = ChunkDiffusion(cfg)
    ts = [int(t) for t in d.sampler.timesteps]
    assert ts[0] == cfg.train_timesteps - 1 and len(ts) == cfg.sampling_steps and ts == sorted(ts, reverse=True)


def test_ddim_step_is_the_schedulers_step():
    """ChunkDiffusion.sample steps with its own DDIM update: the same sample as diffusers' DDIMScheduler.step."""
    cfg = micro_config().dit
    d = ChunkDiffusion(cfg)
    assert [t for t, _, _ in d.schedule] == [int(t) for t in d.sampler.timesteps]
    torch.manual_seed(0)
    y, eps = torch.randn(4, 3, 8) * 2, torch.randn(4, 3, 8)
    for t, alpha, alpha_prev in d.schedule:
        expected = d.sampler.step(eps, t, y).prev_sample
        torch.testing.assert_close(ddim_step(y, eps, alpha, alpha_prev), expected, atol=1e-6, rtol=1e-5)
    ref = y
    for t in d.sampler.timesteps:  # the whole chain, against the scheduler's, with a noise model that depends on y
        ref = d.sampler.step(torch.tanh(ref), int(t), ref).prev_sample
    torch.testing.assert_close(d.sample(y, lambda x, t: torch.tanh(x)), ref, atol=1e-5, rtol=1e-5)
