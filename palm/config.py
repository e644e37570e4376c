"""Validated PALM configuration, with the `paper` and `tiny` presets.

Every size is a field with a docstring; presets live in one registry (`PRESETS`) rather than
being scattered through the model code. A bad value fails at construction with a message that
names the field.
"""

from __future__ import annotations

import math
from typing import Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt, field_validator, model_validator

from palm_client.contract import CAMERA_NAMES, CONTROL_HZ

CNN_STRIDES = (2, 2, 1, 2)  # the cnn_keypoints encoder's 4 conv layers; the keypoints read the map after the third
CNN_STRIDE = math.prod(CNN_STRIDES)  # its output map is 1/8 of its input side
# what a model's text token carries, in training and serving: "subtask", the active subtask's instruction (palm-serve
# switches it when the progress completes a subtask); "task", the whole task's (palm-serve counts the subtasks from the
# progress and never switches it: the paper's real-robot task, "driven by a single high-level instruction")
InstructionMode = Literal["subtask", "task"]
INSTRUCTION_MODES: tuple[str, ...] = get_args(InstructionMode)
# what decodes a model's progress (PALMConfig.progress_decoder)
ProgressDecoder = Literal["dit", "head"]

MAX_SAMPLE_DRAWS = 32  # chunks one Act may sample (dit.sample_draws): each costs a DiT pass over the ten DDIM steps


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True, frozen=False)


def _check_heads(width: int, heads: int, where: str) -> None:
    if width % heads != 0:
        raise ValueError(f"{where}: width {width} is not divisible by heads {heads}")


class VisionConfig(_Strict):
    """The per-frame image encoder (frozen in serving and in the paper)."""

    kind: Literal["mae_vit", "tiny_vit", "cnn_keypoints"] = Field(
        "mae_vit",
        description="mae_vit: ViT-B/16 with MAE weights; tiny_vit: small ViT pre-trained by us with MAE; "
        "cnn_keypoints: a small CNN with spatial-softmax keypoints, trained end to end (not frozen)",
    )
    image_size: PositiveInt = Field(224, description="square input resolution in pixels (what clients send)")
    patch_size: PositiveInt = Field(16, description="ViT patch size in pixels")
    width: PositiveInt = Field(768, description="ViT hidden size")
    depth: PositiveInt = Field(12, description="ViT transformer blocks")
    heads: PositiveInt = Field(12, description="ViT attention heads")
    mlp_ratio: float = Field(4.0, gt=0, description="ViT MLP hidden size / width")
    frozen: bool = Field(True, description="keep the encoder frozen (the paper does)")
    weights: str | None = Field(None, description="local path to mae_pretrain_vit_base.pth or to our tiny encoder safetensors")
    cnn_size: PositiveInt = Field(64, description="cnn_keypoints: the side the input is area-downsampled to before the CNN")
    cnn_channels: list[PositiveInt] = Field(
        default_factory=lambda: [32, 64, 64, 128],
        description="cnn_keypoints: channels of its 4 conv layers (strides 2, 2, 1, 2: an 8x downsampled map)",
    )
    keypoints: PositiveInt = Field(32, description="cnn_keypoints: spatial-softmax keypoints (read at 1/4 of cnn_size)")
    random_shift: int = Field(4, ge=0, description="cnn_keypoints: random-shift augmentation in training, pixels at cnn_size")
    random_lighting: float = Field(
        0.0,
        ge=0,
        le=1,
        description="cnn_keypoints: share of training frames shown under another light: each colour channel scaled "
        "by one gain, log-uniform in lighting_gain, times a per-channel tint uniform in [lighting_tint, 1], then clipped",
    )
    lighting_gain: tuple[PositiveFloat, PositiveFloat] = Field(
        (0.25, 1.8), description="cnn_keypoints: the range of random_lighting's gain (the simulator's presets span 0.25-1.8)"
    )
    lighting_tint: float = Field(
        0.45, gt=0, le=1, description="cnn_keypoints: the deepest per-channel tint of random_lighting (the warm preset's blue)"
    )

    @model_validator(mode="after")
    def _check(self) -> "VisionConfig":
        _check_heads(self.width, self.heads, "vision")
        if self.kind == "cnn_keypoints":
            if self.frozen:
                raise ValueError("vision.frozen: a cnn_keypoints encoder is trained end to end; set vision.frozen: false")
            if self.cnn_size % CNN_STRIDE != 0 or self.cnn_size > self.image_size:
                raise ValueError(f"vision.cnn_size: {self.cnn_size} must be a multiple of {CNN_STRIDE} and at most "
                                 f"vision.image_size {self.image_size}")
            if self.image_size % self.cnn_size != 0:
                raise ValueError(f"vision.image_size: {self.image_size} must be a multiple of vision.cnn_size {self.cnn_size}")
            if len(self.cnn_channels) != 4:
                raise ValueError(f"vision.cnn_channels: expected 4 channel counts, got {self.cnn_channels}")
            low, high = self.lighting_gain
            if low > high:
                raise ValueError(f"vision.lighting_gain: expected [low, high] with low <= high, got [{low}, {high}]")
        elif self.image_size % self.patch_size != 0:
            raise ValueError(f"vision.image_size: {self.image_size} is not a multiple of vision.patch_size {self.patch_size}")
        return self

    @property
    def grid(self) -> int:
        """Side of the encoder's token grid: image_size / patch_size (ViT), cnn_size / 8 (CNN)."""
        if self.kind == "cnn_keypoints":
            return self.cnn_size // CNN_STRIDE
        return self.image_size // self.patch_size

    @property
    def num_patches(self) -> int:
        return self.grid * self.grid


class TextConfig(_Strict):
    """The frozen instruction encoder; its embedding is cached per instruction string."""

    kind: Literal["clip", "minilm", "hash"] = Field("clip", description="clip: CLIP ViT-B/32 text tower (projected text_embeds); minilm: all-MiniLM-L6-v2 sentence encoder; hash: deterministic bag-of-words, for tests only")
    dim: PositiveInt = Field(512, description="embedding size the encoder outputs")
    path: str | None = Field(None, description="local directory of the text model (clip); minilm finds its package")

    @model_validator(mode="before")
    @classmethod
    def _drop_max_chars(cls, data):
        """Checkpoints written before max_chars went away carry it: ignored (the server's
        --max-instruction-chars is the limit)."""
        if isinstance(data, dict) and "max_chars" in data:
            data = {k: v for k, v in data.items() if k != "max_chars"}
        return data


class ResamplerConfig(_Strict):
    """Perceiver Resampler shared by both camera views: 197 tokens -> `num_latents` latents."""

    width: PositiveInt = Field(768, description="latent width (the vision width in the paper)")
    depth: PositiveInt = Field(3, description="cross-attention layers")
    heads: PositiveInt = Field(8, description="attention heads")
    num_latents: PositiveInt = Field(6, description="latents per view (Seer uses 6)")
    conditioned: bool = Field(False, description="the latents also see the step's instruction and state (added to the learned latents), so they can pick out the instructed object; the paper's resampler is unconditioned")

    @model_validator(mode="after")
    def _check(self) -> "ResamplerConfig":
        _check_heads(self.width, self.heads, "resampler")
        return self


class BackboneConfig(_Strict):
    """GPT-2-style transformer over the whole history window."""

    width: PositiveInt = Field(384, description="hidden size")
    depth: PositiveInt = Field(24, description="transformer blocks")
    heads: PositiveInt = Field(12, description="attention heads")
    dropout: float = Field(0.0, ge=0, lt=1, description="residual/attention dropout in training")

    @model_validator(mode="after")
    def _check(self) -> "BackboneConfig":
        _check_heads(self.width, self.heads, "backbone")
        return self


class AffordanceConfig(_Strict):
    """The four affordance query groups and their training-only decoders."""

    queries_per_group: PositiveInt = Field(2, description="learned query tokens in each of <Global>, <Local>, <Spatial>, <Dynamic>")
    decoder_width: PositiveInt = Field(384, description="decoder hidden size")
    decoder_depth: PositiveInt = Field(2, description="decoder layers (MLP layers or Transformer blocks)")
    decoder_heads: PositiveInt = Field(16, description="decoder attention heads")
    map_size: PositiveInt = Field(56, description="side of the predicted masks, heatmaps and future frames, per camera")
    num_candidates: PositiveInt = Field(8, description="M: candidate placement points predicted per camera")
    dynamic_latent: PositiveInt = Field(32, description="size of the dynamic head's latent variable z")
    focal_gamma: float = Field(2.0, ge=0, description="focal loss gamma")
    focal_alpha: float = Field(0.25, ge=0, le=1, description="focal loss alpha (weight of positives)")
    kl_beta: float = Field(1e-3, ge=0, description="beta on the dynamic head's KL term")
    object_feature_weight: float = Field(1.0, ge=0, description="weight, inside the Global loss, of the cosine distance to the object's masked-pooled frozen feature at t+n")
    dynamic_map_weight: float = Field(1.0, ge=0, description="weight, inside the Dynamic loss, of the per-pixel BCE of the dynamic probability map")
    supervised_steps: Literal["last", "all"] = Field("last", description="window steps whose affordance queries the heads decode in training: the newest (the one served) or all 7")

    @model_validator(mode="after")
    def _check(self) -> "AffordanceConfig":
        _check_heads(self.decoder_width, self.decoder_heads, "affordance.decoder")
        return self


class DiTConfig(_Strict):
    """Diffusion Transformer that denoises the action-progress chunk."""

    width: PositiveInt = Field(384, description="hidden size")
    depth: PositiveInt = Field(12, description="adaLN-Zero blocks")
    heads: PositiveInt = Field(12, description="attention heads")
    train_timesteps: PositiveInt = Field(100, description="diffusion steps of the training schedule")
    sampling_steps: PositiveInt = Field(10, description="DDIM steps at inference (paper: 10)")
    schedule: Literal["squaredcos_cap_v2"] = Field("squaredcos_cap_v2", description="cosine noise schedule")
    train_draws: PositiveInt = Field(1, le=64, description="noise draws per action target in training (each its own timestep and noise): the DiT learns from K draws per backbone pass, at the DiT's cost only")
    sample_noise_scale: float = Field(1.0, ge=0, le=1, description="scale of the starting noise of DDIM sampling at inference: 1 draws from the learned distribution, 0 starts every chunk from the prior's mean (deterministic, closer to the mean action; README \"Sampling noise\")")
    sample_draws: PositiveInt = Field(1, le=MAX_SAMPLE_DRAWS, description="chunks sampled per Act at inference, each from its own noise; above 1 the served chunk is their medoid (the draw nearest the others), which keeps to the densest mode instead of averaging modes as noise 0 does (README \"Sampling noise 0.5 places more fruit\")")

    @model_validator(mode="after")
    def _check(self) -> "DiTConfig":
        _check_heads(self.width, self.heads, "dit")
        if self.sampling_steps > self.train_timesteps:
            raise ValueError(f"dit.sampling_steps: {self.sampling_steps} exceeds dit.train_timesteps {self.train_timesteps}")
        return self


class LossWeights(_Strict):
    """Weights of each loss term in the total."""

    action: float = Field(1.0, ge=0, description="epsilon MSE of the DiT")
    progress: float = Field(1.0, ge=0, description="weight of the progress in the action loss, relative to each action channel (1: the "
                            "paper's joint objective): of the DiT's progress channel in its epsilon MSE, or of the progress head's "
                            "squared error in the same [-1, 1] units (progress_decoder head); below 1 a progress added to a model trained "
                            "without it (init_from) takes less of the shared gradient while it is new")
    stage: float = Field(0.1, ge=0, description="cross-entropy of the stage head")
    global_: float = Field(0.1, ge=0, alias="global", description="focal + Dice on the future object mask")
    local: float = Field(0.1, ge=0, description="focal + KL on the future contact heatmap")
    spatial: float = Field(0.1, ge=0, description="set-matching on placement points")
    dynamic: float = Field(0.1, ge=0, description="masked reconstruction NLL + beta KL")
    frame: float = Field(0.1, ge=0, description="whole-future-frame MSE (pre-training)")

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


# the bounds of the switch rule, shared with palm-serve's flags that override it (palm_server/config.py)
MAX_PROGRESS_CONFIRM_ACTS = 100
MAX_MIN_SUBTASK_STEPS = 1000


class SwitchConfig(_Strict):
    """The subtask switch rule palm-serve applies to this model's progress (palm_server/episodes.py
    SubtaskTracker): a subtask completes when the predicted progress is >= `progress_threshold` on
    `progress_confirm_acts` consecutive Acts, after at least `min_subtask_steps` Acts in it; the last
    subtask, whose completion ends the episode, needs `done_confirm_acts` such Acts. These are
    serving defaults carried by the checkpoint, because the best rule depends on how the model's
    progress is calibrated (measured in closed loop: Avg. Len. against Switch Ahead); palm-serve's
    flags of the same names override them. The stall rule (`stall_acts`, `stall_noise_scale`) belongs
    to it: a subtask that has not completed after `stall_acts` Acts is sampled with more noise until
    it does."""

    progress_threshold: float = Field(0.9, ge=0, le=1, description="phi: progress that completes a subtask (the paper's 0.9)")
    progress_confirm_acts: int = Field(2, ge=1, le=MAX_PROGRESS_CONFIRM_ACTS, description="consecutive Acts whose progress is >= phi that complete a subtask")
    min_subtask_steps: int = Field(3, ge=1, le=MAX_MIN_SUBTASK_STEPS, description="minimum dwell: Acts an episode spends in a subtask before it may advance")
    done_confirm_acts: int | None = Field(None, ge=1, le=MAX_PROGRESS_CONFIRM_ACTS, description="consecutive Acts whose progress is >= phi that complete the last subtask, which ends the episode (default: progress_confirm_acts)")
    stall_acts: int = Field(0, ge=0, le=MAX_MIN_SUBTASK_STEPS, description="Acts in one subtask after which, until it completes, the DiT samples with stall_noise_scale instead of dit.sample_noise_scale (a policy that hovers without finishing its subtask explores more); 0: off")
    stall_noise_scale: float = Field(1.0, ge=0, le=1, description="the sampling noise of a subtask that has run stall_acts Acts without completing")


class PALMConfig(_Strict):
    """Everything that fixes the architecture of one PALM model."""

    preset: str = Field("paper", description="name of the preset this config came from")
    cameras: list[str] = Field(default_factory=lambda: list(CAMERA_NAMES), description="camera view names, in token order (eye-on-base, eye-in-hand)")
    history: PositiveInt = Field(7, description="observation steps in the backbone window")
    history_stride: PositiveInt = Field(3, description="control ticks between two observations of the window, in training and serving: the client Acts every history_stride ticks (at most `chunk`)")
    chunk: PositiveInt = Field(3, description="n: action steps predicted per call; affordances are predicted at t+n")
    action_dim: PositiveInt = Field(7, description="6-D end-effector delta + gripper")
    pose_dim: PositiveInt = Field(6, description="end-effector pose (xyz + roll pitch yaw) in the state")
    hidden_pose: list[int] = Field(default_factory=list, description="pose entries the policy does not see (0 x, 1 y, 2 z, 3-5 roll pitch yaw), "
                                   "held at the dataset mean in training and serving: [0, 1] makes the reach direction come from the images "
                                   "(along a straight reach, the tool's xy from the start pose gives the direction: a copycat shortcut)")
    max_stages: PositiveInt = Field(8, description="stage head classes: the most subtasks one instruction may have")
    control_hz: float = Field(CONTROL_HZ, gt=0, description="control rate the policy was trained at")
    predict_progress: bool = Field(True, description="the model also predicts one progress value per step (False: the paper's 'no progress' ablation)")
    progress_decoder: ProgressDecoder = Field("dit", description="what decodes the progress: dit, the DiT jointly with the actions (the paper: "
                                              "one more channel of the denoised chunk); head, a small MLP on each action-progress query's "
                                              "output, trained beside the DiT, which then denoises the actions alone")
    vision: VisionConfig = Field(default_factory=VisionConfig)
    text: TextConfig = Field(default_factory=TextConfig)
    resampler: ResamplerConfig = Field(default_factory=ResamplerConfig)
    backbone: BackboneConfig = Field(default_factory=BackboneConfig)
    affordance: AffordanceConfig = Field(default_factory=AffordanceConfig)
    dit: DiTConfig = Field(default_factory=DiTConfig)
    loss: LossWeights = Field(default_factory=LossWeights)
    switch: SwitchConfig = Field(default_factory=SwitchConfig, description="serving default of the subtask switch rule")

    @field_validator("cameras")
    @classmethod
    def _cams(cls, v: list[str]) -> list[str]:
        if not v:
            raise ValueError("cameras: expected at least one camera name")
        if len(set(v)) != len(v):
            raise ValueError(f"cameras: names must be unique, got {v}")
        return v

    @model_validator(mode="after")
    def _check(self) -> "PALMConfig":
        if self.pose_dim >= self.action_dim:
            raise ValueError(f"pose_dim: {self.pose_dim} must be smaller than action_dim {self.action_dim} (the last action entry is the gripper)")
        bad = [i for i in self.hidden_pose if not 0 <= i < self.pose_dim]
        if bad or len(set(self.hidden_pose)) != len(self.hidden_pose):
            raise ValueError(f"hidden_pose: expected distinct pose indices in [0, {self.pose_dim}), got {self.hidden_pose}")
        if self.history_stride > self.chunk:
            raise ValueError(f"history_stride: {self.history_stride} exceeds chunk {self.chunk}: the client would run out of actions between Acts")
        if self.affordance.map_size % self.vision.grid != 0:
            raise ValueError(f"affordance.map_size: {self.affordance.map_size} must be a multiple of the ViT patch grid {self.vision.grid}")
        return self

    def with_noise_scale(self, scale: float) -> "PALMConfig":
        """This config with `dit.sample_noise_scale` set to `scale` (0 to 1)."""
        if not 0 <= scale <= 1:
            raise ValueError(f"noise_scale: {scale} is outside [0, 1] (dit.sample_noise_scale)")
        return self.model_copy(update={"dit": self.dit.model_copy(update={"sample_noise_scale": float(scale)})})

    def with_sample_draws(self, draws: int) -> "PALMConfig":
        """This config with `dit.sample_draws` set to `draws` (1 to MAX_SAMPLE_DRAWS)."""
        if not 1 <= draws <= MAX_SAMPLE_DRAWS:
            raise ValueError(f"sample_draws: {draws} is outside [1, {MAX_SAMPLE_DRAWS}] (dit.sample_draws)")
        return self.model_copy(update={"dit": self.dit.model_copy(update={"sample_draws": int(draws)})})

    def with_switch(self, **rule: float | int | None) -> "PALMConfig":
        """This config with the given `switch` fields set (None leaves a field as it is)."""
        update = {k: v for k, v in rule.items() if v is not None}
        return self.model_copy(update={"switch": SwitchConfig(**{**self.switch.model_dump(), **update})})

    # token bookkeeping --------------------------------------------------------------------
    @property
    def context_tokens(self) -> int:
        """text + state + per camera (resampler latents + CLS)."""
        return 2 + len(self.cameras) * (self.resampler.num_latents + 1)

    @property
    def affordance_tokens(self) -> int:
        return 4 * self.affordance.queries_per_group

    @property
    def action_query_tokens(self) -> int:
        """One action-progress query per predicted step."""
        return self.chunk

    @property
    def tokens_per_step(self) -> int:
        return self.context_tokens + self.affordance_tokens + self.action_query_tokens


def paper_config() -> PALMConfig:
    """Appendix A sizes: MAE ViT-B/16, resampler 768/3/8, GPT-2 384/24/12, decoders 384/2/16, DiT 384/12/12."""
    return PALMConfig(preset="paper")


def tiny_config() -> PALMConfig:
    """Same architecture, scaled to train on a 2-core CPU at 128x128 (the simulator task).

    One change beyond size: the resampler's latents are conditioned on the step's instruction and
    state (`resampler.conditioned`) and there are 8 per view in 2 layers, so the frame tokens keep
    where the instructed fruit is (a linear probe of the fruit positions from 4 unconditioned
    latents in 1 layer scored far below the patch tokens they read).
    """
    return PALMConfig(
        preset="tiny",
        vision=VisionConfig(kind="tiny_vit", image_size=128, patch_size=16, width=192, depth=4, heads=3),
        text=TextConfig(kind="minilm", dim=384),
        resampler=ResamplerConfig(width=192, depth=2, heads=4, num_latents=8, conditioned=True),
        backbone=BackboneConfig(width=128, depth=4, heads=4),
        affordance=AffordanceConfig(queries_per_group=2, decoder_width=128, decoder_depth=2, decoder_heads=4, map_size=32, num_candidates=8, dynamic_latent=16),
        dit=DiTConfig(width=128, depth=4, heads=4, train_timesteps=100, sampling_steps=10),
    )


PRESETS = {"paper": paper_config, "tiny": tiny_config}


def preset(name: str) -> PALMConfig:
    """Build a preset by name; an unknown name names the valid ones."""
    if name not in PRESETS:
        raise ValueError(f"preset: unknown preset {name!r}, expected one of {sorted(PRESETS)}")
    return PRESETS[name]()
