"""A hand-made test world for the evidence / decision tests: a straight two-lane road along +x
(two dividers, two boundaries) with one pedestrian crossing, and oracle traversals along it."""

from __future__ import annotations

import numpy as np
from shapely.geometry import LineString, Polygon

from changedet.frames.oracle import OracleConfig, OracleFrameSource
from mapstore.elements import MapElement
from mapstore.window import WindowIndex

ROAD_X = (-50.0, 400.0)
CROSSWALK = Polygon([(120.0, -5.0), (124.0, -5.0), (124.0, 5.0), (120.0, 5.0)])  # 4 m x 10 m


def road_elements(crosswalk: bool = True) -> list[MapElement]:
    x0, x1 = ROAD_X
    els = [MapElement("d_left", 0, LineString([(x0, 1.75), (x1, 1.75)])),
           MapElement("d_right", 0, LineString([(x0, -1.75), (x1, -1.75)])),
           MapElement("b_left", 2, LineString([(x0, 5.25), (x1, 5.25)])),
           MapElement("b_right", 2, LineString([(x0, -5.25), (x1, -5.25)]))]
    if crosswalk:
        els.append(MapElement("xwalk", 1, CROSSWALK))
    return els


def poses_along(x_start: float = 60.0, x_end: float = 190.0, step: float = 1.5, y: float = 0.3,
                yaw: float = 0.0) -> list[tuple[float, float, float]]:
    return [(float(x), y, yaw) for x in np.arange(x_start, x_end, step)]


def oracle_traversal(true_els, prior_els, seed: int, config: OracleConfig | None = None, poses=None):
    src = OracleFrameSource(config or OracleConfig(), seed=seed)
    return src.traversal(poses or poses_along(), WindowIndex(true_els), WindowIndex(prior_els))


def store_at_migration(path, version: int):
    """An open DuckDB connection to a new store file at `path` made by the migrations up to `version` only (a
    store an older release wrote), holding the region 'road'; the caller adds rows and closes it."""
    import duckdb

    import sql as sql_files
    from mapstore.crs import tmerc_region

    con = duckdb.connect(str(path))
    for m in sql_files.migrations():
        if m.version <= version:
            con.execute(m.sql)
            con.execute("INSERT INTO schema_migrations (version) VALUES (?)", [m.version])
    con.execute("INSERT INTO regions VALUES ('road', 'tmerc', ?, 0, 0)", [tmerc_region("road", 24.94, 60.17).crs])
    return con
