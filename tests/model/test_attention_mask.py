import torch

from palm.model.backbone import GROUPS, StepLayout, structured_attention_mask

LAYOUT = StepLayout(context=5, per_group=2, action=3)
STEPS = 4


def kind_and_step():
    n = LAYOUT.per_step
    kinds = []
    for i in range(n):
        if i < LAYOUT.context:
            kinds.append("ctx")
        elif i >= LAYOUT.action_slice.start:
            kinds.append("act")
        else:
            kinds.append(GROUPS[(i - LAYOUT.context) // LAYOUT.per_group])
    return [k for _ in range(STEPS) for k in kinds], [t for t in range(STEPS) for _ in range(n)]


def test_mask_rules_token_by_token():
    mask = structured_attention_mask(STEPS, LAYOUT)
    kinds, steps = kind_and_step()
    assert mask.shape == (STEPS * LAYOUT.per_step,) * 2 and mask.dtype == torch.bool
    for r, (rk, rt) in enumerate(zip(kinds, steps)):
        for c, (ck, ct) in enumerate(zip(kinds, steps)):
            if rk == "ctx":
                expected = ck == "ctx" and ct <= rt
            elif rk in GROUPS:
                expected = (ck == "ctx" and ct <= rt) or (ck == rk and ct == rt)
            else:  # action-progress query
                expected = (ck == "ctx" and ct <= rt) or (ck != "ctx" and ct == rt)
            assert bool(mask[r, c]) == expected, (r, c, rk, rt, ck, ct)


def test_no_context_row_sees_a_query_and_groups_are_isolated():
    mask = structured_attention_mask(STEPS, LAYOUT)
    kinds, _ = kind_and_step()
    ctx_rows = [i for i, k in enumerate(kinds) if k == "ctx"]
    query_cols = [i for i, k in enumerate(kinds) if k != "ctx"]
    assert not mask[ctx_rows][:, query_cols].any()
    for g in GROUPS:
        rows = [i for i, k in enumerate(kinds) if k == g]
        others = [i for i, k in enumerate(kinds) if k not in ("ctx", g)]
        assert not mask[rows][:, others].any()


def test_no_row_fully_masked_and_sdpa_is_finite():
    mask = structured_attention_mask(STEPS, LAYOUT)
    assert mask.any(dim=1).all()
    q = torch.randn(1, 1, mask.shape[0], 8)
    out = torch.nn.functional.scaled_dot_product_attention(q, q, q, attn_mask=mask)
    assert torch.isfinite(out).all()


def test_future_steps_do_not_leak():
    """Perturbing step 3 tokens changes no output of steps 0..2."""
    from palm.config import BackboneConfig
    from palm.model.backbone import Backbone

    torch.manual_seed(0)
    bb = Backbone(BackboneConfig(width=16, depth=2, heads=2)).eval()
    mask = structured_attention_mask(STEPS, LAYOUT)
    x = torch.randn(1, STEPS * LAYOUT.per_step, 16)
    y = x.clone()
    y[:, 3 * LAYOUT.per_step :] += 1.0
    n = 3 * LAYOUT.per_step
    assert torch.allclose(bb(x, mask)[:, :n], bb(y, mask)[:, :n], atol=1e-6)
