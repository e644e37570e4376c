"""The PALM module: per-frame encoders, token assembly, structured backbone, heads, DiT.

Data flow of one window of T = history steps (shapes for one sample):

    images (C views, H, W, 3) --ViT (frozen)--> (C, 1 + P, Dv) --resampler + proj--> (C*(L+1), D)
        (a conditioned resampler's latents also see the step's instruction + state tokens)
    state (7,) --pose Linear | one-hot gripper Linear | MLP--> (D,)
    instruction --text encoder (frozen, cached)--> (Dt,) --Linear--> (D,)
    per step: [text, state, view tokens] + [<Global> <Local> <Spatial> <Dynamic>] + [action-progress]
    + one learned embedding per window position --GPT-2 backbone, structured mask--> outputs
    affordance outputs of step t --stage head--> stage probabilities --> stage embedding
    action-progress outputs of step t + stage embedding --DiT (DDIM, 10 steps)--> (chunk, 7 + 1)
        (progress_decoder "head": the DiT denoises (chunk, 7) and an MLP reads each query's progress)

The text encoder is not part of this module: it is frozen, loaded from its own files, and its
embedding is cached per instruction by the caller (`palm.policy`, the trainer).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from palm.config import PALMConfig
from palm.model.affordance import AffordanceHeads
from palm.model.backbone import GROUPS, Backbone, StepLayout, structured_attention_mask
from palm.model.cnn_encoder import make_image_encoder
from palm.model.diffusion import ChunkDiffusion, medoid_draw
from palm.model.dit import DiT
from palm.model.layers import MLP
from palm.model.normalizer import Normalizer
from palm.model.resampler import PerceiverResampler

EMBED_INIT_STD = 0.02  # std of the learned embeddings and query tokens at init


@dataclass
class WindowOutputs:
    """Backbone outputs split by role, for every step of the window."""

    affordance: torch.Tensor  # (b, T, 4 * q, D)
    action: torch.Tensor  # (b, T, chunk, D)

    def group(self, g: int, per_group: int) -> torch.Tensor:
        return self.affordance[:, :, g * per_group : (g + 1) * per_group]  # (b, T, q, D)


def window_steps(rows: torch.Tensor, steps: slice) -> torch.Tensor:
    """rows (b, T, ...) -> the window steps `steps`; rows that hold only the newest step (b, 1, ...),
    as the trainer's fast path gives targets, are that step already."""
    if rows.shape[1] == 1 and steps.stop is not None and steps.start == steps.stop - 1 and steps.step in (None, 1):
        return rows
    return rows[:, steps]


class PALM(nn.Module):
    def __init__(self, cfg: PALMConfig, with_heads: bool = True):
        super().__init__()
        self.cfg = cfg
        d = cfg.backbone.width
        n_cams = len(cfg.cameras)
        self.layout = StepLayout(cfg.context_tokens, cfg.affordance.queries_per_group, cfg.action_query_tokens)
        # the progress is one more channel of the DiT's chunk, or decoded by its own head (cfg.progress_decoder)
        self.dit_progress = cfg.predict_progress and cfg.progress_decoder == "dit"
        self.y_dim = cfg.action_dim + (1 if self.dit_progress else 0)

        # encoders ----------------------------------------------------------------------------
        self.vision = make_image_encoder(cfg.vision)
        if cfg.vision.frozen:
            self.vision.requires_grad_(False)
        self.resampler = PerceiverResampler(cfg.resampler, cfg.vision.width, cond_width=d)
        self.latent_proj = nn.Linear(cfg.resampler.width, d)
        self.cls_proj = nn.Linear(cfg.vision.width, d)
        self.view_embed = nn.Parameter(torch.randn(n_cams, 1, d) * EMBED_INIT_STD)
        self.text_proj = nn.Linear(cfg.text.dim, d)
        self.pose_proj = nn.Linear(cfg.pose_dim, d // 2)
        self.register_buffer("hidden_pose", torch.tensor(cfg.hidden_pose, dtype=torch.long), persistent=False)
        self.gripper_proj = nn.Linear(2, d - d // 2)
        self.state_mlp = MLP(d, d, d)

        # backbone ------------------------------------------------------------------------------
        self.step_embed = nn.Parameter(torch.randn(cfg.history, d) * EMBED_INIT_STD)
        self.affordance_queries = nn.Parameter(torch.randn(cfg.affordance_tokens, d) * EMBED_INIT_STD)
        self.action_queries = nn.Parameter(torch.randn(cfg.action_query_tokens, d) * EMBED_INIT_STD)
        self.backbone = Backbone(cfg.backbone)
        self.register_buffer("attn_mask", structured_attention_mask(cfg.history, self.layout), persistent=False)

        # stage and action-progress decoder -----------------------------------------------------
        self.stage_head = nn.Sequential(nn.Linear(cfg.affordance_tokens * d, d), nn.GELU(), nn.Linear(d, cfg.max_stages))
        self.stage_embed = nn.Embedding(cfg.max_stages, cfg.dit.width)
        self.dit = DiT(cfg.dit, self.y_dim, cfg.chunk, d)
        self.progress_head = MLP(d, d, 1) if cfg.predict_progress and not self.dit_progress else None
        self.diffusion = ChunkDiffusion(cfg.dit)
        self.sampling_dit = None  # the DiT's denoising step compiled, (y, tokens, mods) -> eps (PALMPolicy.compile_stages)
        self.normalizer = Normalizer(cfg.action_dim, cfg.pose_dim)

        # training-only heads -------------------------------------------------------------------
        self.heads = AffordanceHeads(cfg.affordance, d, n_cams, cfg.vision.grid, cfg.vision.width) if with_heads else None

    # ------------------------------------------------------------------------------------------
    # per-frame encoding (cacheable)
    # ------------------------------------------------------------------------------------------
    def vision_features(self, images: torch.Tensor) -> torch.Tensor:
        """uint8 (b, C, H, W, 3) -> frozen ViT tokens (b, C, 1 + P, Dv)."""
        b, c = images.shape[:2]
        with torch.set_grad_enabled(torch.is_grad_enabled() and not self.cfg.vision.frozen):
            tokens = self.vision(images.flatten(0, 1))  # (b*C, 1 + P, Dv)
        return tokens.view(b, c, *tokens.shape[1:])

    def window_features(self, batch: dict[str, torch.Tensor], feats_key: str, images_key: str, steps: slice = slice(None)) -> torch.Tensor | None:
        """Frozen ViT tokens (b, T', C, 1 + P, Dv) of the window `steps`: batch[feats_key], or the
        encoder run on batch[images_key] (b, T, C, H, W, 3) uint8; None when the batch has neither."""
        if feats_key in batch:
            return window_steps(batch[feats_key], steps)
        if images_key not in batch:
            return None
        imgs = window_steps(batch[images_key], steps)
        return self.vision_features(imgs.flatten(0, 1)).unflatten(0, imgs.shape[:2])

    def frame_tokens(self, feats: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        """ViT tokens (..., C, 1 + P, Dv) [+ the step's condition (..., D)] -> context tokens of the views (..., C * (L + 1), D).

        `cond` (`step_condition`: the step's instruction and state tokens) is used by a conditioned
        resampler (`resampler.conditioned`) and ignored otherwise.
        """
        lead = feats.shape[:-3]
        c, n, dv = feats.shape[-3:]
        flat = feats.reshape(-1, n, dv).to(self.view_embed.dtype)  # (m*C, 1 + P, Dv)
        flat_cond = None
        if cond is not None and self.cfg.resampler.conditioned:
            flat_cond = cond.reshape(-1, cond.shape[-1]).repeat_interleave(c, dim=0)  # (m*C, D)
        latents = self.latent_proj(self.resampler(flat, flat_cond))  # (m*C, L, D)
        cls = self.cls_proj(flat[:, :1])  # (m*C, 1, D)
        view = torch.cat([latents, cls], dim=1).view(-1, c, latents.shape[1] + 1, latents.shape[2])  # (m, C, L+1, D)
        view = view + self.view_embed
        return view.reshape(*lead, c * view.shape[2], view.shape[3])

    def state_token(self, state: torch.Tensor) -> torch.Tensor:
        """(..., 7) -> (..., D): normalized pose Linear | one-hot gripper Linear, concatenated, MLP.
        The `hidden_pose` entries are held at 0 (the dataset mean) whatever the state says."""
        pose = self.normalizer.normalize_pose(state[..., : self.cfg.pose_dim])
        if self.cfg.hidden_pose:
            pose = pose.index_fill(-1, self.hidden_pose, 0.0)
        grip = F.one_hot((state[..., self.cfg.pose_dim] > 0.5).long(), 2).to(pose.dtype)
        return self.state_mlp(torch.cat([self.pose_proj(pose), self.gripper_proj(grip)], dim=-1))

    def text_token(self, text_emb: torch.Tensor) -> torch.Tensor:
        return self.text_proj(text_emb)  # (..., Dt) -> (..., D)

    @staticmethod
    def step_condition(text_tok: torch.Tensor, state_tok: torch.Tensor) -> torch.Tensor:
        """What a conditioned resampler sees of a step: its instruction and state tokens, (..., D)."""
        return text_tok + state_tok

    # ------------------------------------------------------------------------------------------
    # window
    # ------------------------------------------------------------------------------------------
    def run_window(self, text_tok: torch.Tensor, state_tok: torch.Tensor, frame_tok: torch.Tensor) -> WindowOutputs:
        """text_tok (b, T, D), state_tok (b, T, D), frame_tok (b, T, Nf, D) -> outputs of every step."""
        b, t, _ = text_tok.shape
        ctx = torch.cat([text_tok[:, :, None], state_tok[:, :, None], frame_tok], dim=2)  # (b, T, context, D)
        queries = torch.cat([self.affordance_queries, self.action_queries], dim=0)  # (Q, D)
        x = torch.cat([ctx, queries.to(ctx.dtype).expand(b, t, -1, -1)], dim=2)  # (b, T, per_step, D)
        x = x + self.step_embed[:t, None]
        mask = self.attn_mask[: t * self.layout.per_step, : t * self.layout.per_step]
        y = self.backbone(x.flatten(1, 2), mask).view(b, t, self.layout.per_step, -1)  # (b, T, per_step, D)
        return WindowOutputs(affordance=y[:, :, self.layout.affordance_slice], action=y[:, :, self.layout.action_slice])

    def window(self, text_emb: torch.Tensor, state: torch.Tensor, feats: torch.Tensor) -> WindowOutputs:
        """A whole window from scratch: text_emb (b, T, Dt), state (b, T, 7), ViT features (b, T, C, 1+P, Dv).

        (`palm.policy` does the same from its per-frame cache: each frame's tokens are made once.)
        """
        text_tok = self.text_token(text_emb)  # (b, T, D)
        state_tok = self.state_token(state)  # (b, T, D)
        frame_tok = self.frame_tokens(feats, self.step_condition(text_tok, state_tok))  # (b, T, Nf, D)
        return self.run_window(text_tok, state_tok, frame_tok)

    def stage_logits(self, affordance: torch.Tensor) -> torch.Tensor:
        return self.stage_head(affordance.flatten(-2))  # (..., 4q, D) -> (..., max_stages)

    def dit_condition(self, action_q: torch.Tensor, stage_logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Stage embedding = stage probabilities @ embedding table (differentiable, the paper's 'stage embedding')."""
        stage_emb = stage_logits.float().softmax(-1).to(self.stage_embed.weight.dtype) @ self.stage_embed.weight  # (n, Wdit)
        return self.dit.condition(action_q, stage_emb)

    # ------------------------------------------------------------------------------------------
    # inference
    # ------------------------------------------------------------------------------------------
    def sample_chunk(self, out: WindowOutputs, noise: torch.Tensor, noise_scale: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Decode the newest step of each window. noise (b, chunk, y_dim), or (b, draws, chunk, y_dim) to
        sample `draws` chunks per window and keep their medoid; scaled by `noise_scale` (b,), one scale
        per window, or by `dit.sample_noise_scale` -> unnormalized actions etc."""
        aff, act = out.affordance[:, -1], out.action[:, -1]  # (b, 4q, D), (b, chunk, D)
        draws = noise.shape[1] if noise.dim() == 4 else 1
        scale = self.cfg.dit.sample_noise_scale
        if noise_scale is not None:
            scale = noise_scale.to(noise.device, noise.dtype).repeat_interleave(draws)[:, None, None]  # (b,) -> (b*draws, 1, 1)
        noise = noise.reshape(-1, *noise.shape[-2:]) * scale  # (b*draws, chunk, y_dim)
        logits = self.stage_logits(aff)
        cond, tokens = self.dit_condition(act, logits)
        if draws > 1:
            cond, tokens = cond.repeat_interleave(draws, 0), tokens.repeat_interleave(draws, 0)  # (b*draws, ...)
        mods = iter(self.dit.modulations(cond, [t for t, _, _ in self.diffusion.schedule]))
        # sample() calls the model once per timestep, in that order: each call takes the next step's modulations
        def step(y: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
            if self.sampling_dit is not None:  # compiled: the condition is in the modulations
                return self.sampling_dit(y.to(cond.dtype), tokens, next(mods))
            return self.dit(y.to(cond.dtype), t, cond, tokens, next(mods))

        y = self.diffusion.sample(noise, step)  # (b*draws, chunk, y_dim)
        if draws > 1:
            y = medoid_draw(y.unflatten(0, (-1, draws)))  # (b, draws, chunk, y_dim) -> (b, chunk, y_dim)
        actions = self.normalizer.unnormalize_action(y[..., : self.cfg.action_dim])
        if self.dit_progress:
            progress = ((y[..., self.cfg.action_dim] + 1) / 2).clamp(0, 1)
        elif self.progress_head is not None:
            progress = ((self.head_progress(act).float() + 1) / 2).clamp(0, 1)  # (b, chunk)
        else:
            progress = torch.zeros(y.shape[:2], device=y.device)
        probs = logits.float().softmax(-1)
        return {"actions": actions, "progress": progress, "stage": probs.argmax(-1), "stage_probs": probs}

    def head_progress(self, action_q: torch.Tensor) -> torch.Tensor:
        """The progress head (progress_decoder "head"): action-progress outputs (n, chunk, D) -> progress (n, chunk) in the
        DiT channel's units, 2 * progress - 1."""
        return self.progress_head(action_q).squeeze(-1)

    # ------------------------------------------------------------------------------------------
    # training
    # ------------------------------------------------------------------------------------------
    def chunk_target(self, actions: torch.Tensor, progress: torch.Tensor) -> torch.Tensor:
        """actions (..., chunk, 7), progress (..., chunk) -> normalized y (..., chunk, y_dim) in [-1, 1]."""
        y = self.normalizer.normalize_action(actions).clamp(-1, 1)
        if self.dit_progress:
            y = torch.cat([y, (2 * progress - 1)[..., None]], dim=-1)
        return y

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """One training loss over every valid step of the window.

        batch: text_emb (b, T, Dt) or (b, Dt); state (b, T, 7); valid (b, T); actions (b, T, chunk, 7);
        progress (b, T, chunk); optional progress_known (b, T) bool (False: no progress target at
        that step, only its actions); stage (b, T); either images (b, T, C, H, W, 3) uint8 or
        vision_feats (b, T, C, 1 + P, Dv). Optional targets at t+n: global_mask, local_heatmap,
        dynamic_mask (b, T, C, S, S); spatial_points (b, T, C, Pt, 2) + spatial_valid;
        future_frame (b, T, C, S, S, 3) float in [0, 1]; future_vision_feats (b, T, C, 1 + P, Dv)
        or future_images (b, T, C, H, W, 3) uint8, the frames at t+n, whose masked-pooled tokens
        are the Global head's object-feature target. A head contributes only when its target is
        in the batch (pre-training passes future_frame, fine-tuning the four affordances).
        """
        w = self.cfg.loss
        feats = self.window_features(batch, "vision_feats", "images")  # (b, T, C, 1+P, Dv)
        b, t = batch["state"].shape[:2]
        text_emb = batch["text_emb"]  # (b, T, Dt): each step's own instruction; (b, Dt): one for the window
        out = self.window(text_emb if text_emb.dim() == 3 else text_emb[:, None].expand(b, t, -1), batch["state"], feats)

        valid = batch["valid"].reshape(-1).float()  # (b*T,)
        n_valid = valid.sum().clamp_min(1)

        def masked_mean(per_row: torch.Tensor) -> torch.Tensor:
            return (per_row.float() * valid).sum() / n_valid

        info: dict[str, float] = {}
        aff = out.affordance.flatten(0, 1)  # (b*T, 4q, D)
        logits = self.stage_logits(aff)
        stage = batch["stage"].reshape(-1).clamp(0, self.cfg.max_stages - 1)
        stage_loss = masked_mean(F.cross_entropy(logits.float(), stage, reduction="none"))
        info["stage"] = stage_loss.item()
        info["stage_acc"] = masked_mean((logits.argmax(-1) == stage).float()).item()

        k = self.cfg.dit.train_draws
        y = self.chunk_target(batch["actions"], batch["progress"]).flatten(0, 1)  # (b*T, chunk, y_dim)
        noisy, eps, td = self.diffusion.add_noise(y.repeat(k, 1, 1))  # (k*b*T, chunk, y_dim): k draws per target
        weight = torch.ones_like(eps[:, :1])  # (k*b*T, 1, y_dim): each channel's weight, 0 where it is no target
        if self.dit_progress:
            weight[..., -1] = w.progress
            if "progress_known" in batch:
                # a step without a progress target (a switch-lag or progress_dropout window's): its progress channel
                # enters as pure noise, as at sampling's start, and is not scored, so only its actions train
                unknown = ~batch["progress_known"].reshape(-1).bool().repeat(k)  # (k*b*T,)
                noisy[..., -1] = torch.where(unknown[:, None], eps[..., -1], noisy[..., -1])
                weight[unknown, 0, -1] = 0.0
        cond, tokens = self.dit_condition(out.action.flatten(0, 1), logits)
        eps_hat = self.dit(noisy.to(cond.dtype), td, cond.repeat(k, 1), tokens.repeat(k, 1, 1))
        squared = (eps_hat.float() - eps) ** 2 * weight  # (k*b*T, chunk, y_dim)
        per_draw = (squared.flatten(1).sum(1) / (weight.sum((1, 2)) * eps.shape[1])).view(k, -1)  # (k, b*T)
        action_loss = masked_mean(per_draw.mean(0))
        if self.progress_head is not None:
            # the head's squared error in the DiT channel's units, weighted as that channel would be against the actions
            target = 2 * batch["progress"].flatten(0, 1).float() - 1  # (b*T, chunk)
            known = batch["progress_known"].reshape(-1).float() if "progress_known" in batch else torch.ones_like(valid)  # (b*T,)
            per_row = ((self.head_progress(out.action.flatten(0, 1)).float() - target) ** 2).mean(-1)  # (b*T,)
            progress_loss = (per_row * valid * known).sum() / (valid * known).sum().clamp_min(1)
            info["progress"] = progress_loss.item()
            action_loss = action_loss + w.progress * progress_loss / self.cfg.action_dim
        info["action"] = action_loss.item()
        total = w.action * action_loss + w.stage * stage_loss

        if self.heads is not None:
            q = self.cfg.affordance.queries_per_group
            if self.cfg.affordance.supervised_steps == "last":  # decode only the newest step: 1/T of the decoder cost
                steps = slice(t - 1, t)
                head_valid = batch["valid"][:, -1].float()
            else:
                steps = slice(0, t)
                head_valid = valid
            n_head = head_valid.sum().clamp_min(1)

            def head_mean(per_row: torch.Tensor) -> torch.Tensor:
                return (per_row.float() * head_valid).sum() / n_head

            def target(name: str) -> torch.Tensor:
                return window_steps(batch[name], steps).flatten(0, 1)

            group = {name: out.group(i, q)[:, steps].flatten(0, 1) for i, name in enumerate(GROUPS)}  # (b*T', q, D)
            patches = feats[:, steps, :, 1:].flatten(0, 1)  # (b*T', C, P, Dv): the frame's frozen patch tokens
            glob = self.heads.global_(group["global"])
            terms = []
            if "global_mask" in batch:
                with torch.no_grad():  # a target: a trainable encoder learns from the online frames only
                    future = self.window_features(batch, "future_vision_feats", "future_images", steps)
                future_patches = None if future is None else future[:, :, :, 1:].flatten(0, 1)  # (b*T', C, P, Dv)
                terms.append(("global", w.global_, self.heads.global_.loss(glob, target("global_mask").float(), future_patches)))
            if "local_heatmap" in batch:
                h = self.heads.local
                logits = h(group["local"], patches, glob.region().detach())  # conditioned on the predicted Global region
                terms.append(("local", w.local, h.loss(logits, target("local_heatmap").float())))
            if "spatial_points" in batch:
                h = self.heads.spatial
                terms.append(("spatial", w.spatial, h.loss(h(group["spatial"]), target("spatial_points").float(), target("spatial_valid"))))
            if "dynamic_mask" in batch and "future_frame" in batch:
                h = self.heads.dynamic
                terms.append(("dynamic", w.dynamic, h.loss(group["dynamic"], patches, target("future_frame").float(), target("dynamic_mask").float())))
            elif "future_frame" in batch:
                h = self.heads.frame
                terms.append(("frame", w.frame, h.loss(h(out.affordance[:, steps].flatten(0, 1)), target("future_frame").float())))
            for name, weight, per_row in terms:
                value = head_mean(per_row)
                info[name] = value.item()
                total = total + weight * value
        info["total"] = total.item()
        return total, info

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """Training forward = the loss (so DistributedDataParallel hooks see it)."""
        return self.loss(batch)

    # ------------------------------------------------------------------------------------------
    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]

    def serving_state_dict(self) -> dict[str, torch.Tensor]:
        """Trainable weights + normalizer buffers; the frozen encoder and training heads stay out."""
        skip = ("vision.",) if self.cfg.vision.frozen else ()
        return {k: v for k, v in self.state_dict().items() if not k.startswith(skip) and not k.startswith("heads.")}
