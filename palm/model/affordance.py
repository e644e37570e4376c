"""Training-only affordance decoders and their losses (paper, Sec. 3.3 and Appendix A).

Each head reads the backbone outputs of its query group at step t and predicts a target at t+n.
None of this is built for serving: `PALM(cfg, with_heads=False)` leaves it out.

Maps are predicted per camera at `affordance.map_size` (S). Patch-token decoders lay S x S out on
the ViT patch grid (g x g tokens with fixed 2-D sin-cos positions), each token decoding an
(S/g) x (S/g) tile. As in the paper:

- Global: 2-layer MLPs -> the future object mask (focal + Dice) and the object's feature, whose
  target is the masked pooling of the frozen encoder's patch tokens at t+n within that mask;
- Local: 2 Transformer blocks over the frame's frozen patch tokens (+ 2-D sin-cos), each token
  also carrying its tile of the Global region, -> the contact heatmap (focal + KL);
- Spatial: 2-layer MLP -> M candidate placement points (nearest-candidate set matching);
- Dynamic: 2 Transformer blocks over the frame's patch tokens -> the dynamic probability map
  (BCE against the tracked motion region) and a latent-variable model of the masked future
  frame (NLL + beta KL).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from palm.config import AffordanceConfig
from palm.model.layers import Block, sincos_2d

EPS = 1e-6


# ------------------------------------------------------------------------------------------
# Losses
# ------------------------------------------------------------------------------------------

def focal_loss(logits: torch.Tensor, target: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """Pixel-wise binary focal loss, mean over pixels, per sample: (n, ...) -> (n,). Soft targets allowed."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")
    p_t = p * target + (1 - p) * (1 - target)
    a_t = alpha * target + (1 - alpha) * (1 - target)
    return (a_t * (1 - p_t) ** gamma * ce).flatten(1).mean(1)


def dice_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Soft Dice loss per sample: (n, ...) -> (n,)."""
    p = torch.sigmoid(logits).flatten(1)
    t = target.flatten(1)
    return 1 - (2 * (p * t).sum(1) + 1) / (p.sum(1) + t.sum(1) + 1)


def l1_normalize(m: torch.Tensor) -> torch.Tensor:
    """M / (sum over the image lattice + eps), per map: (n, S, S)."""
    return m / (m.flatten(1).sum(1).view(-1, *([1] * (m.dim() - 1))) + EPS)


def heatmap_kl(pred_prob: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """KL(target~ || pred~) of l1-normalized maps, (n, S, S) -> (n,)."""
    t, p = l1_normalize(target).flatten(1), l1_normalize(pred_prob).flatten(1)
    return (t * (torch.log(t + EPS) - torch.log(p + EPS))).sum(1)


def chamfer_to_candidates(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Mean over valid targets of the squared distance to the nearest of M candidates.

    pred (n, M, 2), target (n, P, 2), valid (n, P) -> (n,); rows with no valid target give 0.
    """
    d2 = ((target[:, :, None, :] - pred[:, None, :, :]) ** 2).sum(-1)  # (n, P, M)
    nearest = d2.min(dim=2).values  # (n, P)
    count = valid.sum(1)
    return (nearest * valid).sum(1) / count.clamp_min(1)


# ------------------------------------------------------------------------------------------
# The patch grid
# ------------------------------------------------------------------------------------------

def masked_pool(patches: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Masked average pooling of patch tokens within a region (the Global head's object feature).

    patches (n, C, g*g, D) row-major on the patch grid, mask (n, C, S, S) in [0, 1] with S a
    multiple of g. Each patch weighs by the fraction of its pixels inside the mask.
    Returns pooled (n, C, D) and the mask's patch-grid area (n, C) (0 where the object is not in view).
    """
    n, c, p, d = patches.shape
    g = math.isqrt(p)
    s = mask.shape[-1]
    weight = F.avg_pool2d(mask.flatten(0, 1)[:, None].to(patches.dtype), s // g).view(n, c, p)  # (n, C, g*g)
    area = weight.sum(-1)  # (n, C)
    pooled = (weight[..., None] * patches).sum(-2) / area[..., None].clamp_min(EPS)  # (n, C, D)
    return pooled, area


def to_tiles(x: torch.Tensor, grid: int) -> torch.Tensor:
    """Per-camera maps (n, C, S, S, ch) -> one row per patch-grid tile (n, C*g*g, t*t*ch), row-major."""
    n, c, s, _, ch = x.shape
    t = s // grid
    return x.view(n, c, grid, t, grid, t, ch).permute(0, 1, 2, 4, 3, 5, 6).reshape(n, c * grid * grid, t * t * ch)


def from_tiles(tiles: torch.Tensor, cameras: int, grid: int, channels: int) -> torch.Tensor:
    """Inverse of `to_tiles`: (n, C*g*g, t*t*ch) -> (n, C, S, S, ch)."""
    n = tiles.shape[0]
    t = math.isqrt(tiles.shape[-1] // channels)
    x = tiles.view(n, cameras, grid, grid, t, t, channels).permute(0, 1, 2, 4, 3, 5, 6)  # (n, C, g, t, g, t, ch)
    return x.reshape(n, cameras, grid * t, grid * t, channels)


# ------------------------------------------------------------------------------------------
# Decoders
# ------------------------------------------------------------------------------------------

class MLPHead(nn.Module):
    """2-layer MLP over the flattened query tokens of one group."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.GELU(), nn.Linear(hidden, out_dim))

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.net(q.flatten(1))  # (n, k, d) -> (n, out)


class PatchDecoder(nn.Module):
    """Transformer blocks over [condition tokens; per-camera patch-grid tokens with 2-D sin-cos].

    A grid token is the frozen image patch feature at that position (`patch_dim`) or, without
    one, a learned mask token; plus, with `region`, its tile of a per-pixel region map. Fixed 2-D
    sin-cos positions and a camera embedding keep each token on its place in its view.
    `encode`: (n, k, d_in) -> grid outputs (n, C*g*g, w); `forward` decodes them into
    (n, C, S, S, channels), each token one (S/g) x (S/g) tile.
    """

    def __init__(self, cfg: AffordanceConfig, in_dim: int, cameras: int, grid: int, channels: int,
                 patch_dim: int | None = None, region: bool = False):
        super().__init__()
        w = cfg.decoder_width
        self.cameras, self.grid, self.channels = cameras, grid, channels
        self.tile = cfg.map_size // grid
        self.in_proj = nn.Linear(in_dim, w)
        if patch_dim is None:
            self.mask_token = nn.Parameter(torch.zeros(1, 1, w))
            nn.init.normal_(self.mask_token, std=0.02)
        else:
            self.patch_proj = nn.Linear(patch_dim, w)
        self.region_proj = nn.Linear(self.tile * self.tile, w) if region else None
        self.camera_embed = nn.Parameter(torch.zeros(cameras, 1, w))
        self.register_buffer("pos", sincos_2d(w, grid), persistent=False)  # (g*g, w)
        self.blocks = nn.ModuleList(Block(w, cfg.decoder_heads) for _ in range(cfg.decoder_depth))
        self.norm = nn.LayerNorm(w)
        self.out = nn.Linear(w, self.tile * self.tile * channels)
        nn.init.normal_(self.camera_embed, std=0.02)

    def encode(self, cond: torch.Tensor, patches: torch.Tensor | None = None, region: torch.Tensor | None = None) -> torch.Tensor:
        """cond (n, k, d_in); patches (n, C, g*g, Dv) frozen tokens; region (n, C, S, S) -> (n, C*g*g, w)."""
        n, w = cond.shape[0], self.pos.shape[1]
        if patches is None:
            grid_in = self.mask_token.expand(n, self.cameras, -1, -1)  # (n, C, 1, w)
        else:
            grid_in = self.patch_proj(patches.to(self.patch_proj.weight.dtype))  # (n, C, g*g, w)
        grid_tokens = (grid_in + self.pos + self.camera_embed).reshape(n, -1, w)  # (n, C*g*g, w)
        if self.region_proj is not None:
            grid_tokens = grid_tokens + self.region_proj(to_tiles(region[..., None].to(grid_tokens.dtype), self.grid))
        x = torch.cat([self.in_proj(cond), grid_tokens], dim=1)  # (n, k + C*g*g, w)
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x[:, cond.shape[1]:])  # (n, C*g*g, w)

    def forward(self, cond: torch.Tensor, patches: torch.Tensor | None = None, region: torch.Tensor | None = None) -> torch.Tensor:
        tiles = self.out(self.encode(cond, patches, region))  # (n, C*g*g, tile*tile*ch)
        return from_tiles(tiles, self.cameras, self.grid, self.channels)  # (n, C, S, S, ch)


@dataclass
class GlobalPrediction:
    """The Global head's outputs for one step."""

    mask_logits: torch.Tensor  # (n, C, S, S): future object mask
    object_feature: torch.Tensor  # (n, C, Dv): the object's frozen-encoder feature at t+n

    def region(self) -> torch.Tensor:
        return torch.sigmoid(self.mask_logits)  # (n, C, S, S) in [0, 1]


class GlobalHead(nn.Module):
    """<Global>: future object mask per camera (focal + Dice) and the object's feature.

    The feature target is the masked pooling of the frozen encoder's patch tokens of the frame at
    t+n within the object mask (paper, Sec. 3.3); it is scored by cosine distance, averaged over
    the cameras where the object is in view, and weighed by `affordance.object_feature_weight`.
    """

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int, feature_dim: int):
        super().__init__()
        self.cfg, self.cameras, self.feature_dim = cfg, cameras, feature_dim
        self.mlp = MLPHead(cfg.queries_per_group * width, cfg.decoder_width, cameras * cfg.map_size**2)
        self.feature_mlp = MLPHead(cfg.queries_per_group * width, cfg.decoder_width, cameras * feature_dim)

    def forward(self, q: torch.Tensor) -> GlobalPrediction:
        s = self.cfg.map_size
        return GlobalPrediction(
            mask_logits=self.mlp(q).view(-1, self.cameras, s, s),  # (n, C, S, S)
            object_feature=self.feature_mlp(q).view(-1, self.cameras, self.feature_dim),  # (n, C, Dv)
        )

    def loss(self, pred: GlobalPrediction, mask: torch.Tensor, future_patches: torch.Tensor | None = None) -> torch.Tensor:
        """mask (n, C, S, S); future_patches (n, C, g*g, Dv) frozen tokens at t+n, or None (mask terms only) -> (n,)."""
        lg, tg = pred.mask_logits.flatten(0, 1), mask.flatten(0, 1)  # (n*C, S, S)
        per = (focal_loss(lg, tg, self.cfg.focal_alpha, self.cfg.focal_gamma) + dice_loss(lg, tg)).view(-1, self.cameras).mean(1)
        if future_patches is None:
            return per
        target, area = masked_pool(future_patches.float(), mask.float())  # (n, C, Dv), (n, C)
        in_view = (area > 0).float()
        dist = 1 - F.cosine_similarity(pred.object_feature.float(), target, dim=-1, eps=EPS)  # (n, C)
        feature = (dist * in_view).sum(1) / in_view.sum(1).clamp_min(1)
        return per + self.cfg.object_feature_weight * feature


class LocalHead(nn.Module):
    """<Local>: future contact heatmap per camera; focal + KL of the l1-normalized maps.

    Two Transformer blocks over [<Local> queries; the frame's frozen patch tokens with 2-D sin-cos
    positions], each patch token also carrying its tile of the Global region (the Global head's
    predicted mask, detached by the caller), then a Linear to each token's heatmap tile.
    """

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int, grid: int, patch_dim: int):
        super().__init__()
        self.cfg, self.cameras = cfg, cameras
        self.decoder = PatchDecoder(cfg, width, cameras, grid, channels=1, patch_dim=patch_dim, region=True)

    def forward(self, q: torch.Tensor, patches: torch.Tensor, region: torch.Tensor) -> torch.Tensor:
        """q (n, k, d), patches (n, C, g*g, Dv), region (n, C, S, S) in [0, 1] -> logits (n, C, S, S)."""
        return self.decoder(q, patches, region)[..., 0]

    def loss(self, logits: torch.Tensor, heatmap: torch.Tensor) -> torch.Tensor:
        lg, tg = logits.flatten(0, 1), heatmap.flatten(0, 1)
        per = focal_loss(lg, tg, self.cfg.focal_alpha, self.cfg.focal_gamma) + heatmap_kl(torch.sigmoid(lg), tg)
        has_target = (tg.flatten(1).sum(1) > 0).float()  # no contact in view: skip the KL-bearing term
        per = per * has_target
        return per.view(-1, self.cameras).sum(1) / has_target.view(-1, self.cameras).sum(1).clamp_min(1)


class SpatialHead(nn.Module):
    """<Spatial>: M candidate placement points per camera in [0, 1]^2; set-matching loss."""

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int):
        super().__init__()
        self.cfg, self.cameras = cfg, cameras
        self.mlp = MLPHead(cfg.queries_per_group * width, cfg.decoder_width, cameras * cfg.num_candidates * 2)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.mlp(q)).view(-1, self.cameras, self.cfg.num_candidates, 2)  # (n, C, M, 2)

    def loss(self, points: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        per = chamfer_to_candidates(points.flatten(0, 1), target.flatten(0, 1), valid.flatten(0, 1).float())
        has = (valid.flatten(0, 1).sum(1) > 0).float()
        return (per * has).view(-1, self.cameras).sum(1) / has.view(-1, self.cameras).sum(1).clamp_min(1)


@dataclass
class DynamicPrediction:
    """The Dynamic head's outputs for one step."""

    map_logits: torch.Tensor  # (n, C, S, S): pixels of the gripper and moving objects at t+n
    frame: torch.Tensor  # (n, C, S, S, 3): the future frame, [0, 1] units (meaningful on the map)

    def probability(self) -> torch.Tensor:
        return torch.sigmoid(self.map_logits)  # the dynamic probability map, (n, C, S, S) in [0, 1]


class DynamicHead(nn.Module):
    """<Dynamic>: the dynamic probability map at t+n and a latent-variable model of the future
    frame restricted to the dynamic mask.

    Two Transformer blocks read [<Dynamic> queries; the frame's frozen patch tokens with 2-D sin-cos
    positions]; a Linear turns each token into its tile of the dynamic map (per-pixel BCE against
    the tracked motion region: calibrated probabilities, weight `affordance.dynamic_map_weight`).
    The decoder P(x^M | z, <Dynamic>) adds the latent z to each token and decodes its RGB tile;
    the posterior Q(z | x^M) encodes the masked future frame. Loss: Gaussian NLL (unit variance)
    on masked pixels + beta * KL(Q || N(0, I)) + the map term. z enters after the blocks, so the
    map depends only on inputs at time t (the posterior, which sees the mask, cannot leak into
    it). At prediction time (no future frame) z is drawn from the prior.
    """

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int, grid: int, patch_dim: int):
        super().__init__()
        self.cfg, self.cameras, self.grid = cfg, cameras, grid
        w = cfg.decoder_width
        tile = cfg.map_size // grid
        self.posterior = nn.Sequential(nn.Linear(tile * tile * 4, w), nn.GELU(), nn.Linear(w, w))
        self.to_stats = nn.Linear(w, 2 * cfg.dynamic_latent)
        self.decoder = PatchDecoder(cfg, width, cameras, grid, channels=1, patch_dim=patch_dim)  # its `out` is the map
        self.z_proj = nn.Linear(cfg.dynamic_latent, w)
        self.rgb_hidden = nn.Linear(w, w)
        self.rgb_out = nn.Linear(w, tile * tile * 3)

    def encode(self, frame: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior Q(z | x^M): frame (n, C, S, S, 3), mask (n, C, S, S) -> mu, logvar (n, latent)."""
        x = torch.cat([frame * mask[..., None], mask[..., None]], dim=-1)  # (n, C, S, S, 4)
        h = self.posterior(to_tiles(x, self.grid)).mean(1)  # (n, w)
        mu, logvar = self.to_stats(h).chunk(2, dim=-1)
        return mu, logvar.clamp(-10, 10)

    def forward(self, q: torch.Tensor, patches: torch.Tensor, z: torch.Tensor | None = None) -> DynamicPrediction:
        """q (n, k, d), patches (n, C, g*g, Dv), z (n, latent) or None (prior) -> DynamicPrediction."""
        if z is None:
            z = torch.randn(q.shape[0], self.cfg.dynamic_latent, device=q.device, dtype=q.dtype)
        h = self.decoder.encode(q, patches)  # (n, C*g*g, w)
        rgb = self.rgb_out(F.gelu(self.rgb_hidden(h) + self.z_proj(z.to(h.dtype))[:, None]))  # (n, C*g*g, tile*tile*3)
        return DynamicPrediction(
            map_logits=from_tiles(self.decoder.out(h), self.cameras, self.grid, 1)[..., 0],  # (n, C, S, S)
            frame=from_tiles(rgb, self.cameras, self.grid, 3),  # (n, C, S, S, 3)
        )

    def loss(self, q: torch.Tensor, patches: torch.Tensor, frame: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """frame float (n, C, S, S, 3) in [0, 1], mask (n, C, S, S) -> (n,)."""
        mu, logvar = self.encode(frame, mask)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        pred = self.forward(q, patches, z)
        nll = (0.5 * (pred.frame - frame) ** 2 * mask[..., None]).flatten(1).sum(1) / (mask.flatten(1).sum(1) * 3).clamp_min(1)
        kl = 0.5 * (mu**2 + logvar.exp() - 1 - logvar).sum(1)
        bce = F.binary_cross_entropy_with_logits(pred.map_logits, mask, reduction="none").flatten(1).mean(1)
        return nll + self.cfg.kl_beta * kl + self.cfg.dynamic_map_weight * bce


class FrameHead(nn.Module):
    """Pre-training: predict the whole future frame per camera from all affordance queries; MSE."""

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int, grid: int):
        super().__init__()
        self.decoder = PatchDecoder(cfg, width, cameras, grid, channels=3)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.decoder(q)  # (n, C, S, S, 3)

    def loss(self, pred: torch.Tensor, frame: torch.Tensor) -> torch.Tensor:
        return ((pred - frame) ** 2).flatten(1).mean(1)


class AffordanceHeads(nn.Module):
    """All training-only heads, keyed by group name. `patch_dim`: the frozen encoder's token width."""

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int, grid: int, patch_dim: int):
        super().__init__()
        if cfg.map_size % grid != 0:
            raise ValueError(f"affordance.map_size: {cfg.map_size} must be a multiple of the ViT patch grid {grid}")
        self.global_ = GlobalHead(cfg, width, cameras, patch_dim)
        self.local = LocalHead(cfg, width, cameras, grid, patch_dim)
        self.spatial = SpatialHead(cfg, width, cameras)
        self.dynamic = DynamicHead(cfg, width, cameras, grid, patch_dim)
        self.frame = FrameHead(cfg, width, cameras, grid)
