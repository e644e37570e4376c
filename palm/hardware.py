"""What the device under the model can do, asked once where a precision is chosen."""

from __future__ import annotations

from pathlib import Path


def native_bf16(device: str) -> bool:
    """Whether `device` ("cpu", "cuda", "cuda:N") computes bf16 matmuls natively.

    A CPU without AMX or AVX-512 BF16 emulates bf16: on an AVX2 EPYC a bf16 matmul ran at about
    1 GFLOP/s against 37-80 for fp32, so bf16 there is much slower, not faster."""
    import torch

    if device.startswith("cuda"):
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())  # oneDNN's own check: AVX-512 BF16 or AMX
    except (AttributeError, RuntimeError):
        flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").is_file() else ""
        return "avx512_bf16" in flags or "amx_bf16" in flags
