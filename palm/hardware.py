"""What the device under the model can do, asked once where a precision is chosen."""

from __future__ import annotations

from pathlib import Path


def native_bf16(device: str) -> bool:
    """Whether `device` ("cpu", "cuda", "cuda:N") computes bf16 matmuls natively.

    A CPU without AMX or AVX-512 BF16 emulates bf16: on an AVX2 EPYC a bf16 matmul ran at about
    1 GFLOP/s against 37-80 for fp32, and on an AVX-512 Xeon without those (oneDNN says yes there:
    it emulates bf16 with AVX-512BW) at 14-63 against 65-308, so bf16 there is slower, not faster.
    The CPU's own flags decide where the kernel lists them (Linux); elsewhere oneDNN's check."""
    import torch

    if device.startswith("cuda"):
        return torch.cuda.is_available() and torch.cuda.is_bf16_supported()
    flags = cpu_flags()
    if flags:
        return bool({"avx512_bf16", "amx_bf16"} & flags)
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def cpu_flags() -> set[str]:
    """The CPU's feature flags from /proc/cpuinfo (Linux; empty elsewhere)."""
    info = Path("/proc/cpuinfo")
    if not info.is_file():
        return set()
    for line in info.read_text().splitlines():
        if line.startswith("flags"):
            return set(line.partition(":")[2].split())
    return set()


def native_int8_dot() -> bool:
    """Whether the CPU multiplies int8 by int8 into int32 in one instruction (AVX-512 VNNI, AVX-VNNI
    or AMX). Without it ONNX Runtime's u8 x s8 kernel adds pairs of products in int16, which saturates
    on 8-bit weights: on an AVX2 EPYC the int8 tiny ViT's features moved 0.081 from fp32 with 8-bit
    weights and 0.029 with 7-bit ones, where an AVX-512 VNNI Xeon stays under 0.05 with 8-bit ones.
    Unknown flags (not Linux) count as no."""
    return bool({"avx512_vnni", "avx_vnni", "amx_int8"} & cpu_flags())
