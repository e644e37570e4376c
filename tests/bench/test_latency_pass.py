"""The latency pass changes speed, never results: bf16 weights stored once give autocast's very bits."""

import numpy as np
import torch

from palm.policy import PALMPolicy
from palm_client.bench.openpi_peer import observation


def test_bf16_weights_cast_once_match_autocast_bits():
    torch.set_num_threads(1)
    base = PALMPolicy.random_init("tiny", dtype="fp32", seed=3)
    fast = PALMPolicy(base.model, base.text_encoder, dtype="bf16")
    before = PALMPolicy(base.model, base.text_encoder, dtype="fp32")
    before.dtype = "bf16"  # autocast over the fp32 weights: what bf16 did before the pass
    assert all(p.dtype == torch.float32 for p in base.model.parameters()), "the shared fp32 model must stay fp32"
    linear = next(m for m in fast.model.modules() if isinstance(m, torch.nn.Linear))
    assert linear.weight.dtype == torch.bfloat16
    size = base.spec.cameras[0][1]
    obs = [observation(["base", "wrist"], size, k, "x") for k in range(2)]
    out = {}
    for name, pol in (("fast", fast), ("before", before)):
        eps = [pol.new_episode(f"put fruit {k}", k) for k in range(2)]
        for _ in range(3):
            res = pol.step_batch(eps, [o["images"] for o in obs], [o["state"] for o in obs])
        out[name] = res
    for a, b in zip(out["fast"], out["before"]):
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.progress, b.progress)
        np.testing.assert_array_equal(a.stage_probs, b.stage_probs)
        assert a.stage == b.stage
    # and bf16 really is a different computation from fp32 (the test could fail)
    eps = [base.new_episode(f"put fruit {k}", k) for k in range(2)]
    for _ in range(3):
        ref = base.step_batch(eps, [o["images"] for o in obs], [o["state"] for o in obs])
    # (random weights saturate the actions at +-1; the stage probabilities are not saturated)
    assert not np.array_equal(ref[0].stage_probs, out["fast"][0].stage_probs)


def test_dit_modulations_precomputed_for_all_steps_match_per_step():
    """sample_chunk reads each adaLN weight once per chunk; the per-step path gives the same sample."""
    from palm.model.layers import timestep_embedding
    from palm.model.palm import PALM
    from palm.testing import micro_config

    torch.manual_seed(0)
    m = PALM(micro_config(), with_heads=False).eval()
    for p in m.dit.parameters():  # adaLN-Zero starts every modulation at zero: give them values
        p.data.normal_(0, 0.2)
    b, d = 3, m.cfg.backbone.width
    aff = torch.randn(b, 4 * m.cfg.affordance.queries_per_group, d)
    act = torch.randn(b, m.cfg.chunk, d)
    noise = torch.randn(b, m.cfg.chunk, m.y_dim)
    with torch.inference_mode():
        cond, tokens = m.dit_condition(act, m.stage_logits(aff))
        per_step = m.diffusion.sample(noise, lambda y, t: m.dit(y, t, cond, tokens))
        steps = [int(t) for t in m.diffusion.sampler.timesteps]
        mods = m.dit.modulations(cond, steps)
        # each step's modulations are that timestep's, in the sampler's order
        t = torch.full((b,), steps[-1])
        np.testing.assert_allclose(mods[-1][0], m.dit.blocks[0].adaLN(cond + m.dit.t_mlp(
            timestep_embedding(t, m.dit.width))),
            atol=1e-6)
        it = iter(mods)
        cached = m.diffusion.sample(noise, lambda y, t: m.dit(y, t, cond, tokens, next(it)))
    assert not torch.allclose(per_step, noise, atol=1e-3)  # the sampler did move the sample
    torch.testing.assert_close(cached, per_step, atol=1e-5, rtol=1e-5)


def test_bf16_on_a_device_without_native_bf16_is_warned(caplog):
    """bf16 is emulated (much slower than fp32) on CPUs without AMX or AVX-512 BF16: the policy says so."""
    import logging

    from palm.hardware import native_bf16
    from palm.policy import PALMPolicy

    with caplog.at_level(logging.WARNING, logger="palm.policy"):
        PALMPolicy.random_init("tiny", device="cpu", dtype="bf16", seed=0)
        bf16_warned = "event=slow_dtype" in caplog.text
        caplog.clear()
        PALMPolicy.random_init("tiny", device="cpu", dtype="fp32", seed=0)
    assert bf16_warned == (not native_bf16("cpu"))
    assert "event=slow_dtype" not in caplog.text


def test_native_bf16_follows_the_cpu_flags_not_onednn_emulation(monkeypatch):
    """AVX-512 without AVX512_BF16 or AMX: oneDNN runs bf16 (emulated, 4x slower than fp32 on such a
    Xeon), so the flags decide; without /proc/cpuinfo, oneDNN's check."""
    import palm.hardware as hardware

    monkeypatch.setattr(hardware, "cpu_flags", lambda: {"avx2", "avx512f", "avx512bw", "avx512_vnni"})
    assert hardware.native_bf16("cpu") is False
    monkeypatch.setattr(hardware, "cpu_flags", lambda: {"avx512f", "avx512_bf16"})
    assert hardware.native_bf16("cpu") is True
    monkeypatch.setattr(hardware, "cpu_flags", lambda: {"avx2", "amx_bf16", "amx_tile"})
    assert hardware.native_bf16("cpu") is True
    monkeypatch.setattr(hardware, "cpu_flags", lambda: set())
    assert hardware.native_bf16("cpu") is bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def test_native_int8_dot_follows_the_cpu_flags(monkeypatch):
    """VNNI (AVX-512 or AVX) or AMX multiplies int8 into int32; AVX2 alone sums pairs in int16, so
    the onnx-int8 encoder quantizes to 7 bits there (tests/bench/test_fast_paths.py holds its budget)."""
    import palm.hardware as hardware

    for flags, native in [
        ({"avx2", "fma"}, False),
        ({"avx2", "avx512f", "avx512bw"}, False),
        ({"avx512f", "avx512_vnni"}, True),
        ({"avx2", "avx_vnni"}, True),
        ({"amx_int8", "amx_tile"}, True),
        (set(), False),
    ]:
        monkeypatch.setattr(hardware, "cpu_flags", lambda flags=flags: flags)
        assert hardware.native_int8_dot() is native, flags
