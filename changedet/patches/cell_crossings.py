"""Crossings the drives saw painted where the prior has nothing, found in the pooled PACE cell evidence.

PriorMaskMap's vectors never draw a crossing the prior lacks (its queries are anchored on the prior; on the
validation maps 0 inserted crossings were added in 36 runs), but its PACE grid marks the new paint erroneous:
over the traversals of a changed tile, cells of a painted crossing away from every prior element read a mean
P(erroneous) of 0.35 and more in fragments of ~2 x 2 m along its stripes. Here those cells are grouped into
crossings and each group's rotated rectangle becomes an `add` (changedet.patches.build).

In:  the group's tiles, the prior elements near them, `cell_evidence` (per cell: traversals, sums of the
     per-traversal mean probabilities; changedet.evidence.ingest).
Out: `PaintedCrossing`s, region frame, one per group of erroneous cells that
     * lie > `prior_margin_m` from every prior element (and outside prior crossings): cells near a prior line are
       that line's evidence (a moved or deleted line), not new paint;
     * were seen by >= `min_traversals` traversals, with mean P(err) >= `err_level` and >= `err_dominance` x mean
       P(rel) (the evidence's erroneous-cell rule);
     * join when <= `gap_cells` cells apart (a crossing's stripe fragments), number >= `min_cells`, and span a
       rotated rectangle >= `min_width_m` wide: a re-striped line's new cells form a strip <= 1.7 m wide.
The thresholds were chosen on training towns (docs/results.md "Nightly recipe (issue 15)").
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import shapely
from scipy import ndimage
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry

from mapstore import tiles
from mapstore.elements import BOUNDARY, PED_CROSSING, MapElement


@dataclass(frozen=True)
class CellCrossingConfig:
    err_level: float = 0.35  # pooled mean P(err) of a cell: a new crossing's stripe cells read 0.35-0.6, its
    #                          interior ~0.2 (training towns, 6 + 6 inserted crossings)
    err_dominance: float = 2.0  # ... and >= 2 x its mean P(rel) (EvidenceConfig.err_dominance)
    min_traversals: int = 3  # = decide.min_traversals: cells fewer traversals saw are not evidence
    prior_margin_m: float = 0.75  # = PatchConfig.exclusive_margin_m: cells this near a prior element are its own
    gap_cells: int = 4  # fragments <= 2 m apart are one crossing (its stripes are ~0.5 m apart, fragments 1-2 m)
    min_cells: int = 20  # >= 5 m^2 of erroneous cells (training towns: new crossings give 23-90, noise none)
    min_width_m: float = 3.0  # the cells' smaller extent (along or across the road): crossings 4.9-6.4 m on the
    #                           training towns, the new place of a re-striped line 0.8-1.7 m
    max_along_m: float = 9.0  # ... and its extent along the road at most this: crossings' cells span 5.8-6.5 m
    #                           along it on the training towns, the new places of re-striped lines 20 m and more
    #                           (several lines moved side by side merge into one group as wide as a crossing)
    road_search_m: float = 15.0  # the rectangle's sides follow the nearest prior line within this (the road)
    kerb_reach_m: float = 1.5  # ... and its ends across the road reach a kerb this far past its cells (the cells
    #                            within prior_margin_m of the kerb, and its blurred last stripe, are left out)
    along_blur_m: float = 1.0  # PACE's erroneous cells reach this far past the paint along the road (training
    #                            towns: the cells span 5.8-6.5 m for crossings 4-4.5 m wide); taken off each side

    def __post_init__(self) -> None:
        if not 0.0 < self.err_level < 1.0:
            raise ValueError(f"CellCrossingConfig.err_level must be in (0, 1), got {self.err_level}")
        if self.min_traversals < 1 or self.min_cells < 1 or self.gap_cells < 0:
            raise ValueError("CellCrossingConfig: min_traversals and min_cells must be >= 1, gap_cells >= 0")


@dataclass(frozen=True)
class PaintedCrossing:
    geom: Polygon  # the rectangle along the road, kerb to kerb, around the group's cells (region frame)
    cells: int  # erroneous cells in the group
    traversals: int  # median traversals over those cells
    err_mean: float  # mean pooled P(err) over them


def _erroneous_cells(store, region: str, tile_ids: list[int], cfg: CellCrossingConfig) -> tuple[np.ndarray, ...]:
    """(x (N,), y (N,), traversals (N,), err (N,)) of the tiles' cells that read erroneous (module docstring)."""
    store.con.register("_cc_tiles", pa.table({"tile_id": np.asarray(tile_ids, dtype=np.int64)}))
    try:
        rows = store.con.execute(
            "SELECT c.tile_id, c.cell, c.traversals, c.sum_err / c.traversals AS err, c.sum_rel / c.traversals AS rel "
            "FROM cell_evidence c JOIN _cc_tiles t ON c.tile_id = t.tile_id "
            "WHERE c.region = ? AND c.traversals >= ?", [region, cfg.min_traversals]).fetchnumpy()
    finally:
        store.con.unregister("_cc_tiles")
    tid, cell, trav, err, rel = (np.asarray(rows[k]) for k in ("tile_id", "cell", "traversals", "err", "rel"))
    keep = (err >= cfg.err_level) & (err >= cfg.err_dominance * rel)
    x, y = tiles.cell_center(tid[keep].astype(np.int64), cell[keep].astype(np.int64))
    return np.asarray(x), np.asarray(y), trav[keep].astype(np.int64), err[keep].astype(np.float64)


def _road_direction(centre: Point, lines: list[BaseGeometry], cfg: CellCrossingConfig) -> np.ndarray | None:
    """(2,) unit vector along the prior line nearest to `centre` (within `road_search_m`), or None."""
    near = [g for g in lines if g.distance(centre) <= cfg.road_search_m]
    if not near:
        return None
    line = min(near, key=lambda g: g.distance(centre))
    s = line.project(centre)
    a, b = line.interpolate(max(s - 1.0, 0.0)), line.interpolate(min(s + 1.0, line.length))
    d = np.array([b.x - a.x, b.y - a.y])
    n = np.hypot(*d)
    return d / n if n > 0 else None


def _to_kerb(centre: np.ndarray, direction: np.ndarray, end: float, kerbs: BaseGeometry | None,
             cfg: CellCrossingConfig) -> float | None:
    """`end` (metres from `centre` along `direction`) moved out to the first kerb within `kerb_reach_m` past it
    (a crossing spans the road, and its cells within `prior_margin_m` of the kerb were left out as the kerb's);
    None when no kerb is that near."""
    if kerbs is None or kerbs.is_empty:
        return None
    ray = LineString([centre, centre + direction * (end + cfg.kerb_reach_m)])
    hit = ray.intersection(kerbs)
    if hit.is_empty:
        return None
    d = float(shapely.distance(shapely.points(shapely.get_coordinates(hit)), Point(centre)).min())
    return max(end, d)


def _kerb_to_kerb(x: np.ndarray, y: np.ndarray, along: np.ndarray, kerbs: BaseGeometry | None,
                  cfg: CellCrossingConfig) -> tuple[Polygon, float, float] | None:
    """The rectangle around the cells centred at (x, y) (each a 0.5 m square), its sides along and across the
    road direction `along` (2,), from kerb to kerb across the road and `along_blur_m` inside the cells along it;
    with the cells' smaller extent (m, along or across the road) and their extent along the road (m), before
    that. None when either end across the road meets no kerb: a crossing runs from kerb to kerb (every
    inserted crossing of the training towns does; a group of noisy cells at an AV2 junction reaches none)."""
    half = tiles.CELL_SIZE / 2
    across = np.array([-along[1], along[0]])
    xy = np.column_stack([x, y])  # (N, 2)
    u, v = xy @ along, xy @ across  # (N,) each
    u0, u1 = u.min() - half, u.max() + half
    width, length = float(min(u1 - u0, v.max() - v.min() + 2 * half)), float(u1 - u0)
    mid = 0.5 * (u0 + u1) * along + 0.5 * (v.min() + v.max()) * across  # (2,) the cells' box centre
    vm = float(mid @ across)
    up = _to_kerb(mid, across, v.max() + half - vm, kerbs, cfg)
    down = _to_kerb(mid, -across, vm - (v.min() - half), kerbs, cfg)
    if up is None or down is None:
        return None
    blur = min(cfg.along_blur_m, max(0.0, (u1 - u0 - cfg.min_width_m) / 2))  # never below min_width_m
    u0, u1, v0, v1 = u0 + blur, u1 - blur, vm - down, vm + up
    corners = [u0 * along + v0 * across, u1 * along + v0 * across, u1 * along + v1 * across, u0 * along + v1 * across]
    return Polygon(corners), width, length


def painted_crossings(store, region: str, tile_ids: list[int], prior: Sequence[MapElement],
                      cfg: CellCrossingConfig = CellCrossingConfig()) -> list[PaintedCrossing]:
    """Crossings painted where the prior has nothing, in the tiles `tile_ids` (module docstring).

    prior: the live prior elements near the tiles (region frame)."""
    x, y, trav, err = _erroneous_cells(store, region, tile_ids, cfg)
    lines = [e.geom for e in prior if e.cls != PED_CROSSING]
    kerbs = shapely.union_all([e.geom for e in prior if e.cls == BOUNDARY]) if prior else None
    if len(x) and prior:
        union = shapely.union_all([e.geom for e in prior])
        far = shapely.distance(shapely.points(np.column_stack([x, y])), union) > cfg.prior_margin_m  # 0 inside
        x, y, trav, err = x[far], y[far], trav[far], err[far]
    if len(x) < cfg.min_cells:
        return []
    ix = np.floor(x / tiles.CELL_SIZE).astype(np.int64)
    iy = np.floor(y / tiles.CELL_SIZE).astype(np.int64)
    ix, iy = ix - ix.min(), iy - iy.min()
    grid = np.zeros((ix.max() + 1, iy.max() + 1), dtype=bool)  # (W, H) the cells' bounding box
    grid[ix, iy] = True
    joined = ndimage.binary_dilation(grid, iterations=cfg.gap_cells) if cfg.gap_cells else grid
    label, n = ndimage.label(joined, structure=np.ones((3, 3)))
    cell_label = label[ix, iy]  # (N,) the group of each erroneous cell
    out = []
    for k in range(1, n + 1):
        m = cell_label == k
        if m.sum() < cfg.min_cells:
            continue
        along = _road_direction(Point(x[m].mean(), y[m].mean()), lines, cfg)
        box = None if along is None else _kerb_to_kerb(x[m], y[m], along, kerbs, cfg)
        if box is None:
            continue  # no road to cross, or no kerb at an end
        rect, width, length = box
        if width < cfg.min_width_m or length > cfg.max_along_m:
            continue
        out.append(PaintedCrossing(rect, int(m.sum()), int(np.median(trav[m])), float(err[m].mean())))
    return out
