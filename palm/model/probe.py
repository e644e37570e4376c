"""The layout probe: how linearly the fruits' table positions can be read from a model's tokens.

    OMP_NUM_THREADS=1 python -m palm.model.probe --data /work/data/fruit1000 \\
        --ckpt palm/assets/checkpoints/fruit-tiny --fit 160 800 --held-out 200

For the first frame of each episode it takes (1) the frozen encoder's tokens (CLS + patches,
flattened) and (2) the checkpoint's frame tokens (`PALM.frame_tokens`: resampler latents and CLS
projected to the backbone width, what the backbone sees), of both views and of each view alone,
and fits a ridge regression from each to the xy of the three fruits (6 targets, metres; with
`--target pineapple-yaw`, to the pineapple's axis modulo pi as sin 2y, cos 2y; with `--target
pineapple-turn`, from the first frame above the pineapple instead, to the turn the tool still has to
make there). Fitting uses the first N episodes (N layouts: each episode is one seed); the score is
R2 (mean over the targets) on the last
`--held-out` episodes, which no fit saw. The ridge strength is chosen per fit by leave-one-out
error on the fitting layouts only.

The first-frame positions are not stored in the dataset: they are re-created from each episode's
seed and variant by the simulator's `reset` (no rendering), and the reset's robot state is checked
against the episode's first recorded state, so a simulator that changed since the data were
collected fails loudly instead of probing the wrong layout.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Sequence

import numpy as np
import torch

from palm.checkpoint import load_checkpoint, load_text_encoder
from palm.data.format import EpisodeDataset
from palm.sim import FruitTableEnv
from palm.sim.scene import FRUITS
from palm_client.usage import ArgumentParser, UsageError, at_least, flag_first, run_cli

PROG = "python -m palm.model.probe"

RIDGE_GRID = np.logspace(-4, 4, 33)  # ridge strength, relative to the mean kernel diagonal
STATE_TOLERANCE = 1e-4  # |reset state - recorded first state|: the same layout
ABOVE_RADIUS = 0.04  # metres (xy) from the pineapple: the tool is above it (the recipe's palm-collect --turn-within 0.04)
ABOVE_HEIGHT = 0.1  # metres: the tool's height over the table while it hovers, before the descent


# ------------------------------------------------------------------------------------------
# Targets: the fruits' first-frame xy, from the simulator
# ------------------------------------------------------------------------------------------

def first_frame_layouts(ds: EpisodeDataset, episodes: Sequence[int]) -> np.ndarray:
    """Episode indices -> fruit xy at the first frame, (n, F, 2) metres, fruits in `palm.sim.scene.FRUITS` order."""
    return first_frame_targets(ds, episodes, lambda env: [env.body_pose(fr.name)[0][:2] for fr in FRUITS])


def first_frame_pineapple_yaws(ds: EpisodeDataset, episodes: Sequence[int]) -> np.ndarray:
    """Episode indices -> the pineapple's grasp yaw y at the first frame as (sin 2y, cos 2y), (n, 1, 2): the
    capsule's axis modulo pi (`palm.sim.expert.capsule_grasp_yaw`) on the unit circle, without the jump at +-pi/2."""
    from palm.sim.expert import capsule_grasp_yaw

    def read(env: FruitTableEnv) -> list[list[float]]:
        y = capsule_grasp_yaw(env.object_axis("pineapple"))
        return [[np.sin(2 * y), np.cos(2 * y)]]

    return first_frame_targets(ds, episodes, read)


def pineapple_pose(env: FruitTableEnv) -> list[float]:
    """x, y and grasp yaw of the pineapple (the first frame's, after `first_frame_targets`' reset)."""
    from palm.sim.expert import capsule_grasp_yaw

    pos, _ = env.body_pose("pineapple")
    return [float(pos[0]), float(pos[1]), capsule_grasp_yaw(env.object_axis("pineapple"))]


def above_pineapple_steps(ds: EpisodeDataset, episodes: Sequence[int], poses: np.ndarray) -> list[int]:
    """Per episode, the first step of its first subtask (the pineapple pick) with the tool within
    `ABOVE_RADIUS` (xy) of the pineapple's first-frame position and `ABOVE_HEIGHT` over the table: where the
    wrist camera looks down at it, before the descent. poses (n, 3): `pineapple_pose` of each episode."""
    steps = []
    for e, (x, y, _) in zip(episodes, poses):
        f = ds.episode(e)
        first = f.stage == f.stage[0]
        near = np.hypot(f.state[:, 0] - x, f.state[:, 1] - y) < ABOVE_RADIUS
        hits = np.flatnonzero(first & near & (f.state[:, 2] > ABOVE_HEIGHT))
        if len(hits) == 0:
            raise ValueError(f"episode {e} ({f.path}): the tool never comes within {ABOVE_RADIUS} m above the pineapple "
                             "in the first subtask; the turn target needs a pineapple pick first")
        steps.append(int(hits[0]))
    return steps


def pineapple_turns(ds: EpisodeDataset, episodes: Sequence[int]) -> tuple[np.ndarray, list[int]]:
    """Episode indices -> (the turn the tool still has to make, (n, 1, 2) as (sin 2d, cos 2d), d = grasp yaw -
    tool yaw, modulo pi; the step each is read at, `above_pineapple_steps`)."""
    poses = first_frame_targets(ds, episodes, pineapple_pose)  # (n, 3)
    steps = above_pineapple_steps(ds, episodes, poses)
    tool_yaw = np.array([ds.episode(e).state[t, 5] for e, t in zip(episodes, steps)])
    d = poses[:, 2] - tool_yaw
    return np.stack([np.sin(2 * d), np.cos(2 * d)], -1)[:, None], steps


def first_frame_targets(ds: EpisodeDataset, episodes: Sequence[int], read) -> np.ndarray:
    """Episode indices -> `read(env)` after the simulator's reset to each episode's first frame, stacked (n, ...);
    the reset's robot state must match the recorded first state."""
    env = FruitTableEnv(image_size=16, render_images=False)
    out = []
    try:
        for e in episodes:
            f = ds.episode(e)
            if f.seed < 0 or "name" not in f.variant:
                raise ValueError(f"episode {e} ({f.path}): no simulator seed/variant recorded; the probe needs simulator data")
            env.reset(seed=f.seed, options={"variant": f.variant["name"]})
            gap = float(np.abs(env.state() - f.state[0]).max())
            if gap > STATE_TOLERANCE:
                raise ValueError(f"episode {e} ({f.path}): the simulator's reset with seed {f.seed} gives a first state "
                                 f"{gap:.3g} away from the recorded one; the data come from another simulator version")
            out.append(read(env))
    finally:
        env.close()
    return np.array(out, dtype=np.float64)


# ------------------------------------------------------------------------------------------
# Features
# ------------------------------------------------------------------------------------------

@torch.inference_mode()
def first_frame_features(model, ds: EpisodeDataset, episodes: Sequence[int], batch: int = 32,
                         steps: Sequence[int] | None = None) -> dict[str, np.ndarray]:
    """Episode indices -> feature rows of their first frames (or of `steps`, one per episode): "encoder tokens" (n, C*(1+P)*Dv) and "frame tokens"
    (n, C*(L+1)*D) of all views, and the same of each view alone ("encoder tokens, base", ...).

    A conditioned resampler (`resampler.conditioned`) reads the frame as the server does: with that
    step's subtask instruction and state."""
    cams = model.cfg.cameras
    text = load_text_encoder(model.cfg) if model.cfg.resampler.conditioned else None
    parts: dict[str, list[np.ndarray]] = {}

    def add(name: str, per_view: torch.Tensor) -> None:  # per_view (b, C, tokens, width)
        parts.setdefault(name, []).append(per_view.flatten(1).float().numpy())
        if len(cams) > 1:
            for j, c in enumerate(cams):
                parts.setdefault(f"{name}, {c}", []).append(per_view[:, j].flatten(1).float().numpy())

    steps = [0] * len(episodes) if steps is None else list(steps)
    for lo in range(0, len(episodes), batch):
        rows = list(zip(episodes[lo : lo + batch], steps[lo : lo + batch]))
        imgs = np.stack([np.stack([ds.episode(e).images(c, [t])[0] for c in cams]) for e, t in rows])  # (b, C, H, W, 3)
        feats = model.vision_features(torch.from_numpy(imgs))  # (b, C, 1 + P, Dv)
        add("encoder tokens", feats)
        cond = None
        if text is not None:
            eps = [(ds.episode(e), t) for e, t in rows]
            text_tok = model.text_token(torch.stack([text.embed(f.subtask_instruction(t)) for f, t in eps]))  # (b, D)
            state_tok = model.state_token(torch.from_numpy(np.stack([f.state[t] for f, t in eps]).astype(np.float32)))
            cond = model.step_condition(text_tok, state_tok)  # (b, D)
        add("frame tokens", model.frame_tokens(feats, cond).unflatten(1, (len(cams), -1)))  # (b, C, L+1, D)
    return {k: np.concatenate(v) for k, v in parts.items()}


# ------------------------------------------------------------------------------------------
# Ridge regression (dual form: features far outnumber layouts) and R2
# ------------------------------------------------------------------------------------------

def loo_mse(s: np.ndarray, u: np.ndarray, yc: np.ndarray, lam: float) -> float:
    """Leave-one-out mean squared error of kernel ridge with an intercept, in closed form.

    s, u: eigenvalues and eigenvectors of the centred kernel (n,), (n, n); yc (n, k) centred targets.
    """
    shrink = s / (s + lam)  # (n,)
    fitted = u @ (shrink[:, None] * (u.T @ yc))
    h_diag = (u**2) @ shrink + 1 / len(yc)  # + the fitted intercept's leverage
    return float((((yc - fitted) / (1 - h_diag)[:, None]) ** 2).mean())


def fit_ridge(x: np.ndarray, y: np.ndarray, grid: np.ndarray = RIDGE_GRID) -> dict:
    """Standardize x, centre y, pick the ridge strength by leave-one-out error, return the fit.

    x (n, p), y (n, k). Kernel K = Z Z^T / p; with K = U diag(s) U^T, the hat matrix for strength
    lam is U diag(s / (s + lam)) U^T + 1 1^T / n (the intercept) and the leave-one-out residual is
    (y - y_hat) / (1 - H_ii).
    """
    mean, std = x.mean(0), x.std(0) + 1e-8
    z = (x - mean) / std  # (n, p)
    y_mean = y.mean(0)
    yc = y - y_mean
    k = z @ z.T / z.shape[1]  # (n, n)
    s, u = np.linalg.eigh(k)
    s = np.clip(s, 0, None)
    scale = s.mean()
    lam = min(grid * scale, key=lambda lam: loo_mse(s, u, yc, lam))
    alpha = u @ ((u.T @ yc) / (s + lam)[:, None])  # (n, k): dual coefficients
    weights = z.T @ alpha / z.shape[1]  # (p, k)
    return {"mean": mean, "std": std, "y_mean": y_mean, "weights": weights, "ridge": lam / scale}


def predict_ridge(fit: dict, x: np.ndarray) -> np.ndarray:
    return ((x - fit["mean"]) / fit["std"]) @ fit["weights"] + fit["y_mean"]


def r2_score(y: np.ndarray, pred: np.ndarray) -> float:
    """Mean over target columns of 1 - SS_res / SS_tot (0: the held-out mean; below 0: worse)."""
    ss_res = ((y - pred) ** 2).sum(0)
    ss_tot = ((y - y.mean(0)) ** 2).sum(0)
    return float((1 - ss_res / ss_tot).mean())


def probe(features: dict[str, np.ndarray], targets: np.ndarray, fit_sizes: Sequence[int], held_out: int) -> dict[str, dict[int, dict]]:
    """R2 on the last `held_out` rows of each feature set, fitted on the first N rows for each N."""
    y = targets.reshape(len(targets), -1)  # (n, F*2)
    test = slice(len(y) - held_out, len(y))
    out: dict[str, dict[int, dict]] = {}
    for name, x in features.items():
        out[name] = {}
        for n in fit_sizes:
            fit = fit_ridge(x[:n], y[:n])
            out[name][n] = {"r2": r2_score(y[test], predict_ridge(fit, x[test])),
                            "train_r2": r2_score(y[:n], predict_ridge(fit, x[:n])), "ridge": fit["ridge"], "dim": x.shape[1]}
    return out


# ------------------------------------------------------------------------------------------

def probe_cli(argv: list[str] | None = None) -> None:
    p = ArgumentParser(prog=PROG, description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, help="episode dataset directory made by palm-collect (read only)")
    p.add_argument("--ckpt", default="palm/assets/checkpoints/fruit-tiny", help="checkpoint directory (its frozen encoder and frame tokens)")
    p.add_argument("--fit", type=at_least(2), nargs="+", default=[160, 800], help="numbers of fitting layouts (the first N episodes)")
    p.add_argument("--held-out", type=at_least(2), default=200, help="held-out layouts: the dataset's last episodes")
    p.add_argument("--target", choices=sorted(TARGETS), default="layout",
                   help="what to read from the tokens: layout (the 3 fruits' xy), pineapple-yaw (the capsule's axis "
                   "modulo pi as sin 2y, cos 2y: what the grasp must turn to) or pineapple-turn (the turn the tool "
                   "still has to make, read at the first frame above the pineapple: data collected with palm-collect "
                   "--turn-within, where the tool arrives there unturned). Default layout")
    args = p.parse_args(argv)

    t0 = time.perf_counter()
    try:
        ds = EpisodeDataset(args.data)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError("--data", str(e)) from None
    need = max(args.fit) + args.held_out
    if need > len(ds):
        raise UsageError("--fit", f"{max(args.fit)} fitting + {args.held_out} held-out layouts need {need} episodes, {args.data} has {len(ds)}")
    try:
        model, _ = load_checkpoint(args.ckpt)
    except (FileNotFoundError, ValueError) as e:
        raise UsageError("--ckpt", flag_first(str(e)).removeprefix("--ckpt: ")) from None
    episodes = list(range(max(args.fit))) + list(range(len(ds) - args.held_out, len(ds)))
    try:
        targets = TARGETS[args.target][0](ds, episodes)
    except ValueError as e:
        raise UsageError("--data", str(e)) from None
    targets, steps = targets if isinstance(targets, tuple) else (targets, None)
    t1 = time.perf_counter()
    features = first_frame_features(model, ds, episodes, steps=steps)
    t2 = time.perf_counter()
    res = probe(features, targets, args.fit, args.held_out)
    frames = "first-frame" if steps is None else "above-the-pineapple"
    print(f"{args.target} probe: {args.ckpt} on {args.data}; ridge (LOO-chosen) from {frames} tokens to {TARGETS[args.target][1]};")
    print(f"R2 on {args.held_out} held-out layouts (train R2 in brackets); layouts {t1 - t0:.0f} s, features {t2 - t1:.0f} s, fits {time.perf_counter() - t2:.0f} s")
    print(f"{'features':<22} {'dim':>6} " + " ".join(f"{f'fit {n}':>16}" for n in args.fit))
    for name, rows in res.items():
        cells = " ".join(f"{r['r2']:>7.3f} [{r['train_r2']:.2f}]".rjust(16) for r in rows.values())
        print(f"{name:<22} {next(iter(rows.values()))['dim']:>6} {cells}")


TARGETS = {  # --target: (episode indices -> targets (n, k, 2) [, the step of each], what the line says)
    "layout": (first_frame_layouts, "the 3 fruits' xy"),
    "pineapple-yaw": (first_frame_pineapple_yaws, "the pineapple's axis (sin 2y, cos 2y)"),
    "pineapple-turn": (pineapple_turns, "the turn left to the grasp yaw (sin 2d, cos 2d)"),
}


def main(argv: list[str] | None = None) -> int:
    return run_cli(PROG, probe_cli, argv)


if __name__ == "__main__":
    raise SystemExit(main())
