"""Validation-frame pictures: what a trained PriorMaskMap sees and says on the real validation maps.

One PNG per frame, four BEV panels (60 m x 30 m, the car drives up, row 0 = 30 m ahead):
  1. sensor: the lidar-style intensity channel;
  2. biased prior: the prior raster the network got (per class colour), with the bias type;
  3. PACE erroneous map: the network's probability that a prior cell is erroneous (Eq. 2 class
     "erroneous"), the prior's lines drawn thinly on top;
  4. prediction vs truth: the ground truth (thick, light) and the predicted vectors scoring at least
     ``score_threshold`` (coloured by class, opacity by score).
Frames come from the val split (the real AV2 logs and the Lanelet2 map, never seen in training),
spread evenly over it so every map appears. Only PriorMaskMap-family checkpoints with PACE
(``priormaskmap`` and its ablations) can be drawn; the baselines and PGMapNet have no PACE output.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from changedet.frames.model_zoo import has_pace, load_network
from changedet.sensor.synthetic import CH_INTENSITY
from changedet.synth.dataset import EVAL_BIASES, DatasetConfig, FrameSet, build_split, collate
from changedet.synth.pictures import CLASS_COLOURS
from models.bev import DEFAULT_GRID, BEVGrid
from models.pace import ERRONEOUS
from models.priormaskmap import postprocess

PANEL_TITLES = ("sensor: intensity", "biased prior", "PACE: P(erroneous)", "prediction vs truth")


@dataclass(frozen=True)
class ValPictureConfig:
    frames: int = 4  # pictures to draw
    val_frames: int = 160  # frames of the val split to choose from (= changedet.training.RunConfig.val_frames)
    val_seed: int = 1000  # = RunConfig.val_seed: the frames the checkpoint was validated on
    bias: str = "mixed"  # prior bias set (EVAL_BIASES)
    score_threshold: float = 0.3  # ours: predictions drawn at or above this score
    intensity_range: tuple[float, float] = (0.0, 0.6)  # as changedet.synth.pictures (paint ~0.3-0.7)
    panel_inches: tuple[float, float] = (2.2, 4.4)  # one 100 x 200 cell panel
    dpi: int = 100


def _rgb(raster: np.ndarray) -> np.ndarray:
    """(3, H, W) {0, 1} class raster -> (H, W, 3) float image, class colours on black."""
    img = np.zeros(raster.shape[1:] + (3,), np.float32)
    for c in range(raster.shape[0]):
        col = np.asarray(matplotlib.colors.to_rgb(CLASS_COLOURS[c] if c != 2 else "#e0e0e0"), np.float32)
        img[raster[c] > 0.5] = col
    return img


def _lines(ax, vectors, grid: BEVGrid, lw: float, alpha=1.0, colour: str | None = None) -> None:
    for item in vectors:
        cls, pts = item[0], item[1]
        a = alpha if not callable(alpha) else alpha(item)
        cr = grid.ego_to_pixel(np.asarray(pts))
        ax.plot(cr[:, 0], cr[:, 1], color=colour or CLASS_COLOURS[cls], lw=lw, alpha=a, solid_capstyle="round")


def _frame_indices(n_set: int, n: int) -> list[int]:
    """n indices spread evenly over a set of n_set frames (every map of the concatenated val split)."""
    if n < 1:
        raise ValueError(f"--frames must be >= 1, got {n}")
    n = min(n, n_set)
    return [int((k + 0.5) * n_set / n) for k in range(n)]  # bin centres: 160 frames, 4 -> 20, 60, 100, 140


@torch.no_grad()
def draw_frame(model, fs: FrameSet, i: int, cfg: ValPictureConfig = ValPictureConfig(),
               grid: BEVGrid = DEFAULT_GRID) -> tuple[plt.Figure, dict]:
    """The four-panel figure of frame i of `fs`, and a summary (world, detections drawn)."""
    sample = fs.sample(i)
    batch = collate([sample])
    out = model(batch)
    pace = out["pace_logits"].softmax(1)[0, ERRONEOUS].numpy()  # (H, W)
    prior_raster = out["prior_raster_used"][0].numpy()  # (3, H, W)
    preds = [p for p in postprocess(out, 0.0, grid)[0] if p[2] >= cfg.score_threshold]
    truth = fs.frames.full_vectors(i)
    prior = fs.prior(i)
    fig, axes = plt.subplots(1, 4, figsize=(cfg.panel_inches[0] * 4, cfg.panel_inches[1]))
    ext = (0, grid.cols, grid.rows, 0)
    lo, hi = cfg.intensity_range
    axes[0].imshow(sample["sensor"][CH_INTENSITY], cmap="inferno", vmin=lo, vmax=hi, interpolation="nearest", extent=ext)
    axes[1].imshow(_rgb(prior_raster), interpolation="nearest", extent=ext)
    im = axes[2].imshow(pace, cmap="magma", vmin=0.0, vmax=1.0, interpolation="nearest", extent=ext)
    _lines(axes[2], prior, grid, lw=0.5, alpha=0.6, colour="#7fdbff")
    axes[3].set_facecolor("white")
    _lines(axes[3], truth, grid, lw=4.0, alpha=1.0, colour="#d9d9d9")
    _lines(axes[3], preds, grid, lw=1.3, alpha=lambda p: 0.35 + 0.65 * float(p[2]))
    for ax, title in zip(axes, PANEL_TITLES):
        ax.set_xlim(0, grid.cols)
        ax.set_ylim(grid.rows, 0)
        ax.set_aspect("equal")
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(title, fontsize=9)
    fig.colorbar(im, ax=axes[2], fraction=0.08, pad=0.02)
    world = str(fs.frames.world[i])
    fig.suptitle(f"{world}, frame {i} ({fs.bias} bias; truth light grey, predictions >= {cfg.score_threshold:.1f} "
                 f"coloured: divider / crossing / boundary)", fontsize=8)
    fig.tight_layout()
    return fig, {"frame": i, "world": world, "predictions_drawn": len(preds), "truth_vectors": len(truth),
                 "prior_vectors": len(prior)}


def save_val_pictures(checkpoint: Path | str, out_dir: Path | str, cfg: ValPictureConfig = ValPictureConfig(),
                      data_cfg: DatasetConfig = DatasetConfig(), fs: FrameSet | None = None) -> list[dict]:
    """Draw cfg.frames validation frames of the checkpoint's model into out_dir (PNGs + index.json).

    fs: the frames to choose from (default: the val split of cfg.val_frames frames, cfg.bias priors).
    Raises ValueError for a checkpoint without PACE output or an unknown bias; nothing is written then."""
    if cfg.bias not in EVAL_BIASES:
        raise ValueError(f"unknown bias {cfg.bias!r}; expected one of {', '.join(EVAL_BIASES)}")
    model, spec, _ = load_network(checkpoint)
    if not has_pace(model):
        raise ValueError(f"{checkpoint}: holds {spec.name!r}, which has no PACE output to draw (need priormaskmap "
                         f"or one of its ablations)")
    if fs is None:
        fs = build_split("val", cfg.val_frames, cfg.val_seed, cfg.bias, data_cfg)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    index = []
    for k, i in enumerate(_frame_indices(len(fs), cfg.frames)):
        fig, info = draw_frame(model, fs, i, cfg)
        name = f"val_{k:02d}_{info['world'].replace(':', '_')}.png"
        fig.savefig(out_dir / name, dpi=cfg.dpi)
        plt.close(fig)
        index.append({"png": name, **info})
    (out_dir / "index.json").write_text(json.dumps({"checkpoint": str(checkpoint), "model": spec.name,
                                                    "bias": fs.bias, "pictures": index}, indent=2))
    return index


__all__ = ["ValPictureConfig", "draw_frame", "save_val_pictures"]
