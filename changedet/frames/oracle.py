"""The oracle frame source: PACE probabilities and vectors from ground truth plus controllable noise.

It stands in for the network so that evidence, decisions and patches can be tested and
measured on their own (issue 6). Per frame it takes the true world's ego vectors and the
prior's ego vectors around the pose (`mapstore.window.WindowIndex.query`) and returns a
`FrameOutputs`:

* PACE labels by PriorMaskMap's Eq. 2 on the two 3-class rasters: *empty* where neither the
  prior nor the truth has anything, *erroneous* where they differ in any class (a prior
  element that is gone, or a true element the prior lacks), *reliable* otherwise. With
  `tolerance_px > 0` a pixel only differs when the other raster has no same-class pixel within
  that many pixels (absorbs sub-pixel geometry noise; 0 = Eq. 2 exactly).
* Noise: each cell's label flips to a random other class with `flip_rate`; probabilities are
  softmax((margin * onehot + N(0, sigma)) / temperature).
* What is there (`FrameOutputs.class_probs`, with `class_probs`): per class on its own, the true raster
  with the same noise: a cell's presence flips with `flip_rate`, and P = sigmoid((margin * (2 t - 1) +
  N(0, sigma)) / temperature), quantised to uint8. Drawn from a second Generator of the same seed, so the
  PACE probabilities and vectors are those of an oracle without it, draw for draw.
* Vectors: the true vectors resampled to 20 points, each dropped with `drop_rate`, shifted by
  a per-vector offset and per-point jitter, plus Poisson(`false_positive_rate`) random short
  false vectors per frame. Scores are uniform in the configured ranges.

Everything is drawn from seeded numpy Generators (one for PACE and vectors, one for the class
probabilities), so a (config, seed, frames) triple reproduces exactly.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from changedet.frames.outputs import EMPTY, ERR, REL, FrameOutputs, FrameVector, quantize_class_probs
from models.bev import DEFAULT_GRID, NUM_POINTS, BEVGrid, rasterize, resample_polyline


CLASS_STREAM = 1  # second entropy word of the class-noise Generator: (seed, 1), apart from the PACE stream (seed)


@dataclass(frozen=True)
class OracleConfig:
    # --- PACE probabilities ---
    flip_rate: float = 0.02  # per-cell label noise; a few percent is what a well-trained PACE head gets wrong
    logit_margin: float = 4.0  # logit of the labelled class over the others: p = 0.96 at T = 1
    logit_noise_sigma: float = 0.5  # Gaussian noise on every logit, makes confidences vary cell to cell
    temperature: float = 1.0  # softmax temperature; > 1 gives softer (less confident) probabilities
    tolerance_px: int = 0  # Eq. 2 exactly; 1 = a pixel differs only if no same-class pixel within 1 px
    raster_thickness: int = 1  # line width of the prior / truth rasters in pixels (models.bev.rasterize default)
    # --- what is there (per-class probabilities, the same noise as PACE's) ---
    class_probs: bool = True  # give FrameOutputs.class_probs from the truth raster; False leaves them None
    # --- sensor view ---
    occlusion_rate: float = 0.0  # probability per frame of one unobserved (occluded) rectangle
    occlusion_rows: int = 40  # its size in BEV rows (12 m along x) ...
    occlusion_cols: int = 20  # ... and columns (6 m along y): a truck-sized shadow
    # --- vectors ---
    drop_rate: float = 0.05  # probability that a true vector is missed in a frame
    vector_offset_sigma: float = 0.05  # metres, one rigid offset per vector (systematic error)
    vector_jitter_sigma: float = 0.05  # metres, independent per point
    false_positive_rate: float = 0.1  # mean number of spurious vectors per frame (Poisson)
    false_positive_length: float = 6.0  # metres, length of a spurious line
    true_score_range: tuple[float, float] = (0.6, 1.0)  # scores of true detections
    false_score_range: tuple[float, float] = (0.3, 0.6)  # spurious detections score lower, as a detector's do

    def __post_init__(self) -> None:
        for name in ("flip_rate", "drop_rate", "occlusion_rate"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"OracleConfig.{name} must be in [0, 1], got {v}")
        if self.temperature <= 0:
            raise ValueError(f"OracleConfig.temperature must be > 0, got {self.temperature}")
        for name in ("logit_noise_sigma", "vector_offset_sigma", "vector_jitter_sigma", "false_positive_rate"):
            if getattr(self, name) < 0:
                raise ValueError(f"OracleConfig.{name} must be >= 0, got {getattr(self, name)}")


def _cls_pts(v: Any) -> tuple[int, np.ndarray]:
    """(cls, pts) of an EgoVector-like object (attributes cls, pts) or of a (cls, pts, ...) tuple."""
    if hasattr(v, "cls") and hasattr(v, "pts"):
        return int(v.cls), np.asarray(v.pts, dtype=np.float64)
    return int(v[0]), np.asarray(v[1], dtype=np.float64)


def pace_labels(true_raster: np.ndarray, prior_raster: np.ndarray, tolerance_px: int = 0) -> np.ndarray:
    """PriorMaskMap Eq. 2 on (3, H, W) {0,1} rasters -> (H, W) int8 labels 0 reliable, 1 erroneous, 2 empty."""
    t = true_raster.astype(bool)
    p = prior_raster.astype(bool)
    if tolerance_px > 0:
        k = np.ones((2 * tolerance_px + 1, 2 * tolerance_px + 1), np.uint8)
        t_dil = np.stack([cv2.dilate(c.astype(np.uint8), k).astype(bool) for c in t])
        p_dil = np.stack([cv2.dilate(c.astype(np.uint8), k).astype(bool) for c in p])
        differ = ((p & ~t_dil) | (t & ~p_dil)).any(axis=0)
    else:
        differ = (p != t).any(axis=0)
    occupied = t.any(axis=0) | p.any(axis=0)
    labels = np.full(t.shape[1:], EMPTY, dtype=np.int8)
    labels[occupied] = REL
    labels[differ] = ERR
    return labels


class OracleFrameSource:
    """Turns ground-truth and prior ego vectors into noisy `FrameOutputs`, deterministically from a seed."""

    def __init__(self, config: OracleConfig = OracleConfig(), seed: int = 0, grid: BEVGrid = DEFAULT_GRID):
        self.config = config
        self.grid = grid
        self.rng = np.random.default_rng(seed)
        self.class_rng = np.random.default_rng([seed, CLASS_STREAM])  # class noise: leaves self.rng's draws as they were

    def frame(self, pose: tuple[float, float, float], true_vectors: Iterable[Any],
              prior_vectors: Iterable[Any], timestamp_ns: int | None = None) -> FrameOutputs:
        """One frame. true_vectors / prior_vectors: EgoVector-like (cls, pts (P, 2) ego metres)."""
        cfg, g = self.config, self.grid
        true_cp = [_cls_pts(v) for v in true_vectors]
        prior_cp = [_cls_pts(v) for v in prior_vectors]
        t_r = rasterize(true_cp, g, thickness=cfg.raster_thickness)  # (3, H, W) uint8
        p_r = rasterize(prior_cp, g, thickness=cfg.raster_thickness)  # (3, H, W) uint8
        labels = pace_labels(t_r, p_r, cfg.tolerance_px)  # (H, W)
        probs = self._noisy_probs(labels)  # (3, H, W) float32
        observed = self._observed()  # (H, W) bool
        beta = (1.0 - probs[ERR]).astype(np.float32)  # trust in the prior: 1 - P(erroneous)
        vectors = self._noisy_vectors(true_cp)
        classes = self._noisy_classes(t_r) if cfg.class_probs else None  # (3, H, W) uint8
        return FrameOutputs(pose=(float(pose[0]), float(pose[1]), float(pose[2])), pace_probs=probs,
                            observed=observed, prior_occupied=p_r.any(axis=0), beta=beta,
                            vectors=vectors, timestamp_ns=timestamp_ns, class_probs=classes)

    def traversal(self, poses: Sequence[tuple[float, float, float]], true_window: Any,
                  prior_window: Any) -> list[FrameOutputs]:
        """Frames along poses; true_window / prior_window: objects with .query(x, y, yaw) -> ego vectors
        (a `mapstore.window.WindowIndex` over the true world and over the prior)."""
        return [self.frame(p, true_window.query(*p), prior_window.query(*p)) for p in poses]

    # ---- noise models ----

    def _noisy_probs(self, labels: np.ndarray) -> np.ndarray:
        """(H, W) labels -> (3, H, W) float32 probabilities with label flips and logit noise."""
        cfg, rng = self.config, self.rng
        lab = labels.astype(np.int64)
        if cfg.flip_rate > 0:
            flip = rng.random(lab.shape) < cfg.flip_rate
            lab = np.where(flip, (lab + rng.integers(1, 3, size=lab.shape)) % 3, lab)
        logits = np.zeros((3,) + lab.shape, dtype=np.float32)
        np.put_along_axis(logits, lab[None], np.float32(cfg.logit_margin), axis=0)
        if cfg.logit_noise_sigma > 0:
            logits += rng.normal(0.0, cfg.logit_noise_sigma, size=logits.shape).astype(np.float32)
        logits /= np.float32(cfg.temperature)
        logits -= logits.max(axis=0, keepdims=True)
        e = np.exp(logits)
        return (e / e.sum(axis=0, keepdims=True)).astype(np.float32)

    def _noisy_classes(self, true_raster: np.ndarray) -> np.ndarray:
        """(3, H, W) {0, 1} true raster -> (3, H, W) uint8 quantised per-class probabilities (module docstring)."""
        cfg, rng = self.config, self.class_rng
        present = true_raster.astype(bool)
        if cfg.flip_rate > 0:
            present ^= rng.random(present.shape, dtype=np.float32) < cfg.flip_rate
        logits = np.where(present, np.float32(cfg.logit_margin), np.float32(-cfg.logit_margin))  # (3, H, W)
        if cfg.logit_noise_sigma > 0:
            logits += np.float32(cfg.logit_noise_sigma) * rng.standard_normal(logits.shape, dtype=np.float32)
        logits /= np.float32(cfg.temperature)
        return quantize_class_probs(1.0 / (1.0 + np.exp(-logits)))

    def _observed(self) -> np.ndarray:
        cfg, g, rng = self.config, self.grid, self.rng
        obs = np.ones(g.shape, dtype=bool)
        if cfg.occlusion_rate > 0 and rng.random() < cfg.occlusion_rate:
            r0 = int(rng.integers(0, max(1, g.rows - cfg.occlusion_rows)))
            c0 = int(rng.integers(0, max(1, g.cols - cfg.occlusion_cols)))
            obs[r0:r0 + cfg.occlusion_rows, c0:c0 + cfg.occlusion_cols] = False
        return obs

    def _noisy_vectors(self, true_cp: list[tuple[int, np.ndarray]]) -> list[FrameVector]:
        cfg, g, rng = self.config, self.grid, self.rng
        out: list[FrameVector] = []
        for cls, pts in true_cp:
            if len(pts) < 2 or rng.random() < cfg.drop_rate:
                continue
            p = resample_polyline(pts, NUM_POINTS)  # (20, 2)
            p = p + rng.normal(0.0, cfg.vector_offset_sigma, size=(1, 2))
            p = p + rng.normal(0.0, cfg.vector_jitter_sigma, size=p.shape)
            out.append(FrameVector(cls=cls, pts=p, score=float(rng.uniform(*cfg.true_score_range))))
        for _ in range(int(rng.poisson(cfg.false_positive_rate))):
            centre = np.array([rng.uniform(-g.x_max, g.x_max), rng.uniform(-g.y_max, g.y_max)])
            ang = rng.uniform(0, np.pi)
            d = 0.5 * cfg.false_positive_length * np.array([np.cos(ang), np.sin(ang)])
            line = np.linspace(centre - d, centre + d, NUM_POINTS)  # (20, 2)
            cls = int(rng.choice([0, 2]))  # spurious lines; spurious crossings are rarer and not modelled
            out.append(FrameVector(cls=cls, pts=line, score=float(rng.uniform(*cfg.false_score_range))))
        return out


