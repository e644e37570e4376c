import pytest
import torch

from palm.config import VisionConfig
from palm.model.vision import ViTEncoder, load_mae_into, mae_encoder_keys


def _official_like_state(depth=2, width=32, grid=4, patch=8):
    """A synthetic state dict with the official MAE encoder key names and shapes."""
    enc = ViTEncoder(VisionConfig(kind="mae_vit", image_size=grid * patch, patch_size=patch, width=width, depth=depth, heads=2))
    return {k: torch.randn_like(v) for k, v in enc.state_dict().items()}, enc


def test_key_set_matches_the_official_names():
    keys = mae_encoder_keys(12)
    assert len(keys) == 4 + 2 + 12 * 12
    assert {"cls_token", "pos_embed", "patch_embed.proj.weight", "blocks.11.attn.qkv.bias", "norm.weight"} <= keys


def test_loader_accepts_exact_keys(tmp_path):
    state, enc = _official_like_state()
    torch.save({"model": state}, tmp_path / "mae.pth")
    load_mae_into(enc, tmp_path / "mae.pth")
    assert torch.equal(enc.blocks[1].mlp.fc2.weight, state["blocks.1.mlp.fc2.weight"])


@pytest.mark.parametrize("change", ["missing", "extra"])
def test_loader_refuses_missing_or_extra_keys(tmp_path, change):
    state, enc = _official_like_state()
    if change == "missing":
        del state["blocks.0.attn.qkv.weight"]
    else:
        state["decoder_embed.weight"] = torch.zeros(1)
    torch.save({"model": state}, tmp_path / "mae.pth")
    with pytest.raises(ValueError, match=change):
        load_mae_into(enc, tmp_path / "mae.pth")


def test_loader_refuses_a_file_without_model_key(tmp_path):
    state, enc = _official_like_state()
    torch.save(state, tmp_path / "bare.pth")
    with pytest.raises(ValueError, match="key 'model'"):
        load_mae_into(enc, tmp_path / "bare.pth")
