"""What palm-eval and palm-demo ask their own palm-serve to serve: --ckpt DIR, --preset P --random-init,
or (neither) the shipped checkpoint. One set of flags, one check, the palm-serve arguments."""

from __future__ import annotations

import argparse

from palm_client.usage import UsageError

PRESETS = ("tiny", "paper")


def add_served_model_args(group, ckpt_help: str, random_init_help: str) -> None:
    group.add_argument("--ckpt", metavar="DIR", help=ckpt_help)
    group.add_argument("--preset", choices=list(PRESETS), help="with --random-init: the model size preset")
    group.add_argument("--random-init", nargs="?", const=True, default=None, metavar="PRESET", help=random_init_help)


def check_served_model(args: argparse.Namespace) -> None:
    """Fold the older form --random-init PRESET into --preset, and refuse combinations that name no
    single model (in place; UsageError names the flag)."""
    if isinstance(args.random_init, str):
        if args.random_init not in PRESETS:
            raise UsageError("--random-init", f"expected the preset tiny or paper, got {args.random_init!r}")
        if args.preset and args.preset != args.random_init:
            raise UsageError("--random-init", f"names preset {args.random_init}, --preset says {args.preset}")
        args.preset, args.random_init = args.random_init, True
    if args.random_init and not args.preset:
        raise UsageError("--random-init", "needs a model size: add --preset tiny (or paper)")
    if args.preset and not args.random_init:
        raise UsageError("--preset", f"{args.preset} needs --random-init (or serve a checkpoint with --ckpt DIR)")
    if args.random_init and args.ckpt:
        raise UsageError("--random-init", "serves random weights, --ckpt a checkpoint: give one of them")


def served_model_args(args: argparse.Namespace) -> list[str]:
    """The palm-serve arguments of a checked namespace: [] serves the shipped checkpoint."""
    if args.random_init:
        return ["--preset", args.preset, "--random-init"]
    return ["--ckpt", args.ckpt] if args.ckpt else []
