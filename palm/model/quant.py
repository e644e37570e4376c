"""int8 serving precisions: the backbone's and the DiT's Linear layers with int8 weights.

At batch 1 both are bound by reading their weights (the DiT's ten sampling steps read its block
weights ten times), so int8 weights move a quarter of the bytes of fp32 ones. Two kernels:

- `int8` (`Int8WeightOnlyLinear`): weight-only. int8 weights with one fp32 scale per output
  channel; activations stay fp32, the matmul is fp32 on the int8 weights converted in the call and
  the scale is applied to the output (x @ (s * W)^T == (x @ W^T) * s). Works on every device and
  dtype. On an AVX2 CPU there is no fused int8-weight kernel in torch 2.13 (torch's
  `_weight_int8pack_mm` and torchao's `Int8WeightOnlyConfig` are 1.4-50x slower than fp32 there),
  so the int8 -> fp32 conversion in the call decides: measured on an AVX2 CPU (README), the paper
  DiT's sampling got 1.5x faster, the tiny preset's nothing (its weights fit the caches anyway).
- `int8-dynamic` (`dynamic_int8_linears`): torch's fbgemm dynamic-quantized Linear. int8 weights
  per output channel, each call quantizes its activations to int8 (one scale per tensor) and
  multiplies in int8 with int32 accumulation (AVX2 kernels). CPU only; about 2x faster than fp32
  per Linear on this AVX2 CPU, at a larger error (the activations are rounded too).

The frozen ViT, the resampler, the projections and the heads keep their precision: only
`model.backbone` and `model.dit` are converted. `weight_bytes_per_act` counts what one step reads.
"""

from __future__ import annotations

import copy
import warnings

import torch
import torch.nn.functional as F
from torch import nn

INT8_DTYPES = ("int8", "int8-dynamic")
QUANTIZED_PARTS = ("backbone", "dit")  # the weight-bandwidth-bound parts of one step


class Int8WeightOnlyLinear(nn.Module):
    """A Linear whose weight is int8 with one scale per output channel (symmetric, max-abs / 127)."""

    def __init__(self, linear: nn.Linear):
        super().__init__()
        w = linear.weight.detach().float()  # (out, in)
        scale = w.abs().amax(dim=1).clamp_min(1e-12) / 127.0  # (out,)
        self.in_features, self.out_features = linear.in_features, linear.out_features
        self.register_buffer("qweight", torch.round(w / scale[:, None]).clamp(-127, 127).to(torch.int8))
        self.register_buffer("scale", scale)
        self.register_buffer("bias", None if linear.bias is None else linear.bias.detach().float().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.linear(x, self.qweight.to(x.dtype)) * self.scale.to(x.dtype)  # (..., out)
        return y if self.bias is None else y + self.bias.to(x.dtype)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, weight=int8 per-channel"


def _replace_linears(module: nn.Module, make) -> int:
    count = 0
    for name, child in module.named_children():
        if isinstance(child, nn.Linear):
            setattr(module, name, make(child))
            count += 1
        else:
            count += _replace_linears(child, make)
    return count


def dynamic_int8_linears(module: nn.Module) -> nn.Module:
    """`module` with every Linear swapped for fbgemm's dynamic-quantized Linear (per-channel weights)."""
    if "fbgemm" not in torch.backends.quantized.supported_engines:
        raise ValueError("dtype: int8-dynamic needs torch's fbgemm engine (an x86 CPU build of torch); use int8")
    torch.backends.quantized.engine = "fbgemm"
    from torch.ao.nn.quantized.dynamic import Linear as DynamicLinear
    from torch.ao.quantization import per_channel_dynamic_qconfig

    def make(linear: nn.Linear) -> nn.Module:
        linear.qconfig = per_channel_dynamic_qconfig
        return DynamicLinear.from_float(linear)

    with warnings.catch_warnings():  # torch.ao.quantization's deprecation notice: the kernels are still torch's own
        warnings.simplefilter("ignore")
        _replace_linears(module, make)
    return module


def quantize_model(model: nn.Module, dtype: str) -> nn.Module:
    """A copy of the PALM `model` whose backbone and DiT Linears use the int8 precision `dtype`."""
    if dtype not in INT8_DTYPES:
        raise ValueError(f"dtype: expected one of {list(INT8_DTYPES)}, got {dtype!r}")
    model = copy.deepcopy(model)
    for part in QUANTIZED_PARTS:
        sub = getattr(model, part)
        if dtype == "int8":
            _replace_linears(sub, Int8WeightOnlyLinear)
        else:
            dynamic_int8_linears(sub)
    return model


# ------------------------------------------------------------------------------------------
# bytes of weights one step reads
# ------------------------------------------------------------------------------------------


def _weight_bytes(module: nn.Module) -> int:
    """Bytes of the weights (and biases) a call of this module reads itself, its children's left out."""
    if isinstance(module, Int8WeightOnlyLinear):
        return (
            module.qweight.numel() + 4 * module.scale.numel() + (0 if module.bias is None else 4 * module.bias.numel())
        )
    if type(module).__name__ == "Linear" and hasattr(module, "_packed_params"):  # fbgemm dynamic Linear
        w, b = module._packed_params._weight_bias()
        return w.numel() + 4 * w.shape[0] + (0 if b is None else 4 * b.numel())  # int8 + per-channel scales
    return sum(p.numel() * p.element_size() for p in module.parameters(recurse=False))


def weight_bytes_per_act(step, model: nn.Module) -> dict[str, int]:
    """Run `step()` once and count, per top-level part of `model`, the bytes of weights its modules
    read (each call of a module reads its weights again: the DiT's blocks ten times per chunk)."""
    totals: dict[str, int] = {}
    hooks = []
    for part, sub in model.named_children():
        for module in sub.modules():  # each module counts its own weights (not its children's)
            if _weight_bytes(module):

                def hook(_m, _inp, _out, part=part, n=_weight_bytes(module)):
                    totals[part] = totals.get(part, 0) + n

                hooks.append(module.register_forward_hook(hook))
    try:
        step()
    finally:
        for h in hooks:
            h.remove()
    return totals
