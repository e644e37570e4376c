"""Checkpoint directories: `config.json` + `model.safetensors` (+ the frozen encoder files).

Layout of a checkpoint directory:

    config.json              {"format", "model_name", "config": PALMConfig, "encoders": {...},
                              "train": resolved training config or null}
    model.safetensors        trainable weights + normalizer buffers (never the training heads)
    vision_encoder.safetensors   only when the frozen image encoder is ours (the `tiny` preset)
    heads.safetensors        training-only affordance heads (optional; for resuming training)

`encoders.vision` records where the frozen image encoder comes from and its sha256: either the
file beside the config (`vision_encoder.safetensors`), the official MAE file by path, or
`random` for random-init serving. `encoders.text` records the text encoder's files likewise.
Loading never unpickles: safetensors for ours, `torch.load(weights_only=True)` for MAE.

A checkpoint is data from elsewhere, so loading trusts it little: every file it names must lie
inside the checkpoint directory (no `../`, no absolute path) unless the operator names that file
explicitly (`vision_weights`, `text_dir`), and the model it describes is bounded in size
(MAX_PARAMETERS, MAX_DEPTH, MAX_IMAGE_SIZE) before anything is allocated.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import torch
from pydantic import ValidationError
from safetensors.torch import load_file, save_file

from palm.config import INSTRUCTION_MODES, MAX_SAMPLE_DRAWS, InstructionMode, PALMConfig, SwitchConfig
from palm.model.palm import PALM
from palm.model.text import TextEncoder, build_text_encoder
from palm.model.vision import load_mae_into

FORMAT = "palm-checkpoint/1"
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"
VISION_FILE = "vision_encoder.safetensors"
HEADS_FILE = "heads.safetensors"
DEFAULT_CHECKPOINT = Path(__file__).parent / "assets" / "checkpoints" / "fruit-tiny"
MAX_PARAMETERS = 2_000_000_000  # about 8 GB of fp32 weights: beyond that a config.json is refused
MAX_DEPTH = 64                  # layers of any one transformer
MAX_IMAGE_SIZE = 1024           # pixels per side


def inside(directory: Path, name: str, field: str) -> Path:
    """`directory / name`, refused (ValueError naming `field`) unless it stays inside `directory`."""
    root = directory.resolve()
    path = (root / name).resolve()
    if not path.is_relative_to(root):
        raise ValueError(f"ckpt: {field} = {str(name)[:200]!r} points outside the checkpoint directory {directory}; "
                         "files a checkpoint names must lie inside it (or be given explicitly to palm-serve)")
    return path


def check_model_size(cfg: PALMConfig) -> None:
    """Refuse a config.json that describes an absurdly large model, before any tensor is allocated."""
    blocks = {"vision": cfg.vision, "resampler": cfg.resampler, "backbone": cfg.backbone, "dit": cfg.dit}
    for name, block in blocks.items():
        if block.depth > MAX_DEPTH:
            raise ValueError(f"ckpt: {name}.depth = {block.depth} exceeds {MAX_DEPTH}")
    if cfg.vision.image_size > MAX_IMAGE_SIZE:
        raise ValueError(f"ckpt: vision.image_size = {cfg.vision.image_size} exceeds {MAX_IMAGE_SIZE}")
    # a transformer block holds about 12 * width^2 weights
    estimate = sum(12 * b.width ** 2 * b.depth for b in blocks.values())
    estimate += 12 * cfg.affordance.decoder_width ** 2 * cfg.affordance.decoder_depth * 4
    if estimate > MAX_PARAMETERS:
        raise ValueError(f"ckpt: the config describes about {estimate / 1e9:.1f}G parameters; at most "
                         f"{MAX_PARAMETERS / 1e9:.0f}G are served (widths and depths in config.json)")


def file_sha256(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def default_checkpoint_dir() -> Path:
    """The trained `tiny` fruit-table checkpoint shipped inside the package."""
    if not (DEFAULT_CHECKPOINT / CONFIG_FILE).is_file():
        raise FileNotFoundError(
            f"no default checkpoint is installed at {DEFAULT_CHECKPOINT}; pass --ckpt DIR, or --preset tiny --random-init to serve random weights"
        )
    return DEFAULT_CHECKPOINT


def _contiguous(state: dict[str, torch.Tensor], dtype: torch.dtype | None = None) -> dict[str, torch.Tensor]:
    """CPU, contiguous; floats cast to `dtype` when given, except the normalizer's statistics."""
    out = {}
    for k, v in state.items():
        v = v.detach().contiguous().cpu()
        if dtype is not None and v.is_floating_point() and not k.startswith("normalizer."):
            v = v.to(dtype)
        out[k] = v
    return out


def save_checkpoint(model: PALM, directory: str | Path, text_encoder: TextEncoder | None = None, train_config: dict | None = None,
                    model_name: str | None = None, vision_source: dict | None = None, with_heads: bool = True,
                    storage_dtype: torch.dtype | None = None) -> Path:
    """Write a checkpoint directory; returns its path.

    `storage_dtype=torch.bfloat16` halves the files (weights are cast back to fp32 on load).
    """
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    save_file(_contiguous(model.serving_state_dict(), storage_dtype), str(out / WEIGHTS_FILE))
    if model.cfg.vision.frozen and vision_source is None:
        save_file(_contiguous(model.vision.state_dict(), storage_dtype), str(out / VISION_FILE))
        vision_source = {"kind": "file", "file": VISION_FILE, "sha256": file_sha256(out / VISION_FILE)}
    if with_heads and model.heads is not None:
        save_file(_contiguous(model.heads.state_dict(), storage_dtype), str(out / HEADS_FILE))
    meta = {
        "format": FORMAT,
        "storage_dtype": str(storage_dtype or torch.float32).replace("torch.", ""),
        "model_name": model_name or f"palm-{model.cfg.preset}",
        "config": model.cfg.model_dump(by_alias=True),
        "encoders": {"vision": vision_source or {"kind": "trainable"}, "text": text_encoder.source() if text_encoder else {"kind": model.cfg.text.kind}},
        "train": train_config,
    }
    (out / CONFIG_FILE).write_text(json.dumps(meta, indent=2))
    for f in out.glob("*.safetensors"):
        f.chmod(0o644)  # safetensors writes 0600; a packaged or shared checkpoint must be readable
    return out


def read_meta(directory: str | Path) -> dict:
    path = Path(directory) / CONFIG_FILE
    if not path.is_file():
        raise FileNotFoundError(f"ckpt: {Path(directory)} is not a PALM checkpoint (no {CONFIG_FILE})")
    if path.stat().st_size > 1 << 20:
        raise ValueError(f"ckpt: {path} is over 1 MiB; not a PALM {CONFIG_FILE}")
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"ckpt: {path} is not valid JSON ({exc})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        meta = meta if isinstance(meta, dict) else {}
        raise ValueError(f"ckpt: {path} has format {meta.get('format')!r}, expected {FORMAT!r}")
    return meta


def load_checkpoint(directory: str | Path, with_heads: bool = False, vision_weights: str | None = None,
                    text_dir: str | None = None, confine: bool = False) -> tuple[PALM, dict]:
    """Build the model from `config.json`, load its weights; returns (model, meta).

    `vision_weights` is where the official MAE file lies on this machine, `text_dir` the CLIP text
    model's directory. `confine` (palm-serve): every other file the checkpoint names must lie inside
    its directory; without it (the trainer reading its own runs) recorded absolute paths are followed.
    """
    directory = Path(directory)
    meta = read_meta(directory)
    try:
        tree = meta.get("config")
        if isinstance(tree, dict):  # checkpoints from before `history_stride` existed were trained on consecutive steps
            tree = {"history_stride": 1, **tree}
        cfg = PALMConfig.model_validate(tree)
    except ValidationError as exc:
        first = exc.errors()[0]
        raise ValueError(f"ckpt: {CONFIG_FILE} config.{'.'.join(map(str, first['loc']))}: {first['msg']}") from None
    check_model_size(cfg)
    if text_dir is not None:
        cfg = cfg.model_copy(update={"text": cfg.text.model_copy(update={"path": str(text_dir)})})
    elif cfg.text.path is not None and confine:
        path = inside(directory, cfg.text.path, "config.text.path (pass --text-dir DIR to use it)")
        cfg = cfg.model_copy(update={"text": cfg.text.model_copy(update={"path": str(path)})})
    model = PALM(cfg, with_heads=with_heads)
    state = load_file(str(directory / WEIGHTS_FILE))
    missing, unexpected = model.load_state_dict(state, strict=False)
    allowed_missing = {k for k in model.state_dict() if k.startswith(("vision.", "heads."))}
    bad_missing = sorted(set(missing) - allowed_missing)
    if bad_missing or unexpected:
        raise ValueError(f"ckpt: {directory / WEIGHTS_FILE} does not match the config: missing {bad_missing[:5]}, unexpected {list(unexpected)[:5]}")
    src = meta.get("encoders", {}).get("vision", {})
    if src.get("kind") == "file":
        path = inside(directory, src["file"], "encoders.vision.file") if confine else directory / src["file"]
        if file_sha256(path) != src["sha256"]:
            raise ValueError(f"ckpt: {path} does not match the sha256 recorded in {CONFIG_FILE}")
        model.vision.load_state_dict(load_file(str(path)), strict=True)
    elif src.get("kind") == "mae":
        if vision_weights:
            path = Path(vision_weights)
        elif confine:
            path = inside(directory, src["path"], "encoders.vision.path (pass --vision-weights PATH to use it)")
        else:
            path = Path(src["path"])
        if src.get("sha256") and file_sha256(path) != src["sha256"]:
            raise ValueError(f"vision.weights: {path} does not match the sha256 recorded in {directory / CONFIG_FILE}")
        load_mae_into(model.vision, path)
    if with_heads and (directory / HEADS_FILE).is_file():
        model.heads.load_state_dict(load_file(str(directory / HEADS_FILE)), strict=True)
    return model.eval(), meta


def trained_instruction_mode(meta: dict) -> InstructionMode:
    """The instruction the checkpoint's model was trained on (its training record's `instruction_mode`): "subtask"
    or "task" (palm.config.InstructionMode). Without a training record: "subtask" for a model that predicts
    progress, "task" for one that does not (nothing could switch its instruction)."""
    progress = (meta.get("config") or {}).get("predict_progress", True)
    mode = (meta.get("train") or {}).get("instruction_mode", "subtask" if progress else "task")
    if mode not in INSTRUCTION_MODES:
        raise ValueError(f"ckpt: {CONFIG_FILE} train.instruction_mode: expected one of {', '.join(INSTRUCTION_MODES)}, "
                         f"got {str(mode)[:40]!r}")
    return mode


def weights_hash(directory: str | Path) -> str:
    return file_sha256(Path(directory) / WEIGHTS_FILE)


def load_text_encoder(cfg: PALMConfig) -> TextEncoder:
    return build_text_encoder(cfg.text)


def export_for_serving(src: str | Path, dst: str | Path, storage_dtype: torch.dtype = torch.bfloat16,
                       with_heads: bool = False, sample_noise_scale: float | None = None,
                       switch: dict[str, float | int | None] | None = None, sample_draws: int | None = None) -> Path:
    """A serving-only copy of a checkpoint: no optimizer state, smaller floats, and no training heads
    unless `with_heads` (a copy to continue training from with `init_from=`). `sample_noise_scale`
    sets the copy's `dit.sample_noise_scale`, what palm-serve samples with unless --noise-scale says,
    and `sample_draws` its `dit.sample_draws` (--sample-draws);
    `switch` sets fields of the copy's subtask switch rule (palm.config.SwitchConfig), palm-serve's
    defaults for it."""
    model, meta = load_checkpoint(src, with_heads=with_heads)
    if sample_noise_scale is not None:
        model.cfg = model.cfg.with_noise_scale(sample_noise_scale)
    if sample_draws is not None:
        model.cfg = model.cfg.with_sample_draws(sample_draws)
    if switch:
        model.cfg = model.cfg.with_switch(**switch)
    return save_checkpoint(model, dst, load_text_encoder(model.cfg), train_config=meta.get("train"), model_name=meta["model_name"],
                           vision_source=None if meta["encoders"]["vision"]["kind"] == "file" else meta["encoders"]["vision"],
                           with_heads=with_heads, storage_dtype=storage_dtype)


def main(argv: list[str] | None = None) -> None:
    import argparse

    ap = argparse.ArgumentParser(prog="python -m palm.checkpoint", description="Export a training checkpoint for serving: "
                                 "drops the training-only heads and optimizer state, stores floats in bf16 (normalizer stays fp32).")
    ap.add_argument("src", help="training checkpoint directory (e.g. runs/fruit-tiny/ckpt)")
    ap.add_argument("dst", help="output directory")
    ap.add_argument("--dtype", choices=["bf16", "fp16", "fp32"], default="bf16", help="storage dtype of the weights (default bf16)")
    ap.add_argument("--with-heads", action="store_true", help="keep the training-only affordance heads: a copy to continue "
                    "training from (palm-train ... init_from=DST), e.g. to carry a run to another machine")
    ap.add_argument("--noise-scale", type=float, default=None, metavar="S",
                    help="the copy's dit.sample_noise_scale (0 to 1), palm-serve's default sampling noise (default: the source's)")
    ap.add_argument("--sample-draws", type=int, default=None, metavar="N",
                    help=f"the copy's dit.sample_draws (1 to {MAX_SAMPLE_DRAWS}): chunks sampled per Act, the medoid "
                    "served (default: the source's)")
    rule = ap.add_argument_group("the subtask switch rule palm-serve applies by default (palm-serve's flags of the same "
                                 "names override it; default: the source's)")
    for name, field in SwitchConfig.model_fields.items():  # one flag per field, named as palm-serve's
        kind = float if field.annotation is float else int  # done_confirm_acts is int | None
        rule.add_argument("--" + name.replace("_", "-"), dest=name, type=kind, default=None,
                          metavar="PHI" if kind is float else "N", help=field.description)
    args = ap.parse_args(argv)
    dtype = {"bf16": torch.bfloat16, "fp16": torch.float16, "fp32": torch.float32}[args.dtype]
    switch = {name: getattr(args, name) for name in SwitchConfig.model_fields if getattr(args, name) is not None}
    if args.noise_scale is not None and not 0 <= args.noise_scale <= 1:
        ap.error(f"--noise-scale: expected 0 to 1 (dit.sample_noise_scale), got {args.noise_scale}")
    if args.sample_draws is not None and not 1 <= args.sample_draws <= MAX_SAMPLE_DRAWS:
        ap.error(f"--sample-draws: expected 1 to {MAX_SAMPLE_DRAWS} (dit.sample_draws), got {args.sample_draws}")
    try:  # checked before the checkpoint is read, so the error names the flag
        SwitchConfig(**switch)
    except ValidationError as exc:
        err = exc.errors()[0]
        ap.error(f"--{str(err['loc'][-1]).replace('_', '-')}: {err['msg']}, got {err.get('input')!r}")
    out = export_for_serving(args.src, args.dst, dtype, with_heads=args.with_heads,
                             sample_noise_scale=args.noise_scale, switch=switch, sample_draws=args.sample_draws)
    size = sum(f.stat().st_size for f in out.iterdir()) / 1e6
    print(f"wrote {out} ({size:.1f} MB)")


if __name__ == "__main__":
    main()
