"""The dense perception network (HDMapNet's line): the road read from the sensor alone, per cell.

Inputs (dict of tensors, batch B): sensor (B, C_s, 200, 100) only; no prior of any kind. Training also
reads gt_raster (B, 3, 200, 100) and gt (B dicts of labels (K,), pts (K, 20, 2) normalised) in the
losses (models.dense_losses), never in the forward pass.
Outputs (dict):
  seg_logits (B, 3, 200, 100): per-class logits (divider, ped_crossing, boundary), sigmoid each;
  dir (B, 2, 200, 100): (cos 2t, sin 2t) of the line tangent angle t in pixel coordinates;
  in eval mode also the vectors (models.vectorize) in the decoder's format, so that
  models.priormaskmap.postprocess, the benchmarks and the evaluator read them as any network's:
  pred_logits (B, Q, 3) (the logit of the element's score on its class, NO_QUERY_LOGIT elsewhere and
  on padding rows; Q = the most elements of a sample in the batch, at least 1) and pred_pts (B, Q, 20, 2)
  normalised; pace_logits, beta and prior_raster_used None (no prior, no PACE).

Pipeline: sensor -> BEVEncoder (models.encoder, as PriorMaskMap's) -> F_BEV (B, C, h, w) + stem
(B, C_stem, H, W); 1x1 conv of F_BEV, bilinear up to 200 x 100, concatenated with the stem ->
head_layers x (3x3 conv-GN-ReLU) -> 1x1 class head (3) and 1x1 direction head (2).
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models.bev import DEFAULT_GRID, BEVGrid
from models.dense_config import DenseConfig
from models.encoder import BEVEncoder, conv_gn_relu
from models.priormaskmap import NO_QUERY_LOGIT
from models.vectorize import DEFAULT_VECTORIZE, VectorizeConfig, vectorize

SCORE_CLAMP = 1e-4  # element scores are kept in [1e-4, 1 - 1e-4] so that their logits stay finite


class DenseNet(nn.Module):
    """Per-cell class and direction heads on the shared BEV encoder, vectorised in eval mode."""

    def __init__(self, cfg: DenseConfig, vectorize_cfg: VectorizeConfig | None = DEFAULT_VECTORIZE,
                 grid: BEVGrid = DEFAULT_GRID) -> None:
        super().__init__()
        self.cfg = cfg
        self.vectorize_cfg = vectorize_cfg  # None: eval mode returns the dense outputs only
        self.grid = grid
        g, c = cfg.norm_groups, cfg.head_channels
        self.encoder = BEVEncoder(cfg.base())
        self.lateral = nn.Conv2d(cfg.embed_dim, c, 1)
        self.head = nn.Sequential(conv_gn_relu(c + cfg.stem_channels, c, g),
                                  *[conv_gn_relu(c, c, g) for _ in range(cfg.head_layers - 1)])
        self.cls_head = nn.Conv2d(c, cfg.num_classes, 1)
        self.dir_head = nn.Conv2d(c, 2, 1)
        nn.init.constant_(self.cls_head.bias, -math.log((1.0 - cfg.cls_prior_prob) / cfg.cls_prior_prob))

    def forward(self, batch: dict) -> dict:
        cfg = self.cfg
        sensor = batch["sensor"]
        if sensor.dim() != 4 or sensor.shape[1:] != (cfg.sensor_channels, cfg.bev_rows, cfg.bev_cols):
            raise ValueError(
                f"sensor must be (B, {cfg.sensor_channels}, {cfg.bev_rows}, {cfg.bev_cols}), got {tuple(sensor.shape)}"
            )
        f_bev, stem = self.encoder(sensor)  # (B, C, h, w), (B, C_stem, H, W)
        up = F.interpolate(self.lateral(f_bev), size=(cfg.bev_rows, cfg.bev_cols), mode="bilinear",
                           align_corners=False)  # (B, C_head, H, W)
        x = self.head(torch.cat([up, stem], dim=1))  # (B, C_head, H, W)
        out = {"seg_logits": self.cls_head(x), "dir": self.dir_head(x),  # (B, 3, H, W), (B, 2, H, W)
               "pace_logits": None, "beta": None, "prior_raster_used": None}
        if not self.training and self.vectorize_cfg is not None:
            dets = [vectorize(p, d, self.vectorize_cfg, self.grid)
                    for p, d in zip(out["seg_logits"].detach().float().sigmoid().cpu().numpy(),
                                    out["dir"].detach().float().cpu().numpy())]
            out.update(pack_vectors(dets, cfg.num_classes, self.vectorize_cfg.num_points, self.grid, sensor.device))
        return out


def pack_vectors(dets: list[list[tuple[int, np.ndarray, float]]], num_classes: int, num_points: int,
                 grid: BEVGrid = DEFAULT_GRID, device: torch.device | str = "cpu") -> dict:
    """Per sample [(cls, (P, 2) ego metres, score)] -> {"pred_logits" (B, Q, K), "pred_pts" (B, Q, P, 2)
    normalised}: one row per element (its score's logit on its class), padding rows NO_QUERY_LOGIT."""
    q = max([1] + [len(d) for d in dets])
    logits = torch.full((len(dets), q, num_classes), NO_QUERY_LOGIT)
    pts = torch.zeros((len(dets), q, num_points, 2))
    for i, sample in enumerate(dets):
        for j, (c, p, s) in enumerate(sample):
            s = min(max(s, SCORE_CLAMP), 1.0 - SCORE_CLAMP)
            logits[i, j, c] = math.log(s / (1.0 - s))
            pts[i, j] = torch.from_numpy(grid.normalize(p).astype(np.float32))
    return {"pred_logits": logits.to(device), "pred_pts": pts.to(device)}


def build_dense(cfg: DenseConfig) -> DenseNet:
    return DenseNet(cfg)


__all__ = ["DenseNet", "build_dense", "pack_vectors"]
