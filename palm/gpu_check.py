"""The paper step on a GPU: bf16, torch.compile, CUDA graphs, batch 1/8/32 (scripts/gpu_check.sh).

    python -m palm.gpu_check                          # paper preset, random init, cuda, bf16, batch 1,8,32
    python -m palm.gpu_check --batches 1,8 --steps 50 --json out/gpu_step.json

Each stage of the policy step is compiled on its own with `torch.compile(mode="reduce-overhead")`:
the frozen ViT, the backbone window and the ten DDIM sampling steps of the DiT (with the stage head
and the unnormalizing). That mode records CUDA graphs (inductor's cudagraph trees) and replays
them; with `dynamic=False` every batch size gets its own graphs (static shapes), recorded in the
untimed warm-up. Per batch size it prints the per-stage p50/p99 (the policy's own stage timers,
which synchronize the GPU), Acts/s and the peak GPU memory, then the GPU targets of issue 14:
paper step p50 <= 25 ms at batch 1, batch-32 throughput >= 8x batch 1's.

Without a GPU it exits 3 with one line (what it needs), unless --allow-cpu (the tests run the
harness that way on a tiny preset, without compile, to check everything but CUDA).
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

STAGES = ("encode", "backbone", "sampling", "total")
NO_GPU_EXIT = 3


def percentile_rows(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Per-step stage timings (ms) -> {stage: {p50, p99}}."""
    return {
        s: {
            "p50": float(np.percentile([r[s] for r in rows], 50)),
            "p99": float(np.percentile([r[s] for r in rows], 99)),
        }
        for s in STAGES
    }


def targets(results: list[dict]) -> list[dict]:
    """The GPU targets of issue 14 that this check measures (the round trip is palm-bench's)."""
    by = {r["batch"]: r for r in results}
    out = []
    if 1 in by:
        p50 = by[1]["stages"]["total"]["p50"]
        out.append(
            {"target": "paper step p50, batch 1", "want": "<= 25 ms", "measured": f"{p50:.1f} ms", "met": p50 <= 25}
        )
    if 1 in by and 32 in by:
        gain = by[32]["acts_per_s"] / by[1]["acts_per_s"]
        out.append(
            {"target": "Acts/s at batch 32 / at batch 1", "want": ">= 8x", "measured": f"{gain:.1f}x", "met": gain >= 8}
        )
    return out


def format_report(meta: dict, results: list[dict]) -> str:
    lines = [
        f"gpu_check: {meta['device_name']} | torch {meta['torch']} | {meta['preset']} {meta['dtype']} "
        f"| compile {meta['compile']} | {meta['steps']} steps per batch size"
    ]
    head = f"{'batch':>5} " + " ".join(f"{s + ' p50/p99 ms':>22}" for s in STAGES) + f" {'Acts/s':>8} {'peak MiB':>9}"
    lines.append(head)
    for r in results:
        cells = " ".join(f"{r['stages'][s]['p50']:>10.2f} / {r['stages'][s]['p99']:<9.2f}" for s in STAGES)
        lines.append(f"{r['batch']:>5} {cells} {r['acts_per_s']:>8.1f} {r['peak_mib']:>9.0f}")
    for t in targets(results):
        lines.append(
            f"target {t['target']}: want {t['want']}, measured {t['measured']}: {'met' if t['met'] else 'NOT met'}"
        )
    return "\n".join(lines)


def compile_stages(model, mode: str = "reduce-overhead") -> None:
    """Swap the model's three stage methods for compiled ones (static shapes: one set of CUDA graphs
    per batch size)."""
    import torch

    for name in ("vision_features", "run_window", "sample_chunk"):
        setattr(model, name, torch.compile(getattr(model, name), mode=mode, dynamic=False, fullgraph=False))


def run_batch(policy, batch: int, steps: int, warmup: int) -> dict:
    """`batch` episodes stepped together: warm-up (records the graphs), then `steps` timed steps."""
    import torch

    from palm_client.bench.openpi_peer import observation

    cuda = policy.device.type == "cuda"
    cams = [name for name, _, _ in policy.spec.cameras]
    size = policy.spec.cameras[0][1]
    obs = [observation(cams, size, k, "put the grape on the white bowl") for k in range(batch)]
    eps = [policy.new_episode(f"gpu check {k}", k) for k in range(batch)]
    images, states = [o["images"] for o in obs], [o["state"] for o in obs]
    if cuda:
        torch.cuda.reset_peak_memory_stats(policy.device)
    rows, start = [], 0.0
    for i in range(warmup + steps):
        if i == warmup:
            start = time.perf_counter()
        if cuda:
            torch.compiler.cudagraph_mark_step_begin()
        t0 = time.perf_counter()
        res = policy.step_batch(eps, images, states)[0]
        total = (time.perf_counter() - t0) * 1e3
        if i >= warmup:
            rows.append({**res.timings_ms, "total": total})
    wall = time.perf_counter() - start
    peak = torch.cuda.max_memory_allocated(policy.device) / 2**20 if cuda else 0.0
    return {"batch": batch, "stages": percentile_rows(rows), "acts_per_s": batch * steps / wall, "peak_mib": peak}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m palm.gpu_check", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--preset", choices=["tiny", "paper"], default="paper", help="random weights of this preset")
    p.add_argument("--device", default="cuda", help="torch device (default: cuda)")
    p.add_argument("--dtype", choices=["bf16", "fp32"], default="bf16", help="served precision (default: bf16)")
    p.add_argument("--batches", default="1,8,32", help="batch sizes, comma list (default: 1,8,32)")
    p.add_argument("--steps", type=int, default=50, help="timed steps per batch size (default: 50)")
    p.add_argument("--warmup", type=int, default=10, help="untimed steps first: compile, record the graphs")
    p.add_argument("--no-compile", dest="compile", action="store_false", help="eager (the baseline)")
    p.add_argument("--allow-cpu", action="store_true", help="run on the CPU too (tests of the harness)")
    p.add_argument("--json", help="also write the figures to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        batches = [int(b) for b in args.batches.split(",") if b.strip()]
    except ValueError:
        batches = []
    if not batches or min(batches) < 1:
        print(f"gpu_check: --batches: expected positive integers like 1,8,32, got {args.batches!r}", file=sys.stderr)
        return 2
    import torch

    on_gpu = args.device.startswith("cuda")
    if on_gpu and not torch.cuda.is_available():
        print(
            f"gpu_check: no CUDA GPU is visible to torch {torch.__version__} (cuda build: {torch.version.cuda}): "
            "nothing measured; run it on a machine with an NVIDIA GPU and a CUDA build of torch",
            file=sys.stderr,
        )
        return NO_GPU_EXIT
    if not on_gpu and not args.allow_cpu:
        print(f"gpu_check: --device {args.device} is not a GPU (--allow-cpu runs the harness anyway)", file=sys.stderr)
        return 2
    from palm.policy import PALMPolicy

    policy = PALMPolicy.random_init(args.preset, device=args.device, dtype=args.dtype)
    if args.compile:
        compile_stages(policy.model)
    meta = {
        "device_name": torch.cuda.get_device_name(policy.device) if on_gpu else args.device,
        "torch": torch.__version__,
        "preset": args.preset,
        "dtype": args.dtype,
        "compile": args.compile,
        "steps": args.steps,
    }
    results = []
    for b in batches:
        print(f"gpu_check: batch {b} ({args.warmup} warm-up steps record its graphs)", file=sys.stderr, flush=True)
        results.append(run_batch(policy, b, args.steps, args.warmup))
    print(format_report(meta, results))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "results": results, "targets": targets(results)}, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
