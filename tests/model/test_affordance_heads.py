"""The affordance heads on hand-made labels: each one learns what the paper asks of it.

Toy sizes (a 4 x 4 patch grid, 8 x 8 maps, 2 x 2-pixel tiles) so every test trains in seconds.
"""

import pytest
import torch
import torch.nn.functional as F

from palm.config import AffordanceConfig
from palm.model.affordance import DynamicHead, GlobalHead, LocalHead, from_tiles, masked_pool, to_tiles
from palm.model.vision import PatchEmbed

WIDTH, GRID, S, TILE = 16, 4, 8, 2  # query width, patch grid, map side, pixels per tile side


def _cfg() -> AffordanceConfig:
    return AffordanceConfig(queries_per_group=1, decoder_width=32, decoder_depth=2, decoder_heads=2, map_size=S, num_candidates=4, dynamic_latent=4)


def _train(head: torch.nn.Module, loss_fn, steps: int, lr: float = 3e-3) -> tuple[float, float]:
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    first = None
    for _ in range(steps):
        loss = loss_fn().mean()
        first = loss.item() if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    return first, loss.item()


def _tile_mask(n: int, rows: torch.Tensor, cols: torch.Tensor) -> torch.Tensor:
    """(n,) patch-grid cells -> (n, 1, S, S) masks covering exactly that tile."""
    m = torch.zeros(n, 1, S, S)
    for i, (r, c) in enumerate(zip(rows.tolist(), cols.tolist())):
        m[i, 0, r * TILE : (r + 1) * TILE, c * TILE : (c + 1) * TILE] = 1
    return m


# ------------------------------------------------------------------------------------------
# The patch grid: tile k of a map is the pixels of ViT patch k
# ------------------------------------------------------------------------------------------

def test_tiles_follow_the_vit_patch_order():
    x = torch.rand(2, 3, S, S, 3)  # (n, C, S, S, ch)
    tiles = to_tiles(x, GRID)  # (n, C*g*g, t*t*ch)
    embed = PatchEmbed(TILE, TILE * TILE * 3)
    with torch.no_grad():  # a patch embedding that copies its patch's pixels: its token order is the ViT's
        embed.proj.weight.copy_(torch.eye(TILE * TILE * 3).view(-1, TILE, TILE, 3).permute(0, 3, 1, 2))
        embed.proj.bias.zero_()
        vit = embed(x.flatten(0, 1).permute(0, 3, 1, 2))  # (n*C, g*g, t*t*3)
    assert torch.allclose(tiles, vit.reshape(2, 3 * GRID * GRID, -1))
    assert torch.equal(from_tiles(tiles, 3, GRID, 3), x)


# ------------------------------------------------------------------------------------------
# Global: mask + masked pooling
# ------------------------------------------------------------------------------------------

def test_masked_pool_picks_the_objects_patch_features():
    obj, bg = torch.full((8,), 3.0), torch.full((8,), -1.0)
    patches = bg.repeat(1, 1, GRID * GRID, 1)  # (1, 1, 16, 8)
    for r, c in ((1, 2), (1, 3), (2, 2), (2, 3)):
        patches[0, 0, r * GRID + c] = obj
    mask = torch.zeros(1, 1, S, S)
    mask[0, 0, 2:6, 4:8] = 1  # exactly the four object patches
    pooled, area = masked_pool(patches, mask)
    assert torch.allclose(pooled[0, 0], obj) and area.item() == pytest.approx(4.0)

    half = torch.zeros(1, 1, S, S)
    half[0, 0, 2:4, 3:5] = 1  # half of background patch (1, 1) and half of object patch (1, 2)
    pooled, area = masked_pool(patches, half)
    assert torch.allclose(pooled[0, 0], (obj + bg) / 2) and area.item() == pytest.approx(1.0)

    pooled, area = masked_pool(patches, torch.zeros(1, 1, S, S))
    assert area.item() == 0 and torch.isfinite(pooled).all()


def test_global_head_learns_hand_made_masks_and_object_features():
    torch.manual_seed(0)
    head = GlobalHead(_cfg(), WIDTH, cameras=2, feature_dim=8)
    q = torch.randn(2, 1, WIDTH)  # two scenes
    mask = torch.zeros(2, 2, S, S)
    mask[0, 0, 1:4, 1:4] = 1
    mask[0, 1, 5:8, 0:3] = 1
    mask[1, 0, 4:7, 3:8] = 1  # scene 1: object out of view of camera 1
    patches = torch.randn(2, 2, GRID * GRID, 8)
    target, area = masked_pool(patches, mask)
    first, last = _train(head, lambda: head.loss(head(q), mask, patches), steps=80, lr=1e-2)
    assert last < 0.3 * first, (first, last)

    pred = head(q)
    hit = pred.region() > 0.5
    iou = (hit & (mask > 0)).flatten(2).sum(-1) / (hit | (mask > 0)).flatten(2).sum(-1).clamp_min(1)
    assert iou[0].min() > 0.9 and iou[1, 0] > 0.9, iou
    assert not hit[1, 1].any()
    cos = F.cosine_similarity(pred.object_feature, target, dim=-1)
    assert cos[0].min() > 0.95 and cos[1, 0] > 0.95, cos
    assert area[1, 1] == 0  # nothing to pool: that camera's feature term is left out
    no_view = torch.zeros_like(mask)
    assert torch.allclose(head.loss(pred, no_view, patches), head.loss(pred, no_view))


# ------------------------------------------------------------------------------------------
# Local: patch tokens at the right positions, conditioned on the Global region
# ------------------------------------------------------------------------------------------

def _two_object_scene(n: int, g: torch.Generator):
    """Patch tokens with two identical object markers; the Global region covers one of them."""
    cells = torch.stack([torch.randperm(GRID * GRID, generator=g)[:2] for _ in range(n)])  # (n, 2) distinct
    marker = torch.zeros(8)
    marker[0] = 4.0
    patches = 0.1 * torch.randn(n, 1, GRID * GRID, 8, generator=g)
    rows = torch.arange(n)
    patches[rows, 0, cells[:, 0]] += marker
    patches[rows, 0, cells[:, 1]] += marker
    target_cell = cells[:, 0]
    region = _tile_mask(n, target_cell // GRID, target_cell % GRID)  # the Global prior: object A
    return patches, region, target_cell


def test_local_head_reads_patch_features_at_their_positions_within_the_global_region():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    head = LocalHead(_cfg(), WIDTH, cameras=1, grid=GRID, patch_dim=8)
    q = torch.zeros(32, 1, WIDTH)

    def loss():
        patches, region, _ = _two_object_scene(32, g)
        return head.loss(head(q, patches, region), region)  # contact heatmap: the object inside the region

    first, last = _train(head, loss, steps=150)
    assert last < 0.5 * first, (first, last)
    patches, region, cell = _two_object_scene(64, torch.Generator().manual_seed(1))
    with torch.no_grad():
        logits = head(torch.zeros(64, 1, WIDTH), patches, region)  # (64, 1, S, S)
    peak = logits.flatten(1).argmax(1)
    peak_cell = (peak // S // TILE) * GRID + (peak % S) // TILE
    assert (peak_cell == cell).float().mean() > 0.9  # not the other, identical object outside the region

    moved = patches.clone()
    moved[:, :, [0, 1]] = moved[:, :, [1, 0]]
    with torch.no_grad():  # the output follows the patch tokens: swapping two tokens changes it
        assert not torch.allclose(head(torch.zeros(64, 1, WIDTH), moved, region), logits)


# ------------------------------------------------------------------------------------------
# Dynamic: probability map of the moving region, latent-variable reconstruction
# ------------------------------------------------------------------------------------------

RED = torch.tensor([1.0, 0.1, 0.1])


def _moving_square(n: int, g: torch.Generator):
    """Frame t: a red tile on grey; frame t+n: the tile one cell to the right. Tokens: raw tile pixels."""
    r = torch.randint(0, GRID, (n,), generator=g)
    c = torch.randint(0, GRID - 1, (n,), generator=g)
    now, future = torch.full((n, 1, S, S, 3), 0.5), torch.full((n, 1, S, S, 3), 0.5)
    now_mask, moved = _tile_mask(n, r, c), _tile_mask(n, r, c + 1)
    now[now_mask > 0] = RED
    future[moved > 0] = RED
    patches = to_tiles(now, GRID).view(n, 1, GRID * GRID, TILE * TILE * 3)
    return patches, future, moved  # hand-made "encoder": each patch token is its tile's pixels


def test_dynamic_map_concentrates_on_the_moving_region_and_ignores_z():
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(0)
    head = DynamicHead(_cfg(), WIDTH, cameras=1, grid=GRID, patch_dim=TILE * TILE * 3)
    q = torch.zeros(32, 1, WIDTH)

    def loss():
        patches, future, moved = _moving_square(32, g)
        return head.loss(q, patches, future, moved)

    first, last = _train(head, loss, steps=300)
    assert last < 0.3 * first, (first, last)
    patches, future, moved = _moving_square(64, torch.Generator().manual_seed(1))
    q = torch.zeros(64, 1, WIDTH)
    with torch.no_grad():
        pred = head(q, patches)
        prob = pred.probability()
        assert prob.min() >= 0 and prob.max() <= 1
        inside = (prob * moved).flatten(1).sum(1) / moved.flatten(1).sum(1)
        outside = (prob * (1 - moved)).flatten(1).sum(1) / (1 - moved).flatten(1).sum(1)
        assert inside.mean() > 0.7 and outside.mean() < 0.1, (inside.mean(), outside.mean())
        mass = (prob * moved).flatten(1).sum(1) / prob.flatten(1).sum(1)
        assert mass.mean() > 0.5  # most of the map's mass is on the tile the square moves to
        # the map is predicted from time-t inputs only: the latent changes the frame, not the map
        other = head(q, patches, z=torch.randn(64, _cfg().dynamic_latent))
        assert torch.equal(other.map_logits, pred.map_logits) and not torch.allclose(other.frame, pred.frame)
        mu, _ = head.encode(future, moved)
        recon = head(q, patches, z=mu).frame
        err = ((recon - future).abs() * moved[..., None]).sum() / (moved.sum() * 3)
        assert err < 0.15, err  # the masked future pixels (the red tile) are reconstructed
