"""The frozen ViT encoder run by a dedicated inference runtime: ONNX Runtime on the CPU.

The encoder is frozen and its input size is fixed, so it is exported once (torch.onnx, from the
weights in memory: nothing is downloaded) and run by ONNX Runtime's CPU provider. Measured against
eager torch, `torch.compile` (inductor) and OpenVINO on the paper preset's ViT-B/16 (README,
"Serving precision and the encoder runtime"), it was the fastest on an AVX2 CPU, and the lightest
of the two dedicated runtimes to install.

The exported file is cached under `cache_dir` (default: a private per-user folder in the temp
dir), named by a hash of the encoder's weights, its config and the exporter's versions, so a
server restart re-uses it and a different encoder never picks up a stale file.

    runtime = OnnxEncoder(model.vision)      # exports on the first use, later loads the cached file
    tokens = runtime(images)                 # uint8 (b, C, H, W, 3) -> (b, C, 1 + P, Dv) float32
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import os
import stat
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from palm.model.cnn_encoder import make_image_encoder
from palm.model.vision import ViTEncoder
from palm_client.contract import ENCODER_RUNTIMES

ONNX_PACKAGES = ("onnxruntime", "onnx", "onnxscript")  # run it; export it (torch.onnx needs the last two)
ONNX_INSTALL_HINT = "pip install 'palm-serving[onnx]'"
log = logging.getLogger("palm.encoder_runtime")


def missing_onnx_packages() -> list[str]:
    return [name for name in ONNX_PACKAGES if importlib.util.find_spec(name) is None]


def check_encoder_runtime(runtime: str, device: str = "cpu") -> None:
    """Raise a one-line ValueError naming the field when `runtime` cannot run here."""
    if runtime not in ENCODER_RUNTIMES:
        raise ValueError(f"encoder_runtime: expected one of {list(ENCODER_RUNTIMES)}, got {str(runtime)[:40]!r}")
    if runtime == "onnx":
        if not str(device).startswith("cpu"):
            raise ValueError(
                f"encoder_runtime: 'onnx' runs the encoder on the CPU only, got device {device!r} "
                "(use --encoder-runtime torch on a GPU)"
            )
        missing = missing_onnx_packages()
        if missing:
            raise ValueError(
                f"encoder_runtime: 'onnx' needs the packages {', '.join(missing)}, which are not "
                f"installed ({ONNX_INSTALL_HINT}); or use --encoder-runtime torch"
            )


def default_cache_dir() -> Path:
    return Path(tempfile.gettempdir()) / f"palm-encoder-cache-{os.getuid()}"


def _private_dir(path: Path) -> Path:
    """`path`, created 0700; refused when another user owns it or can write to it (a planted
    model file would give wrong features)."""
    path.mkdir(mode=0o700, parents=True, exist_ok=True)
    st = path.stat()
    if st.st_uid != os.getuid() or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        raise ValueError(f"encoder_cache: {path} must be owned by this user and writable by nobody else")
    return path


def encoder_key(encoder: ViTEncoder) -> str:
    """A hash of what the exported file depends on: weights, config, torch and onnx versions."""
    import onnx

    h = hashlib.sha256()
    h.update(encoder.cfg.model_dump_json().encode())
    h.update(f"torch {torch.__version__} onnx {onnx.__version__}".encode())
    for name, tensor in sorted(encoder.state_dict().items()):
        h.update(name.encode())
        h.update(tensor.detach().float().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:24]


def export_onnx(encoder: ViTEncoder, path: Path) -> Path:
    """Export `encoder` (uint8 (b, H, W, 3) -> (b, 1 + P, Dv)), any batch size, to `path` atomically."""
    size = encoder.cfg.image_size
    example = torch.zeros(2, size, size, 3, dtype=torch.uint8)
    fp32 = encoder if all(p.dtype == torch.float32 for p in encoder.parameters()) else _fp32_copy(encoder)
    tmp = path.with_suffix(f".tmp{os.getpid()}")
    batch = torch.export.Dim("batch", min=1, max=4096)
    t0 = time.perf_counter()
    with torch.no_grad():
        torch.onnx.export(
            fp32.eval(),
            (example,),
            str(tmp),
            input_names=["images"],
            output_names=["tokens"],
            dynamic_shapes={"images": {0: batch}},
            dynamo=True,
            external_data=False,
            verbose=False,
        )
    os.replace(tmp, path)
    log.info(
        "event=encoder_export runtime=onnx file=%s mb=%.0f seconds=%.1f",
        path,
        path.stat().st_size / 1e6,
        time.perf_counter() - t0,
    )
    return path


def _fp32_copy(encoder: ViTEncoder) -> ViTEncoder:
    copy = make_image_encoder(encoder.cfg)
    copy.load_state_dict({k: v.float() for k, v in encoder.state_dict().items()})
    return copy


class OnnxEncoder:
    """The frozen ViT through ONNX Runtime (CPU provider): uint8 images in, fp32 tokens out."""

    def __init__(self, encoder: ViTEncoder, cache_dir: str | Path | None = None, threads: int | None = None):
        check_encoder_runtime("onnx")
        import onnxruntime as ort

        directory = _private_dir(Path(cache_dir) if cache_dir else default_cache_dir())
        self.path = directory / f"vit-{encoder_key(encoder)}.onnx"
        if not self.path.is_file():
            export_onnx(encoder, self.path)
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3  # errors only
        self.session = ort.InferenceSession(str(self.path), options, providers=["CPUExecutionProvider"])

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (b, C, H, W, 3) -> frozen ViT tokens (b, C, 1 + P, Dv), as `PALM.vision_features`."""
        b, c = images.shape[:2]
        flat = np.ascontiguousarray(images.flatten(0, 1).cpu().numpy())  # (b*C, H, W, 3): both cameras in one run
        tokens = torch.from_numpy(self.session.run(None, {"images": flat})[0])  # (b*C, 1 + P, Dv)
        return tokens.view(b, c, *tokens.shape[1:])
