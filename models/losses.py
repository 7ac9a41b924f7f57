"""Training losses of PriorMaskMap and its baselines (MapTRv2 recipe plus the PACE loss).

Per decoder layer (deep supervision, equal weights) after Hungarian matching (models.matcher):
  cls  w_cls * sigmoid focal loss over all queries and classes / number of GT
  pts  w_pts * L1 of matched points against the GT in its best order, summed over P x 2 / number of GT
  dir  w_dir * (1 - cos) of consecutive-point edge directions in metres, summed over edges / number of GT
One-to-many queries (if on): the same three losses against the GT repeated k_one2many times,
times lambda_one2many. Dense losses: aux BEV segmentation (BCE with pos_weight, mean over cells, as
MapTRv2's SimpleLoss), PACE softmax focal loss (Eq. 2 labels from the raster PACE actually saw),
summed over cells / number of non-empty-label cells.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from models.config import ModelConfig
from models.matcher import HungarianMatcher
from models.pace import EMPTY, ERRONEOUS, IGNORE, kerb_blind_labels, paint_blind_labels, tolerant_pace_labels

COS_EPS = 1e-6  # cosine similarity epsilon for zero-length edges


def sigmoid_focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float, gamma: float) -> torch.Tensor:
    """logits, targets (..., C) -> scalar sum of the RetinaNet focal loss."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (a_t * (1 - p_t).pow(gamma) * ce).sum()


def softmax_focal_loss(logits: torch.Tensor, labels: torch.Tensor, gamma: float) -> torch.Tensor:
    """logits (B, K, H, W), labels (B, H, W) long -> (B, H, W) per-cell multi-class focal loss."""
    logp = F.log_softmax(logits, dim=1).gather(1, labels[:, None]).squeeze(1)  # (B, H, W)
    return -(1 - logp.exp()).pow(gamma) * logp


def pace_loss(pace_logits: torch.Tensor, gt_raster: torch.Tensor, prior_raster: torch.Tensor,
              cfg: ModelConfig, paint_seen: torch.Tensor | None = None,
              kerb_seen: torch.Tensor | None = None) -> torch.Tensor:
    """PACE focal loss: logits (B, 3, H, W) against the labels (Eq. 2, or its tolerant form when the config
    sets a tolerance) of the raster PACE saw (B, 3, H, W); normalised by the non-empty labelled cells.
    paint_seen (B,) bool: frames without paint ignore the paint-only erroneous cells (`paint_blind_labels`);
    kerb_seen (B,) bool: frames whose ground does not mark the boundaries ignore the boundary-only ones
    (`kerb_blind_labels`)."""
    labels = tolerant_pace_labels(gt_raster, prior_raster, cfg.pace_tolerance_cells, cfg.pace_ignore_cells)
    band = max(cfg.pace_tolerance_cells + cfg.pace_ignore_cells, 1)
    if paint_seen is not None:
        labels = paint_blind_labels(labels, gt_raster, prior_raster, paint_seen, band)
    if kerb_seen is not None:
        labels = kerb_blind_labels(labels, gt_raster, prior_raster, kerb_seen, band)
    valid = labels != IGNORE  # (B, H, W)
    weight = torch.where(labels == ERRONEOUS, cfg.pace_err_weight, 1.0) * valid  # (B, H, W)
    per_cell = softmax_focal_loss(pace_logits, labels.clamp(min=0), cfg.pace_focal_gamma) * weight
    n_fg = ((labels != EMPTY) & valid).sum().clamp(min=1)
    return cfg.w_pace * per_cell.sum() / n_fg


def pace_stage_losses(outputs: dict, batch: dict, cfg: ModelConfig) -> dict[str, torch.Tensor]:
    """The PACE-first stage's loss (models.priormaskmap.PACEStage outputs): the PACE term alone."""
    pace = pace_loss(outputs["pace_logits"], batch["gt_raster"].float(), outputs["prior_raster_used"], cfg,
                     batch.get("paint_seen"), batch.get("kerb_seen"))
    return {"pace": pace, "total": pace}


def build_matcher(cfg: ModelConfig) -> HungarianMatcher:
    return HungarianMatcher(cfg.cost_cls, cfg.cost_pts, cfg.focal_alpha, cfg.focal_gamma, cfg.closed_classes)


def matched_targets(
    logits: torch.Tensor, pts: torch.Tensor, gt: list[dict], matches: list
) -> tuple[torch.Tensor, torch.Tensor | None, torch.Tensor | None]:
    """Hungarian matches -> one-hot class targets (B, Q, K), matched predicted points (n, P, 2) and their
    ground truth in the best order (n, P, 2); the point tensors are None when nothing matched."""
    target = torch.zeros_like(logits)  # (B, Q, K)
    pred_m, gt_m = [], []
    for b, (qi, gi, best) in enumerate(matches):
        if len(qi):
            target[b, qi, gt[b]["labels"][gi]] = 1.0
            pred_m.append(pts[b, qi])
            gt_m.append(best)
    if not pred_m:
        return target, None, None
    return target, torch.cat(pred_m), torch.cat(gt_m).to(pts.dtype)


def vector_losses(
    logits: torch.Tensor,
    pts: torch.Tensor,
    gt: list[dict],
    perms: list[torch.Tensor],
    matcher: HungarianMatcher,
    cfg: ModelConfig,
) -> dict[str, torch.Tensor]:
    """logits (B, Q, K), pts (B, Q, P, 2) normalised; gt and its permutations -> {cls, pts, dir}."""
    matches = matcher(logits, pts, gt, perms)
    num_gt = max(1, sum(len(t["labels"]) for t in gt))
    target, pm, gm = matched_targets(logits, pts, gt, matches)
    cls = cfg.w_cls * sigmoid_focal_loss(logits, target, cfg.focal_alpha, cfg.focal_gamma) / num_gt
    if pm is None:
        zero = pts.sum() * 0.0
        return {"cls": cls, "pts": zero, "dir": zero}
    l_pts = cfg.w_pts * (pm - gm).abs().sum() / num_gt
    scale = torch.tensor([cfg.x_range_m, cfg.y_range_m], dtype=pts.dtype, device=pts.device)
    ep, eg = (pm[:, 1:] - pm[:, :-1]) * scale, (gm[:, 1:] - gm[:, :-1]) * scale  # (n, P-1, 2) metres
    l_dir = cfg.w_dir * (1.0 - F.cosine_similarity(ep, eg, dim=-1, eps=COS_EPS)).sum() / num_gt
    return {"cls": cls, "pts": l_pts, "dir": l_dir}


def _repeat_gt(gt: list[dict], perms: list[torch.Tensor], k: int) -> tuple[list[dict], list[torch.Tensor]]:
    rep = [{"labels": t["labels"].repeat(k), "pts": t["pts"].repeat(k, 1, 1)} for t in gt]
    return rep, [p.repeat(k, 1, 1, 1) for p in perms]


def compute_losses(outputs: dict, batch: dict, cfg: ModelConfig) -> dict[str, torch.Tensor]:
    """Model outputs and the batch (needs "gt"; "gt_raster" for the dense losses) -> scalar losses incl. "total"."""
    if "gt" not in batch:
        raise ValueError("compute_losses: the batch has no 'gt' targets")
    gt = [{"labels": t["labels"].long(), "pts": t["pts"].float()} for t in batch["gt"]]
    matcher = build_matcher(cfg)
    perms = matcher.permutations(gt)
    losses: dict[str, torch.Tensor] = {}
    layers = outputs["aux"] + [{"pred_logits": outputs["pred_logits"], "pred_pts": outputs["pred_pts"]}]
    for i, layer in enumerate(layers):
        prefix = "" if i == len(layers) - 1 else f"d{i}."
        for name, val in vector_losses(layer["pred_logits"], layer["pred_pts"], gt, perms, matcher, cfg).items():
            losses[prefix + name] = val
    o2m = outputs.get("one2many")
    if o2m is not None:
        gt_rep, perms_rep = _repeat_gt(gt, perms, cfg.k_one2many)
        o2m_layers = o2m["aux"] + [{"pred_logits": o2m["pred_logits"], "pred_pts": o2m["pred_pts"]}]
        for layer in o2m_layers:
            for name, val in vector_losses(layer["pred_logits"], layer["pred_pts"], gt_rep, perms_rep, matcher, cfg).items():
                losses["o2m." + name] = losses.get("o2m." + name, 0.0) + cfg.lambda_one2many * val
    gt_raster = batch.get("gt_raster")
    if gt_raster is not None:
        gt_raster = gt_raster.float()
        pos_w = torch.tensor(cfg.seg_pos_weight, dtype=gt_raster.dtype, device=gt_raster.device)
        losses["seg"] = cfg.w_seg * F.binary_cross_entropy_with_logits(
            outputs["seg_logits"], gt_raster, pos_weight=pos_w
        )
        if outputs.get("pace_logits") is not None:
            losses["pace"] = pace_loss(outputs["pace_logits"], gt_raster, outputs["prior_raster_used"], cfg,
                                       batch.get("paint_seen"), batch.get("kerb_seen"))
    losses["total"] = sum(losses.values())
    return losses
