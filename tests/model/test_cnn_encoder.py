"""The keypoint CNN (`vision.kind: cnn_keypoints`): its downsampling, shifts, keypoints and token shape."""

import pytest
import torch

from palm.config import VisionConfig
from palm.model.cnn_encoder import KeypointCNN, area_downsample, random_lighting, random_shift, spatial_softmax
from palm.model.palm import PALM
from palm.testing import micro_config, random_batch


def _cnn_config(**kw) -> VisionConfig:
    base = dict(
        kind="cnn_keypoints",
        image_size=64,
        cnn_size=32,
        width=32,
        heads=2,
        frozen=False,
        cnn_channels=[8, 8, 8, 8],
        keypoints=4,
    )
    return VisionConfig(**{**base, **kw})


def test_area_downsample_is_the_rounded_block_mean():
    images = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    small = area_downsample(images, 32)
    assert small.shape == (2, 32, 32, 3) and small.dtype == torch.uint8
    block = images[1, 2:4, 6:8, 0].float().mean()  # output pixel (1, 3)
    assert small[1, 1, 3, 0] == torch.round(block)
    assert area_downsample(small, 32) is small  # already at size
    with pytest.raises(ValueError, match="multiple of vision.cnn_size 32"):
        area_downsample(torch.zeros(1, 48, 48, 3, dtype=torch.uint8), 32)


def test_random_lighting_scales_each_channel_within_the_range_and_clips():
    torch.manual_seed(0)
    x = torch.full((400, 3, 4, 4), 0.7)
    relit = random_lighting(x, 1.0, (0.25, 1.8), 0.45)
    factor = relit[:, :, 0, 0] / 0.7  # (n, 3): one gain per image and channel, the same over the image
    assert torch.equal(relit, relit[:, :, :1, :1].expand_as(relit))
    assert factor.min() >= 0.25 * 0.45 - 1e-6 and factor.max() <= 1 / 0.7 + 1e-6  # 1: the clip
    assert (relit == 1.0).any() and (factor < 0.25).any()  # bright ones clipped, dim and tinted ones darker
    assert not torch.equal(factor[:, 0], factor[:, 1])  # each channel its own tint
    assert torch.equal(random_lighting(x, 0.0, (0.25, 1.8), 0.45), x)
    some = random_lighting(x, 0.5, (0.25, 1.8), 0.45)
    untouched = (some == 0.7).flatten(1).all(1).float().mean()
    assert 0.35 < untouched < 0.65


def test_random_lighting_applies_in_training_only():
    cnn = KeypointCNN(_cnn_config(random_lighting=1.0, random_shift=0))
    images = torch.randint(0, 256, (2, 64, 64, 3), dtype=torch.uint8)
    cnn.eval()
    assert torch.equal(cnn.preprocess(images), cnn.preprocess(images))
    cnn.train()
    assert not torch.equal(cnn.preprocess(images), cnn.preprocess(images))
    with pytest.raises(ValueError, match="random_lighting"):
        _cnn_config(random_lighting=1.5)


def test_random_shift_moves_each_image_by_whole_pixels_within_the_pad():
    torch.manual_seed(0)
    x = torch.arange(16 * 16, dtype=torch.float32).view(1, 1, 16, 16).repeat(8, 1, 1, 1)
    shifted = random_shift(x, 2)
    assert shifted.shape == x.shape
    centre = shifted[:, 0, 8, 8]  # the original value under the centre pixel: (8 + dy) * 16 + (8 + dx)
    dy, dx = torch.div(centre, 16, rounding_mode="floor") - 8, centre % 16 - 8
    assert dy.abs().max() <= 2 and dx.abs().max() <= 2 and len(set(zip(dy.tolist(), dx.tolist()))) > 1
    interior = shifted[:, 0, 4:12, 4:12] - x[:, 0, 4:12, 4:12]
    assert torch.equal(interior, (dy * 16 + dx)[:, None, None].expand_as(interior))  # a pure translation


def test_spatial_softmax_finds_a_hand_made_peak():
    maps = torch.full((1, 2, 8, 8), -10.0)
    maps[0, 0, 0, 7] = 10.0  # top right: x = 1, y = -1
    maps[0, 1, 7, 0] = 10.0  # bottom left: x = -1, y = 1
    points = spatial_softmax(maps, torch.tensor(1.0))
    torch.testing.assert_close(points, torch.tensor([[[1.0, -1.0], [-1.0, 1.0]]]), atol=1e-3, rtol=0)


def test_tokens_have_the_vit_shape_and_only_training_shifts():
    cfg = _cnn_config()
    enc = KeypointCNN(cfg)
    images = torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8)
    enc.eval()
    a, b = enc(images), enc(images)
    assert a.shape == (3, 1 + cfg.grid**2, cfg.width) and cfg.grid == 4 and torch.equal(a, b)
    enc.train()
    assert not torch.equal(enc(images), enc(images))  # a new shift per call
    moved = images.roll(8, dims=2)  # the scene moved right: the keypoint token (CLS slot) follows
    enc.eval()
    assert not torch.allclose(enc(images)[:, 0], enc(moved)[:, 0])


def test_the_config_refuses_a_frozen_or_misfit_cnn():
    with pytest.raises(ValueError, match="vision.frozen"):
        _cnn_config(frozen=True)
    with pytest.raises(ValueError, match="vision.cnn_size"):
        _cnn_config(cnn_size=36)
    with pytest.raises(ValueError, match="vision.cnn_channels"):
        _cnn_config(cnn_channels=[8, 8])


def test_palm_trains_the_cnn_end_to_end_and_not_through_the_global_target():
    torch.manual_seed(0)
    cfg = micro_config(vision=_cnn_config(image_size=32, cnn_size=32))
    model = PALM(cfg, with_heads=True).train()
    assert any(p is model.vision.patch_proj.weight for p in model.trainable_parameters())
    calls = []  # per encoder call: does its output carry a gradient?
    model.vision.register_forward_hook(lambda mod, inp, out: calls.append(out.requires_grad))
    loss, info = model.loss(random_batch(cfg))
    loss.backward()
    assert "global" in info and model.vision.keypoint_maps.weight.grad.abs().sum() > 0
    # the online frames train the encoder; the frames at t+n (the Global head's object-feature target) do not
    assert calls == [True, False]
