"""Model benchmark: score a network (or the copy-the-prior baseline) on seeded frames of any map.

`bench_model` builds fresh seeded base frames on the given map (an AV2 log folder / map JSON, a
Lanelet2 .osm, a GeoJSON file, osm:helsinki / osm:kotka, procedural[:k]), a prior per frame for the
bias set (EVAL_BIASES), runs the model and scores its vectors against the full-resolution ground
truth with the chamfer-AP evaluator (MapTR protocol). "copy-prior" scores the biased prior itself
as predictions with score 1: the honest baseline any prior-based method must beat.

Models are named as in changedet.frames.model_zoo (ablations included, e.g. ``priormaskmap-novec``,
``pgmapnet-nosd``); a checkpoint records which model it holds, so ``--checkpoint`` alone is enough.
PGMapNet models get their SD-map and memory rasters (changedet.synth.pg_inputs: the map's SD layer,
derived from its lane graph where it has no OSM one; simulated memory), frames on their range's grid
and that range's chamfer thresholds.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import torch

from changedet.frames.model_zoo import (
    BASE_MODELS,
    canonical_name,
    load_network,
    network_eval_config,
    network_grid,
    reads_sd_inputs,
)
from changedet.paths import ROOT
from changedet.synth.dataset import EVAL_BIASES, DatasetConfig, FrameSet, cached_frames, collate, load_world
from changedet.synth.pg_inputs import PGFrameSet, PGInputConfig, with_pg_inputs
from models.bev import DEFAULT_GRID
from models.evaluator import EvalConfig, evaluate
from models.priormaskmap import PriorMaskMap, postprocess

# base names; ablations (changedet.frames.model_zoo) are accepted too
MODEL_CHOICES: tuple[str, ...] = BASE_MODELS + ("copy-prior",)
WEIGHTS_DIR = ROOT / "models" / "weights"
DEFAULT_CHECKPOINT = WEIGHTS_DIR / "priormaskmap_tiny.pt"


@dataclass(frozen=True)
class BenchConfig:
    batch_size: int = 8  # ours: inference batch on CPU
    score_threshold: float = 0.0  # MapTR evaluates all top-50 detections (AP integrates over scores)


def default_checkpoint(model: str) -> Path:
    name = canonical_name(model)
    return DEFAULT_CHECKPOINT if name == "priormaskmap" else WEIGHTS_DIR / f"{name}_tiny.pt"


def load_model(checkpoint: Path | str, expect_variant: str | None = None) -> torch.nn.Module:
    """A model in eval mode from a checkpoint; ValueError if it holds another model than `expect_variant`
    (a model name, ablations included)."""
    return load_network(checkpoint, expect_variant)[0]


@torch.no_grad()
def predict(model: torch.nn.Module, fs: FrameSet, cfg: BenchConfig = BenchConfig()) -> tuple[list, float]:
    """-> (per frame a list of (cls, (P, 2) ego metres, score), frames per second of the forward pass)."""
    if reads_sd_inputs(model) and not isinstance(fs, PGFrameSet):
        raise ValueError("a PGMapNet model needs frames with SD and memory rasters (changedet.synth.pg_inputs)")
    grid = network_grid(model)
    if fs.grid != grid:
        raise ValueError(f"the frames' grid {fs.grid} is not the model's {grid}")
    model.eval()
    preds, t_model = [], 0.0
    for a in range(0, len(fs), cfg.batch_size):
        batch = collate([fs.sample(i) for i in range(a, min(len(fs), a + cfg.batch_size))])
        t0 = time.perf_counter()
        out = model(batch)
        t_model += time.perf_counter() - t0
        preds.extend(postprocess(out, cfg.score_threshold, grid))
    return preds, len(fs) / max(t_model, 1e-9)


def copy_prior_predictions(fs: FrameSet) -> list:
    """The frame's prior itself as predictions (score 1), as the copy-the-prior baseline."""
    return [[(c, p, 1.0) for c, p in fs.prior(i)] for i in range(len(fs))]


def ground_truth(fs: FrameSet) -> list:
    return [fs.frames.full_vectors(i) for i in range(len(fs))]


def score_set(model: PriorMaskMap | None, fs: FrameSet, cfg: BenchConfig = BenchConfig()) -> dict:
    """Evaluator output (AP per class and threshold, mAP) plus frames and model frames/s for one set."""
    if model is None:
        preds, fps = copy_prior_predictions(fs), None
    else:
        preds, fps = predict(model, fs, cfg)
    res = evaluate(preds, ground_truth(fs), network_eval_config(model) if model is not None else EvalConfig())
    res["frames"] = len(fs)
    res["bias"] = fs.bias
    if fps is not None:
        res["frames_per_s"] = round(fps, 2)
    return res


def bench_model(map_source: str, model: str | None = None, checkpoint: str | Path | None = None,
                frames: int = 50, bias: str = "mixed", seed: int = 0,
                data_cfg: DatasetConfig = DatasetConfig(), cfg: BenchConfig = BenchConfig(),
                pg_cfg: PGInputConfig = PGInputConfig()) -> dict:
    """Score `model` on `frames` fresh seeded frames of `map_source` with the `bias` prior set.

    model: a model name (changedet.frames.model_zoo) or "copy-prior"; None: the model the checkpoint holds
    (priormaskmap without a checkpoint). With both, the checkpoint must hold that model."""
    if model is not None and model != "copy-prior":
        canonical_name(model)  # ValueError for an unknown name
    if bias not in EVAL_BIASES:
        raise ValueError(f"unknown bias {bias!r}; expected one of {', '.join(EVAL_BIASES)}")
    if frames < 1:
        raise ValueError(f"--frames must be >= 1, got {frames}")
    net, ckpt = None, None
    if model != "copy-prior":
        ckpt = Path(checkpoint) if checkpoint else default_checkpoint(model or "priormaskmap")
        if not ckpt.is_file():
            name = model or "priormaskmap"
            raise ValueError(f"{ckpt}: no checkpoint for {name!r} (train one with `changedet train --model {name} "
                             f"--out {ckpt}` or pass --checkpoint)")
        net, spec, _ = load_network(ckpt, model)
        model = spec.name
    world = load_world(map_source)
    grid = network_grid(net) if net is not None else DEFAULT_GRID
    base = cached_frames(map_source, frames, seed, data_cfg, world, grid=grid)
    fs = FrameSet(base, bias, seed, data_cfg, grid)
    if net is not None and reads_sd_inputs(net):
        fs = with_pg_inputs(fs, [world], training=False, pg=pg_cfg)
    res = score_set(net, fs, cfg)
    res.update({"map": str(map_source), "model": model, "seed": seed,
                "checkpoint": str(ckpt) if net is not None else None})
    if net is not None and reads_sd_inputs(net):
        res["range"] = net.cfg.range_name
    return res


def summary_row(res: dict) -> dict:
    """Per-class mean AP and mAP in points (x100), rounded, for tables."""
    row = {name: round(100 * v["mean"], 1) for name, v in res["AP"].items()}
    row["mAP"] = round(100 * res["mAP"], 1)
    return row


__all__ = [
    "MODEL_CHOICES",
    "BenchConfig",
    "bench_model",
    "copy_prior_predictions",
    "default_checkpoint",
    "load_model",
    "predict",
    "score_set",
    "summary_row",
]
