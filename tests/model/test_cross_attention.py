"""CrossAttention's query-side order (few queries, long context) is the same function as the
key/value order, values and gradients alike."""

import torch

from palm.model.layers import CrossAttention


def test_query_side_equals_keys_and_values():
    torch.manual_seed(0)
    attn = CrossAttention(32, 4, kv_width=24).double()  # float64: the two orders agree to rounding
    key_bias = torch.randn_like(attn.kv.bias)  # a key bias too: it must cancel in the softmax
    with torch.no_grad():
        attn.kv.bias.copy_(key_bias)
    x = torch.randn(5, 3, 32, dtype=torch.float64, requires_grad=True)
    context = torch.randn(5, 40, 24, dtype=torch.float64, requires_grad=True)
    assert attn.query_side(3, 40) and not attn.query_side(40, 3)
    fast = attn(x, context)
    attn.query_side = lambda n, m: False  # the key/value order on the same weights
    slow = attn(x, context)
    torch.testing.assert_close(fast, slow, rtol=1e-10, atol=1e-12)
    wrt = [x, context, attn.q.weight, attn.kv.weight, attn.proj.weight]
    fast_grads = torch.autograd.grad(fast.square().sum(), wrt)
    slow_grads = torch.autograd.grad(slow.square().sum(), wrt)
    for a, b in zip(fast_grads, slow_grads):
        torch.testing.assert_close(a, b, rtol=1e-9, atol=1e-12)
