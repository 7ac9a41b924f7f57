"""Benchmark (diagnostic): what the pooled PACE cells say on a deleted divider stretch and on the dividers that stay.

A divider deleted over a stretch (`delete_divider`, a world change) is found by no tile vote today: each
cell's mean P(erroneous) stays near its mean P(reliable), so the erroneous class never dominates, and the
drives' vectors still draw the line. This reads a change run kept with `--keep` (a TRAINING town: the
validation maps choose nothing) and prints, over the cells that >= `min_traversals` traversals saw, the
pooled mean P(erroneous) / P(reliable) at points every 0.5 m along the prior's dividers, split into the
deleted stretches (points of a removed prior divider farther than `stretch_m` from every true element) and
the dividers that stay. A pooled-cell rule for dividers would need the two to separate.

    .venv/bin/changedet bench changes --map osm:../shared/data/osm/krems.osm.gz --changes 6 --traversals 3 \\
        --seed 3 --frames model --mix delete_divider=1 --keep data/dd/krems
    .venv/bin/python -m bench.bench_deleted_dividers data/dd/krems [more kept runs]
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import shapely

from mapstore import tiles
from mapstore.elements import DIVIDER
from mapstore.store import MapStore


@dataclass(frozen=True)
class Config:
    spacing_m: float = 0.5  # one evidence cell between the points read along each divider
    stretch_m: float = 0.75  # a removed divider's point this far from every true element lies on the deleted stretch
    min_traversals: int = 3  # = decide.min_traversals: cells seen by fewer are no evidence


def _truth(run: Path) -> tuple[set[str], shapely.Geometry]:
    """(prior element ids the changes removed, union of the true world's geometry) of a kept run."""
    feats = json.loads((run / "logs.gt" / "changes.geojson").read_text())["features"]
    removed = {e for f in feats for e in f["properties"]["removed"]}
    rows = pq.read_table(run / "logs.gt" / "true_elements.parquet", columns=["wkb"]).to_pylist()
    return removed, shapely.union_all([shapely.from_wkb(r["wkb"]) for r in rows])


def divider_cells(run: Path, cfg: Config = Config()) -> dict[str, np.ndarray]:
    """{"deleted": (N, 3), "kept": (M, 3)} pooled (mean P(erroneous), mean P(reliable), mean P(divider)) at
    divider points; P(divider) is the "what is there" layer (sum_div / class_traversals; NaN where no
    traversal gave class probabilities)."""
    removed, true = _truth(run)
    store = MapStore.open(run / "bench.duckdb", read_only=True)
    try:
        region = store.regions()[0].name
        rows = store.con.execute(
            "SELECT tile_id, cell, sum_err / (sum_rel + sum_err + sum_empty), sum_rel / (sum_rel + sum_err + sum_empty), "
            "CASE WHEN class_traversals > 0 THEN sum_div / class_traversals END "
            "FROM cell_evidence WHERE region = ? AND traversals >= ?", [region, cfg.min_traversals]).fetchall()
        prior = store.elements(region, version=1, classes=[DIVIDER])
    finally:
        store.close()
    cells = {(int(t), int(c)): (e, r, np.nan if d is None else d) for t, c, e, r, d in rows}
    out: dict[str, list] = {"deleted": [], "kept": []}
    for el in prior:
        n = max(2, int(el.geom.length / cfg.spacing_m))
        pts = shapely.get_coordinates(el.geom.interpolate(np.linspace(0.0, el.geom.length, n)))  # (n, 2)
        off = shapely.distance(shapely.points(pts), true) > cfg.stretch_m  # (n,)
        tid, cell = tiles.cell_of(pts[:, 0], pts[:, 1])
        for t, c, far in zip(np.atleast_1d(tid), np.atleast_1d(cell), off):
            v = cells.get((int(t), int(c)))
            if v is not None:
                out["deleted" if (el.id in removed and far) else "kept"].append(v)
    return {k: np.asarray(v, dtype=np.float64).reshape(-1, 3) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="folders kept by `changedet bench changes --keep`")
    args = ap.parse_args()
    print("| run | divider points | cells | P(err) q50 / q90 | P(rel) q50 | P(err) >= 2 P(rel) | P(divider) q10 / q50 / q90 |\n"
          "| --- | --- | ---: | --- | --- | ---: | --- |")
    for run in args.runs:
        for kind, v in divider_cells(run).items():
            if len(v) == 0:
                print(f"| {run.name} | {kind} | 0 | - | - | - | - |")
                continue
            print(f"| {run.name} | {kind} | {len(v)} | {np.median(v[:, 0]):.2f} / {np.quantile(v[:, 0], 0.9):.2f} | "
                  f"{np.median(v[:, 1]):.2f} | {np.mean(v[:, 0] >= 2 * v[:, 1]):.2f} | {_quantiles(v[:, 2])} |")


def _quantiles(x: np.ndarray) -> str:
    x = x[np.isfinite(x)]
    return " / ".join(f"{q:.2f}" for q in np.quantile(x, (0.1, 0.5, 0.9))) if len(x) else "-"


if __name__ == "__main__":
    main()
