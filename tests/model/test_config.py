import pytest
from pydantic import ValidationError

from palm.config import BackboneConfig, PALMConfig, VisionConfig, preset


def test_presets_have_the_paper_sizes():
    p = preset("paper")
    assert (p.vision.width, p.vision.depth, p.vision.heads, p.vision.image_size, p.vision.num_patches) == (768, 12, 12, 224, 196)
    assert (p.resampler.width, p.resampler.depth, p.resampler.heads) == (768, 3, 8)
    assert (p.backbone.width, p.backbone.depth, p.backbone.heads) == (384, 24, 12)
    assert (p.affordance.decoder_width, p.affordance.decoder_depth, p.affordance.decoder_heads) == (384, 2, 16)
    assert (p.dit.width, p.dit.depth, p.dit.heads, p.dit.sampling_steps, p.chunk, p.history) == (384, 12, 12, 10, 3, 7)
    assert p.vision.frozen and p.cameras == ["base", "wrist"]
    t = preset("tiny")
    assert t.vision.image_size == 128 and t.text.kind == "minilm"


def test_unknown_preset_names_the_choices():
    with pytest.raises(ValueError, match=r"preset: unknown preset 'huge'.*paper.*tiny"):
        preset("huge")


def test_negative_size_names_the_field():
    with pytest.raises(ValidationError, match="width"):
        BackboneConfig(width=-4)


def test_heads_must_divide_width():
    with pytest.raises(ValidationError, match="backbone: width 384 is not divisible by heads 7"):
        BackboneConfig(width=384, heads=7)


def test_image_size_must_fit_patches():
    with pytest.raises(ValidationError, match="vision.image_size"):
        VisionConfig(image_size=100, patch_size=16)


def test_unknown_field_is_refused():
    with pytest.raises(ValidationError, match="histroy"):
        PALMConfig(histroy=7)


def test_duplicate_cameras_refused():
    with pytest.raises(ValidationError, match="cameras"):
        PALMConfig(cameras=["base", "base"])


def test_lighting_gain_range_must_be_ordered():
    VisionConfig(kind="cnn_keypoints", frozen=False, image_size=128, lighting_gain=(0.5, 0.5))  # one gain: allowed
    with pytest.raises(ValidationError, match=r"vision.lighting_gain: expected \[low, high\] with low <= high, got \[1.5, 0.5\]"):
        VisionConfig(kind="cnn_keypoints", frozen=False, image_size=128, lighting_gain=(1.5, 0.5))
