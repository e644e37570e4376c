"""palm-train: train PALM from an episode dataset.

    palm-train mae    --config train.yaml [key=value ...]   pre-train the tiny image encoder (MAE)
    palm-train policy --config train.yaml [key=value ...]   train the policy (stage=pretrain|finetune)

Overrides use dotted keys and YAML values: `steps=500 lr=3e-4 model.backbone.depth=2`.
Multi-GPU / multi-node: `torchrun --nproc-per-node N -m palm.train.cli policy ...` (DDP;
gloo on CPU, NCCL on GPU). Re-running with the same `out` resumes from `out/ckpt`.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pydantic import ValidationError

from palm.train.config import TrainConfig, load_train_config
from palm_client.usage import ArgumentParser, UsageError, from_validation_error, run_cli


def _fields_help() -> str:
    rows = [f"  {name:18s} {f.description or ''} ({'required' if f.is_required() else f'default: {f.get_default(call_default_factory=True)!r}'})"
            for name, f in TrainConfig.model_fields.items() if name not in ("mae",)]
    return "config fields:\n" + "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    return run_cli("palm-train", train, argv)


def train(argv: list[str] | None = None) -> None:
    ap = ArgumentParser(prog="palm-train", description=__doc__, epilog=_fields_help(), formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("command", choices=["mae", "policy"], help="mae: pre-train the tiny image encoder; policy: train PALM")
    ap.add_argument("--config", help="YAML or JSON file with the fields below")
    ap.add_argument("overrides", nargs="*", help="key=value overrides applied on top of --config")
    args = ap.parse_intermixed_args(argv)  # overrides may come before or after --config
    try:
        cfg = load_train_config(args.config, args.overrides)
    except ValidationError as exc:  # a config error is a usage error: say which field, and where to set it
        raise from_validation_error(exc, name_of=lambda path: path, file=None,
                                    hint="; set it in the --config file or as FIELD=VALUE") from None
    except (OSError, ValueError) as exc:
        raise UsageError("--config", str(exc).splitlines()[0][:300]) from None

    import torch

    from palm.allocator import keep_freed_memory

    keep_freed_memory()  # a step frees and re-allocates the same large tensors: keep their pages
    torch.manual_seed(cfg.seed)
    if args.command == "mae":
        from palm.train.config import resolve_bf16
        from palm.train.mae import pretrain_mae
        from palm.train.trainer import model_config

        out = Path(cfg.out) / "vision_encoder.safetensors"
        pretrain_mae(cfg.data, model_config(cfg).vision, cfg.mae, out, seed=cfg.seed, bf16=resolve_bf16(cfg.bf16, cfg.device))
        print(f"wrote {out}; train the policy with vision_weights={out}")
        return
    from palm.train.trainer import Trainer

    trainer = Trainer(cfg)
    history = trainer.fit()
    if trainer.rank == 0:
        last = history[-1] if history else {}
        print(f"checkpoint: {trainer.ckpt_dir}  step {trainer.step}  " + " ".join(f"{k}={v:.4f}" for k, v in last.items()))


if __name__ == "__main__":
    raise SystemExit(main())
