"""Benchmark (diagnostic): how far the network's vectors move away from the prior where the world changed.

Vector votes (`changedet.evidence.vectors`, `DecisionConfig.vec_min_m`) can only find a change the network's
vectors show. This re-runs the network over drives of a store kept by `bench.bench_decision_calibration`
(a TRAINING world: the test maps choose nothing) and measures, per (tile, traversal) with >= 500 observed
cells, the vector disagreement (prior unseen + vectors the prior lacks, metres) at several match tolerances,
separately for the tiles a change record touches and for the others. The change records come from the
scenario's ground truth beside the logs (`<logs>.gt/<log>/truth.json`).

    .venv/bin/python -m bench.bench_vector_tolerance --run data/calib2/osm_helsinki-8 [--logs 18]
        [--tolerances 0.5,0.75,1.0] [--json-out F]
"""

from __future__ import annotations

import argparse
import glob
import json
from pathlib import Path

import numpy as np
from shapely import wkt

from changedet.evidence.process import prior_near
from changedet.evidence.traversal import EvidenceConfig, traversal_evidence
from changedet.evidence.vectors import vector_disagreement
from changedet.frames.logs import read_log
from changedet.frames.network import ModelFrameSource
from changedet.frames.snapshot import PriorSnapshot
from mapstore import tiles
from mapstore.store import MapStore

MIN_CELLS = 500  # = DecisionConfig.min_cells_observed: rows that could vote
PRIOR_MARGIN_M = 60.0  # log frames this far outside the prior are not read (InferConfig.region_margin_m)
QUANTILES = (0.5, 0.75, 0.9, 1.0)


def change_tiles(run: Path) -> dict[int, str]:
    """Tiles of every change record of the run -> its change type."""
    out: dict[int, str] = {}
    for f in glob.glob(str(run / "logs.gt" / "*" / "truth.json")):
        for c in json.loads(Path(f).read_text())["changes"]:
            for t in tiles.tiles_for_bbox(*wkt.loads(c["area_wkt"]).bounds).tolist():
                out[int(t)] = c["change_type"]
    return out


def measure(run: Path, n_logs: int, tolerances: list[float]) -> list[dict]:
    """Rows (log, tolerance, tile, changed, cells, prior_m, missing_m, new_m) over a seeded pick of the run's logs."""
    with MapStore.open(run / "bench.duckdb", read_only=True) as st:
        region = st.con.execute("SELECT name FROM regions").fetchone()[0]
        snap = PriorSnapshot.from_store(st, region, version=1, context=False)  # the prior before any patch
    changed = change_tiles(run)
    logs = sorted(glob.glob(str(run / "logs" / "*")))
    rng = np.random.default_rng(0)
    pick = logs if len(logs) <= n_logs else [logs[i] for i in sorted(rng.choice(len(logs), n_logs, replace=False))]
    source = ModelFrameSource(None)
    rows = []
    for path in pick:
        frames = source.frames(read_log(path, snap.bounds(PRIOR_MARGIN_M)), snap.index)  # the network once per log
        for tol in tolerances:
            cfg = EvidenceConfig(vec_match_tol_m=tol)
            ev = traversal_evidence(frames, cfg)
            vector_disagreement(ev, prior_near(snap.index, ev), ev.observations, cfg)
            for i, t in enumerate(ev.tile_ids):
                rows.append({"log": Path(path).name, "tol": tol, "tile": int(t), "changed": int(t) in changed,
                             "cells": int(ev.tile_cells_observed[i]), "prior_m": float(ev.vec("prior")[i]),
                             "missing_m": float(ev.vec("missing")[i]), "new_m": float(ev.vec("new")[i])})
        print(f"[vector tolerance] {Path(path).name}", flush=True)
    return rows


def summary(rows: list[dict], tolerances: list[float]) -> list[dict]:
    out = []
    for tol in tolerances:
        for changed in (True, False):
            sel = [r for r in rows if r["tol"] == tol and r["changed"] == changed and r["cells"] >= MIN_CELLS]
            if not sel:
                continue
            dis = np.array([r["missing_m"] + r["new_m"] for r in sel])
            seen = np.array([r["prior_m"] + r["new_m"] for r in sel])
            share = np.divide(dis, seen, out=np.zeros_like(dis), where=seen > 0)
            out.append({"tol_m": tol, "tiles": "changed" if changed else "unchanged", "rows": len(sel),
                        "disagreement_m_quantiles": [round(float(q), 1) for q in np.quantile(dis, QUANTILES)],
                        "share_quantiles": [round(float(q), 3) for q in np.quantile(share, QUANTILES)],
                        "rows_over_10m_and_share_0.1": int(((dis >= 10) & (share >= 0.1)).sum())})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, required=True, help="a store folder kept by bench_decision_calibration")
    ap.add_argument("--logs", type=int, default=18)
    ap.add_argument("--tolerances", default="0.5,0.75,1.0")
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args()
    tols = [float(t) for t in args.tolerances.split(",")]
    rows = measure(args.run, args.logs, tols)
    res = summary(rows, tols)
    print("\n| tolerance | tiles | rows | disagreement m (q50 / q75 / q90 / max) | share (q50 / q75 / q90 / max) "
          "| rows >= 10 m and >= 0.1 |\n| --- | --- | --- | --- | --- | --- |")
    for r in res:
        print(f"| {r['tol_m']} m | {r['tiles']} | {r['rows']} | {' / '.join(map(str, r['disagreement_m_quantiles']))} "
              f"| {' / '.join(map(str, r['share_quantiles']))} | {r['rows_over_10m_and_share_0.1']} |")
    if args.json_out:
        args.json_out.write_text(json.dumps({"run": str(args.run), "summary": res, "rows": rows}, indent=2))


if __name__ == "__main__":
    main()
