"""Benchmark: does PACE find a local change made to the WORLD (the night's case), per change type?

For each local change type of the nightly mix (changedet.synth.bias.local_world), frames of one town get one
change made to the world the sensor sees; the prior is the map as it was (the frame's true map), and the
sensor frame is re-rendered from the changed world at the frame's pose (each line keeps its dash pattern).
Against the tolerant labels the network trains on (models.pace.tolerant_pace_labels, 1 + 1 cells), per type:

  * wrong prior cells: prior cells the change made erroneous (a moved line's old place, a deleted crossing);
  * missing cells: true cells the prior lacks (a moved line's new place, an inserted crossing);
  * reliable prior cells: the rest of the prior (should stay low);
  * of these, the same-class ones (the truth has a line of the prior cell's class within tolerance + ignore) and
    the class-swapped ones (the truth has only another class there: a kerb moved onto a divider's place by a
    lane reduction). Eq. 2 labels on the union of the classes call a swapped cell reliable, though the prior's
    line there is wrong, so a network that reads kerbs well is charged for flagging it;

each as the mean P(erroneous) and the share whose argmax is erroneous. The recipe's held-out town is the default.

    .venv/bin/python -m bench.bench_pace_changes [--checkpoint models/weights/priormaskmap_tiny.pt]
        [--world osm:osm/moscow.osm.gz] [--frames 16] [--seed 4242] [--json-out F]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from changedet.bench.model import WEIGHTS_DIR
from changedet.frames.model_zoo import load_network
from changedet.sensor.synthetic import SensorConfig, render_frame
from changedet.synth import mix as M
from changedet.synth.bias import LocalChangeConfig, local_world
from changedet.synth.dataset import DatasetConfig, cached_frames, collate, make_sample
from models.pace import ERRONEOUS, OCC_THRESHOLD, RELIABLE, same_class_cells, tolerant_pace_labels

CHANGE_TYPES = (M.LANE_GEOMETRY_CHANGE, M.DELETE_CROSSWALK, M.INSERT_CROSSWALK, M.DELETE_DIVIDER, M.LANE_ADDITION,
                M.LANE_REDUCTION, M.LANE_WIDENING, M.LANE_NARROWING, M.LOCAL_WARP)
POOL_FRAMES = 60  # base frames drawn from; the first `--frames` that take the change are scored
TOLERANCE_CELLS, IGNORE_CELLS = 1, 1  # the nightly recipe's labels (changedet.training.RECIPES["nightly"])
CHANGE_SEED = 7  # the change draws (the frames have their own seed)


def changed_samples(frames, change: str, n: int, rng: np.random.Generator, cfg: DatasetConfig) -> list[dict]:
    """Up to n samples with one `change` made to the world: prior = the frame's truth, sensor re-rendered."""
    lc = LocalChangeConfig(weights=((change, 1.0),), max_changes=1)
    out = []
    for i in range(len(frames)):
        true = frames.true_vectors(i)
        if not true:
            continue
        world, dashed, records = local_world(true, frames.true_dashed(i), rng, lc)
        if not records:
            continue  # no site for this change in the frame
        keep = [k for k, (_, p) in enumerate(world) if len(p) >= 2]
        world, dashed = [world[k] for k in keep], [dashed[k] for k in keep]
        sensor = render_frame(world, rng, SensorConfig(), pose=tuple(frames.poses[i]), dashed=dashed)
        out.append(make_sample(frames, i, true, cfg, truth=world, sensor=sensor))
        if len(out) >= n:
            break
    return out


@torch.no_grad()
def score(model, samples: list[dict]) -> dict:
    """Mean P(erroneous) and argmax-erroneous share on the wrong / missing / reliable prior cells."""
    batch = collate(samples)
    p = model(batch)["pace_logits"].softmax(1)  # (B, 3, H, W)
    labels = tolerant_pace_labels(batch["gt_raster"], batch["prior_raster"], TOLERANCE_CELLS, IGNORE_CELLS)
    on_prior = (batch["prior_raster"] > OCC_THRESHOLD).any(1)  # (B, H, W)
    argmax_err = p.argmax(1) == ERRONEOUS
    masks = {"wrong_prior": (labels == ERRONEOUS) & on_prior, "missing": (labels == ERRONEOUS) & ~on_prior,
             "reliable_prior": (labels == RELIABLE) & on_prior}
    same = same_class_cells(batch["gt_raster"], batch["prior_raster"], TOLERANCE_CELLS + IGNORE_CELLS)
    masks["reliable_same_class"] = masks["reliable_prior"] & same
    masks["class_swapped"] = masks["reliable_prior"] & ~same
    out = {"frames": len(samples)}
    for name, m in masks.items():
        n = int(m.sum())
        out[name] = {"cells": n, "p_err": round(float(p[:, ERRONEOUS][m].mean()), 3) if n else None,
                     "argmax_err": round(float(argmax_err[m].float().mean()), 3) if n else None}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=WEIGHTS_DIR / "priormaskmap_tiny.pt")
    ap.add_argument("--world", default="osm:osm/moscow.osm.gz")
    ap.add_argument("--frames", type=int, default=16, help="changed frames per change type")
    ap.add_argument("--seed", type=int, default=4242, help="seed of the base frames")
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _, _ = load_network(args.checkpoint)
    model.eval()
    cfg = DatasetConfig()
    frames = cached_frames(args.world, POOL_FRAMES, args.seed, cfg)
    rows = {}
    for change in CHANGE_TYPES:
        samples = changed_samples(frames, change, args.frames, np.random.default_rng(CHANGE_SEED), cfg)
        if not samples:
            print(f"{change:22s} no frame with a site for it")
            continue
        r = rows[change] = score(model, samples)
        cells = "  ".join(f"{k} {v['p_err'] if v['p_err'] is not None else '-'} "
                          f"({v['argmax_err'] if v['argmax_err'] is not None else '-'}, {v['cells']} cells)"
                          for k, v in r.items() if k != "frames")
        print(f"{change:22s} [{r['frames']:2d} frames] P(err) (argmax share): {cells}", flush=True)
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps({"checkpoint": str(args.checkpoint), "world": args.world,
                                             "seed": args.seed, "types": rows}, indent=2))


if __name__ == "__main__":
    main()
