"""Benchmark: how much of a CORRECT prior PACE calls erroneous (issue 15's first measure).

At night ~98 % of the map is right. A PACE that calls correct prior cells erroneous makes the pipeline
see change everywhere. Per map, frames are made as for validation (seeded drives, the project's sensor),
the prior is the true map ("clean" bias), and the network's PACE argmax is read on every prior cell:

  * false_erroneous: share of prior cells whose argmax is ERRONEOUS (per class too, the class of the
    prior line in the cell: divider / ped_crossing / boundary);
  * mean_p_erroneous: mean P(erroneous) over the prior cells;
  * by_gap: the false share by the distance from the cell to the nearest point *inside* another line of the
    frame (a line's next piece, met at its end, does not count): < 0.7 m, 0.7-1.5 m, farther; real maps draw
    edge lines inside kerbs and lines in pairs, which our generators did not (changedet.synth.style).

Maps: the real validation maps (never trained on) and training towns, among them the held-out ones
(changedet.training.HELD_OUT_WORLDS: never trained on by the nightly recipe). With --style the towns (not
the real maps) are drawn as the training worlds are: cut into HD-map pieces, with companion lines beside
kerbs and dividers (changedet.synth.style): the held-out measure of lines close together.

    .venv/bin/python -m bench.bench_pace_clean [--checkpoint models/weights/priormaskmap_tiny.pt]
        [--frames 40] [--seed 1000] [--maps val,osm:osm/moscow.osm.gz,osm:kotka] [--style] [--json-out F]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import shapely
import torch
from shapely.geometry import LineString, Polygon

from changedet.bench.model import WEIGHTS_DIR
from changedet.frames.model_zoo import load_network
from changedet.synth.dataset import DatasetConfig, FrameSet, cached_frames, collate, validation_maps
from changedet.synth.segments import SegmentConfig
from changedet.synth.style import StyleConfig
from changedet.training import HELD_OUT_WORLDS
from models.bev import DEFAULT_GRID
from models.pace import ERRONEOUS, OCC_THRESHOLD

CLASS_NAMES = ("divider", "ped_crossing", "boundary")
GAP_BINS_M = (0.7, 1.5)  # by_gap: another line nearer than 0.7 m, 0.7-1.5 m, farther
END_TOL_M = 0.05  # a nearest point this near a line's end is its end (the next piece of a cut line)
ON_LINE_M = 0.2  # ... unless the cell lies on it


def neighbour_gap(vectors: list, cells_rc: np.ndarray) -> np.ndarray:
    """(N,) metres from each cell centre (row, col) to the second-nearest line of the frame, counting a
    line only where its nearest point is inside it (not at an end) or the cell lies on it."""
    pts = shapely.points(DEFAULT_GRID.pixel_to_ego(np.stack([cells_rc[:, 1] + 0.5, cells_rc[:, 0] + 0.5], -1)))
    cols = [np.full(len(pts), np.inf), np.full(len(pts), np.inf)]
    for c, p in vectors:
        if len(p) < 2:
            continue
        g = Polygon(p).exterior if c == 1 else LineString(p)
        d = shapely.distance(g, pts)
        if c != 1:
            pos = shapely.line_locate_point(g, pts)
            inside = (pos > END_TOL_M) & (pos < g.length - END_TOL_M)
            d = np.where(inside | (d < ON_LINE_M), d, np.inf)
        cols.append(d)
    return np.sort(np.stack(cols, 1), 1)[:, 1]


@torch.no_grad()
def false_erroneous(model, fs: FrameSet, batch_size: int = 8) -> dict:
    """PACE on correct priors: share of prior cells called erroneous (all, per class) and mean P(err)."""
    n_err, n_cells = np.zeros(4), np.zeros(4)  # per class 0..2, then all
    g_err, g_cells = np.zeros(len(GAP_BINS_M) + 1), np.zeros(len(GAP_BINS_M) + 1)  # per gap bin
    p_sum = 0.0
    for a in range(0, len(fs), batch_size):
        batch = collate([fs.sample(i) for i in range(a, min(len(fs), a + batch_size))])
        out = model(batch)
        probs = out["pace_logits"].softmax(1)  # (B, 3, H, W)
        err = probs.argmax(1) == ERRONEOUS  # (B, H, W)
        occ = batch["prior_raster"] > OCC_THRESHOLD  # (B, 3, H, W) per class
        anyocc = occ.any(1)  # (B, H, W)
        for c in range(3):
            n_cells[c] += float(occ[:, c].sum())
            n_err[c] += float((occ[:, c] & err).sum())
        n_cells[3] += float(anyocc.sum())
        n_err[3] += float((anyocc & err).sum())
        p_sum += float(probs[:, ERRONEOUS][anyocc].sum())
        for j in range(len(batch["gt"])):
            rc = np.argwhere(anyocc[j].numpy())  # (N, 2) row, col
            k = np.digitize(neighbour_gap(fs.frames.full_vectors(a + j), rc), GAP_BINS_M)  # the prior is the truth
            e = err[j].numpy()[rc[:, 0], rc[:, 1]]
            g_cells += np.bincount(k, minlength=len(g_cells))
            g_err += np.bincount(k, weights=e.astype(np.float64), minlength=len(g_cells))
    share = n_err / np.maximum(n_cells, 1)
    bins = [f"< {GAP_BINS_M[0]} m", f"{GAP_BINS_M[0]}-{GAP_BINS_M[1]} m", f">= {GAP_BINS_M[1]} m"]
    return {"frames": len(fs), "false_erroneous": round(100 * share[3], 1),
            "by_class": {CLASS_NAMES[c]: round(100 * share[c], 1) for c in range(3)},
            "mean_p_erroneous": round(p_sum / max(n_cells[3], 1), 3), "prior_cells": int(n_cells[3]),
            "by_gap": {b: {"cells_share": round(100 * g_cells[q] / max(g_cells.sum(), 1), 1),
                           "false_erroneous": round(100 * g_err[q] / max(g_cells[q], 1), 1),
                           "share_of_false": round(100 * g_err[q] / max(g_err.sum(), 1), 1)}
                       for q, b in enumerate(bins)}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--checkpoint", type=Path, default=WEIGHTS_DIR / "priormaskmap_tiny.pt")
    ap.add_argument("--frames", type=int, default=40, help="frames per map")
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--maps", default="val," + ",".join(HELD_OUT_WORLDS) + ",osm:kotka",
                    help="'val' (the real validation maps) and load_world names, comma-separated")
    ap.add_argument("--style", action="store_true", help="draw the towns as the nightly recipe's training worlds")
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    model, _, _ = load_network(args.checkpoint)
    model.eval()
    cfg = DatasetConfig()
    names: list[str | Path] = []
    real = set(validation_maps())
    for m in args.maps.split(","):
        names += validation_maps() if m == "val" else [m]
    rows = {}
    for name in names:
        t0 = time.perf_counter()
        styled = args.style and name not in real
        frames = cached_frames(name, args.frames, args.seed, cfg, segments=SegmentConfig() if styled else None,
                               style=StyleConfig() if styled else None)
        fs = FrameSet(frames, "clean", args.seed, cfg)
        label = Path(str(name)).name + (" (styled)" if styled else "")
        rows[label] = false_erroneous(model, fs) | {"seconds": round(time.perf_counter() - t0, 1)}
        r = rows[label]
        print(f"{label:45s} false erroneous {r['false_erroneous']:5.1f} %  (divider {r['by_class']['divider']}, "
              f"crossing {r['by_class']['ped_crossing']}, boundary {r['by_class']['boundary']})  "
              f"mean P(err) {r['mean_p_erroneous']:.3f}  [{r['frames']} frames]", flush=True)
        print("    another line " + ";  ".join(f"{b}: {v['cells_share']}% of cells, {v['false_erroneous']}% false, "
                                             f"{v['share_of_false']}% of the false" for b, v in r["by_gap"].items()))
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps({"checkpoint": str(args.checkpoint), "seed": args.seed,
                                             "style": args.style, "maps": rows},
                                            indent=2))


if __name__ == "__main__":
    main()
