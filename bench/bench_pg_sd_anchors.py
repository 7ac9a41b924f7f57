"""Benchmark: does PGMapNet keep right SD anchors? SD map only, on frames of an OSM world.

On an OSM-generated world the SD roads are the ways the world was drawn from, so its SD anchors
(changedet.synth.sd_anchors) lie on the true lines. The frames (80, seed 1000, the correct map as prior, no
memory) are scored twice: the network's predictions, and its SD anchors copied as predictions (score 0.5). A
network that keeps right anchors scores at least the copy.

    .venv/bin/python -m bench.bench_pg_sd_anchors CKPT [--world osm:helsinki] [--frames 80]
"""

from __future__ import annotations

import argparse

import torch

from changedet.bench.model import BenchConfig, ground_truth, score_set, summary_row
from changedet.frames.model_zoo import load_network
from changedet.synth.dataset import DatasetConfig, FrameSet, cached_frames, load_world
from changedet.synth.pg_inputs import PGInputConfig, with_pg_inputs
from models.bev import DEFAULT_GRID
from models.evaluator import evaluate

COPY_SCORE = 0.5  # the anchors' score when copied as predictions (their order does not matter: one score)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint")
    ap.add_argument("--world", default="osm:helsinki")
    ap.add_argument("--frames", type=int, default=80)
    args = ap.parse_args()
    torch.set_num_threads(1)
    world = load_world(args.world)
    fr = cached_frames(args.world, args.frames, 1000, DatasetConfig(), None, False, DEFAULT_GRID)
    fs = with_pg_inputs(FrameSet(fr, "clean", 1000), [world], training=False, pg=PGInputConfig(eval_memory="none"))
    model, _, _ = load_network(args.checkpoint)
    print("network, SD only:", summary_row(score_set(model, fs, BenchConfig())), flush=True)
    preds = []
    for i in range(len(fs)):
        s = fs.sample(i)
        pts = DEFAULT_GRID.denormalize(s["anchor_pts"])  # (A, P, 2) ego metres
        preds.append([(int(s["anchor_cls"][k]), pts[k], COPY_SCORE) for k in range(len(pts)) if s["anchor_valid"][k]])
    r = evaluate(preds, ground_truth(fs))
    print("SD anchors copied:", {k: round(100 * v["mean"], 1) for k, v in r["AP"].items()}, "mAP",
          round(100 * r["mAP"], 1))


if __name__ == "__main__":
    main()
