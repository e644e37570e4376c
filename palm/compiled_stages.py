"""Stages of the policy step compiled ahead of time (AOTInductor) and cached on disk (palm-serve --compile).

At the tiny model's widths a step costs more in per-op overhead than in arithmetic (the tiny DiT:
about 100 ops on 3 tokens per call, ten calls per Act, its matmuls 36 us each in oneDNN at M = 3).
`torch.export` captures a stage on the arguments a real Act passes it, with the batch dynamic (one
graph for every batch size, draws included); AOTInductor compiles it with frozen weights into a
package (a shared library) that runs with no Python between the ops. Two stages pay for it:

- "sampling", one denoising step of the DiT (`DenoiseStep`), with max-autotune, so on the CPU
  inductor's own C++ GEMM kernels take the small matmuls;
- "encode", the image encoder and the resampler of each new frame (`FrameEncoder`), without
  max-autotune: torch 2.13's C++ GEMM template gave the conditioned resampler wrong outputs (max
  difference 4.3 against eager; 3e-6 without it, the same kernels otherwise; likely pytorch#149475,
  a Linear whose input is also its residual, which torch 2.13 still has). Only for the
  keypoint CNN (5.2 -> 3.1 ms at batch 1): the paper's ViT-B/16 is bound by its matmuls, and
  compiled it got slower (486 -> 662 ms for two frames, a 448 MB package), so ViTs stay eager.
The backbone does not (3.0 against 3.1 ms eager at batch 1, slower at batch 8), so it stays eager.

A package is written to a private cache folder (`palm.artifact_cache`), named by a hash of
everything its code depends on: the stage's weights and the source of its modules, the precision,
the device (the CPU's vector ISA and feature flags, or the GPU's name), the torch threads (compiled into the
kernels) and the torch version. The first start compiles (about a minute per stage on 2 cores);
every later start with the same key loads the file in a second or two.

    step = compiled_stage("sampling", DenoiseStep(model.dit, "fp32", cpu), example, "fp32", cpu)
    eps = step(y, tokens, mods)   # as DiT.forward(y, t, cond, tokens, mods) with mods given
"""

from __future__ import annotations

import hashlib
import inspect
import logging
import time
from contextlib import nullcontext
from pathlib import Path

import torch

from palm.artifact_cache import default_cache_dir, hash_weights, load_or_build, private_dir, publish, temporary_path
from palm.hardware import cpu_flags

log = logging.getLogger("palm.compiled_stages")

FORMAT = "palm-stage-aoti-1"  # bump when what a package holds changes meaning
MAX_BATCH = 65536  # the exported batch dimension's bound (windows x draws, or frames)
STAGES = ("sampling", "encode")


class _Stage(torch.nn.Module):
    """A stage in the served precision: bf16 runs under autocast inside the graph."""

    def __init__(self, dtype: str, device: torch.device):
        super().__init__()
        self.bf16 = dtype == "bf16"
        self.device_type = device.type

    def _autocast(self):
        return torch.autocast(device_type=self.device_type, dtype=torch.bfloat16) if self.bf16 else nullcontext()


class DenoiseStep(_Stage):
    """One denoising step of the sampler with its modulations precomputed (`DiT.modulations`):
    (y, tokens, mods) -> epsilon."""

    def __init__(self, dit: torch.nn.Module, dtype: str, device: torch.device):
        super().__init__(dtype, device)
        self.dit = dit

    def forward(self, y: torch.Tensor, tokens: torch.Tensor, mods: list[torch.Tensor]) -> torch.Tensor:
        with self._autocast():
            return self.dit(y, None, None, tokens, mods)


class FrameEncoder(_Stage):
    """Each new frame's context tokens: uint8 images (n, C, H, W, 3) and the step's condition (n, D)
    -> (n, Nf, D), as `PALM.frame_tokens(PALM.vision_features(images), cond)`."""

    def __init__(self, model: torch.nn.Module, dtype: str, device: torch.device):
        super().__init__(dtype, device)
        self.model = model

    def forward(self, images: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        with self._autocast():
            return self.model.frame_tokens(self.model.vision_features(images), cond)


COMPILED_ENCODERS = ("cnn_keypoints",)  # vision.kind values whose frame encoder is compiled (module docstring)


def encoder_stage_pays(vision_kind: str, encoder_runtime: str) -> bool:
    """Whether the frame encoder is compiled: a keypoint CNN run by torch (an ONNX runtime has its own)."""
    return vision_kind in COMPILED_ENCODERS and encoder_runtime == "torch"


def inductor_settings(stage: str, device: torch.device) -> dict:
    """AOTInductor's settings: frozen weights always; for sampling, max-autotune (on the CPU it picks,
    per matmul, inductor's C++ GEMM or ATen's oneDNN)."""
    settings: dict = {"freezing": True}
    if stage == "sampling":
        settings["max_autotune"] = True
        if device.type == "cpu":
            settings["max_autotune_gemm_backends"] = "CPP,ATEN"
    return settings


def device_signature(device: torch.device) -> str:
    """What the compiled code is built for: the GPU's name, or the CPU's vector ISA, its feature flags
    (inductor compiles with -march=native: a package from another CPU model could hold instructions this
    one lacks) and the torch threads."""
    if device.type == "cuda":
        return f"cuda {torch.cuda.get_device_name(device)} {torch.version.cuda}"
    flags = hashlib.sha256(" ".join(sorted(cpu_flags())).encode()).hexdigest()[:12]
    return f"{device.type} {torch.backends.cpu.get_cpu_capability()} flags {flags} threads {torch.get_num_threads()}"


def stage_key(stage: str, module: torch.nn.Module, example: tuple, dtype: str, device: torch.device) -> str:
    """A hash of what the compiled stage depends on (module docstring); the example's shapes past the
    batch and its dtypes too."""
    h = hashlib.sha256()
    sources = sorted({inspect.getfile(type(m)) for m in module.modules()} | {__file__})
    for path in sources:
        h.update(Path(path).read_bytes())
    h.update(f"{FORMAT} {stage} torch {torch.__version__} {dtype} {device_signature(device)}".encode())
    h.update(repr(sorted(inductor_settings(stage, device).items())).encode())
    hash_weights(h, module)
    for t in torch.utils._pytree.tree_leaves(example):
        h.update(f"{t.dtype} {tuple(t.shape[1:])}".encode())
    return h.hexdigest()[:24]


def export_stage(module: torch.nn.Module, example: tuple) -> torch.export.ExportedProgram:
    """`module` captured on `example`, the first dimension of every tensor in it one dynamic batch
    (1 to MAX_BATCH; the example's own batch must be 2 or more: export specializes a size of 1)."""
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    shapes = torch.utils._pytree.tree_map(lambda t: {0: batch} if isinstance(t, torch.Tensor) else None, example)
    return torch.export.export(module, example, dynamic_shapes=shapes)


def require_cpp_compiler() -> None:
    """Refuse to compile, naming the option, where inductor finds no C++ compiler (g++ on PATH, or $CXX):
    the packages are C++ built at the first start (later starts only load them)."""
    from torch._inductor.cpp_builder import get_cpp_compiler
    from torch._inductor.exc import InvalidCxxCompiler

    try:
        get_cpp_compiler()
    except InvalidCxxCompiler:
        raise ValueError(
            "compile: needs a C++ compiler to build the compiled stages and found none (g++ on PATH, or $CXX): "
            "install one (Debian/Ubuntu: apt-get install g++; the Docker images: --build-arg WITH_COMPILER=1) "
            "or serve without --compile"
        ) from None


class CompiledStage:
    """A loaded package: called with the example's arguments, any batch size, any strides."""

    def __init__(self, path: Path):
        self.path = path
        self.from_cache = False  # set by compiled_stage: True when an earlier start compiled it
        self._run = torch._inductor.aoti_load_package(str(path))

    def __call__(self, *args):
        # the package reads its inputs at the example's (contiguous) strides and checks none: a strided
        # view (the newest step's condition, cond[:, -1]) would be read as the wrong rows
        return self._run(*(_contiguous(a) for a in args))


def _contiguous(x):
    if isinstance(x, torch.Tensor):
        return x.contiguous()
    if isinstance(x, (list, tuple)):
        return [_contiguous(v) for v in x]
    return x


def compiled_stage(
    stage: str, module: _Stage, example: tuple, dtype: str, device: torch.device, cache_dir: str | Path | None = None
) -> CompiledStage:
    """`module` (one of STAGES) compiled for `dtype` on `device`: loaded from `cache_dir` (default: the user's
    ~/.cache/palm/compile, `palm.artifact_cache.default_cache_dir`) when it holds this key's package, else
    compiled there first. `example`: the arguments as the step passes them (their dtypes and every size but
    the batch are fixed in the package). Call it under the grad mode the step runs in."""
    if stage not in STAGES:
        raise ValueError(f"stage: expected one of {list(STAGES)}, got {str(stage)[:40]!r}")
    directory = private_dir(Path(cache_dir) if cache_dir else default_cache_dir("compile"), "compile_cache")
    path = directory / f"{stage}-{stage_key(stage, module, example, dtype, device)}.pt2"

    def build() -> None:
        require_cpp_compiler()
        t0 = time.perf_counter()
        tmp = temporary_path(path)
        try:
            program = export_stage(module.eval(), example)
            torch._inductor.aoti_compile_and_package(
                program, package_path=str(tmp), inductor_configs=inductor_settings(stage, device)
            )
            publish(tmp, path, f"compiled_stage stage={stage} dtype={dtype} device={device.type}", t0)
        finally:
            tmp.unlink(missing_ok=True)  # a compile that failed leaves nothing behind

    loaded, from_cache = load_or_build(path, build, CompiledStage)
    loaded.from_cache = from_cache
    if from_cache:
        log.info("event=compiled_stage_cached stage=%s file=%s", stage, path)
    return loaded
