"""Print a module-by-module parameter count of a preset: `python -m palm.model.summary --preset paper`."""

from __future__ import annotations

import argparse

from palm.config import PRESETS, preset
from palm.model.palm import PALM

PARTS = [
    ("image encoder (frozen)", "vision"),
    ("perceiver resampler", "resampler"),
    ("view projections", ("latent_proj", "cls_proj", "view_embed")),
    ("text + state tokens", ("text_proj", "pose_proj", "gripper_proj", "state_mlp")),
    ("queries + step embedding", ("affordance_queries", "action_queries", "step_embed")),
    ("GPT-2 backbone", "backbone"),
    ("stage head + embedding", ("stage_head", "stage_embed")),
    ("DiT decoder", "dit"),
    ("affordance heads (training only)", "heads"),
]


def count(model: PALM, names) -> tuple[int, int]:
    names = (names,) if isinstance(names, str) else names
    total = trainable = 0
    for name, p in model.named_parameters():
        if name.split(".")[0] in names:
            total += p.numel()
            trainable += p.numel() if p.requires_grad else 0
    return total, trainable


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="Parameter count of a PALM preset, per module, against the paper's 68M trainable.")
    ap.add_argument("--preset", default="paper", choices=sorted(PRESETS), help="which preset to count (default: paper)")
    args = ap.parse_args(argv)
    model = PALM(preset(args.preset), with_heads=True)
    print(f"PALM preset {args.preset!r}")
    print(f"{'module':36s} {'params':>12s} {'trainable':>12s}")
    for label, names in PARTS:
        total, trainable = count(model, names)
        print(f"{label:36s} {total / 1e6:11.2f}M {trainable / 1e6:11.2f}M")
    trainable = sum(p.numel() for p in model.parameters() if p.requires_grad)
    heads = sum(p.numel() for p in model.heads.parameters())
    print(f"{'trainable, all':36s} {'':12s} {trainable / 1e6:11.2f}M")
    print(f"{'trainable, served (no heads)':36s} {'':12s} {(trainable - heads) / 1e6:11.2f}M")
    print("paper (Appendix A): 68M trainable")


if __name__ == "__main__":
    main()
