"""The accuracy cost of a faster serving configuration: its actions against fp32's, Act for Act.

    python -m palm.precision_budget --ckpt palm/assets/checkpoints/fruit-tiny --acts 100
    python -m palm.precision_budget --preset paper --acts 20 --variants int8,int8-dynamic

Every variant (DTYPE[-compiled][-onnx|-onnx-int8], as palm-bench's) and the fp32 eager reference step the same fixed
episodes (`--acts` Acts in episodes of `--episode-len`: seeded random camera images, states drawn
around the checkpoint's normalizer mean, the same DiT noise), and the report gives, per variant,
the max and mean absolute difference of the actions (and of the progress) over all Acts (and the
max per action dimension), beside
the spread of the fp32 actions (their std per dimension, averaged) for scale. The onnx variants
also give the max difference of the encoder features. Random-init presets start the DiT at
adaLN-Zero (it predicts zero, so every precision gives the same actions): `--preset` re-draws those
zero-initialised layers (std 0.02) so the difference shows.
"""

from __future__ import annotations

import argparse
import json
import os

import numpy as np


def observations(policy, acts: int, seed: int = 0):
    """`acts` (images, state) pairs, fixed by `seed`."""
    rng = np.random.default_rng(seed)
    norm = policy.model.normalizer
    mean, std = norm.pose_mean.float().cpu().numpy(), norm.pose_std.float().cpu().numpy()
    size = policy.spec.cameras[0][1]
    for _ in range(acts):
        images = {name: rng.integers(0, 256, (size, size, 3), dtype=np.uint8) for name, _, _ in policy.spec.cameras}
        pose = mean + std * rng.normal(0, 1, mean.shape)
        yield images, np.concatenate([pose, [float(rng.integers(0, 2))]]).astype(np.float32)


def episode_outputs(policy, acts: int, episode_len: int) -> dict[str, np.ndarray]:
    actions, progress = [], []
    ep = None
    for i, (images, state) in enumerate(observations(policy, acts)):
        if i % episode_len == 0:
            ep = policy.new_episode("put the pineapple on the white plate", seed=i // episode_len)
        res = policy.step(ep, images, state)
        actions.append(res.actions)
        progress.append(res.progress)
    return {"actions": np.stack(actions), "progress": np.stack(progress)}


def budget(reference: dict, other: dict) -> dict:
    da = np.abs(other["actions"] - reference["actions"])
    dp = np.abs(other["progress"] - reference["progress"])
    return {
        "actions_max": float(da.max()),
        "actions_mean": float(da.mean()),
        "progress_max": float(dp.max()),
        "progress_mean": float(dp.mean()),
        "actions_max_by_dim": da.reshape(-1, da.shape[-1]).max(0).tolist(),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m palm.precision_budget",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--ckpt", help="checkpoint directory")
    src.add_argument("--preset", choices=["tiny", "paper"], help="random weights of this preset")
    p.add_argument(
        "--variants", default="int8,int8-dynamic,fp32-onnx", help="DTYPE[-compiled][-onnx|-onnx-int8] comma list"
    )
    p.add_argument("--acts", type=int, default=100, help="Acts compared (default: 100)")
    p.add_argument("--episode-len", type=int, default=20, help="Acts per episode (default: 20)")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="also write the figures here")
    args = p.parse_args(argv)
    import torch

    from palm.policy import PALMPolicy
    from palm_client.bench.runs import parse_variant

    torch.set_num_threads(args.threads)
    if args.ckpt:
        base = PALMPolicy.from_checkpoint(args.ckpt)
    else:
        base = PALMPolicy.random_init(args.preset)
        gen = torch.Generator().manual_seed(1)
        with torch.no_grad():
            for param in base.model.dit.parameters():
                if not param.any():  # adaLN-Zero and the final layer: give them values
                    param.copy_(torch.randn(param.shape, generator=gen) * 0.02)
    reference = episode_outputs(base, args.acts, args.episode_len)
    spread = float(reference["actions"].reshape(-1, reference["actions"].shape[-1]).std(0).mean())
    report = {
        "source": args.ckpt or f"{args.preset} random init",
        "acts": args.acts,
        "fp32_action_std": spread,
        "load_avg": list(os.getloadavg()),
        "variants": {},
    }
    print(f"{report['source']}: {args.acts} Acts vs fp32 eager; fp32 actions' std (mean over dims) {spread:.4f}")
    for v in args.variants.split(","):
        dtype, _, runtime, compiled = parse_variant(v)
        policy = PALMPolicy(base.model, base.text_encoder, dtype=dtype, encoder_runtime=runtime)
        if compiled:
            policy.compile_stages()
        row = budget(reference, episode_outputs(policy, args.acts, args.episode_len))
        if runtime != "torch":
            images = next(observations(base, 1))[0]
            batch = torch.from_numpy(np.stack([images[c] for c, _, _ in base.spec.cameras]))[None]
            with torch.inference_mode():
                row["features_max"] = float((policy.vision_features(batch) - base.vision_features(batch)).abs().max())
        report["variants"][v] = row
        extra = f", features max {row['features_max']:.2e}" if "features_max" in row else ""
        dims = " ".join(f"{x:.1e}" for x in row["actions_max_by_dim"])
        print(
            f"  {v:18s} actions max {row['actions_max']:.2e} mean {row['actions_mean']:.2e} (max by dim: {dims}) | "
            f"progress max {row['progress_max']:.2e} mean {row['progress_mean']:.2e}{extra}",
            flush=True,
        )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
