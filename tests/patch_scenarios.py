"""Small hand-made change scenarios for the patch tests: a straight road through tile (0, 0).

The prior: boundaries at y = 10 and y = 24, a divider at y = 17 (x from -50 to 150, so they run
through three tiles), and a crosswalk at x 20..24 in tile (0, 0). Traversals are written straight
into the store (observations, cell evidence, tile summaries, tile state): no network, no evidence
code, so the patch stages are tested alone.
"""

from __future__ import annotations

from datetime import datetime, timedelta

import numpy as np
import pyarrow as pa
import shapely
from shapely.geometry import LineString, Polygon

from changedet.decide import sync_changed_tiles
from changedet.patches.build import _cells_of
from mapstore import tiles
from mapstore.crs import av2_city_region
from mapstore.elements import MapElement
from mapstore.importers import ImportResult
from mapstore.store import MapStore

REGION = "pit"
TILE = int(tiles.tile_id(0, 0))
NOW = datetime(2024, 5, 1, 12, 0, 0)

B1 = LineString([(-50, 10), (150, 10)])
B2 = LineString([(-50, 24), (150, 24)])
D1 = LineString([(-50, 17), (150, 17)])
C1 = Polygon([(20, 10.5), (24, 10.5), (24, 23.5), (20, 23.5)])
NEW_DIVIDER = LineString([(3, 10.5), (25, 13.5), (47, 10.5)])  # a lane bulge starting and ending at b1


def prior_elements() -> list[MapElement]:
    return [MapElement("b1", 2, B1, {"kind": "curb"}), MapElement("b2", 2, B2, {"kind": "curb"}),
            MapElement("d1", 0, D1, {"mark_type": "DASHED_WHITE"}), MapElement("c1", 1, C1, {})]


def make_store(path) -> MapStore:
    store = MapStore.open(path)
    store.import_result(ImportResult(region=av2_city_region("PIT", REGION), elements=prior_elements(),
                                     source="scenario"))
    return store


def noisy(g, rng: np.random.Generator, sigma: float = 0.05):
    """The geometry with every vertex moved by N(0, sigma) metres (densified first)."""
    line = g.exterior if isinstance(g, Polygon) else g
    pts = shapely.get_coordinates(shapely.segmentize(line, 2.0))
    pts = pts + rng.normal(0.0, sigma, pts.shape)
    if isinstance(g, Polygon):
        pts[-1] = pts[0]
        return Polygon(pts)
    return LineString(pts)


def clip_view(g, xmin: float = -10.0, xmax: float = 60.0):
    """What a traversal along the road sees of a geometry (x in [xmin, xmax])."""
    if isinstance(g, Polygon):
        return g
    return g.intersection(shapely.box(xmin, -100, xmax, 100))


def add_traversal(store: MapStore, log_id: str, world: list[tuple[int, object]], seed: int,
                  when: datetime = NOW) -> None:
    """Observations of one traversal: every (cls, geom) of `world`, noisy and clipped to its view."""
    rng = np.random.default_rng(seed)
    rows = []
    for k, (cls, g) in enumerate(world):
        og = noisy(clip_view(g), rng)
        rp = og.representative_point()
        tid, _ = tiles.cell_of(rp.x, rp.y)
        rows.append((REGION, f"{log_id}-o{k}", log_id, cls, shapely.to_wkb(og), *og.bounds, 0.9, int(tid)))
    store.con.executemany("INSERT INTO observations VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)", rows)
    store.con.execute("INSERT INTO tile_traversals (region, tile_id, log_id, cells_observed, prior_occupied, err_mass, rel_mass, observed_at) VALUES (?, ?, ?, 4000, 600, ?, ?, ?)",
                      [REGION, TILE, log_id, 40.0, 400.0, when]).fetchall()


def write_cells(store: MapStore, geom, traversals: int, rel: float, err: float, when: datetime = NOW) -> None:
    """Cell evidence on a geometry's cells: each of `traversals` saw mean P(rel) = rel, P(err) = err."""
    tid, cell = _cells_of(geom, tiles.CELL_SIZE / 2)
    tab = pa.table({"tile_id": tid, "cell": cell.astype(np.int32)})
    store.con.register("_cells", tab)
    try:
        store.con.execute(
            "INSERT INTO cell_evidence (region, tile_id, cell, traversals, sum_rel, sum_err, sum_empty, last_seen) "
            "SELECT ?, tile_id, cell, ?, ?, ?, ?, ? FROM _cells "
            "ON CONFLICT (region, tile_id, cell) DO UPDATE SET traversals = excluded.traversals, "
            "sum_rel = excluded.sum_rel, sum_err = excluded.sum_err, sum_empty = excluded.sum_empty",
            [REGION, traversals, traversals * rel, traversals * err, traversals * (1 - rel - err), when]).fetchall()
    finally:
        store.con.unregister("_cells")


def set_tile(store: MapStore, tile: int = TILE, state: str = "changed", posterior: float = 0.97,
             support: int = 3, when: datetime = NOW) -> None:
    with store.transaction():  # a writer of tile_state keeps changed_tile_state in sync (changedet.decide)
        store.con.execute("INSERT OR REPLACE INTO tile_state VALUES (?, ?, ?, ?, ?, ?, ?)",
                          [REGION, tile, state, posterior, support, when, when]).fetchall()
        sync_changed_tiles(store, REGION)


def road_world(with_crosswalk: bool = True) -> list[tuple[int, object]]:
    w = [(2, B1), (2, B2), (0, D1)]
    return w + ([(1, C1)] if with_crosswalk else [])


def crosswalk_deleted(store: MapStore, n_logs: int = 3) -> None:
    """The crosswalk is gone: n_logs traversals see the road without it; its cells read erroneous."""
    for i in range(n_logs):
        add_traversal(store, f"log{i}", road_world(with_crosswalk=False), seed=i, when=NOW - timedelta(hours=i))
    for g in (B1, B2, D1):
        write_cells(store, g.intersection(shapely.box(0, 0, 50, 50)), n_logs, rel=0.9, err=0.05)
    write_cells(store, C1, n_logs, rel=0.05, err=0.9)
    set_tile(store, support=n_logs)


def lane_added(store: MapStore, n_logs: int = 3) -> None:
    """A new divider appeared: n_logs traversals see it beside the unchanged road."""
    for i in range(n_logs):
        add_traversal(store, f"log{i}", road_world() + [(0, NEW_DIVIDER)], seed=10 + i,
                      when=NOW - timedelta(hours=i))
    for g in (B1, B2, D1, C1):
        write_cells(store, g.intersection(shapely.box(0, 0, 50, 50)), n_logs, rel=0.9, err=0.05)
    set_tile(store, support=n_logs)


def shifted_d1(by: float = 1.0) -> LineString:
    """d1 re-striped: moved `by` metres to the left between x = 15 and 35, with 10 m tapers."""
    x = np.linspace(-50, 150, 401)
    ramp = np.clip(np.minimum((x - 5) / 10, (45 - x) / 10), 0, 1)
    return LineString(np.column_stack([x, 17 + by * ramp]))


def d1_drawn(store: MapStore, drawn, paint, paint_err: float, d1_rel: float, d1_err: float, seed: int,
             n_logs: int = 3) -> None:
    """The drives draw d1 as `drawn` beside the unchanged road and crossing; PACE's cells read `paint_err`
    erroneous along `paint` (where paint is that the prior lacks) and d1_rel / d1_err on d1's old cells; the
    tile is `changed`."""
    for i in range(n_logs):
        add_traversal(store, f"log{i}", [(2, B1), (2, B2), (0, drawn), (1, C1)], seed=seed + i,
                      when=NOW - timedelta(hours=i))
    box = shapely.box(0, 0, 50, 50)
    write_cells(store, paint.intersection(box), n_logs, rel=0.05, err=paint_err)
    write_cells(store, D1.intersection(box), n_logs, rel=d1_rel, err=d1_err)
    set_tile(store, support=n_logs)


def divider_moved(store: MapStore, n_logs: int = 3, new_paint_err: float = 0.4) -> None:
    """d1 re-striped (`shifted_d1`): the traversals draw it there, its old cells read half erroneous, and the
    new paint reads `new_paint_err` erroneous (a true line the prior lacks)."""
    d1_drawn(store, shifted_d1(), shifted_d1(), new_paint_err, 0.4, 0.5, seed=20, n_logs=n_logs)


def write_element_views(store: MapStore, element_id: str, logs: dict[str, float], seen_m: float,
                        tile: int = TILE) -> None:
    """Vector evidence of a prior element: each log saw `seen_m` of it well and found no vector for logs[log] metres."""
    store.con.executemany("INSERT INTO element_traversals (region, tile_id, element_id, log_id, seen_m, missing_m) "
                          "VALUES (?, ?, ?, ?, ?, ?)",
                          [(REGION, tile, element_id, lid, seen_m, miss) for lid, miss in logs.items()])


def add_votes(store, tile: int, logs: list[str], err: float, when) -> None:
    """Per-(tile, log) summaries: err 40 of 440 occupied votes "changed" (DecisionConfig), err 0.5 does not."""
    for k, log in enumerate(logs):
        store.con.execute("INSERT INTO tile_traversals (region, tile_id, log_id, cells_observed, prior_occupied, err_mass, rel_mass, observed_at) VALUES (?, ?, ?, 4000, 600, ?, 400.0, ?)",
                          [REGION, tile, log, err, when + timedelta(minutes=k)]).fetchall()
