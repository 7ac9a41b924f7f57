"""Where a patch's operations move the map: the tiles whose prior an applied patch changed.

A patch is built for one connected group of `changed` tiles, but its operations reach beyond them: a
replaced divider is re-drawn along its whole length, and its changed stretch often runs a few metres into
a neighbouring tile that the drives had not yet flagged (the tile holds little of the change, so its
erroneous share stays under the vote floor). The evidence gathered there was judged against the old
geometry, so it is stale once the patch lands, and the tile's prior did change in the new version: a user
querying `changed_tiles` expects it listed. `moved_tiles` is that set; `changedet.patches.lifecycle`
resets it together with the group's tiles, and the change benchmark counts false updates with it.

Rule: points sampled along each op's geometry; an add's or a retire's points all move the map, a
replace's points move it where the new (old) geometry lies more than `tol_m` from the old (new) one; a
tile is moved when >= `min_len_m` of moved geometry lies in it (so a line end touching a tile edge does
not move the tile beyond it).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from mapstore import tiles
from mapstore.versioning import Op


@dataclass(frozen=True)
class MovedConfig:
    tol_m: float = 0.25  # a map point moved by less (half a 0.5 m evidence cell) leaves the tile's prior as it was
    min_len_m: float = 0.5  # a tile needs this much moved geometry (one evidence cell) to count as changed
    spacing_m: float = 0.1  # point spacing along the geometry (a fifth of min_len_m)


def lines_of(g: BaseGeometry) -> list[BaseGeometry]:
    """Line parts of a geometry (a polygon's exterior, the parts of a multi-geometry)."""
    out = []
    for p in shapely.get_parts(g):
        if p.is_empty:
            continue
        if p.geom_type == "Polygon":
            out.append(p.exterior)
        elif p.geom_type in ("LineString", "LinearRing"):
            out.append(p)
    return out


def sample_points(g: BaseGeometry, spacing: float) -> np.ndarray:
    """(N, 2) points every `spacing` metres along a geometry's lines (outlines for polygons), ends kept."""
    pts = []
    for line in lines_of(g):
        n = max(2, int(np.ceil(line.length / spacing)) + 1)
        pts.append(shapely.get_coordinates(line.interpolate(np.linspace(0.0, line.length, n))))
    return np.concatenate(pts) if pts else np.zeros((0, 2))


def far_points(g: BaseGeometry, other: BaseGeometry, spacing_m: float, tol_m: float) -> np.ndarray:
    """Points sampled along g every spacing_m that lie more than tol_m from other's lines -> (K, 2)."""
    pts = sample_points(g, spacing_m)
    if not len(pts):
        return np.zeros((0, 2))
    return pts[shapely.distance(shapely.points(pts), shapely.union_all(lines_of(other))) > tol_m]


def moved_points(ops: Iterable[Op], config: MovedConfig = MovedConfig()) -> np.ndarray:
    """(N, 2) region-frame points where the ops move the map (see the module docstring)."""
    moved: list[np.ndarray] = []
    for op in ops:
        if op.kind == "add":
            moved.append(sample_points(op.geom, config.spacing_m))
        elif op.kind == "retire":
            moved.append(sample_points(op.old_geom, config.spacing_m))
        else:
            for a, b in ((op.geom, op.old_geom), (op.old_geom, op.geom)):
                moved.append(far_points(a, b, config.spacing_m, config.tol_m))
    return np.concatenate(moved) if moved else np.zeros((0, 2))


def moved_tiles(ops: Iterable[Op], config: MovedConfig = MovedConfig()) -> set[int]:
    """Tile ids where the ops move >= `config.min_len_m` of map geometry."""
    pts = moved_points(ops, config)
    if len(pts) == 0:
        return set()
    tx, ty = tiles.tile_of(pts[:, 0], pts[:, 1])
    ids, counts = np.unique(np.asarray(tiles.tile_id(tx, ty), dtype=np.int64).reshape(-1), return_counts=True)
    return {int(t) for t in ids[counts * config.spacing_m >= config.min_len_m]}
