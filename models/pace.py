"""PACE: prior-aware confidence estimation (paper Sec. 3, Eq. 2-3).

A U-Net over concat(F_BEV, M_R) predicts, for every cell of the 200 x 100 grid, whether the prior
is reliable, erroneous, or the cell is empty. The U-Net runs at the BEV feature resolution (with
M_R max-pooled to it) and a light full-resolution head (skip from the encoder stem and the full
resolution M_R) gives the 200 x 100 logits, so a 1-cell-wide prior line can be judged per cell.

Eq. 2 (labels, per cell, on the union of the classes):
    occ_gt = any_c GT[c] > 0.5,  occ_p = any_c M_R[c] > 0.5
    empty      where not occ_gt and not occ_p
    erroneous  where occ_gt != occ_p
    reliable   where occ_gt and occ_p
Eq. 3 (training input): the raster is split into patch x patch cells; each patch independently takes
the GT raster with probability alpha (Bernoulli(alpha)), else keeps the biased prior. Labels always
come from the (mixed raster, GT) pair, so mixed-in GT patches are "reliable" wherever GT has a line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models.config import ModelConfig
from models.encoder import conv_gn_relu

RELIABLE, ERRONEOUS, EMPTY = 0, 1, 2  # PACE channel order
IGNORE = -1  # label of the cells the PACE loss skips (the ignore band of tolerant labels)
OCC_THRESHOLD = 0.5  # a raster cell counts as occupied above this (rasters are {0, 1})


def pace_labels(gt_raster: torch.Tensor, prior_raster: torch.Tensor) -> torch.Tensor:
    """Eq. 2. gt_raster, prior_raster (B, C, H, W) -> (B, H, W) long in {RELIABLE, ERRONEOUS, EMPTY}."""
    return tolerant_pace_labels(gt_raster, prior_raster, 0, 0)


def near_cells(occ: torch.Tensor, cells: int) -> torch.Tensor:
    """(B, H, W) bool -> cells within `cells` (Chebyshev distance) of an occupied one: a square dilation, done as
    a dilation along the columns, then along the rows (the same cells as a (2 cells + 1)^2 max pool; a stride-1
    max pool is 10-20x slower on a CPU, and the frame contexts run it seven times per forward)."""
    if cells <= 0:
        return occ
    return _dilate_along(_dilate_along(occ, cells, dim=-1), cells, dim=-2)


def _dilate_along(x: torch.Tensor, cells: int, dim: int) -> torch.Tensor:
    """bool x -> x OR its copies shifted by 1..cells either way along `dim` (zeros shifted in)."""
    n = x.shape[dim]
    out = x
    for d in range(1, min(cells, n - 1) + 1):
        pad = torch.zeros_like(x.narrow(dim, 0, d))
        out = out | torch.cat([pad, x.narrow(dim, 0, n - d)], dim=dim) | torch.cat([x.narrow(dim, d, n - d), pad], dim=dim)
    return out


def tolerant_pace_labels(gt_raster: torch.Tensor, prior_raster: torch.Tensor, tolerance_cells: int,
                         ignore_cells: int) -> torch.Tensor:
    """Eq. 2 with a tolerance (ours, training labels). (B, C, H, W) rasters -> (B, H, W) long labels.

    A prior cell within `tolerance_cells` of a true line (and a true-line cell within it of the prior) is
    reliable; one more than tolerance + `ignore_cells` away is erroneous; in between it is IGNORE, so a
    label never rewards hitting one exact 0.3 m cell. Unoccupied cells are empty. With both 0 this is
    Eq. 2 exactly (`pace_labels`: both lines' cells reliable where they meet, erroneous where only one
    has a line); evaluation always reports the strict Eq. 2 IoU."""
    if tolerance_cells < 0 or ignore_cells < 0:
        raise ValueError(f"tolerant_pace_labels: cells must be >= 0, got {tolerance_cells}, {ignore_cells}")
    if gt_raster.shape != prior_raster.shape:
        raise ValueError(f"pace_labels: GT raster {tuple(gt_raster.shape)} != prior raster {tuple(prior_raster.shape)}")
    occ_gt = (gt_raster > OCC_THRESHOLD).any(dim=1)  # (B, H, W)
    occ_p = (prior_raster > OCC_THRESHOLD).any(dim=1)  # (B, H, W)
    far = tolerance_cells + ignore_cells
    reliable = (occ_p & near_cells(occ_gt, tolerance_cells)) | (occ_gt & near_cells(occ_p, tolerance_cells))
    erroneous = (occ_p & ~near_cells(occ_gt, far)) | (occ_gt & ~near_cells(occ_p, far))
    labels = torch.full(occ_gt.shape, EMPTY, dtype=torch.long, device=gt_raster.device)
    labels[occ_gt | occ_p] = IGNORE
    labels[erroneous] = ERRONEOUS
    labels[reliable] = RELIABLE
    return labels


def same_class_cells(gt_raster: torch.Tensor, prior_raster: torch.Tensor, cells: int) -> torch.Tensor:
    """(B, C, H, W) rasters -> (B, H, W) bool: prior cells with a true line of one of their own classes within
    `cells` (Chebyshev distance). Eq. 2 labels the union of the classes, so a prior divider where the world now
    has a kerb (a lane reduction's boundary moved onto the divider's place) is "reliable" there; this tells
    such class-swapped cells apart (bench.bench_pace_changes reports them separately)."""
    occ_gt, occ_p = gt_raster > OCC_THRESHOLD, prior_raster > OCC_THRESHOLD  # (B, C, H, W)
    hit = torch.zeros(occ_p.shape[0], *occ_p.shape[2:], dtype=torch.bool, device=prior_raster.device)
    for c in range(occ_p.shape[1]):
        hit |= occ_p[:, c] & near_cells(occ_gt[:, c], cells)
    return hit


PAINT_CLASSES = (0, 1)  # divider, ped_crossing: what the lidar sees as paint (a boundary is a kerb: height)
KERB_CLASS = 2


@dataclass(frozen=True)
class PaintContext:
    """How PACE measures whether a frame shows paint at all (issue 28), from its own two inputs.

    The sensor channels are those of `changedet.sensor.channels` (a test checks they agree); intensity is
    normalised so that the frame's road reads `IntensityNorm.road_reference` (0.065)."""

    intensity_ch: int = 0
    height_ch: int = 1
    density_ch: int = 2
    ground_band_m: float = 0.3  # |height above ground| below this: a ground cell (= IntensityNorm.ground_band_m)
    bright_level: float = 0.13  # a ground cell this bright is paint: twice the normalised road level
    near_cells: int = 1  # a prior line cell counts as shown when a bright cell lies this close (prior offsets)
    asphalt_cells: int = 3  # ... and a ground cell this far from every prior line is asphalt (0.9 m)


PAINT_CONTEXT = PaintContext()
PAINT_CONTEXT_CHANNELS = 2  # shown share on the prior's painted lines, bright share on the asphalt


def paint_context(sensor: torch.Tensor, raster: torch.Tensor, pc: PaintContext = PAINT_CONTEXT) -> torch.Tensor:
    """Does the frame show paint? sensor (B, C_s, H, W), prior raster M_R (B, 3, H, W) -> (B, 2) in [0, 1]:
    the share of the prior's observed painted-line cells (divider, crossing) with a bright ground cell within
    `near_cells`, and the share of asphalt cells that read as bright (the frame's speckle).

    A frame whose lidar shows paint puts most of its correct lines well above its speckle (synthetic frames
    with paint 0.54-0.84 against 0.17-0.29; no paint 0.04-0.22; the real sweeps: adcf7d18 0.62, 7fab2350
    0.10-0.14). PACE reads both, so that a line without paint counts as a deletion only where the frame's
    other lines show theirs (the label rule of `paint_blind_labels`)."""
    ground = (sensor[:, pc.density_ch] > 0) & (sensor[:, pc.height_ch].abs() < pc.ground_band_m)  # (B, H, W)
    bright = ground & (sensor[:, pc.intensity_ch] > pc.bright_level)  # (B, H, W)
    lines = raster > OCC_THRESHOLD  # (B, 3, H, W)
    painted = lines[:, list(PAINT_CLASSES)].any(dim=1)  # (B, H, W)
    seen = near_cells(ground, pc.near_cells) & painted  # prior paint cells where the ground was seen
    shown = near_cells(bright, pc.near_cells) & seen
    asphalt = ground & ~near_cells(lines.any(dim=1), pc.asphalt_cells)  # (B, H, W)
    on = shown.flatten(1).sum(1) / seen.flatten(1).sum(1).clamp(min=1)  # (B,)
    off = (bright & asphalt).flatten(1).sum(1) / asphalt.flatten(1).sum(1).clamp(min=1)
    return torch.stack([on, off], dim=1).to(sensor.dtype)  # (B, 2)


@dataclass(frozen=True)
class KerbContext:
    """How PACE measures whether a frame's ground marks the road boundaries at all (issue 28).

    A kerb shows as a raised step on the far side of a boundary, a sidewalk as brighter ground; where the
    ground runs on past the boundary at road level and brightness (parking, driveways), neither shows. The
    channels, the ground band, the bright level and the road (asphalt) cells are those of `PaintContext`."""

    raised_m: tuple[float, float] = (0.06, 0.35)  # an observed cell this high above the ground is a step
    near_cells: int = 1  # a prior boundary cell counts as marked when a raised (or bright) cell lies this close


KERB_CONTEXT = KerbContext()
KERB_CONTEXT_CHANNELS = 3  # raised share on the prior's boundaries, raised share on the road, bright share on boundaries


def kerb_context(sensor: torch.Tensor, raster: torch.Tensor, kc: KerbContext = KERB_CONTEXT,
                 pc: PaintContext = PAINT_CONTEXT) -> torch.Tensor:
    """Does the frame's ground mark the road boundaries? sensor (B, C_s, H, W), prior raster M_R (B, 3, H, W)
    -> (B, 3) in [0, 1]: the share of the prior's observed boundary cells with a raised cell within
    `near_cells`, the share of the road's ground cells that read as raised (the frame's height noise), and
    the share of the observed boundary cells with a bright ground cell within `near_cells` (a sidewalk).

    Measured on the shared sweeps: the choice log (7fab2350) reads about as many raised cells on its boundaries
    as on its road (no kerb shows); synthetic frames with a kerb read two to three times more. PACE reads all
    three, so that a boundary with nothing beside it counts as moved only where the frame's other boundaries
    show their kerb (the label rule of `kerb_blind_labels`)."""
    obs = sensor[:, pc.density_ch] > 0  # (B, H, W)
    h = sensor[:, pc.height_ch]
    raised = obs & (h > kc.raised_m[0]) & (h < kc.raised_m[1])  # (B, H, W)
    ground = obs & (h.abs() < pc.ground_band_m)
    bright = ground & (sensor[:, pc.intensity_ch] > pc.bright_level)
    lines = raster > OCC_THRESHOLD  # (B, 3, H, W)
    seen = lines[:, KERB_CLASS] & near_cells(obs, kc.near_cells)  # prior boundary cells where the frame saw something
    road = ground & ~near_cells(lines.any(dim=1), pc.asphalt_cells)  # (B, H, W)
    n_seen = seen.flatten(1).sum(1).clamp(min=1)  # (B,)
    on = (near_cells(raised, kc.near_cells) & seen).flatten(1).sum(1) / n_seen
    off = (raised & road).flatten(1).sum(1) / road.flatten(1).sum(1).clamp(min=1)
    walk = (near_cells(bright, kc.near_cells) & seen).flatten(1).sum(1) / n_seen
    return torch.stack([on, off, walk], dim=1).to(sensor.dtype)  # (B, 3)


def context_channels(cfg: ModelConfig) -> int:
    """The frame-level context channels PACE reads after the raster (paint, then kerb)."""
    return PAINT_CONTEXT_CHANNELS * cfg.pace_paint_context + KERB_CONTEXT_CHANNELS * cfg.pace_kerb_context


def frame_context(sensor: torch.Tensor, raster: torch.Tensor, cfg: ModelConfig) -> torch.Tensor:
    """(B, context_channels(cfg)) the frame-level context PACE reads: `paint_context`, then `kerb_context`."""
    parts = ([paint_context(sensor, raster)] if cfg.pace_paint_context else []) + (
        [kerb_context(sensor, raster)] if cfg.pace_kerb_context else [])
    return torch.cat(parts, dim=1)


def _blind_labels(labels: torch.Tensor, gt_raster: torch.Tensor, prior_raster: torch.Tensor, seen: torch.Tensor,
                  band_cells: int, unseen: tuple[int, ...], other: tuple[int, ...]) -> torch.Tensor:
    """In the frames where `seen` (B,) is False, the erroneous cells of labels (B, H, W) within band_cells of a
    line of the classes `unseen` (in either raster (B, 3, H, W)) and away from every line of the classes `other`
    become IGNORE (the sensor could not tell them); a new (B, H, W) tensor."""
    blind = ~seen.bool()
    if not bool(blind.any()):
        return labels
    occ = lambda r, cls: (r[:, list(cls)] > OCC_THRESHOLD).any(dim=1)  # noqa: E731  (B, H, W)
    near_unseen = near_cells(occ(gt_raster, unseen) | occ(prior_raster, unseen), band_cells)
    near_other = near_cells(occ(gt_raster, other) | occ(prior_raster, other), band_cells)
    hide = blind[:, None, None] & near_unseen & ~near_other & (labels == ERRONEOUS)
    return torch.where(hide, torch.full_like(labels, IGNORE), labels)


def kerb_blind_labels(labels: torch.Tensor, gt_raster: torch.Tensor, prior_raster: torch.Tensor,
                      kerb_seen: torch.Tensor, band_cells: int) -> torch.Tensor:
    """The label rule for frames whose ground does not mark the road boundary (issue 28).

    labels (B, H, W); rasters (B, 3, H, W); kerb_seen (B,) bool. Where a frame shows no kerb step and its
    ground runs on past the boundary as road, a boundary of the prior that the world lacks (or one of the
    world that the prior lacks) is not something the ground could tell: its erroneous cells (within
    band_cells of those boundaries and away from every painted line) become IGNORE. Where the frame's
    kerbs show, a boundary without one stays erroneous. Returns a new (B, H, W) tensor."""
    return _blind_labels(labels, gt_raster, prior_raster, kerb_seen, band_cells, (KERB_CLASS,), PAINT_CLASSES)


def paint_blind_labels(labels: torch.Tensor, gt_raster: torch.Tensor, prior_raster: torch.Tensor,
                       paint_seen: torch.Tensor, band_cells: int) -> torch.Tensor:
    """The label rule for frames whose lidar shows no paint at all (issue 28).

    labels (B, H, W) from `tolerant_pace_labels`; rasters (B, 3, H, W); paint_seen (B,) bool. Where a frame
    shows no paint, a painted line (divider, crossing) of the prior that the world lacks, or one of the world
    that the prior lacks, is not something the sensor could tell: its erroneous cells (within band_cells of
    those lines and away from every kerb) become IGNORE. Where the frame shows paint elsewhere, a line
    without paint IS the evidence of a deleted line, and the labels stay. Returns a new (B, H, W) tensor."""
    return _blind_labels(labels, gt_raster, prior_raster, paint_seen, band_cells, PAINT_CLASSES, (KERB_CLASS,))


def mix_prior_raster(
    prior_raster: torch.Tensor,
    gt_raster: torch.Tensor,
    patch: int = 20,
    alpha: float = 0.5,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Eq. 3. (B, C, H, W) biased prior and GT rasters -> (B, C, H, W) patch-wise mix.

    Each patch x patch block (the last row/column of blocks may be smaller) takes the GT raster
    where a Bernoulli(alpha) draw is 1 and the prior elsewhere; one draw per sample and block,
    shared by all classes.
    """
    if gt_raster.shape != prior_raster.shape:
        raise ValueError(f"mix_prior_raster: GT raster {tuple(gt_raster.shape)} != prior {tuple(prior_raster.shape)}")
    if patch < 1 or not 0.0 <= alpha <= 1.0:
        raise ValueError(f"mix_prior_raster: need patch >= 1 and alpha in [0, 1], got {patch}, {alpha}")
    b, _, h, w = prior_raster.shape
    ph, pw = math.ceil(h / patch), math.ceil(w / patch)
    draw = torch.rand((b, 1, ph, pw), generator=generator, device=prior_raster.device) < alpha  # (B, 1, ph, pw)
    take_gt = draw.repeat_interleave(patch, 2).repeat_interleave(patch, 3)[:, :, :h, :w]  # (B, 1, H, W)
    return torch.where(take_gt, gt_raster, prior_raster)


class PACE(nn.Module):
    """U-Net over concat(F_BEV, M_R) -> (B, 3, H, W) logits [reliable, erroneous, empty]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        c, g, k = cfg.embed_dim, cfg.norm_groups, cfg.num_classes
        self.stride = cfg.bev_stride
        # the frame's context (paint, kerb: a few scalars, broadcast) joins the raster as the last input channels
        self.cfg = cfg
        self.context = context_channels(cfg)
        self.inp = conv_gn_relu(c + k + self.context, c, g)
        self.downs = nn.ModuleList([conv_gn_relu(c, c, g, stride=2) for _ in range(cfg.pace_levels)])
        self.ups = nn.ModuleList([conv_gn_relu(2 * c, c, g) for _ in range(cfg.pace_levels)])
        hc = cfg.pace_head_channels
        self.head_in = nn.Conv2d(c, hc, 1)
        self.head = nn.Sequential(  # full resolution: 1x1 mixing, then a 3x3 to the logits (CPU budget)
            nn.Conv2d(hc + cfg.stem_channels + k + self.context, hc, 1, bias=False),
            nn.GroupNorm(math.gcd(g, hc), hc),
            nn.ReLU(inplace=True),
            nn.Conv2d(hc, 3, 3, padding=1),
        )

    def forward(self, f_bev: torch.Tensor, stem: torch.Tensor, raster: torch.Tensor,
                sensor: torch.Tensor | None = None) -> torch.Tensor:
        """f_bev (B, C, h, w), stem (B, C_stem, H, W), raster M_R (B, 3, H, W), sensor (B, C_s, H, W) (read
        only with a frame context: `frame_context`) -> logits (B, 3, H, W)."""
        r_small = F.max_pool2d(raster, self.stride) if self.stride > 1 else raster  # (B, 3, h, w)
        r_full = raster
        if self.context:
            if sensor is None:
                raise ValueError("PACE with a frame context (pace_paint_context, pace_kerb_context) needs the sensor frame")
            ctx = frame_context(sensor, raster, self.cfg)[:, :, None, None]  # (B, X, 1, 1)
            r_small = torch.cat([r_small, ctx.expand(-1, -1, *r_small.shape[-2:])], dim=1)  # (B, 3 + X, h, w)
            r_full = torch.cat([raster, ctx.expand(-1, -1, *raster.shape[-2:])], dim=1)  # (B, 3 + X, H, W)
        x = self.inp(torch.cat([f_bev, r_small], dim=1))  # (B, C, h, w)
        skips = []
        for down in self.downs:
            skips.append(x)
            x = down(x)
        for up in self.ups:
            skip = skips.pop()
            x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
            x = up(torch.cat([x, skip], dim=1))
        x = F.interpolate(self.head_in(x), size=raster.shape[-2:], mode="bilinear", align_corners=False)
        return self.head(torch.cat([x, stem, r_full], dim=1))  # (B, 3, H, W)
