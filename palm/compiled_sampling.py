"""The DiT's denoising step compiled ahead of time (AOTInductor) and cached on disk (palm-serve
--compile-sampling).

At a small width the DiT's ten calls per chunk cost more in per-call overhead than in arithmetic
(the tiny DiT: about 100 ops on 3 tokens per call, its matmuls 36 us each in oneDNN at M = 3).
`torch.export` captures one step on the arguments a real Act passes it, with the batch dynamic
(one graph for every batch size, draws included); AOTInductor compiles it with frozen weights and
max-autotune, so on the CPU its own C++ GEMM kernels take the small matmuls, and packages it as a
shared library that runs without Python between the ops. The package is written to a private cache
folder (`palm.artifact_cache`), named by a hash of everything the compiled code depends on: the
DiT's weights and the source of its modules, the precision, the device (the CPU's vector ISA or
the GPU's name), the torch threads (baked into the kernels) and the torch version. The first start
compiles (about a minute on 2 cores); every later start with the same key loads the file in a
second or two.

    step = compiled_denoise_step(model.dit, example, "fp32", torch.device("cpu"))
    eps = step(y, t, cond, tokens, mods)   # as DiT.forward(y, t, cond, tokens, mods) with mods given
"""

from __future__ import annotations

import hashlib
import inspect
import logging
import time
from pathlib import Path

import torch

from palm.artifact_cache import default_cache_dir, private_dir, publish, temporary_path
from palm.model.dit import DiT

log = logging.getLogger("palm.compiled_sampling")

FORMAT = "palm-dit-step-aoti-1"  # bump when what the package holds changes meaning
MAX_BATCH = 65536  # the exported batch dimension's bound (windows x draws)


class DenoiseStep(torch.nn.Module):
    """One denoising step of the sampler with its modulations precomputed (`DiT.modulations`):
    (y, tokens, mods) -> epsilon, in the served precision (bf16: autocast inside the graph)."""

    def __init__(self, dit: DiT, dtype: str, device: torch.device):
        super().__init__()
        self.dit = dit
        self.bf16 = dtype == "bf16"
        self.device_type = device.type

    def forward(self, y: torch.Tensor, tokens: torch.Tensor, mods: list[torch.Tensor]) -> torch.Tensor:
        if self.bf16:
            with torch.autocast(device_type=self.device_type, dtype=torch.bfloat16):
                return self.dit(y, None, None, tokens, mods)
        return self.dit(y, None, None, tokens, mods)


def inductor_settings(device: torch.device) -> dict:
    """AOTInductor's settings: frozen weights (constants the C++ GEMM template needs) and max-autotune;
    on the CPU autotune picks, per matmul, inductor's C++ GEMM or ATen's (oneDNN)."""
    settings = {"freezing": True, "max_autotune": True}
    if device.type == "cpu":
        settings["max_autotune_gemm_backends"] = "CPP,ATEN"
    return settings


def device_signature(device: torch.device) -> str:
    if device.type == "cuda":
        return f"cuda {torch.cuda.get_device_name(device)} {torch.version.cuda}"
    return f"{device.type} {torch.backends.cpu.get_cpu_capability()} threads {torch.get_num_threads()}"


def step_key(dit: DiT, example: tuple, dtype: str, device: torch.device) -> str:
    """A hash of what the compiled step depends on (module docstring); the example's shapes past the
    batch and its dtypes too."""
    h = hashlib.sha256()
    sources = sorted({inspect.getfile(type(m)) for m in dit.modules()} | {__file__})
    for path in sources:
        h.update(Path(path).read_bytes())
    h.update(f"{FORMAT} torch {torch.__version__} {dtype} {device_signature(device)}".encode())
    h.update(repr(sorted(inductor_settings(device).items())).encode())
    for name, tensor in sorted(dit.state_dict().items()):
        h.update(f"{name} {tensor.dtype} {tuple(tensor.shape)}".encode())
        h.update(tensor.detach().float().cpu().contiguous().numpy().tobytes())
    y, tokens, mods = example
    for t in (y, tokens, *mods):
        h.update(f"{t.dtype} {tuple(t.shape[1:])}".encode())
    return h.hexdigest()[:24]


def export_step(step: DenoiseStep, example: tuple) -> torch.export.ExportedProgram:
    """`step` captured on `example` = (y, tokens, mods), the batch dimension dynamic (1 to MAX_BATCH)."""
    y, tokens, mods = example
    batch = torch.export.Dim("batch", min=1, max=MAX_BATCH)
    shapes = ({0: batch}, {0: batch}, [{0: batch}] * len(mods))
    return torch.export.export(step, (y, tokens, mods), dynamic_shapes=shapes)


class CompiledDenoiseStep:
    """The loaded package, called as `DiT.forward` is by the sampler (t and cond are in the mods)."""

    def __init__(self, path: Path, from_cache: bool):
        self.path = path
        self.from_cache = from_cache  # False: compiled by this process
        self._run = torch._inductor.aoti_load_package(str(path))

    def __call__(self, y: torch.Tensor, t, cond, tokens: torch.Tensor, mods: list[torch.Tensor]) -> torch.Tensor:
        return self._run(y, tokens, mods)


def compiled_denoise_step(
    dit: DiT, example: tuple, dtype: str, device: torch.device, cache_dir: str | Path | None = None
) -> CompiledDenoiseStep:
    """The compiled step for `dit` served in `dtype` on `device`: loaded from `cache_dir` (default: a
    private folder in the temp dir) when it holds this key's package, else compiled there first.
    `example` = (y, tokens, mods) as the sampler passes them (their dtypes and every size but the batch
    are fixed in the package)."""
    directory = private_dir(Path(cache_dir) if cache_dir else default_cache_dir("compile"), "compile_cache")
    path = directory / f"dit-step-{step_key(dit, example, dtype, device)}.pt2"
    if path.is_file():
        log.info("event=compiled_step_cached file=%s", path)
        return CompiledDenoiseStep(path, from_cache=True)
    t0 = time.perf_counter()
    program = export_step(DenoiseStep(dit, dtype, device).eval(), example)
    tmp = temporary_path(path)
    torch._inductor.aoti_compile_and_package(program, package_path=str(tmp), inductor_configs=inductor_settings(device))
    publish(tmp, path, f"compiled_step dtype={dtype} device={device.type}", t0)
    return CompiledDenoiseStep(path, from_cache=False)
