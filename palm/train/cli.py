"""palm-train: train PALM from an episode dataset.

    palm-train mae    --config train.yaml [key=value ...]   pre-train the tiny image encoder (MAE)
    palm-train policy --config train.yaml [key=value ...]   train the policy (stage=pretrain|finetune)

Overrides use dotted keys and YAML values: `steps=500 lr=3e-4 model.backbone.depth=2`.
Multi-GPU / multi-node: `torchrun --nproc-per-node N -m palm.train.cli policy ...` (DDP;
gloo on CPU, NCCL on GPU). Re-running with the same `out` resumes from `out/ckpt`.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from palm.train.config import TrainConfig, load_train_config


def _fields_help() -> str:
    rows = [f"  {name:18s} {f.description or ''} (default: {f.default!r})" for name, f in TrainConfig.model_fields.items() if name not in ("mae",)]
    return "config fields:\n" + "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="palm-train", description=__doc__, epilog=_fields_help(), formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=["mae", "policy"], help="mae: pre-train the tiny image encoder; policy: train PALM")
    ap.add_argument("--config", help="YAML or JSON file with the fields below")
    ap.add_argument("overrides", nargs="*", help="key=value overrides applied on top of --config")
    args = ap.parse_intermixed_args(argv)  # overrides may come before or after --config
    try:
        cfg = load_train_config(args.config, args.overrides)
    except Exception as e:  # a config error is a usage error: say which field
        print(f"palm-train: {e}", file=sys.stderr)
        raise SystemExit(2)

    import torch

    torch.manual_seed(cfg.seed)
    if args.command == "mae":
        from palm.train.mae import pretrain_mae
        from palm.train.trainer import model_config

        out = Path(cfg.out) / "vision_encoder.safetensors"
        pretrain_mae(cfg.data, model_config(cfg).vision, cfg.mae, out, seed=cfg.seed, bf16=cfg.bf16)
        print(f"wrote {out}; train the policy with vision_weights={out}")
        return
    from palm.train.trainer import Trainer

    trainer = Trainer(cfg)
    history = trainer.fit()
    if trainer.rank == 0:
        last = history[-1] if history else {}
        print(f"checkpoint: {trainer.ckpt_dir}  step {trainer.step}  " + " ".join(f"{k}={v:.4f}" for k, v in last.items()))


if __name__ == "__main__":
    main()
