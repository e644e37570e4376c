"""Time one policy step per stage, for presets x precision x cache, beside the machine's matmul limit.

    python -m palm.policy_bench                       # tiny and paper, fp32/bf16, cached/uncached
    python -m palm.policy_bench --preset paper --steps 5

Every configuration runs in the same process, one after another, so the figures compare as
ratios on a noisy machine. The matmul throughput (fp32 and bf16 GEMM) is measured in the same
run; `GFLOP/s` per row is the step's FLOPs (counted by torch's FLOP counter) over its median time.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from palm.config import PRESETS
from palm.policy import PALMPolicy


def matmul_gflops(dtype: torch.dtype, n: int = 1024, seconds: float = 1.0) -> float:
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    for _ in range(3):
        a @ b
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        count += 1
    return 2 * n**3 * count / (time.perf_counter() - start) / 1e9


def _obs(policy: PALMPolicy, rng: np.random.Generator):
    images = {name: rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for name, h, w in policy.spec.cameras}
    return images, rng.random(policy.spec.state_dim).astype(np.float32)


def one_step(policy: PALMPolicy):
    """A function that runs one step of an episode whose window is already full (what a served Act does)."""
    ep = policy.new_episode("count flops", 0)
    rng = np.random.default_rng(0)
    for _ in range(policy.spec.history - 1):
        policy.step(ep, *_obs(policy, rng))
    return lambda: policy.step(ep, *_obs(policy, rng))


def step_flops(policy: PALMPolicy) -> float:
    step = one_step(policy)
    policy.grad_mode = torch.enable_grad  # the FLOP counter's module hooks fail under inference_mode and no_grad
    try:
        with FlopCounterMode(display=False) as counter:
            step()
    finally:
        policy.grad_mode = torch.inference_mode
    return counter.get_total_flops()


def time_steps(policy: PALMPolicy, steps: int, warmup: int) -> dict[str, float]:
    ep = policy.new_episode("put the grape in the white bowl", 0)
    rng = np.random.default_rng(0)
    rows = []
    for i in range(warmup + steps):
        t0 = time.perf_counter()
        res = policy.step(ep, *_obs(policy, rng))
        total = (time.perf_counter() - t0) * 1e3
        if i >= warmup:
            rows.append({**res.timings_ms, "total": total})
    return {k: statistics.median(r[k] for r in rows) for k in rows[0]}


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", action="append", choices=sorted(PRESETS), help="preset(s) to time (default: tiny and paper)")
    ap.add_argument("--steps", type=int, default=10, help="timed steps per configuration (median reported)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed steps first (fills the history window)")
    ap.add_argument("--threads", type=int, default=None, help="torch intra-op threads (default: torch's choice)")
    ap.add_argument("--json", help="also write the rows to this JSON file")
    args = ap.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    presets = args.preset or ["tiny", "paper"]

    limits = {"fp32": matmul_gflops(torch.float32), "bf16": matmul_gflops(torch.bfloat16)}
    print(f"matmul throughput on this machine: fp32 {limits['fp32']:.0f} GFLOP/s, bf16 {limits['bf16']:.0f} GFLOP/s (1024^3 GEMM, {torch.get_num_threads()} threads)")
    print(f"{'preset':7s} {'dtype':5s} {'cache':6s} {'encode':>9s} {'backbone':>9s} {'sampling':>9s} {'total':>9s} {'GFLOP':>7s} {'GFLOP/s':>8s} {'% of matmul':>11s}")
    rows = []
    for name in presets:
        base = PALMPolicy.random_init(name)
        for dtype in ("fp32", "bf16"):
            for cache in (True, False):
                policy = PALMPolicy(base.model, base.text_encoder, dtype=dtype, use_cache=cache)
                flops = step_flops(policy)
                t = time_steps(policy, args.steps, args.warmup)
                rate = flops / (t["total"] / 1e3) / 1e9
                row = {"preset": name, "dtype": dtype, "cache": cache, **t, "gflop": flops / 1e9, "gflops_per_s": rate, "matmul_limit": limits[dtype]}
                rows.append(row)
                print(f"{name:7s} {dtype:5s} {str(cache):6s} {t['encode']:8.1f}ms {t['backbone']:8.1f}ms {t['sampling']:8.1f}ms {t['total']:8.1f}ms "
                      f"{flops / 1e9:7.1f} {rate:8.1f} {100 * rate / limits[dtype]:10.0f}%")
        by = {(r["dtype"], r["cache"]): r["total"] for r in rows if r["preset"] == name}
        print(f"{name}: cached bf16 is {by[('fp32', False)] / by[('bf16', True)]:.1f}x faster than uncached fp32")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"matmul_gflops": limits, "rows": rows}, f, indent=2)


if __name__ == "__main__":
    main()
