"""Benchmark: evidence ingestion (excluding the network), frames/s, beside the time to read the bytes once.

    .venv/bin/python -m bench.bench_ingest [--traversals 8] [--frames 150] [--batch 1] [--seed 0] [--repeats 1]
                                           [--json]

A hand-built 1 km road (two dividers, two boundaries, a crossing every 100 m, half of them gone
in the true world) is driven `--traversals` times, `--frames` frames each (1.5 m apart, 10 Hz
at 54 km/h, with a small yaw wobble). The oracle produces the frames before any timing (it stands
in for the network, which is excluded). Timed per traversal:

  * read:    touching every byte of the frames' arrays once (probabilities, observed, prior masks)
             - the floor any ingestion has to pay;
  * cells:   `changedet.evidence.traversal.cell_evidence` (ego cells -> global cells, per-traversal means,
             tile summaries);
  * map:     `changedet.evidence.traversal.local_map` (frame vectors merged into the traversal's local map);
  * vectors: `changedet.evidence.vectors.vector_disagreement` (the local map diffed against the prior
             near the traversal, per tile and per prior element);
  * store:   `changedet.evidence.ingest.ingest_traversals` into a fresh DuckDB file (one transaction per
             `--batch` logs: MERGE of the cell deltas, tile rows, observations, registry rows);

then one `changedet.decide.decide_tiles` over the region. It prints frames/s per stage, end to end
(cells + map + vectors + store), and the ratio end-to-end time / read time, each by wall clock and by CPU
time of the process (all its threads, DuckDB's included): on the shared 2-core machine the wall
clock mostly measures the other jobs, CPU time what this code costs. A warm-up ingest into a
throwaway store comes first (the first Arrow registration in a process costs ~0.8 s, once).
Target (issue 6): >= 1,000 frames/s end to end.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import torch
from shapely.geometry import LineString, Polygon

from changedet.bench.metrics import tile_scores, truth_tiles
from changedet.decide import DecisionConfig, decide_tiles
from changedet.evidence.ingest import IngestMeta, ingest_traversals
from changedet.evidence.process import prior_near
from changedet.evidence.traversal import EvidenceConfig, cell_evidence, local_map
from changedet.evidence.vectors import vector_disagreement
from changedet.frames.oracle import OracleConfig, OracleFrameSource
from mapstore.crs import tmerc_region
from mapstore.elements import MapElement
from mapstore.store import MapStore
from mapstore.window import WindowIndex

ROAD_M = 1000.0  # road length
CROSSING_EVERY_M = 100.0  # one crossing per block
CROSSING_OFFSET_M = 20.0  # off the 50 m tile edges, so each crossing lies in one column of tiles
STEP_M = 1.5  # frame spacing: 10 Hz at 54 km/h
YAW_WOBBLE_RAD = 0.03  # lane keeping: +-1.7 degrees
CHANGE_BUFFER_M = 1.0  # affected area around a removed crossing (as the scenario engine's change records)


def road(with_gone: bool) -> list[MapElement]:
    els = [MapElement("dl", 0, LineString([(0, 1.75), (ROAD_M, 1.75)])),
           MapElement("dr", 0, LineString([(0, -1.75), (ROAD_M, -1.75)])),
           MapElement("bl", 2, LineString([(0, 5.25), (ROAD_M, 5.25)])),
           MapElement("br", 2, LineString([(0, -5.25), (ROAD_M, -5.25)]))]
    for k, x in enumerate(np.arange(CROSSING_EVERY_M, ROAD_M, CROSSING_EVERY_M) + CROSSING_OFFSET_M):
        if with_gone or k % 2 == 0:
            els.append(MapElement(f"x{k}", 1, Polygon([(x, -5), (x + 4, -5), (x + 4, 5), (x, 5)])))
    return els


STAGES = ("read_once", "cells", "local_map", "vectors", "store")


class Clock:
    """Accumulates wall and CPU seconds per stage."""

    def __init__(self) -> None:
        self.wall: dict[str, float] = {}
        self.cpu: dict[str, float] = {}

    def run(self, stage: str, fn, *args):
        w, c = time.perf_counter(), time.process_time()
        out = fn(*args)
        self.wall[stage] = self.wall.get(stage, 0.0) + time.perf_counter() - w
        self.cpu[stage] = self.cpu.get(stage, 0.0) + time.process_time() - c
        return out


def read_once(frames) -> int:
    """Read every byte of the frames' arrays once (a SIMD OR-reduction over uint64 words)."""
    acc = 0
    for f in frames:
        for a in (f.pace_probs, f.observed, f.prior_occupied):
            acc ^= int(np.bitwise_or.reduce(a.reshape(-1).view(np.uint64)))
    return acc


def warm_up(d: Path, frames) -> float:
    """First ingest of the process into a throwaway store (one-time Arrow / DuckDB set-up); seconds."""
    t = time.perf_counter()
    st = MapStore.open(d / "warmup.duckdb")
    st.add_region(tmerc_region("warmup", 24.94, 60.17))
    ingest_traversals(st, "warmup", [("warmup", cell_evidence(frames[:2]), IngestMeta(datetime(2024, 1, 1)))])
    st.close()
    return time.perf_counter() - t


def measure(args) -> dict:
    """One run of the benchmark (module docstring); returns its figures."""
    rng = np.random.default_rng(args.seed)
    true_w, prior_w = WindowIndex(road(with_gone=False)), WindowIndex(road(with_gone=True))
    ecfg = EvidenceConfig()
    clock = Clock()
    n_frames = n_cells = n_obs = 0
    with tempfile.TemporaryDirectory() as d:
        store = MapStore.open(Path(d) / "bench.duckdb")
        store.add_region(tmerc_region("bench", 24.94, 60.17))
        pending = []
        t_warm = None
        for k in range(args.traversals):
            x0 = rng.uniform(30.0, ROAD_M - 30.0 - STEP_M * args.frames)
            xs = x0 + STEP_M * np.arange(args.frames)
            yaws = YAW_WOBBLE_RAD * np.sin(xs / 40.0 + rng.uniform(0, 6.3))
            poses = [(float(x), float(rng.normal(0.0, 0.2)), float(a)) for x, a in zip(xs, yaws)]
            frames = OracleFrameSource(OracleConfig(), seed=args.seed * 1000 + k).traversal(poses, true_w, prior_w)
            if t_warm is None:
                t_warm = warm_up(Path(d), frames)
            clock.run("read_once", read_once, frames)
            ev = clock.run("cells", cell_evidence, frames, ecfg)
            ev.observations = clock.run("local_map", local_map, frames, ecfg)
            clock.run("vectors", lambda e: vector_disagreement(e, prior_near(prior_w, e), e.observations, ecfg), ev)
            n_frames += len(frames)
            n_cells += ev.cells
            n_obs += len(ev.observations)
            pending.append((f"log-{k:04d}", ev, IngestMeta(datetime(2024, 6, 1) + timedelta(hours=k))))
            if len(pending) >= args.batch or k == args.traversals - 1:
                clock.run("store", ingest_traversals, store, "bench", pending)
                pending = []
        decisions = clock.run("decide", decide_tiles, store, "bench")
        changed = sum(d.state == "changed" for d in decisions)
        store.close()
    # tile metrics against the crossings that are gone, over tiles enough traversals judged
    gone = [el.geom.buffer(CHANGE_BUFFER_M) for el in road(with_gone=True) if el.cls == 1
            and el.id not in {e.id for e in road(with_gone=False)}]
    truth, ignore = truth_tiles(gone)
    judged = {d.tile_id for d in decisions if d.votes >= DecisionConfig().min_traversals}
    scores = tile_scores({d.tile_id for d in decisions if d.state == "changed"}, truth & judged,
                         ignore | (truth - judged))
    for c in (clock.wall, clock.cpu):
        c["end_to_end"] = c["cells"] + c["local_map"] + c["vectors"] + c["store"]
    return {
        "frames": n_frames, "traversals": args.traversals, "batch": args.batch,
        "cells_per_traversal": n_cells / args.traversals, "observations": n_obs,
        "frames_per_s_wall": {k: n_frames / clock.wall[k] for k in STAGES + ("end_to_end",)},
        "frames_per_s_cpu": {k: n_frames / clock.cpu[k] for k in STAGES + ("end_to_end",)},
        "ratio_end_to_end_over_read_wall": clock.wall["end_to_end"] / clock.wall["read_once"],
        "ratio_end_to_end_over_read_cpu": clock.cpu["end_to_end"] / clock.cpu["read_once"],
        "decide_s": clock.wall["decide"], "warm_up_s": t_warm,
        "bytes_per_frame": int(sum(a.nbytes for a in (frames[0].pace_probs, frames[0].observed,
                                                      frames[0].prior_occupied))),
        "tiles_decided": len(decisions), "tiles_changed": changed,
        "tile_scores_judged": scores.to_dict(), "scores": scores,
    }


def _median(runs: list[dict], *keys: str) -> float:
    vals = []
    for r in runs:
        v = r
        for k in keys:
            v = v[k]
        vals.append(v)
    return float(np.median(vals))


def main() -> None:
    torch.set_num_threads(1)  # the 2 cores are shared; evidence uses one torch scatter per frame
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--traversals", type=int, default=8)
    ap.add_argument("--frames", type=int, default=150, help="frames per traversal")
    ap.add_argument("--batch", type=int, default=1, help="logs per ingest transaction")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeats", type=int, default=1, help="whole runs; the figures are their medians")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    if args.repeats < 1:
        raise SystemExit("--repeats must be >= 1")

    runs = [measure(args) for _ in range(args.repeats)]
    res = dict(runs[-1])
    scores = res.pop("scores")
    for r in runs:
        r.pop("scores")
    for clock in ("frames_per_s_wall", "frames_per_s_cpu"):
        res[clock] = {k: _median(runs, clock, k) for k in STAGES + ("end_to_end",)}
    for k in ("ratio_end_to_end_over_read_wall", "ratio_end_to_end_over_read_cpu", "decide_s"):
        res[k] = _median(runs, k)
    res["repeats"] = args.repeats
    res["runs"] = [{k: r[k] for k in ("frames_per_s_wall", "frames_per_s_cpu", "ratio_end_to_end_over_read_wall",
                                      "ratio_end_to_end_over_read_cpu")} for r in runs]
    if args.json:
        print(json.dumps(res, indent=2))
        return
    n_frames = res["frames"]
    print(f"{n_frames} frames ({args.traversals} traversals x {args.frames}), {res['bytes_per_frame'] / 1e3:.0f} kB "
          f"a frame, {res['cells_per_traversal']:.0f} global cells a traversal, {args.batch} log(s) a transaction"
          + (f"; medians of {args.repeats} runs" if args.repeats > 1 else ""))
    print(f"  {'stage':11s} {'frames/s wall':>14s} {'frames/s CPU':>13s}")
    for k in STAGES + ("end_to_end",):
        print(f"  {k:11s} {res['frames_per_s_wall'][k]:14.0f} {res['frames_per_s_cpu'][k]:13.0f}")
    print(f"  end to end / read once: {res['ratio_end_to_end_over_read_wall']:.1f}x wall, "
          f"{res['ratio_end_to_end_over_read_cpu']:.1f}x CPU")
    if args.repeats > 1:
        print("  per run, end to end frames/s wall / CPU (ratio CPU): " + ", ".join(
            f"{r['frames_per_s_wall']['end_to_end']:.0f} / {r['frames_per_s_cpu']['end_to_end']:.0f} "
            f"({r['ratio_end_to_end_over_read_cpu']:.1f}x)" for r in res["runs"]))
    print(f"  tiles judged by >= 3 traversals: precision {scores.precision:.2f} recall {scores.recall:.2f} "
          f"(tp {scores.tp}, fp {scores.fp}, fn {scores.fn})")
    print(f"  decide {res['decide_s'] * 1e3:.1f} ms for {res['tiles_decided']} tiles ({res['tiles_changed']} "
          f"changed); warm-up ingest {res['warm_up_s']:.2f} s (once per process)")


if __name__ == "__main__":
    main()
