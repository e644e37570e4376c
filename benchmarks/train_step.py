"""Training step benchmark: windows per second of the tiny preset's fine-tune step, before and after.

    python benchmarks/train_step.py --threads 1 --repeats 4

Times, in one run, one optimizer step (forward, backward, AdamW) of `PALM.loss` on a batch of
cached-feature windows of random values (the shapes the trainer feeds: 64 windows x 7 steps x 2
views of 65 frozen tokens; the Local and Dynamic heads on or off), each variant in its own child
process so that the allocator setting is that process's own, and the variants interleaved:
  - baseline: glibc's default allocator, the resampler's keys and values projected from every token;
  - allocator: `palm.allocator.keep_freed_memory()` (what palm-train does);
  - query-side: the resampler's cross-attention in the query-side order (`CrossAttention.query_side`);
  - both: what palm-train runs now.
Autocast follows `bf16: auto` (fp32 on a CPU without native bf16). Prints the median per variant
and the ratio to the baseline.

    python benchmarks/train_step.py --threads 2 --histories 7,3,2,1

times what palm-train runs now ("both") with each window length (`model.history`) instead, the
ratio to the first.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

VARIANTS = {"baseline": (False, False), "allocator": (True, False), "query-side": (False, True), "both": (True, True)}


def child(
    keep: bool, query_side: bool, threads: int, batch: int, heads: bool, repeats: int, history: int | None = None
) -> list[float]:
    import torch

    if keep:
        from palm.allocator import keep_freed_memory

        keep_freed_memory()
    from palm.config import preset
    from palm.model.layers import CrossAttention
    from palm.model.palm import PALM
    from palm.testing import random_batch
    from palm.train.config import resolve_bf16

    if not query_side:
        CrossAttention.query_side = lambda self, n, m: False
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    cfg = preset("tiny")
    if history:
        cfg = cfg.model_copy(update={"history": history})
    model = PALM(cfg, with_heads=True)
    rb = random_batch(cfg, b=batch)
    t, c = cfg.history, len(cfg.cameras)
    feats = torch.randn(batch, t, c, 1 + cfg.vision.num_patches, cfg.vision.width)  # (b, T, C, 1+P, Dv)
    data = {k: rb[k] for k in ("state", "valid", "actions", "progress", "stage")}
    data |= {"text_emb": torch.randn(batch, t, cfg.text.dim), "vision_feats": feats}
    for k in ("global_mask", "spatial_points", "spatial_valid"):
        data[k] = rb[k][:, -1:]  # the newest step's targets, as TrainingArrays gives them
    data["future_vision_feats"] = feats[:, -1:]
    if heads:
        for k in ("local_heatmap", "dynamic_mask", "future_frame"):
            data[k] = rb[k][:, -1:]
    bf16 = resolve_bf16("auto", "cpu")
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)

    def step() -> float:
        start = time.perf_counter()
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss, _ = model.loss(data)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        return time.perf_counter() - start

    step()  # warm-up
    return [step() for _ in range(repeats)]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch threads per child (default 1)")
    ap.add_argument("--batch", type=int, default=64, help="windows per step (default 64, the recipe's)")
    ap.add_argument(
        "--heads", action="store_true", help="with the Local and Dynamic heads (the recipe runs them every 4th step)"
    )
    ap.add_argument("--repeats", type=int, default=3, help="timed steps per child (default 3)")
    ap.add_argument("--rounds", type=int, default=2, help="times each variant runs, interleaved (default 2)")
    ap.add_argument("--histories", help="window lengths to compare instead of the variants, e.g. 7,3,2,1")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        name, _, history = args.child.partition("@")
        keep, query_side = VARIANTS[name]
        print(
            json.dumps(child(keep, query_side, args.threads, args.batch, args.heads, args.repeats, int(history or 0)))
        )
        return
    names = [f"both@{h}" for h in args.histories.split(",")] if args.histories else list(VARIANTS)
    times: dict[str, list[float]] = {name: [] for name in names}
    for _ in range(args.rounds):
        for name in names:
            cmd = [
                sys.executable,
                __file__,
                "--child",
                name,
                "--threads",
                str(args.threads),
                "--batch",
                str(args.batch),
                "--repeats",
                str(args.repeats),
            ] + (["--heads"] if args.heads else [])
            out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
            times[name] += json.loads(out.strip().splitlines()[-1])
    with open("/proc/loadavg") as f:
        load = f.read().split()[:3]
    first = times[names[0]]
    base = sorted(first)[len(first) // 2]
    print(
        f"tiny fine-tune step, {args.batch} windows, {args.threads} thread(s), heads {'on' if args.heads else 'off'}, "
        f"load average {' '.join(load)}"
    )
    for name, ts in times.items():
        med = sorted(ts)[len(ts) // 2]
        label = f"history {name.split('@')[1]}" if "@" in name else name
        print(f"  {label:<11} {med * 1000:8.0f} ms  {args.batch / med:6.1f} windows/s  {base / med:5.2f}x")


if __name__ == "__main__":
    main()
