"""Labels and losses of the dense perception network (models.dense), built from the batch's ground truth.

Labels (plain functions, HDMapNet's line: dense targets drawn from the vectors):
  class    (B, 3, H, W) {0, 1}: dividers and boundaries = gt_raster dilated to `line_label_cells` cells;
           ped_crossing = the crossing polygons of the gt vectors filled (an area, decoded as one)
  direction (B, 2, H, W) (cos 2t, sin 2t) of each line's tangent angle t in pixel coordinates
           (t = atan2(d row, d col)), drawn `dir_label_cells` wide along every divider and boundary,
           and its mask (B, H, W) bool. The doubled angle makes a line and its reverse the same label:
           the chamfer evaluator (and a map) does not care which way a line runs.
Losses: per-class sigmoid focal loss summed over cells / number of positive cells (RetinaNet's
normalisation) + 1 - soft dice per class (V-Net) + masked L1 of the direction. Keys: focal, dice, dir, total.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from models.bev import DEFAULT_GRID, BEVGrid, rasterize
from models.dense_config import DenseConfig
from models.losses import sigmoid_focal_loss

CV_SHIFT_BITS = 4  # OpenCV sub-pixel bits for the direction lines (1/16 cell, as models.bev.BEVGrid.shift_bits)


def class_labels(gt_raster: torch.Tensor, gt: list[dict], cfg: DenseConfig, grid: BEVGrid = DEFAULT_GRID
                 ) -> torch.Tensor:
    """gt_raster (B, 3, H, W) {0, 1} 1-cell lines, gt: B dicts {"labels": (K,), "pts": (K, P, 2) normalised}
    -> (B, 3, H, W) float {0, 1}: the line classes dilated to line_label_cells, the crossing class filled (its
    outline as gt_raster draws it, not dilated)."""
    k = cfg.line_label_cells
    lines = F.max_pool2d(gt_raster.float(), k, stride=1, padding=k // 2) if k > 1 else gt_raster.float()  # (B, 3, H, W)
    filled = torch.from_numpy(np.stack([crossing_fill(g, cfg, grid) for g in gt])).to(lines)  # (B, H, W)
    out = lines.clone()
    # the crossing's own outline undilated: a dilated one would grow the area by a cell all round
    out[:, cfg.crossing_class] = torch.maximum(filled, gt_raster[:, cfg.crossing_class].float())
    return out


def _ego_vectors(g: dict, grid: BEVGrid) -> list[tuple[int, np.ndarray]]:
    """{"labels": (K,), "pts": (K, P, 2) normalised} -> K of (cls, (P, 2) ego metres)."""
    labels = g["labels"].cpu().numpy()
    pts = g["pts"].detach().double().cpu().numpy()
    return [(int(c), grid.denormalize(p)) for c, p in zip(labels, pts)]


def crossing_fill(g: dict, cfg: DenseConfig, grid: BEVGrid = DEFAULT_GRID) -> np.ndarray:
    """One sample's gt -> (H, W) float32 {0, 1}: its crossing polygons filled."""
    rings = [(c, p) for c, p in _ego_vectors(g, grid) if c == cfg.crossing_class]
    return rasterize(rings, grid, fill_crossings=True)[cfg.crossing_class].astype(np.float32)


def direction_labels(gt: list[dict], cfg: DenseConfig, grid: BEVGrid = DEFAULT_GRID
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """gt: B dicts {"labels": (K,), "pts": (K, P, 2) normalised} -> target (B, 2, H, W) (cos 2t, sin 2t) and
    mask (B, H, W) bool: every segment of every divider and boundary drawn dir_label_cells wide."""
    targets, masks = [], []
    scale = 1 << CV_SHIFT_BITS
    for g in gt:
        tgt = np.zeros((2, grid.rows, grid.cols), np.float32)
        mask = np.zeros((grid.rows, grid.cols), np.uint8)
        for c, p in _ego_vectors(g, grid):
            if c == cfg.crossing_class or len(p) < 2:
                continue
            cr = grid.ego_to_pixel(p) - 0.5  # (P, 2) col, row; OpenCV: integer = pixel centre
            fixed = np.round(cr * scale).astype(np.int64)
            d = np.diff(cr, axis=0)  # (P-1, 2)
            ang = 2.0 * np.arctan2(d[:, 1], d[:, 0])  # (P-1,) doubled tangent angle
            for j in np.flatnonzero(np.hypot(d[:, 0], d[:, 1]) > 0):
                a, b = tuple(int(v) for v in fixed[j]), tuple(int(v) for v in fixed[j + 1])
                cv2.line(tgt[0], a, b, float(np.cos(ang[j])), cfg.dir_label_cells, cv2.LINE_8, CV_SHIFT_BITS)
                cv2.line(tgt[1], a, b, float(np.sin(ang[j])), cfg.dir_label_cells, cv2.LINE_8, CV_SHIFT_BITS)
                cv2.line(mask, a, b, 1, cfg.dir_label_cells, cv2.LINE_8, CV_SHIFT_BITS)
        targets.append(tgt)
        masks.append(mask.astype(bool))
    return torch.from_numpy(np.stack(targets)), torch.from_numpy(np.stack(masks))


def dice_loss(logits: torch.Tensor, labels: torch.Tensor, eps: float) -> torch.Tensor:
    """logits, labels (B, K, H, W) -> scalar mean over classes of 1 - soft dice (sums over the batch)."""
    p = logits.sigmoid()
    inter = (p * labels).sum(dim=(0, 2, 3))  # (K,)
    dice = (2.0 * inter + eps) / (p.sum(dim=(0, 2, 3)) + labels.sum(dim=(0, 2, 3)) + eps)  # (K,)
    return (1.0 - dice).mean()


def dense_losses(outputs: dict, batch: dict, cfg: DenseConfig, grid: BEVGrid = DEFAULT_GRID) -> dict[str, torch.Tensor]:
    """outputs {"seg_logits" (B, 3, H, W), "dir" (B, 2, H, W)}, batch {"gt_raster" (B, 3, H, W), "gt"}
    -> {"focal", "dice", "dir", "total"} scalars."""
    if "gt_raster" not in batch or "gt" not in batch:
        raise ValueError("dense_losses: the batch needs 'gt_raster' and 'gt'")
    seg = outputs["seg_logits"]  # (B, 3, H, W)
    labels = class_labels(batch["gt_raster"].to(seg.device), batch["gt"], cfg, grid).to(seg.dtype)  # (B, 3, H, W)
    n_pos = labels.sum().clamp(min=1.0)
    focal = cfg.w_focal * sigmoid_focal_loss(seg, labels, cfg.focal_alpha, cfg.focal_gamma) / n_pos
    dice = cfg.w_dice * dice_loss(seg, labels, cfg.dice_eps)
    target, mask = direction_labels(batch["gt"], cfg, grid)  # (B, 2, H, W), (B, H, W)
    target, mask = target.to(seg), mask.to(seg.device)
    err = (outputs["dir"] - target).abs().sum(dim=1)  # (B, H, W)
    l_dir = cfg.w_dir * (err * mask).sum() / mask.sum().clamp(min=1)
    return {"focal": focal, "dice": dice, "dir": l_dir, "total": focal + dice + l_dir}


__all__ = ["class_labels", "crossing_fill", "dense_losses", "dice_loss", "direction_labels"]
