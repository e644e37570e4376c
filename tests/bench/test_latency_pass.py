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
