import json

import pytest
import torch

from palm.config import TextConfig
from palm.model.text import CLIPTextEncoder, build_text_encoder


def _write_tiny_clip(root):
    """A randomly initialised CLIP text tower with a real (small) byte-level BPE vocab."""
    from transformers import CLIPTextConfig, CLIPTextModelWithProjection
    # byte-level BPE alphabet: printable bytes map to themselves, the rest to code points from 256 up
    printable = [b for b in range(256) if 33 <= b <= 126 or 161 <= b <= 172 or 174 <= b <= 255]
    others = [b for b in range(256) if b not in printable]
    chars = [chr(b) for b in printable] + [chr(256 + i) for i in range(len(others))]
    tokens = chars + [c + "</w>" for c in chars] + ["th", "the</w>", "<|startoftext|>", "<|endoftext|>"]
    root.mkdir()
    (root / "vocab.json").write_text(json.dumps({t: i for i, t in enumerate(tokens)}))
    (root / "merges.txt").write_text("#version: 0.2\nt h\nth e</w>\n")
    cfg = CLIPTextConfig(vocab_size=len(tokens), hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                         projection_dim=24, max_position_embeddings=77, bos_token_id=len(tokens) - 2, eos_token_id=len(tokens) - 1, pad_token_id=len(tokens) - 1)
    torch.manual_seed(0)
    model = CLIPTextModelWithProjection(cfg).eval()
    model.save_pretrained(root)
    return model


def test_clip_uses_projected_text_embeds_and_real_tokenizer(tmp_path):
    model = _write_tiny_clip(tmp_path / "clip")
    enc = build_text_encoder(TextConfig(kind="clip", dim=24, path=str(tmp_path / "clip")))
    assert isinstance(enc, CLIPTextEncoder)
    ids = enc.tokenizer(["put the grape"], return_tensors="pt")
    assert ids["input_ids"].shape[1] > 4  # a real tokenization, not 2 special tokens
    with torch.no_grad():
        expected = model(**ids).text_embeds[0]
    got = enc.embed("put the grape")
    assert got.shape == (24,)
    torch.testing.assert_close(got, expected, atol=1e-5, rtol=1e-5)
    assert enc.embed("put the grape") is got  # cached per string
    assert not torch.allclose(enc.embed("put the orange"), got)


def test_clip_without_vocab_files_is_refused(tmp_path):
    _write_tiny_clip(tmp_path / "clip")
    (tmp_path / "clip" / "merges.txt").unlink()
    with pytest.raises(FileNotFoundError, match="merges.txt"):
        build_text_encoder(TextConfig(kind="clip", dim=24, path=str(tmp_path / "clip")))


def test_clip_dim_mismatch_names_the_field(tmp_path):
    _write_tiny_clip(tmp_path / "clip")
    with pytest.raises(ValueError, match="text.dim"):
        build_text_encoder(TextConfig(kind="clip", dim=512, path=str(tmp_path / "clip")))


def test_minilm_is_real_and_offline():
    enc = build_text_encoder(TextConfig(kind="minilm", dim=384))
    a, b, c = enc.embed("pick up the grape"), enc.embed("grasp the grape"), enc.embed("the stock market fell")
    assert a.shape == (384,) and abs(float(a.norm()) - 1) < 1e-4
    assert float(a @ b) > float(a @ c)  # a pretrained encoder: paraphrases are closer
