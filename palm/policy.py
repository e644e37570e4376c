"""Inference API used by the server: per-episode feature cache -> actions, progress, stage.

Window rule (the same in training, `palm.data` sampler): each `step` adds one observation to the
episode's window (the client Acts every `history_stride` control ticks, so the window is spaced
as the training windows are); until an episode has `history` observations the window is
left-padded by repeating its first one. Each observation keeps the instruction that was active
when it arrived (a subtask switch changes the newest steps only, as in training). The newest
observation is always the last window position.

Noise: the DiT's initial noise for an episode's k-th step comes from a generator seeded by
(episode seed, k), so `step_batch` equals the `step`s and a rerun equals the first run.
"""

from __future__ import annotations

import copy
import logging
import time
from collections import deque
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from palm.checkpoint import load_checkpoint, load_text_encoder, trained_instruction_mode, weights_hash
from palm.compiled_stages import DenoiseStep, FrameEncoder, compiled_stage, encoder_stage_pays
from palm.config import InstructionMode, PALMConfig, SwitchConfig, preset
from palm.encoder_runtime import OnnxEncoder, check_encoder_runtime
from palm.hardware import native_bf16
from palm.model.palm import PALM
from palm.model.quant import INT8_DTYPES, quantize_model
from palm.model.text import TextEncoder
from palm_client.contract import ACTION_NAMES, SERVING_DTYPES, STATE_NAMES

STATE_STD_LIMIT = 500.0       # a pose value further than this many training std devs from the mean is refused
GRIPPER_STATE_RANGE = (-1.0, 2.0)  # the gripper state is thresholded at 0.5; this bounds it loosely
# serving precisions: fp32; bf16 (autocast, bf16 weights); int8 / int8-dynamic (palm.model.quant: the
# backbone's and the DiT's Linears with int8 weights, the rest fp32)
DTYPES = SERVING_DTYPES


@dataclass(frozen=True)
class PolicySpec:
    model_name: str
    preset: str
    checkpoint_hash: str
    cameras: list[tuple[str, int, int]]
    state_dim: int
    action_dim: int
    chunk: int
    history: int
    control_hz: float
    max_stages: int
    predicts_progress: bool
    history_stride: int = 1  # control ticks between the observations of the window (the client Acts this often)
    state_names: list[str] = field(default_factory=lambda: list(STATE_NAMES))
    action_names: list[str] = field(default_factory=lambda: list(ACTION_NAMES))
    # the accepted range of each state dimension (empty: any finite value)
    state_min: tuple[float, ...] = ()
    state_max: tuple[float, ...] = ()
    # the checkpoint's subtask switch rule (palm.config.SwitchConfig fields), palm-serve's defaults
    switch: dict[str, float | int] = field(default_factory=lambda: SwitchConfig().model_dump())
    # the instruction the model was trained on (palm.config.InstructionMode): "task" keeps the whole task's all episode
    instruction_mode: InstructionMode = "subtask"


def state_range(model: PALM) -> tuple[tuple[float, ...], tuple[float, ...]]:
    """Per state dimension (lo, hi): pose within STATE_STD_LIMIT std devs of the checkpoint's
    normalizer mean, the gripper in GRIPPER_STATE_RANGE. A state outside is refused before the model
    sees it (a huge finite value would otherwise turn the model's outputs into NaN)."""
    norm = model.normalizer
    mean, std = norm.pose_mean.float().cpu(), norm.pose_std.float().cpu()
    lo = (mean - STATE_STD_LIMIT * std).tolist() + [GRIPPER_STATE_RANGE[0]]
    hi = (mean + STATE_STD_LIMIT * std).tolist() + [GRIPPER_STATE_RANGE[1]]
    return tuple(lo), tuple(hi)


@dataclass
class StepResult:
    actions: np.ndarray  # (chunk, action_dim) float32
    progress: np.ndarray  # (chunk,) float32
    stage: int
    stage_probs: np.ndarray  # (max_stages,) float32
    timings_ms: dict[str, float]


@dataclass
class EpisodeState:
    """Everything one episode needs between steps. Owned by one caller at a time."""

    seed: int
    instruction: str
    frames: deque  # per step: frame tokens (Nf, D) when cached, raw images (C, H, W, 3) uint8 when not
    states: deque  # per step: state (7,) float32 tensor
    step_instructions: deque  # per step: the instruction that was active when the observation arrived
    step_index: int = 0
    noise_scale: float | None = None  # this episode's sampling noise for its next Acts (None: dit.sample_noise_scale)


def bf16_matmul_weights(model: PALM) -> PALM:
    """A copy of `model` whose Linear and Conv weights are stored in bf16.

    Autocast runs those ops in bf16 anyway, but casts an fp32 weight again on every call (its cast
    cache is off under inference_mode): for the DiT's 10 steps that re-cast cost more than the
    matmuls. Stored in bf16, the cast is a no-op and the results are the same bits. The rest (norms,
    embeddings, the normalizer's statistics) stays fp32. A copy, so an fp32 policy can share `model`.
    """
    model = copy.deepcopy(model)
    for module in model.modules():
        if isinstance(module, (torch.nn.Linear, torch.nn.Conv2d)):
            module.to(torch.bfloat16)
    return model


class PALMPolicy:
    def __init__(self, model: PALM, text_encoder: TextEncoder, device: str = "cpu", dtype: str = "fp32",
                 use_cache: bool = True, model_name: str | None = None, checkpoint_hash: str = "random-init",
                 encoder_runtime: str = "torch", encoder_cache: str | Path | None = None,
                 instruction_mode: InstructionMode = "subtask"):
        """`encoder_runtime`: "torch" (the model's own ViT), "onnx" (the frozen ViT exported once to
        `encoder_cache` and run by ONNX Runtime, fp32 on the CPU: palm.encoder_runtime) or "onnx-int8"
        (the same with int8 matmul weights). `instruction_mode`: the instruction the model was trained on
        (a checkpoint's training record, palm.checkpoint.trained_instruction_mode)."""
        if dtype not in DTYPES:
            raise ValueError(f"dtype: expected one of {list(DTYPES)}, got {str(dtype)[:40]!r}")
        if device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError(f"device: {device!r} requested but CUDA is not available")
        if dtype == "int8-dynamic" and not device.startswith("cpu"):
            raise ValueError(f"dtype: int8-dynamic runs on the CPU only (fbgemm), got device {device!r}; use int8")
        check_encoder_runtime(encoder_runtime, device)
        if model.sampling_dit is not None:  # a compiled step belongs to the policy that compiled it: this one starts eager
            model = copy.copy(model)
            model.sampling_dit = None
        self.cfg: PALMConfig = model.cfg
        # built from the fp32 encoder, before any precision change below
        self.onnx_encoder = (
            OnnxEncoder(model.vision, encoder_runtime, encoder_cache)
            if encoder_runtime != "torch"
            else None
        )
        self.encoder_runtime = encoder_runtime
        self.compiled_encode = None  # the frame encoder compiled ahead of time (compile_stages)
        if dtype == "bf16":
            if not native_bf16(device):
                logging.getLogger("palm.policy").warning(
                    "event=slow_dtype dtype=bf16 device=%s: this device has no native bf16 (no AMX or AVX-512 BF16 "
                    "on a CPU), so bf16 is emulated and much slower than fp32; serve fp32, or int8 for fewer weight "
                    "bytes", device)
            model = bf16_matmul_weights(model)
        elif dtype in INT8_DTYPES:
            model = quantize_model(model, dtype)
        self.model = model.to(device).eval()
        self.text_encoder = text_encoder
        self.device = torch.device(device)
        self.dtype = dtype
        self.use_cache = use_cache
        self.grad_mode = torch.inference_mode  # swappable for tools that need autograd on (a FLOP counter)
        c = self.cfg
        size = c.vision.image_size
        state_min, state_max = state_range(model)
        self.spec = PolicySpec(
            model_name=model_name or f"palm-{c.preset}", preset=c.preset, checkpoint_hash=checkpoint_hash,
            cameras=[(name, size, size) for name in c.cameras], state_dim=c.pose_dim + 1, action_dim=c.action_dim,
            chunk=c.chunk, history=c.history, control_hz=c.control_hz, max_stages=c.max_stages,
            predicts_progress=c.predict_progress, state_min=state_min, state_max=state_max,
            history_stride=c.history_stride, switch=c.switch.model_dump(), instruction_mode=instruction_mode,
        )

    # construction ---------------------------------------------------------------------------
    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", dtype: str = "fp32", use_cache: bool = True,
                        vision_weights: str | None = None, text_dir: str | None = None,
                        confine: bool = False, encoder_runtime: str = "torch",
                        encoder_cache: str | Path | None = None) -> "PALMPolicy":
        """`confine` (palm-serve): files the checkpoint names must lie inside it (palm.checkpoint)."""
        check_encoder_runtime(encoder_runtime, device)  # before the weights load: a missing package is one line
        model, meta = load_checkpoint(path, with_heads=False, vision_weights=vision_weights, text_dir=text_dir,
                                      confine=confine)
        return cls(model, load_text_encoder(model.cfg), device, dtype, use_cache, meta["model_name"], weights_hash(path),
                   encoder_runtime, encoder_cache, trained_instruction_mode(meta))

    @classmethod
    def random_init(cls, preset_name: str, device: str = "cpu", dtype: str = "fp32", seed: int = 0, use_cache: bool = True,
                    config: PALMConfig | None = None, encoder_runtime: str = "torch",
                    encoder_cache: str | Path | None = None) -> "PALMPolicy":
        """Random trainable weights (and a random frozen encoder): for trying the service and benchmarks."""
        torch.manual_seed(seed)
        cfg = config or preset(preset_name)
        name = f"palm-{cfg.preset}-random"
        if cfg.text.kind == "clip" and cfg.text.path is None:
            # No CLIP directory to load: the test-only hash encoder stands in. Said in the log and in
            # the served model name (the metadata), so nobody mistakes it for CLIP.
            logging.getLogger("palm.policy").warning(
                "event=text_encoder_swap preset=%s from=clip to=hash reason='no model.text.path': instructions are "
                "embedded by the test-only bag-of-words hash encoder, not CLIP", cfg.preset)
            cfg = cfg.model_copy(update={"text": cfg.text.model_copy(update={"kind": "hash"})})
            name += "-hash-text"
        check_encoder_runtime(encoder_runtime, device)
        model = PALM(cfg, with_heads=False)
        return cls(model, load_text_encoder(cfg), device, dtype, use_cache, name, f"random-init-seed-{seed}",
                   encoder_runtime, encoder_cache)

    # episodes -------------------------------------------------------------------------------
    def new_episode(self, instruction: str, seed: int = 0) -> EpisodeState:
        h = self.cfg.history
        self.text_encoder.embed(instruction)  # encoded once here (cached), not in the model worker's step
        return EpisodeState(seed=int(seed), instruction=instruction,
                            frames=deque(maxlen=h), states=deque(maxlen=h), step_instructions=deque(maxlen=h))

    def set_instruction(self, ep: EpisodeState, instruction: str) -> None:
        """Switch the instruction (a new subtask); the frame history is kept."""
        ep.instruction = instruction
        self.text_encoder.embed(instruction)

    # moving an episode to another server of the same checkpoint ----------------------------------
    def frame_shape(self) -> tuple[int, ...]:
        """The shape of one cached frame: tokens (Nf, D), or the raw images (C, H, W, 3) without the cache."""
        c = self.cfg
        if self.use_cache:
            return (c.context_tokens - 2, c.backbone.width)
        return (len(c.cameras), c.vision.image_size, c.vision.image_size, 3)

    def export_state(self, ep: EpisodeState) -> dict:
        """The episode as plain numpy arrays and numbers: `import_state` rebuilds it exactly."""
        shape = self.frame_shape()
        frames = torch.stack(list(ep.frames)) if ep.frames else torch.zeros((0, *shape))  # (n, *frame_shape)
        kind = "uint8" if not self.use_cache else str(frames.dtype).removeprefix("torch.")
        # float32 holds bf16/fp16 tokens exactly; raw frames stay uint8
        frames = frames.cpu().numpy() if not self.use_cache else frames.float().cpu().numpy()
        states = torch.stack(list(ep.states)).numpy() if ep.states else np.zeros((0, self.spec.state_dim), np.float32)
        return {"seed": ep.seed, "instruction": ep.instruction, "step_index": ep.step_index,
                "frames": frames, "frames_dtype": kind, "states": states.astype(np.float32),
                "step_instructions": list(ep.step_instructions)}

    def import_state(self, exported: dict) -> EpisodeState:
        """An `export_state` dict -> a live EpisodeState; a wrong shape or dtype is a ValueError naming it."""
        h, shape = self.cfg.history, self.frame_shape()
        frames, states = np.asarray(exported["frames"]), np.asarray(exported["states"])
        n = frames.shape[0] if frames.ndim else -1
        kinds = ("uint8",) if not self.use_cache else ("float32", "bfloat16", "float16")
        if exported["frames_dtype"] not in kinds:
            raise ValueError(f"frames_dtype: expected one of {list(kinds)}, got {str(exported['frames_dtype'])[:40]!r}")
        want = np.uint8 if not self.use_cache else np.float32
        if frames.dtype != want or frames.shape[1:] != shape or not 0 <= n <= h:
            raise ValueError(f"frames: expected (0..{h}, {', '.join(map(str, shape))}) {np.dtype(want).name}, "
                             f"got {tuple(frames.shape)} {frames.dtype.name}")
        if states.dtype != np.float32 or states.shape != (n, self.spec.state_dim) or not np.isfinite(states).all():
            raise ValueError(f"states: expected ({n}, {self.spec.state_dim}) finite float32 (one per frame), "
                             f"got {tuple(states.shape)} {states.dtype.name}")
        if self.use_cache and not np.isfinite(frames).all():
            raise ValueError("frames: expected finite values")
        texts = list(exported.get("step_instructions") or [exported["instruction"]] * n)  # older exports: one for all
        if len(texts) != n or not all(isinstance(t, str) and t for t in texts):
            raise ValueError(f"step_instructions: expected {n} non-empty instructions (one per frame), got {len(texts)}")
        ep = self.new_episode(str(exported["instruction"]), int(exported["seed"]))
        ep.step_index = int(exported["step_index"])
        dtype = getattr(torch, exported["frames_dtype"])
        for f, s, t in zip(frames, states, texts):
            ep.frames.append(torch.from_numpy(f.copy()).to(self.device, dtype))
            ep.states.append(torch.from_numpy(s.copy()))
            ep.step_instructions.append(t)
        return ep

    @staticmethod
    def mark(ep: EpisodeState) -> tuple:
        """Where the episode stands (its history and step count; cheap: references, no copies of tensors)."""
        return list(ep.frames), list(ep.states), list(ep.step_instructions), ep.step_index

    @staticmethod
    def rewind(ep: EpisodeState, mark: tuple) -> None:
        """Undo the steps since `mark` (the server drops a step whose output was not finite)."""
        frames, states, texts, ep.step_index = mark
        for history, items in ((ep.frames, frames), (ep.states, states), (ep.step_instructions, texts)):
            history.clear()
            history.extend(items)

    def step(self, ep: EpisodeState, images: dict[str, np.ndarray], state: np.ndarray) -> StepResult:
        return self.step_batch([ep], [images], [state])[0]

    def warmup(self, batches: tuple[int, ...] = (1,)) -> None:
        """One throwaway step at each batch size."""
        size = self.cfg.vision.image_size
        images = {cam: np.zeros((size, size, 3), np.uint8) for cam in self.cfg.cameras}
        state = np.zeros(self.spec.state_dim, np.float32)
        for batch in batches:
            eps = [self.new_episode("warm up", seed=0) for _ in range(batch)]
            self.step_batch(eps, [images] * batch, [state] * batch)

    def compile_stages(self, cache_dir: str | Path | None = None) -> None:
        """Run the DiT's denoising step and the frame encoder compiled ahead of time (palm.compiled_stages;
        palm-serve --compile): loaded from `cache_dir` (palm-serve --compile-cache) when an earlier start
        compiled the same stage, else compiled now (about a minute each for the tiny model on 2 cores), so
        no Act waits for a compile. One graph per stage serves every batch size. fp32 and bf16 only (the
        int8 precisions' quantized layers are not compiled); the frame encoder only where it pays (the
        keypoint CNN run by torch: `encoder_stage_pays`), else only the DiT's step."""
        if self.dtype not in ("fp32", "bf16"):
            raise ValueError(f"compile: runs with dtype fp32 or bf16, got {self.dtype!r}")
        # a shallow copy: the same weights, but the compiled DiT is this policy's alone (an fp32 policy
        # shares its model with whoever built it, e.g. palm-bench's eager variant)
        self.model = copy.copy(self.model)
        step_args, frame_args = self._stage_arguments()
        with self.grad_mode():
            self.model.sampling_dit = compiled_stage("sampling", DenoiseStep(self.model.dit, self.dtype, self.device),
                                                     step_args, self.dtype, self.device, cache_dir)
            if encoder_stage_pays(self.cfg.vision.kind, self.encoder_runtime):
                self.compiled_encode = compiled_stage("encode", FrameEncoder(self.model, self.dtype, self.device),
                                                      frame_args, self.dtype, self.device, cache_dir)
        self.warmup(batches=(1,))

    def _stage_arguments(self) -> tuple[tuple, tuple]:
        """The arguments of the first DiT call, (y, tokens, mods), and of the frame encoder, (images, cond),
        in an eager step at batch 2: what the step passes the compiled stages."""
        seen: dict[str, tuple] = {}

        def record_step(y, tokens, mods):
            seen.setdefault("sampling", (y.clone(), tokens.clone(), [m.clone() for m in mods]))
            return self.model.dit(y, None, None, tokens, mods)

        def record_frames(images, cond):
            seen.setdefault("encode", (images.clone(), cond.clone()))
            return self._eager_frames(images, cond)

        self.model.sampling_dit, self.compiled_encode = record_step, record_frames
        try:
            self.warmup(batches=(2,))
        finally:
            self.model.sampling_dit, self.compiled_encode = None, None
        return seen["sampling"], seen["encode"]

    def _encode_frames(self, images: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        """uint8 frames (n, C, H, W, 3) and their steps' condition (n, D) -> context tokens (n, Nf, D)."""
        if self.compiled_encode is not None:
            return self.compiled_encode(images, cond)
        return self._eager_frames(images, cond)

    def _eager_frames(self, images: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        return self.model.frame_tokens(self.vision_features(images), cond)

    # the step ---------------------------------------------------------------------------------
    def _autocast(self):
        if self.dtype == "bf16":
            return torch.autocast(device_type=self.device.type, dtype=torch.bfloat16)
        return nullcontext()

    def vision_features(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (b, C, H, W, 3) -> frozen ViT tokens (b, C, 1 + P, Dv), by the chosen encoder runtime."""
        if self.onnx_encoder is not None:
            return self.onnx_encoder(images).to(self.device)
        return self.model.vision_features(images)

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    def _stack_images(self, images: list[dict[str, np.ndarray]]) -> torch.Tensor:
        arr = np.stack([np.stack([np.asarray(im[cam]) for cam in self.cfg.cameras]) for im in images])  # (B, C, H, W, 3)
        return torch.from_numpy(arr).to(self.device, non_blocking=True)

    def set_noise_scale(self, scale: float) -> None:
        """Scale of the DiT's starting noise from now on (`dit.sample_noise_scale`: 1 samples, 0 is deterministic)."""
        self.model.cfg = self.cfg = self.model.cfg.with_noise_scale(scale)

    @staticmethod
    def set_episode_noise_scale(ep: EpisodeState, scale: float | None) -> None:
        """Sample this episode's next Acts with noise `scale` (0 to 1); None: the model's dit.sample_noise_scale."""
        if scale is not None and not 0 <= scale <= 1:
            raise ValueError(f"noise_scale: {scale} is outside [0, 1]")
        ep.noise_scale = None if scale is None else float(scale)

    def set_sample_draws(self, draws: int) -> None:
        """Chunks sampled per Act from now on (`dit.sample_draws`: above 1 the medoid is served)."""
        self.model.cfg = self.cfg = self.model.cfg.with_sample_draws(draws)

    def _noise(self, ep: EpisodeState) -> torch.Tensor:
        """The starting noise of an episode's next Act: (chunk, y_dim), or (draws, chunk, y_dim) for dit.sample_draws > 1."""
        g = torch.Generator().manual_seed((ep.seed * 1_000_003 + ep.step_index) % (2**63))
        draws = self.cfg.dit.sample_draws
        return torch.randn(draws, self.cfg.chunk, self.model.y_dim, generator=g).squeeze(0)  # one draw: the same numbers as before

    @staticmethod
    def _window(items: deque, length: int) -> list:
        pad = [items[0]] * (length - len(items))  # left-pad by repeating the first step
        return pad + list(items)

    def step_batch(self, eps: list[EpisodeState], images: list[dict[str, np.ndarray]], states: list[np.ndarray]) -> list[StepResult]:
        with self.grad_mode():
            return self._step_batch(eps, images, states)

    def _step_batch(self, eps: list[EpisodeState], images: list[dict[str, np.ndarray]], states: list[np.ndarray]) -> list[StepResult]:
        m, h = self.model, self.cfg.history
        t0 = time.perf_counter()
        new_images = self._stack_images(images)  # (B, C, H, W, 3) uint8
        for ep, s in zip(eps, states):
            ep.states.append(torch.as_tensor(np.asarray(s, np.float32)))
            ep.step_instructions.append(ep.instruction)
        state = torch.stack([torch.stack(self._window(ep.states, h)) for ep in eps]).to(self.device)  # (B, T, 7)
        embed = self.text_encoder.embed  # cached per instruction
        text = torch.stack([torch.stack([embed(t) for t in self._window(ep.step_instructions, h)]) for ep in eps]).to(self.device)  # (B, T, Dt)
        with self._autocast():
            text_tok = m.text_token(text)  # (B, T, D)
            state_tok = m.state_token(state)  # (B, T, D)
            cond = m.step_condition(text_tok, state_tok)  # (B, T, D)
            if self.use_cache:
                new_tokens = self._encode_frames(new_images, cond[:, -1])  # (B, Nf, D)
                for ep, tok in zip(eps, new_tokens):
                    ep.frames.append(tok)
                frame_tok = torch.stack([torch.stack(self._window(ep.frames, h)) for ep in eps])  # (B, T, Nf, D)
            else:
                for ep, im in zip(eps, new_images):
                    ep.frames.append(im)
                raw = torch.stack([torch.stack(self._window(ep.frames, h)) for ep in eps])  # (B, T, C, H, W, 3)
                frame_tok = self._encode_frames(raw.flatten(0, 1), cond.flatten(0, 1)).unflatten(0, raw.shape[:2])  # (B, T, Nf, D)
            self._sync()
            t1 = time.perf_counter()
            out = m.run_window(text_tok, state_tok, frame_tok)
            self._sync()
            t2 = time.perf_counter()
            noise = torch.stack([self._noise(ep) for ep in eps]).to(self.device)  # (B, chunk, y_dim) or (B, draws, chunk, y_dim)
            scales = None  # every episode at the model's own noise (the stall rule off or not fired)
            if any(ep.noise_scale is not None for ep in eps):
                base = self.cfg.dit.sample_noise_scale
                scales = torch.tensor([base if ep.noise_scale is None else ep.noise_scale for ep in eps])  # (B,)
            pred = m.sample_chunk(out, noise, scales)
        pred = {k: v.detach().float().cpu().numpy() for k, v in pred.items()}
        t3 = time.perf_counter()
        timings = {"encode": (t1 - t0) * 1e3, "backbone": (t2 - t1) * 1e3, "sampling": (t3 - t2) * 1e3}
        results = []
        for i, ep in enumerate(eps):
            ep.step_index += 1
            results.append(StepResult(actions=pred["actions"][i].astype(np.float32), progress=pred["progress"][i].astype(np.float32),
                                      stage=int(pred["stage"][i]), stage_probs=pred["stage_probs"][i].astype(np.float32), timings_ms=dict(timings)))
        return results
