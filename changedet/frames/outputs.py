"""What one frame of inference hands to the change-detection stages (`FrameOutputs`).

Both frame sources produce it: the network (PriorMaskMap) and the oracle
(`changedet.frames.oracle`, ground truth plus controllable noise), so evidence, decisions and
patches can be tested and measured apart from the network.

Arrays are on the ego BEV grid of `models.bev` (200 rows x 100 columns at 0.3 m, row 0 =
front x = +30 m, column 0 = left y = +15 m). The pose places the ego frame in the region
frame: a point (ex, ey) of the ego frame is at
    x = pose_x + cos(yaw) * ex - sin(yaw) * ey,   y = pose_y + sin(yaw) * ex + cos(yaw) * ey.

Besides PACE (is the prior right here?), a frame may say what is there: `class_probs`, the per-cell
probability of each map class (divider, ped_crossing, boundary; background is none of them), each
class on its own (a sigmoid per class, as the networks' `seg_logits`). They are stored quantised to
uint8 (`quantize_class_probs`: p x 255, rounded; 60 kB a frame instead of 240 kB in float32) and pooled
into the tile store's "what is there" layer (changedet.evidence.traversal, sql/views/08_cell_classes.sql).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from models.bev import DEFAULT_GRID, NUM_CLASSES

PACE_CLASSES: tuple[str, ...] = ("reliable", "erroneous", "empty")  # PriorMaskMap PACE order
REL, ERR, EMPTY = 0, 1, 2
PROB_SUM_TOL = 1e-3  # softmax outputs in float32 sum to 1 within ~1e-6; leave room for fp16 networks
CLASS_PROB_SCALE = 255  # class_probs are uint8 p x 255: steps of 0.004, far below a per-cell probability's noise


@dataclass
class FrameVector:
    """One predicted vector of a frame, in the ego frame."""

    cls: int  # 0 divider, 1 ped_crossing, 2 boundary
    pts: np.ndarray  # (P, 2) ego metres; a ped_crossing is its closed outline
    score: float  # detection confidence in [0, 1]


@dataclass
class FrameOutputs:
    """Per-frame outputs of a frame source (network or oracle)."""

    pose: tuple[float, float, float]  # x, y (region metres), yaw (radians, ego x axis from region x axis)
    pace_probs: np.ndarray  # (3, 200, 100) float32 [reliable, erroneous, empty], sums to 1 per cell
    observed: np.ndarray  # (200, 100) bool: cells the sensor saw (unobserved != empty)
    prior_occupied: np.ndarray  # (200, 100) bool: the prior raster, any class
    beta: np.ndarray | None = None  # (200, 100) float32 refined prior mask, when the source has one
    vectors: list[FrameVector] = field(default_factory=list)
    timestamp_ns: int | None = None  # sensor time of the frame, when known
    class_probs: np.ndarray | None = None  # (3, 200, 100) uint8 P(divider, ped_crossing, boundary) x 255
    #                                        (quantize_class_probs), per class independent; None: the source has none

    def validate(self, where: str = "frame") -> None:
        """Raise ValueError naming `where` when shapes, dtypes or values are unusable."""
        h, w = DEFAULT_GRID.shape
        if len(self.pose) != 3 or not np.all(np.isfinite(np.asarray(self.pose, dtype=np.float64))):
            raise ValueError(f"{where}: pose must be three finite numbers (x, y, yaw), got {self.pose!r}")
        p = self.pace_probs
        if not isinstance(p, np.ndarray) or p.shape != (len(PACE_CLASSES), h, w):
            raise ValueError(f"{where}: pace_probs must be a (3, {h}, {w}) array, got "
                             f"{getattr(p, 'shape', type(p).__name__)}")
        # written so that NaN fails too; >= 0 and summing to 1 imply <= 1
        if not p.min() >= -PROB_SUM_TOL:
            raise ValueError(f"{where}: pace_probs must be finite probabilities in [0, 1]")
        total = p[0] + p[1]
        total += p[2]
        if not (total.min() >= 1.0 - PROB_SUM_TOL and total.max() <= 1.0 + PROB_SUM_TOL):
            raise ValueError(f"{where}: pace_probs must be finite and sum to 1 over [reliable, erroneous, empty]")
        for name in ("observed", "prior_occupied"):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.shape != (h, w) or a.dtype != np.bool_:
                raise ValueError(f"{where}: {name} must be a ({h}, {w}) bool array, got "
                                 f"{getattr(a, 'shape', type(a).__name__)} {getattr(a, 'dtype', '')}")
        if self.beta is not None and (not isinstance(self.beta, np.ndarray) or self.beta.shape != (h, w)):
            raise ValueError(f"{where}: beta must be a ({h}, {w}) array or None")
        c = self.class_probs
        if c is not None and (not isinstance(c, np.ndarray) or c.shape != (NUM_CLASSES, h, w) or c.dtype != np.uint8):
            raise ValueError(f"{where}: class_probs must be a ({NUM_CLASSES}, {h}, {w}) uint8 array "
                             f"(quantize_class_probs) or None, got {getattr(c, 'shape', type(c).__name__)} "
                             f"{getattr(c, 'dtype', '')}")
        for i, v in enumerate(self.vectors):
            pts = np.asarray(v.pts)
            if not (0 <= int(v.cls) < NUM_CLASSES):
                raise ValueError(f"{where}: vector {i} has unknown class {v.cls!r}")
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.all(np.isfinite(pts)):
                raise ValueError(f"{where}: vector {i} must have (P >= 2, 2) finite points, got {pts.shape}")


def quantize_class_probs(probs: np.ndarray) -> np.ndarray:
    """(..., 3, H, W) probabilities in [0, 1] (float) -> the same shape in uint8, p x CLASS_PROB_SCALE rounded.

    Values outside [0, 1] are clipped, NaN becomes 0 (an unusable cell says nothing is there)."""
    p = np.nan_to_num(np.asarray(probs, dtype=np.float32), nan=0.0)
    return np.rint(np.clip(p, 0.0, 1.0) * np.float32(CLASS_PROB_SCALE)).astype(np.uint8)


def class_probs_from_logits(seg_logits) -> np.ndarray:
    """A network's per-class logits (B, 3, H, W) (torch tensor or array; `seg_logits` of PriorMaskMap and of the
    dense network, models/dense.py) -> (B, 3, H, W) uint8 quantised sigmoid probabilities."""
    import torch

    t = seg_logits if isinstance(seg_logits, torch.Tensor) else torch.as_tensor(np.asarray(seg_logits))
    return quantize_class_probs(t.detach().float().sigmoid().cpu().numpy())
