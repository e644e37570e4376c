"""The in-process half of palm-bench (torch side): the policy called directly, no transport.

palm-bench (in the torch-free client) runs this as its own process and reads one JSON line:

    python -m palm.bench_inproc --preset tiny --dtype fp32 --threads 2 --steps 50 --warmup 5 \
        --concurrency 1,8 --variants fp32,bf16-uncached [--ckpt DIR] [--no-runs]

-> {"matmul_gflops": {"fp32", "bf16"}, "model": {"flops_per_act", "spec", "cameras"}, "gpu": NAME|null,
    "runs": [one palm_client.bench.runs.summarize(...) per (concurrency, variant)]}

Every variant ("bf16", "fp32-uncached", ...) is built on one fp32 model (bf16 keeps its own copy);
"uncached" re-encodes all 7 frames every step (the baseline of the feature cache). --no-runs
measures only the matmul throughput and the FLOPs of one step (palm-bench's FLOP figures for the
served modes).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from palm_client.bench.openpi_peer import observation
from palm_client.bench.runs import PROMPT, summarize

VARIANTS = ("fp32", "bf16", "fp32-uncached", "bf16-uncached")


def run_inproc(policy, concurrency: int, steps: int, warmup: int, mode: str = "inproc", **flops) -> dict:
    """Call `policy.step_batch` directly: `concurrency` episodes stepped together."""
    cameras = [name for name, _, _ in policy.spec.cameras]
    size = policy.spec.cameras[0][1]
    obs = [observation(cameras, size, k, PROMPT) for k in range(concurrency)]
    eps = [policy.new_episode(f"{PROMPT} (episode {k})", k) for k in range(concurrency)]
    images, states = [o["images"] for o in obs], [o["state"] for o in obs]
    lat, server = [], []
    start = 0.0
    for i in range(warmup + steps):
        if i == warmup:
            start = time.perf_counter()
        t0 = time.perf_counter()
        results = policy.step_batch(eps, images, states)
        ms = (time.perf_counter() - t0) * 1e3
        if i >= warmup:
            stages = {k: float(v) for k, v in results[0].timings_ms.items()}
            lat += [ms] * concurrency
            server += [{"queue": 0.0, "decode": 0.0, **stages, "total": ms, "batch_size": concurrency}] * concurrency
    return summarize(mode, concurrency, lat, server, time.perf_counter() - start, 0, 0, **flops)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m palm.bench_inproc", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=["tiny", "paper"], default="tiny")
    p.add_argument("--ckpt", default=None)
    p.add_argument("--dtype", choices=["fp32", "bf16"], default="fp32", help="the served precision")
    p.add_argument("--device", default="cpu")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--steps", type=int, default=50)
    p.add_argument("--warmup", type=int, default=5)
    p.add_argument("--concurrency", default="1", help="comma list")
    p.add_argument("--variants", default=None, help=f"comma list of {', '.join(VARIANTS)} (default: --dtype)")
    p.add_argument("--no-runs", action="store_true", help="only the matmul throughput and the FLOPs of one step")
    return p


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
            dtype, _, cache = name.partition("-")
            built[name] = (
                base
                if name == "fp32"
                else PALMPolicy(
                    base.model, base.text_encoder, device=str(base.device), dtype=dtype, use_cache=cache != "uncached"
                )
            )
        return built[name]

    served = variant(args.dtype)
    mm = {"fp32": matmul_gflops(torch.float32, seconds=0.5), "bf16": matmul_gflops(torch.bfloat16, seconds=0.5)}
    out = {
        "matmul_gflops": mm,
        "gpu": None,
        "runs": [],
        "model": {
            "flops_per_act": step_flops(served),
            "spec": repr(served.spec),
            "cameras": {name: h for name, h, _ in served.spec.cameras},
        },
    }
    if args.device != "cpu" and torch.cuda.is_available():
        out["gpu"] = torch.cuda.get_device_name(torch.device(args.device))
    on_cpu = args.device == "cpu"  # the matmul probe runs on the CPU: no share of it for a GPU
    flops_of: dict[str, float] = {}
    for n in [] if args.no_runs else [int(c) for c in args.concurrency.split(",")]:
        for v in args.variants.split(",") if args.variants else [args.dtype]:
            pol = variant(v)
            if v not in flops_of:  # uncached steps re-encode every frame: more FLOPs
                flops_of[v] = step_flops(pol) if v.endswith("uncached") else out["model"]["flops_per_act"]
            print(f"inproc {v} x{n}", file=sys.stderr, flush=True)
            out["runs"].append(
                run_inproc(
                    pol,
                    n,
                    args.steps,
                    args.warmup,
                    mode="inproc" if v == args.dtype else f"inproc-{v}",
                    flops_per_act=flops_of[v],
                    matmul_gflops=mm[v.split("-")[0]] if on_cpu else None,
                )
            )
    print(json.dumps(out, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
