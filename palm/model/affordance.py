"""Training-only affordance decoders and their losses (paper, Sec. 3.3 and Appendix A).

Each head reads the backbone outputs of its query group at step t and predicts a target at t+n.
None of this is built for serving: `PALM(cfg, with_heads=False)` leaves it out.

Maps are predicted per camera at `affordance.map_size` (S). Patch-token decoders lay S x S out on
the ViT patch grid (g x g tokens with fixed 2-D sin-cos positions), each token decoding an
(S/g) x (S/g) tile.
"""

from __future__ import annotations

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

    (n, k, d_in) -> (n, C, S, S, channels)
    """

    def __init__(self, cfg: AffordanceConfig, in_dim: int, cameras: int, grid: int, channels: int, extra_tokens: int = 0):
        super().__init__()
        w = cfg.decoder_width
        self.cameras, self.grid, self.channels = cameras, grid, channels
        self.tile = cfg.map_size // grid
        self.in_proj = nn.Linear(in_dim, w)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, w))
        self.camera_embed = nn.Parameter(torch.zeros(cameras, 1, w))
        self.register_buffer("pos", sincos_2d(w, grid), persistent=False)  # (g*g, w)
        self.blocks = nn.ModuleList(Block(w, cfg.decoder_heads) for _ in range(cfg.decoder_depth))
        self.norm = nn.LayerNorm(w)
        self.out = nn.Linear(w, self.tile * self.tile * channels)
        self.extra_tokens = extra_tokens
        nn.init.normal_(self.mask_token, std=0.02)
        nn.init.normal_(self.camera_embed, std=0.02)

    def forward(self, cond: torch.Tensor) -> torch.Tensor:
        n = cond.shape[0]
        grid_tokens = (self.mask_token + self.pos[None] + self.camera_embed).reshape(1, -1, self.pos.shape[1])  # (1, C*g*g, w)
        x = torch.cat([self.in_proj(cond), grid_tokens.expand(n, -1, -1)], dim=1)  # (n, k + C*g*g, w)
        for blk in self.blocks:
            x = blk(x)
        tiles = self.out(self.norm(x[:, cond.shape[1]:]))  # (n, C*g*g, tile*tile*ch)
        g, t, c = self.grid, self.tile, self.channels
        tiles = tiles.view(n, self.cameras, g, g, t, t, c).permute(0, 1, 2, 4, 3, 5, 6)  # (n, C, g, t, g, t, ch)
        return tiles.reshape(n, self.cameras, g * t, g * t, c)  # (n, C, S, S, ch)


class GlobalHead(nn.Module):
    """<Global>: future object mask per camera; focal + Dice."""

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int):
        super().__init__()
        self.cfg, self.cameras = cfg, cameras
        self.mlp = MLPHead(cfg.queries_per_group * width, cfg.decoder_width, cameras * cfg.map_size**2)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        s = self.cfg.map_size
        return self.mlp(q).view(-1, self.cameras, s, s)  # logits (n, C, S, S)

    def loss(self, logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        lg, tg = logits.flatten(0, 1), mask.flatten(0, 1)  # (n*C, S, S)
        per = focal_loss(lg, tg, self.cfg.focal_alpha, self.cfg.focal_gamma) + dice_loss(lg, tg)
        return per.view(-1, self.cameras).mean(1)  # (n,)


class LocalHead(nn.Module):
    """<Local>: future contact heatmap per camera; focal + KL of the l1-normalized maps."""

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int, grid: int):
        super().__init__()
        self.cfg, self.cameras = cfg, cameras
        self.decoder = PatchDecoder(cfg, width, cameras, grid, channels=1)

    def forward(self, q: torch.Tensor) -> torch.Tensor:
        return self.decoder(q)[..., 0]  # logits (n, C, S, S)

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


class DynamicHead(nn.Module):
    """<Dynamic>: latent-variable model of the future frame restricted to the dynamic mask.

    Posterior Q(z | x^M) encodes the masked future frame; the decoder P(x^M | z, <Dynamic>) is two
    Transformer blocks on patch tokens. Loss: Gaussian NLL (unit variance) on masked pixels +
    beta * KL(Q || N(0, I)). At prediction time (no future frame) z is drawn from the prior.
    """

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int, grid: int):
        super().__init__()
        self.cfg, self.cameras = cfg, cameras
        s = cfg.map_size
        tile = s // grid
        self.grid, self.tile = grid, tile
        self.posterior = nn.Sequential(nn.Linear(tile * tile * 4, cfg.decoder_width), nn.GELU(), nn.Linear(cfg.decoder_width, cfg.decoder_width))
        self.to_stats = nn.Linear(cfg.decoder_width, 2 * cfg.dynamic_latent)
        self.z_proj = nn.Linear(cfg.dynamic_latent, width)
        self.decoder = PatchDecoder(cfg, width, cameras, grid, channels=3)

    def _tiles(self, x: torch.Tensor) -> torch.Tensor:
        n, c, s, _, ch = x.shape
        g, t = self.grid, self.tile
        return x.view(n, c, g, t, g, t, ch).permute(0, 1, 2, 4, 3, 5, 6).reshape(n, c * g * g, t * t * ch)  # (n, C*g*g, t*t*ch)

    def encode(self, frame: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x = torch.cat([frame * mask[..., None], mask[..., None]], dim=-1)  # (n, C, S, S, 4)
        h = self.posterior(self._tiles(x)).mean(1)  # (n, w)
        mu, logvar = self.to_stats(h).chunk(2, dim=-1)
        return mu, logvar.clamp(-10, 10)

    def forward(self, q: torch.Tensor, z: torch.Tensor | None = None) -> torch.Tensor:
        if z is None:
            z = torch.randn(q.shape[0], self.cfg.dynamic_latent, device=q.device, dtype=q.dtype)
        cond = torch.cat([q, self.z_proj(z)[:, None]], dim=1)  # (n, k + 1, d)
        return self.decoder(cond)  # (n, C, S, S, 3), frame in [0, 1] units

    def loss(self, q: torch.Tensor, frame: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """frame float (n, C, S, S, 3) in [0, 1], mask (n, C, S, S) -> (n,)."""
        mu, logvar = self.encode(frame, mask)
        z = mu + torch.randn_like(mu) * torch.exp(0.5 * logvar)
        recon = self.forward(q, z)
        nll = (0.5 * (recon - frame) ** 2 * mask[..., None]).flatten(1).sum(1) / (mask.flatten(1).sum(1) * 3).clamp_min(1)
        kl = 0.5 * (mu**2 + logvar.exp() - 1 - logvar).sum(1)
        return nll + self.cfg.kl_beta * kl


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
    """All training-only heads, keyed by group name."""

    def __init__(self, cfg: AffordanceConfig, width: int, cameras: int, grid: int):
        super().__init__()
        if cfg.map_size % grid != 0:
            raise ValueError(f"affordance.map_size: {cfg.map_size} must be a multiple of the ViT patch grid {grid}")
        self.global_ = GlobalHead(cfg, width, cameras)
        self.local = LocalHead(cfg, width, cameras, grid)
        self.spatial = SpatialHead(cfg, width, cameras)
        self.dynamic = DynamicHead(cfg, width, cameras, grid)
        self.frame = FrameHead(cfg, width, cameras, grid)
