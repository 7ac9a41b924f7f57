"""A small hand-made store for the review-picture tests: a straight road through tiles (0, 0) and (1, 0).

Prior (region 'rev', AV2 Pittsburgh frame): boundaries b1 (y = 10) and b2 (y = 24), a divider d1
(y = 17) from x = -20 to 110, a short divider d2 (y = 13.5, x 5..45) and crossings c1 (x 20..24)
and c2 (x 70..74). The real world differs: d2 is painted over, b2 bulges out to y = 25 over
x 5..45, and a new divider runs at y = 20.5 over x 60..100. Four traversals are written straight
into the store with SQL (observations and cell evidence, the columns of sql/migrations/001, and the
"what is there" class sums of migration 011: the real world's elements),
and two patch rows in the stored form of `changedet.patches.lifecycle` (ops as Op.to_json dicts):
  P1 (tile (0, 0)): retire d2, replace b2 - needs_review, one reason carrying '<script>';
  P2 (tile (1, 0)): add the new divider - approved.
Run as a script to write the example pictures: `python tests/review_scenario.py docs/review`.
"""

from __future__ import annotations

import json
import sys
import tempfile
from datetime import datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
import shapely
from shapely.geometry import LineString, Polygon

from mapstore import tiles
from mapstore.crs import av2_city_region
from mapstore.elements import CLASS_NAMES, MapElement
from mapstore.importers import ImportResult
from mapstore.store import MapStore

REGION = "rev"
T00 = int(tiles.tile_id(0, 0))
T10 = int(tiles.tile_id(1, 0))
LOGS = [f"log{k}" for k in range(4)]
NOW = datetime(2024, 5, 1, 12, 0, 0)
EVIL_REASON = "<script>alert('x')</script> & \"quoted\" reason"

B1 = LineString([(-20, 10), (110, 10)])
B2 = LineString([(-20, 24), (110, 24)])
B2_NEW = LineString([(-20, 24), (0, 24), (5, 25), (45, 25), (50, 24), (110, 24)])
D1 = LineString([(-20, 17), (110, 17)])
D2 = LineString([(5, 13.5), (45, 13.5)])
C1 = Polygon([(20, 10.5), (24, 10.5), (24, 23.5), (20, 23.5)])
C2 = Polygon([(70, 10.5), (74, 10.5), (74, 23.5), (70, 23.5)])
D_NEW = LineString([(60, 20.5), (100, 20.5)])
VIEW = (-10.0, 100.0)  # x range the traversals drive


def prior_elements() -> list[MapElement]:
    return [MapElement("b1", 2, B1), MapElement("b2", 2, B2), MapElement("d1", 0, D1),
            MapElement("d2", 0, D2, {"mark_type": "DASHED_WHITE"}), MapElement("c1", 1, C1), MapElement("c2", 1, C2)]


def truth() -> list[tuple[int, object]]:
    return [(2, B1), (2, B2_NEW), (0, D1), (1, C1), (1, C2), (0, D_NEW)]


def _noisy(g, rng: np.random.Generator, sigma: float = 0.08):
    line = g.exterior if isinstance(g, Polygon) else g
    pts = shapely.get_coordinates(shapely.segmentize(line, 2.0))
    pts = pts + rng.normal(0.0, sigma, pts.shape)
    if isinstance(g, Polygon):
        pts[-1] = pts[0]
        return Polygon(pts)
    return LineString(pts)


def _observations(store: MapStore) -> None:
    rows = []
    view = shapely.box(VIEW[0], -100, VIEW[1], 100)
    for k, log in enumerate(LOGS):
        rng = np.random.default_rng(k)
        for j, (cls, g) in enumerate(truth()):
            og = _noisy(g if isinstance(g, Polygon) else g.intersection(view), rng)
            rp = og.representative_point()
            tid, _ = tiles.cell_of(rp.x, rp.y)
            rows.append((REGION, f"{log}-o{j}", log, cls, shapely.to_wkb(og), *og.bounds, 0.9, int(tid)))
    store.con.executemany("INSERT INTO observations VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)


def _cell_evidence(store: MapStore) -> None:
    """Every cell of the road band seen by all traversals: faint error noise, strong error on d2 and on the
    stretch of b2 that moved."""
    xs = np.arange(VIEW[0], VIEW[1], tiles.CELL_SIZE) + tiles.CELL_SIZE / 2  # (W,) cell centres
    ys = np.arange(8.0, 26.0, tiles.CELL_SIZE) + tiles.CELL_SIZE / 2  # (H,)
    gx, gy = np.meshgrid(xs, ys)  # (H, W)
    px, py = gx.ravel(), gy.ravel()  # (N,)
    pts = shapely.points(px, py)
    err = np.full(len(px), 0.03)
    err[shapely.distance(pts, D2) < 0.5] = 0.8
    old_b2_moved = shapely.intersection(B2, shapely.box(5, 0, 45, 100))
    err[shapely.distance(pts, old_b2_moved) < 0.5] = 0.6
    rel = np.where(err > 0.5, 0.05, 0.3)
    tid, cell = tiles.cell_of(px, py)
    n = len(LOGS)
    cls = _class_means(pts)  # (3, N) what is there: the real world's paint
    cells = pa.table({"tile_id": tid, "cell": cell.astype(np.int32), "sum_rel": rel * n, "sum_err": err * n,
                      "sum_empty": (1 - rel - err) * n, "sum_div": cls[0] * n, "sum_xw": cls[1] * n,
                      "sum_bnd": cls[2] * n})
    store.con.register("_cells", cells)  # one bulk insert (executemany of 8,000 rows takes a minute)
    store.con.execute("INSERT INTO cell_evidence (region, tile_id, cell, traversals, sum_rel, sum_err, sum_empty, "
                      "last_seen, class_traversals, sum_div, sum_xw, sum_bnd) "
                      "SELECT ?, tile_id, cell, ?, sum_rel, sum_err, sum_empty, ?, ?, sum_div, sum_xw, sum_bnd "
                      "FROM _cells", [REGION, n, NOW, n]).fetchall()
    store.con.unregister("_cells")


def _class_means(pts) -> np.ndarray:
    """(N,) shapely points -> (3, N) mean P(divider, ped_crossing, boundary): 0.85 on the true elements of a class
    (lines within 0.3 m, crossings inside), 0.05 elsewhere (the "what is there" layer, migration 011)."""
    out = np.full((3, len(pts)), 0.05)
    for cls, g in truth():
        on = shapely.contains(g, pts) if isinstance(g, Polygon) else shapely.distance(pts, g) < 0.3
        out[cls, on] = 0.85
    return out


def _op(kind: str, eid: str, cls: int, geom=None, old=None, evidence=None) -> dict:
    """One op in the stored JSON form (mapstore.versioning.Op.to_json)."""
    return {"op": kind, "element_id": eid, "cls": cls, "class": CLASS_NAMES[cls],
            "wkb": None if geom is None else shapely.to_wkb(geom, hex=True), "attrs": None if kind != "add" else {},
            "old_wkb": None if old is None else shapely.to_wkb(old, hex=True), "base_hash": None,
            "evidence": evidence or {}}


def _patches(store: MapStore) -> None:
    p1_ops = [_op("retire", "d2", 0, old=D2, evidence={"err_share": 0.94, "observed_share": 1.0, "traversals": 4}),
              _op("replace", "b2", 2, geom=B2_NEW, old=B2, evidence={"support": 4, "logs": LOGS,
                                                                     "displacement_m": 1.0, "spread_m": 0.12})]
    p2_ops = [_op("add", "P2-0", 0, geom=D_NEW, evidence={"support": 4, "logs": LOGS, "spread_m": 0.1,
                                                          "snapped_ends": 0})]
    prov = {"base_version": 1, "logs": LOGS, "observation_logs": LOGS, "support": 4}
    dropped = [_op("add", "P1-x", 0, geom=LineString([(30, 21), (33, 21)]), evidence={"support": 1}) |
               {"reasons": ["support 1 < 2 logs"]}]
    rows = [("P1", REGION, "needs_review", [T00], p1_ops, prov | {"tiles": [T00], "dropped_ops": dropped}, 0.71,
             ["replace b2: traversals disagree by 0.42 m > 0.4 m", EVIL_REASON]),
            ("P2", REGION, "approved", [T10], p2_ops, prov | {"tiles": [T10]}, 0.88, ["all rules passed"])]
    store.con.executemany(
        "INSERT INTO patches (patch_id, region, status, tiles, ops, provenance, confidence, reasons) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
        [(pid, reg, st, json.dumps(t), json.dumps(o), json.dumps(p), c, json.dumps(r))
         for pid, reg, st, t, o, p, c, r in rows])


def make_store(path) -> Path:
    """Write the scenario store at `path` and close it; returns the path."""
    with MapStore.open(path) as store:
        store.import_result(ImportResult(region=av2_city_region("PIT", REGION), elements=prior_elements(),
                                         source="review scenario"))
        _observations(store)
        _cell_evidence(store)
        _patches(store)
    return Path(path)


if __name__ == "__main__":
    from changedet.patches.review import render_review

    out = Path(sys.argv[1] if len(sys.argv) > 1 else "docs/review")
    with tempfile.TemporaryDirectory() as tmp:
        st = MapStore.open(make_store(Path(tmp) / "review.db"), read_only=True)
        try:
            print(render_review(st, REGION, None, out))
        finally:
            st.close()
