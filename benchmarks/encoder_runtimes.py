"""The frozen ViT under each inference runtime: eager torch, torch.compile, ONNX Runtime (fp32 and
with int8 matmul weights), OpenVINO.

    OMP_NUM_THREADS=1 python benchmarks/encoder_runtimes.py --preset paper --threads 1 --repeats 8

The preset's encoder (random weights: the time does not depend on them) encodes both cameras in
one batch of 2, fp32, as the served step does. The runtimes take turns call by call (interleaved),
so a busy moment of a shared machine falls on all of them; it prints the p50, min and max per
runtime and the max abs difference of its tokens from eager torch (and, for onnx-int8, whose
features move by design, the lowest cosine of a token with its eager one). A runtime whose package is not
installed is skipped and named: only ONNX Runtime is a dependency of the product (the onnx extra);
`pip install openvino` to time OpenVINO. This is the comparison that chose ONNX Runtime (README,
"Serving precision and the encoder runtime").
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from palm.config import preset
from palm.encoder_runtime import export_onnx, quantize_onnx
from palm.model.vision import ViTEncoder


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", choices=["tiny", "paper"], default="paper")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=8, help="timed calls per runtime (default 8)")
    ap.add_argument("--runtimes", default="eager,compile,onnx,onnx-int8,openvino")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    enc = ViTEncoder(preset(args.preset).vision).eval()
    size = enc.cfg.image_size
    images = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (2, size, size, 3), dtype=np.uint8))
    wanted = args.runtimes.split(",")
    calls, setup = {"eager": lambda: enc(images)}, {}
    if "compile" in wanted:
        t0 = time.perf_counter()
        compiled = torch.compile(enc)
        with torch.inference_mode():
            compiled(images)
        setup["compile"] = time.perf_counter() - t0
        calls["compile"] = lambda: compiled(images)
    path = None
    if {"onnx", "onnx-int8", "openvino"} & set(wanted):
        t0 = time.perf_counter()
        path = export_onnx(enc, Path(tempfile.mkdtemp()) / "vit.onnx")
        setup["onnx export"] = time.perf_counter() - t0
    flat = images.numpy()
    if {"onnx", "onnx-int8"} & set(wanted):
        import onnxruntime as ort

        so = ort.SessionOptions()
        so.intra_op_num_threads, so.inter_op_num_threads = args.threads, 1
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        if "onnx" in wanted:
            session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
            calls["onnx"] = lambda: session.run(None, {"images": flat})[0]
        if "onnx-int8" in wanted:
            t0 = time.perf_counter()
            int8_path = quantize_onnx(path, path.with_name("vit-int8.onnx"))
            setup["onnx-int8 quantize"] = time.perf_counter() - t0
            session_int8 = ort.InferenceSession(str(int8_path), so, providers=["CPUExecutionProvider"])
            calls["onnx-int8"] = lambda: session_int8.run(None, {"images": flat})[0]
    if "openvino" in wanted:
        if importlib.util.find_spec("openvino") is None:
            print("openvino: not installed, skipped (pip install openvino)")
        else:
            import openvino as ov

            core = ov.Core()
            compiled_ov = core.compile_model(
                core.read_model(str(path)),
                "CPU",
                {
                    "INFERENCE_NUM_THREADS": args.threads,
                    "INFERENCE_PRECISION_HINT": "f32",
                    "PERFORMANCE_HINT": "LATENCY",
                },
            )
            request = compiled_ov.create_infer_request()
            calls["openvino"] = lambda: request.infer({0: flat})[0]
    with torch.inference_mode():
        ref = enc(images)
        outs = {k: torch.as_tensor(np.asarray(f())) for k, f in calls.items()}
        diffs = {k: float((out - ref).abs().max()) for k, out in outs.items()}
        cosines = {k: float(torch.nn.functional.cosine_similarity(out, ref, dim=-1).min()) for k, out in outs.items()}
        times: dict[str, list[float]] = {k: [] for k in calls}
        for _ in range(args.repeats):
            for k, f in calls.items():
                t0 = time.perf_counter()
                f()
                times[k].append((time.perf_counter() - t0) * 1e3)
    print(f"{args.preset} ViT, 2 images of {size} px, fp32, {args.threads} thread(s), load {os.getloadavg()[0]:.2f}")
    for k, s in setup.items():
        print(f"  setup {k}: {s:.1f} s")
    for k, v in times.items():
        print(
            f"  {k:9s} p50 {statistics.median(v):8.1f} ms  min {min(v):8.1f}  max {max(v):8.1f}  "
            f"max abs diff vs eager {diffs[k]:.1e}  lowest token cosine {cosines[k]:.6f}"
        )


if __name__ == "__main__":
    main()
