"""The training configuration: one YAML/JSON file plus `key=value` overrides on the command line."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt

from palm.config import InstructionMode
from palm.data.sampler import LagProgress
from palm.hardware import native_bf16


class MAEConfig(BaseModel):
    """Pre-training of the `tiny` image encoder with the MAE objective (how the paper's ViT was trained)."""

    model_config = ConfigDict(extra="forbid")
    steps: PositiveInt = Field(3000, description="optimizer steps")
    batch_size: PositiveInt = Field(64, description="frames per step (both cameras pooled)")
    lr: PositiveFloat = Field(1.5e-3, description="peak learning rate")
    mask_ratio: float = Field(0.75, gt=0, lt=1, description="fraction of patches hidden from the encoder")
    decoder_width: PositiveInt = Field(128, description="MAE decoder width")
    decoder_depth: PositiveInt = Field(2, description="MAE decoder blocks")
    max_frames: PositiveInt = Field(20000, description="frames drawn from the dataset into memory")


class TrainConfig(BaseModel):
    """Everything `palm-train` needs; the resolved copy is recorded in the checkpoint."""

    model_config = ConfigDict(extra="forbid")
    data: str = Field(..., description="episode dataset directory (palm-collect output)")
    out: str = Field("runs/palm", description="output directory: checkpoints in out/ckpt, TensorBoard logs in out/tb")
    preset: str = Field("tiny", description="model preset to start from")
    model: dict[str, Any] = Field(default_factory=dict, description="overrides of the preset's PALMConfig fields (nested dicts)")
    stage: Literal["pretrain", "finetune"] = Field("finetune", description="pretrain: future frame + actions + progress; finetune: four affordance heads + actions + progress")
    init_from: str | None = Field(None, description="checkpoint to initialise from (e.g. the pretrain stage's)")
    vision_weights: str | None = Field(None, description="frozen image encoder file: our tiny MAE encoder (safetensors) or the official mae_pretrain_vit_base.pth")
    instruction_mode: InstructionMode = Field("subtask", description="condition on the subtask instruction (switched by the server) or the whole-task instruction")
    steps: PositiveInt = Field(2000, description="optimizer steps in total")
    batch_size: PositiveInt = Field(32, description="windows per step per process")
    lr: PositiveFloat = Field(1e-3, description="peak learning rate (paper: 1e-4 pretrain, 1e-3 finetune)")
    weight_decay: float = Field(1e-4, ge=0, description="AdamW weight decay, on 2-D weights only (paper: 1e-4)")
    betas: tuple[float, float] = Field((0.9, 0.95), description="AdamW betas")
    warmup_steps: int = Field(100, ge=0, description="linear warm-up before the cosine decay")
    min_lr_ratio: float = Field(0.05, ge=0, le=1, description="cosine floor as a fraction of lr")
    grad_clip: PositiveFloat = Field(1.0, description="global gradient-norm clip")
    bf16: bool | Literal["auto"] = Field("auto", description="bf16 autocast; auto: on where the device computes bf16 natively (CPUs with AMX or AVX-512 BF16, GPUs that support it), off elsewhere (on an AVX2 CPU bf16 matmuls are emulated, ~100x slower than fp32)")
    cache_features: bool = Field(True, description="encode every frame once with the frozen encoder and train on the cached features (a cnn_keypoints encoder: cache its 64 px input frames instead)")
    cache_dir: str | None = Field(None, description="where the frozen-feature cache and the flat training arrays live (default: out); runs on the same data can share one")
    workers: int = Field(1, ge=0, description="processes that build the flat training arrays the first time (batches are gathered in the main process, one ahead)")
    history_dropout: float = Field(0.0, ge=0, lt=1, description="share of training windows whose history is made still (every past step is the newest one, and only the newest is supervised), as at an episode's first step: the reach must then come from the frame, not from continuing the motion seen in the history")
    switch_lag_rate: float = Field(0.0, ge=0, le=1, description="share of the windows at a subtask's first switch_lag_steps steps shown as served before the switch: under the previous subtask's instruction, with progress 1 (complete), so the policy carries on, and says so, until the server switches")
    switch_lag_steps: int = Field(0, ge=0, description="how many steps into a subtask the server can still hold the previous instruction: up to one Act's chunk after the Act whose progress crossed the threshold, plus one chunk per extra confirming Act (0: no lag windows)")
    switch_lag_progress: LagProgress = Field("complete", description="the progress target of a switch-lag window's steps past the switch: complete (1: the previous subtask is done, so the model says so until the server switches) or unsupervised (no progress target there: the windows teach the actions only; the shipped recipe's stage 6 with complete called subtasks done early)")
    progress_dropout: float = Field(0.0, ge=0, lt=1, description="share of training windows whose DiT progress channel enters as pure noise and is not scored (as a step without a progress target): their actions are learnt without reading the noised progress target, the shortcut sampling never has")
    ema_decay: float = Field(0.0, ge=0, lt=1, description="serve an exponential moving average of the weights (0: off): out/ckpt, out/best, validation and the closed loop use the average, whose decay warms up as 1 - (1 + step) ** -ema_power up to this value (0.995: about the last 200 steps)")
    ema_power: PositiveFloat = Field(0.75, description="warm-up exponent of the average's decay (Diffusion Policy's 0.75)")
    turn_repeat: PositiveInt = Field(1, description="windows whose expert chunk turns the tool (a yaw step over palm.train.trainer.TURN_STEP, 0.15 rad) are drawn this many times per epoch (1: as often as any other)")
    heads_every: PositiveInt = Field(1, description="the expensive Local and Dynamic heads take part every N-th step (Global, Spatial, actions, progress and stage every step)")
    val_episodes: int = Field(0, ge=0, description="episodes held out (the dataset's last ones) for the open-loop validation figures")
    val_every: int = Field(0, ge=0, description="steps between open-loop validations on the held-out episodes (0: never); the best is kept in out/best")
    val_windows: PositiveInt = Field(256, description="held-out windows per validation (a fixed set)")
    closed_loop_every: int = Field(0, ge=0, description="steps between short closed-loop evaluations of the saved checkpoint on the fruit table (palm-eval; 0: never); the best Avg. Len. is kept in out/best-closed-loop")
    closed_loop_episodes: PositiveInt = Field(3, description="fixed-seed episodes per closed-loop evaluation")
    closed_loop_workers: PositiveInt = Field(1, description="simulator processes of each closed-loop evaluation (training waits for it, so both cores can run episodes)")
    closed_loop_seed: int = Field(100000, ge=0, description="seed of the first closed-loop episode (far from palm-collect's seeds)")
    save_every: PositiveInt = Field(500, description="steps between checkpoints (and at the end)")
    log_every: PositiveInt = Field(10, description="steps between TensorBoard points")
    seed: int = Field(0, description="seed of the model init, the data order and the noise")
    device: str = Field("cpu", description="cpu or cuda")
    mae: MAEConfig = Field(default_factory=MAEConfig)


def resolve_bf16(setting: bool | str, device: str) -> bool:
    """The `bf16` field as a yes/no for this device ("auto" asks `native_bf16`)."""
    return native_bf16(device) if setting == "auto" else bool(setting)


def set_dotted(tree: dict, key: str, value: Any) -> None:
    parts = key.split(".")
    node = tree
    for p in parts[:-1]:
        node = node.setdefault(p, {})
    node[parts[-1]] = value


MAX_EXTENDS = 16  # the longest chain of `extends:` a config file may have (the recipe stages are up to 9 deep)


def deep_merge(base: dict, over: dict) -> dict:
    """`over`'s keys on top of `base`'s, nested dicts merged key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_config_tree(path: str | Path) -> dict[str, Any]:
    """A YAML/JSON config file as a dict. `extends: OTHER` (a path relative to this file) reads OTHER
    first and puts this file's keys on top of it (nested dicts merged), so a variant states only what
    it changes."""
    chain: list[Path] = []
    trees: list[dict[str, Any]] = []
    current: Path | None = Path(path)
    while current is not None:
        current = current.resolve()
        if current in chain:
            raise ValueError(f"extends: {current} extends itself (via {' -> '.join(str(c) for c in chain)})")
        if len(chain) == MAX_EXTENDS:
            raise ValueError(f"extends: more than {MAX_EXTENDS} files in the chain from {path}")
        if not current.is_file():
            where = f" (extended by {chain[-1]})" if chain else ""
            raise FileNotFoundError(f"config: no file at {current}{where}")
        text = current.read_text()
        tree = json.loads(text) if current.suffix == ".json" else (yaml.safe_load(text) or {})
        if not isinstance(tree, dict):
            raise ValueError(f"config: {current} is not a mapping of keys to values")
        parent = tree.pop("extends", None)
        if parent is not None and not isinstance(parent, str):
            raise ValueError(f"extends: expected a path to another config file in {current}, got {parent!r}")
        chain.append(current)
        trees.append(tree)
        current = current.parent / parent if parent else None
    merged: dict[str, Any] = {}
    for tree in reversed(trees):  # the base first, each variant on top
        merged = deep_merge(merged, tree)
    return merged


def load_train_config(path: str | None, overrides: list[str]) -> TrainConfig:
    """Read YAML/JSON (with `extends:`, see `read_config_tree`), apply `a.b=value` overrides (values
    parsed as YAML), validate."""
    tree: dict[str, Any] = read_config_tree(path) if path else {}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override {item!r}: expected key=value, e.g. steps=500 or model.backbone.depth=2")
        key, raw = item.split("=", 1)
        set_dotted(tree, key.strip(), yaml.safe_load(raw))
    return TrainConfig.model_validate(tree)
