"""The frozen ViT encoder run by a dedicated inference runtime: ONNX Runtime on the CPU.

The encoder is frozen and its input size is fixed, so it is exported once (torch.onnx, from the
weights in memory: nothing is downloaded) and run by ONNX Runtime's CPU provider. Measured against
eager torch, `torch.compile` (inductor) and OpenVINO on the paper preset's ViT-B/16 (README,
"Serving precision and the encoder runtime"), it was the fastest on an AVX2 CPU, and the lightest
of the two dedicated runtimes to install.

`onnx-int8` quantizes that file's matmul weights to int8, one scale per output channel, with ONNX
Runtime's dynamic quantization (activations are quantized per call, from their own range; no
calibration data): int8 x int8 products, which AVX-512 VNNI (and AMX) CPUs run several times
faster than fp32. A CPU without VNNI gets 7-bit weights (`reduce_range`), as ONNX Runtime advises:
its AVX2 kernel would saturate on 8-bit ones (`palm.hardware.native_int8_dot`). The features move
(README: the max difference and the actions' accuracy budget), so it is an option, not the default.

The exported file is cached under `cache_dir` (default: a private per-user folder in the temp
dir), named by a hash of the encoder's weights, its config and the exporter's versions, so a
server restart re-uses it and a different encoder never picks up a stale file.

    runtime = OnnxEncoder(model.vision)               # exports on the first use, later loads the cached file
    runtime = OnnxEncoder(model.vision, "onnx-int8")  # the same, its matmul weights in int8
    tokens = runtime(images)                        # uint8 (b, C, H, W, 3) -> (b, C, 1 + P, Dv) float32
"""

from __future__ import annotations

import hashlib
import importlib.util
import logging
import time
from pathlib import Path

import numpy as np
import torch

from palm.artifact_cache import (
    cache_hit,
    default_cache_dir,
    hash_weights,
    load_or_build,
    log_unreadable,
    private_dir,
    publish,
    temporary_path,
)
from palm.hardware import native_int8_dot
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
    if runtime != "torch":
        if not str(device).startswith("cpu"):
            raise ValueError(
                f"encoder_runtime: {runtime!r} runs the encoder on the CPU only, got device {device!r} "
                "(use --encoder-runtime torch on a GPU)"
            )
        missing = missing_onnx_packages()
        if missing:
            raise ValueError(
                f"encoder_runtime: {runtime!r} needs the packages {', '.join(missing)}, which are not "
                f"installed ({ONNX_INSTALL_HINT}); or use --encoder-runtime torch"
            )


def encoder_key(encoder: ViTEncoder) -> str:
    """A hash of what the exported files depend on: weights, config, the torch, onnx and onnxruntime
    versions (the last quantizes for onnx-int8)."""
    import onnx
    import onnxruntime

    h = hashlib.sha256()
    h.update(encoder.cfg.model_dump_json().encode())
    h.update(f"torch {torch.__version__} onnx {onnx.__version__} onnxruntime {onnxruntime.__version__}".encode())
    hash_weights(h, encoder)
    return h.hexdigest()[:24]


def export_onnx(encoder: ViTEncoder, path: Path) -> Path:
    """Export `encoder` (uint8 (b, H, W, 3) -> (b, 1 + P, Dv)), any batch size, to `path` atomically."""
    size = encoder.cfg.image_size
    example = torch.zeros(2, size, size, 3, dtype=torch.uint8)
    fp32 = encoder if all(p.dtype == torch.float32 for p in encoder.parameters()) else _fp32_copy(encoder)
    tmp = temporary_path(path)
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
    return publish(tmp, path, "encoder_export runtime=onnx", t0)


def quantize_onnx(src: Path, path: Path, reduce_range: bool | None = None) -> Path:
    """`src`'s MatMul weights in int8 (per output channel, symmetric; 7 bits with `reduce_range`,
    by default where the CPU lacks VNNI), activations quantized per call (ONNX Runtime's dynamic
    quantization), written to `path` atomically."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    if reduce_range is None:
        reduce_range = not native_int8_dot()

    tmp = temporary_path(path)
    t0 = time.perf_counter()
    root = logging.getLogger()
    level = root.level
    root.setLevel(logging.ERROR)  # it advises its pre-processing pass on the root logger, every time
    try:
        quantize_dynamic(
            str(src),
            str(tmp),
            weight_type=QuantType.QInt8,
            per_channel=True,
            reduce_range=reduce_range,
            op_types_to_quantize=["MatMul"],
        )
    finally:
        root.setLevel(level)
    return publish(tmp, path, "encoder_quantize runtime=onnx-int8", t0)


def _fp32_copy(encoder: ViTEncoder) -> ViTEncoder:
    copy = make_image_encoder(encoder.cfg)
    copy.load_state_dict({k: v.float() for k, v in encoder.state_dict().items()})
    return copy


class OnnxEncoder:
    """The frozen ViT through ONNX Runtime (CPU provider): uint8 images in, fp32 tokens out; with
    runtime "onnx-int8", its matmul weights quantized to int8 (`quantize_onnx`)."""

    def __init__(
        self,
        encoder: ViTEncoder,
        runtime: str = "onnx",
        cache_dir: str | Path | None = None,
        threads: int | None = None,
    ):
        check_encoder_runtime(runtime)
        if runtime not in ("onnx", "onnx-int8"):
            raise ValueError(f"encoder_runtime: OnnxEncoder runs 'onnx' or 'onnx-int8', got {runtime!r}")
        import onnxruntime as ort

        directory = private_dir(Path(cache_dir) if cache_dir else default_cache_dir("encoder"), "encoder_cache")
        fp32_path = directory / f"vit-{encoder_key(encoder)}.onnx"
        reduce_range = not native_int8_dot()
        suffix = "-int8r7.onnx" if reduce_range else "-int8.onnx"  # 7-bit weights where the CPU lacks VNNI
        self.path = fp32_path.with_name(fp32_path.stem + suffix) if runtime == "onnx-int8" else fp32_path
        options = ort.SessionOptions()
        options.intra_op_num_threads = threads or torch.get_num_threads()
        options.inter_op_num_threads = 1
        options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        options.log_severity_level = 3  # errors only

        def build() -> None:  # under the cache folder's lock
            if runtime == "onnx":
                export_onnx(encoder, self.path)
                return
            if not cache_hit(fp32_path):  # onnx-int8 quantizes the fp32 export, itself cached
                export_onnx(encoder, fp32_path)
            try:
                quantize_onnx(fp32_path, self.path, reduce_range)
            except Exception as exc:  # noqa: BLE001 - an unreadable fp32 export: exported again, once
                log_unreadable(fp32_path, exc)
                export_onnx(encoder, fp32_path)
                quantize_onnx(fp32_path, self.path, reduce_range)

        def load(path: Path):
            return ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])

        self.session, self.from_cache = load_or_build(self.path, build, load)

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (b, C, H, W, 3) -> frozen ViT tokens (b, C, 1 + P, Dv), as `PALM.vision_features`."""
        b, c = images.shape[:2]
        flat = np.ascontiguousarray(images.flatten(0, 1).cpu().numpy())  # (b*C, H, W, 3): both cameras in one run
        tokens = torch.from_numpy(self.session.run(None, {"images": flat})[0])  # (b*C, 1 + P, Dv)
        return tokens.view(b, c, *tokens.shape[1:])
