"""Training cost of each affordance head: forward + backward of its loss, per batch.

    OMP_NUM_THREADS=1 python benchmarks/affordance_heads.py --preset tiny --batch 32

Each head gets the inputs `PALM.loss` gives it for one supervised step per window (the default
`affordance.supervised_steps = "last"`): its query group (b, q, D), the frame's frozen patch
tokens (b, C, P, Dv), and random targets of the right shapes. Prints the median and the fastest
of `--repeats` timed calls after `--warmup` calls, in milliseconds, one row per head.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from palm.config import PRESETS, preset
from palm.model.affordance import AffordanceHeads


def head_losses(cfg, batch: int) -> dict[str, callable]:
    a, c = cfg.affordance, len(cfg.cameras)
    s, p, dv, d = a.map_size, cfg.vision.num_patches, cfg.vision.width, cfg.backbone.width
    heads = AffordanceHeads(a, d, c, cfg.vision.grid, dv)
    q = {name: torch.randn(batch, a.queries_per_group, d, requires_grad=True) for name in ("global", "local", "spatial", "dynamic")}
    patches, future_patches = torch.randn(batch, c, p, dv), torch.randn(batch, c, p, dv)
    mask = (torch.rand(batch, c, s, s) > 0.8).float()
    heat, frame = torch.rand(batch, c, s, s), torch.rand(batch, c, s, s, 3)
    points, valid = torch.rand(batch, c, 3, 2), torch.ones(batch, c, 3, dtype=torch.bool)
    region = torch.rand(batch, c, s, s)
    return {
        "global": lambda: heads.global_.loss(heads.global_(q["global"]), mask, future_patches),
        "local": lambda: heads.local.loss(heads.local(q["local"], patches, region), heat),
        "spatial": lambda: heads.spatial.loss(heads.spatial(q["spatial"]), points, valid),
        "dynamic": lambda: heads.dynamic.loss(q["dynamic"], patches, frame, mask),
    }


def time_ms(fn, warmup: int, repeats: int) -> list[float]:
    for _ in range(warmup):
        fn().mean().backward()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn().mean().backward()
        out.append(1e3 * (time.perf_counter() - t0))
    return out


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--preset", default="tiny", choices=sorted(PRESETS), help="model size preset")
    p.add_argument("--batch", type=int, default=32, help="windows per batch (one supervised step each)")
    p.add_argument("--warmup", type=int, default=3, help="untimed calls per head")
    p.add_argument("--repeats", type=int, default=10, help="timed calls per head")
    args = p.parse_args(argv)
    torch.manual_seed(0)
    cfg = preset(args.preset)
    print(f"preset {args.preset}, batch {args.batch}, torch threads {torch.get_num_threads()}: forward + backward per call, ms")
    print(f"{'head':<8} {'median':>8} {'min':>8}")
    for name, fn in head_losses(cfg, args.batch).items():
        ts = time_ms(fn, args.warmup, args.repeats)
        print(f"{name:<8} {statistics.median(ts):8.1f} {min(ts):8.1f}")


if __name__ == "__main__":
    main()
