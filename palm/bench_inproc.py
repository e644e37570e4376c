"""The in-process half of palm-bench (torch side): the policy called directly, no transport.

palm-bench (in the torch-free client) runs this as its own process and reads one JSON line:

    python -m palm.bench_inproc --preset tiny --dtype fp32 --threads 2 --steps 50 --warmup 5 \
        --concurrency 1,8 --variants fp32,int8,fp32-onnx,bf16-uncached [--ckpt DIR] [--no-runs]

-> {"matmul_gflops": {"fp32", "bf16"}, "model": {"flops_per_act", "weight_bytes_per_act", "spec", "cameras"},
    "gpu": NAME|null, "runs": [one palm_client.bench.runs.summarize(...) per (concurrency, variant)]}

A variant is DTYPE[-uncached][-compiled][-onnx] (palm_client.bench.runs.parse_variant): a serving
precision (fp32, bf16, int8, int8-dynamic), "uncached" re-encodes all 7 frames every step (the
baseline of the feature cache), "compiled" runs the DiT's denoising step and the frame encoder compiled
ahead of time (PALMPolicy.compile_stages), "onnx" runs the frozen ViT in ONNX Runtime (palm.encoder_runtime). Every
variant is built on one fp32 model, and the variants of one concurrency are stepped in turn, one
step each round (interleaved), so a busy moment of a shared machine falls on all of them alike.
Each run also reports the bytes of weights one step (one batch) reads, `weight_bytes_per_act`,
beside its FLOPs (the model's, counted on the fp32 torch variant). --no-runs measures only the
matmul throughput and the FLOPs of one step (palm-bench's FLOP figures for the served modes).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from palm_client.bench.openpi_peer import observation
from palm_client.bench.runs import PROMPT, parse_variant, summarize, variant_name
from palm_client.contract import ENCODER_RUNTIMES, SERVING_DTYPES


def run_inproc(policies: dict, concurrency: int, steps: int, warmup: int, flops: dict | None = None) -> list[dict]:
    """Call each policy's `step_batch` directly, `concurrency` episodes stepped together; the
    policies (mode name -> policy) take turns, one step each per round. `flops`: mode name ->
    summarize's keyword arguments (flops_per_act, matmul_gflops)."""
    first = next(iter(policies.values()))
    cameras = [name for name, _, _ in first.spec.cameras]
    size = first.spec.cameras[0][1]
    obs = [observation(cameras, size, k, PROMPT) for k in range(concurrency)]
    images, states = [o["images"] for o in obs], [o["state"] for o in obs]
    eps = {m: [p.new_episode(f"{PROMPT} (episode {k})", k) for k in range(concurrency)] for m, p in policies.items()}
    lat: dict[str, list] = {m: [] for m in policies}
    server: dict[str, list] = {m: [] for m in policies}
    busy = dict.fromkeys(policies, 0.0)  # each mode's own time: its Acts/s exclude the other modes' turns
    for i in range(warmup + steps):
        for mode, policy in policies.items():
            t0 = time.perf_counter()
            results = policy.step_batch(eps[mode], images, states)
            ms = (time.perf_counter() - t0) * 1e3
            if i >= warmup:
                busy[mode] += ms / 1e3
                stages = {k: float(v) for k, v in results[0].timings_ms.items()}
                lat[mode] += [ms] * concurrency
                server[mode] += [
                    {"queue": 0.0, "decode": 0.0, **stages, "total": ms, "batch_size": concurrency}
                ] * concurrency
    return [summarize(m, concurrency, lat[m], server[m], busy[m], 0, 0, **(flops or {}).get(m, {})) for m in policies]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m palm.bench_inproc", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=["tiny", "paper"], default="tiny")
    p.add_argument("--ckpt", default=None)
    p.add_argument("--dtype", choices=SERVING_DTYPES, default="fp32", help="the served precision")
    p.add_argument("--encoder-runtime", choices=ENCODER_RUNTIMES, default="torch", help="the served encoder runtime")
    p.add_argument(
        "--compile",
        action="store_true",
        help="the served model's DiT step and frame encoder compiled (palm-serve --compile)",
    )
    p.add_argument("--encoder-cache", default=None, help="folder of the exported encoder (onnx variants)")
    p.add_argument("--compile-cache", default=None, help="folder of the compiled stages (compiled variants)")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--concurrency", default="1", help="comma list")
    p.add_argument(
        "--variants", default=None, help="comma list of DTYPE[-uncached][-compiled][-onnx] (default: the served one)"
    )
    p.add_argument("--no-runs", action="store_true", help="only the matmul throughput and the FLOPs of one step")
    return p


def step_weight_bytes(policy) -> dict[str, int]:
    """Bytes of weights one step reads, by part (palm.model.quant.weight_bytes_per_act); the ONNX
    Runtime encoder reads the fp32 ViT's weights once per step, outside torch's hooks."""
    from palm.model.quant import weight_bytes_per_act
    from palm.policy_bench import one_step

    parts = weight_bytes_per_act(one_step(policy), policy.model)
    if policy.onnx_encoder is not None:
        parts["vision"] = sum(4 * p.numel() for p in policy.model.vision.parameters())
    return parts


def eager_twin(name: str) -> str:
    """The variant without compiled sampling: the same weights read per step, counted by module hooks,
    which a compiled graph does not run."""
    return name.replace("-compiled", "")


def probe_key(dtype: str) -> str:
    """The matmul probe a precision is compared with: bf16's own; fp32's for the rest (int8 included)."""
    return "bf16" if dtype == "bf16" else "fp32"


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    import torch

    from palm.policy import PALMPolicy
    from palm.policy_bench import matmul_gflops, step_flops

    torch.set_num_threads(args.threads)
    if args.ckpt:  # fp32 weights: every variant is built on this one model
        base = PALMPolicy.from_checkpoint(args.ckpt, device=args.device, dtype="fp32")
    else:
        base = PALMPolicy.random_init(args.preset, device=args.device, dtype="fp32")
    built: dict[str, PALMPolicy] = {}

    def variant(name: str) -> PALMPolicy:
        if name not in built:
            dtype, cached, runtime, compiled = parse_variant(name)
            built[name] = (
                base
                if name == "fp32"
                else PALMPolicy(
                    base.model,
                    base.text_encoder,
                    device=str(base.device),
                    dtype=dtype,
                    use_cache=cached,
                    encoder_runtime=runtime,
                    encoder_cache=args.encoder_cache,
                )
            )
            if compiled:  # compiled (or loaded from the compile cache) now, before any timing
                built[name].compile_stages(args.compile_cache)
        return built[name]

    served_name = variant_name(args.dtype, args.encoder_runtime, args.compile)
    names = args.variants.split(",") if args.variants else [served_name]
    try:
        for name in names:
            variant(name)
        served = variant(served_name)
    except ValueError as exc:  # an unknown variant, or a runtime whose package is missing: one line
        print(f"python -m palm.bench_inproc: {exc}", file=sys.stderr)
        return 2
    mm = {"fp32": matmul_gflops(torch.float32, seconds=0.5), "bf16": matmul_gflops(torch.bfloat16, seconds=0.5)}
    out = {
        "matmul_gflops": mm,
        "gpu": None,
        "runs": [],
        "model": {
            # the model's FLOPs, on fp32 torch (the counter does not see fbgemm's or ONNX Runtime's ops)
            "flops_per_act": step_flops(base),
            "weight_bytes_per_act": step_weight_bytes(variant(eager_twin(served_name))),
            "spec": repr(served.spec),
            "cameras": {name: h for name, h, _ in served.spec.cameras},
        },
    }
    if args.device != "cpu" and torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name(torch.device(args.device))
    on_cpu = args.device == "cpu"  # the matmul probe runs on the CPU: no share of it for a GPU
    flops: dict[str, dict] = {}
    weights: dict[str, int] = {}
    modes = {}
    for v in [] if args.no_runs else names:
        pol = variant(v)
        mode = "inproc" if v == served_name else f"inproc-{v}"
        modes[mode] = pol
        dtype, cached, _, _ = parse_variant(v)
        flops[mode] = {  # uncached steps re-encode every frame: more FLOPs
            "flops_per_act": out["model"]["flops_per_act"] if cached else step_flops(variant("fp32-uncached")),
            "matmul_gflops": mm[probe_key(dtype)] if on_cpu else None,
        }
        weights[mode] = sum(step_weight_bytes(variant(eager_twin(v))).values())
    for n in [] if args.no_runs else [int(c) for c in args.concurrency.split(",")]:
        print(f"inproc {','.join(names)} x{n} (interleaved)", file=sys.stderr, flush=True)
        for run in run_inproc(modes, n, args.steps, args.warmup, flops):
            run["weight_bytes_per_act"] = weights[run["mode"]]
            out["runs"].append(run)
    print(json.dumps(out, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
