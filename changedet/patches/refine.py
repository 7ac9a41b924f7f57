"""A moved line put where the pooled PACE cells see its new paint.

The drives' fused line of a re-striped divider often follows the new paint only part of the way (the
network's points near the ego vehicle move to the new line, those farther out stay near the prior's), so
the spliced replace lands between the old and the new line. PACE marks the new paint erroneous (a true
line the prior lacks) in the cells it covers. `refine_to_paint` slides each point of the fused line along
its normal to the strongest such cell within `search_m` (of offsets as strong, the smallest; a point within
one cell of paint stays), counting only cells that neither the old line nor another prior element pass
through (the old line's cells read erroneous too: paint gone). The offsets are smoothed along the line; a
stretch with too little evidence keeps the fused geometry; where the shifted line folds (normals turned at a
zig-zag of the spliced line), the points behind the way so far are dropped, and if it still folds, the
fused geometry is kept.

In: the replace's new line (region metres), its old line, the other prior elements, the group's area and
the group's pooled cells (`PaintCells.load`). Out: the refined line and how much of it moved.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString
from shapely.geometry.base import BaseGeometry

from mapstore import tiles
from mapstore.store import MapStore


@dataclass(frozen=True)
class RefineConfig:
    spacing_m: float = 0.5  # one evidence cell between refined points
    search_m: float = 1.75  # = PatchConfig.match_tol_m: half a lane either side of the fused line
    step_m: float = 0.25  # half an evidence cell between the offsets tried
    exclude_m: float = 0.45  # = PatchConfig.new_place_margin_m: cells the old line or another prior element pass through
    min_traversals: int = 3  # = decide.min_traversals: a cell seen by fewer is no evidence
    min_err: float = 0.15  # = VetConfig.min_new_place_err: the least mean P(erroneous) that is paint
    tie_err: float = 0.05  # offsets within this of the strongest cell are as good: the smallest move wins
    min_move_m: float = 0.5  # one evidence cell: a point nearer than this to paint is where the cells put it
    window_m: float = 4.0  # offsets are the running median over this much of the line
    min_support_share: float = 0.5  # ... of which at least this share of the points found paint; else no move
    backtrack_m: float = 0.05  # = build.SPLICE_BACKTRACK_M: along-line jitter of a point that is not a fold


@dataclass
class PaintCells:
    """Mean P(erroneous) of the pooled cells of some tiles; NaN where fewer than `min_traversals` saw a cell."""

    err: dict[int, np.ndarray]  # tile_id -> (CELLS_IN_TILE,) float64

    @classmethod
    def load(cls, store: MapStore, region: str, tile_ids: list[int], cfg: RefineConfig) -> PaintCells:
        out: dict[int, np.ndarray] = {}
        marks = ", ".join("?" * len(tile_ids))
        rows = store.con.execute(
            f"SELECT tile_id, cell, traversals, sum_err, sum_rel + sum_err + sum_empty FROM cell_evidence "
            f"WHERE region = ? AND tile_id IN ({marks}) AND traversals >= ?",
            [region, *[int(t) for t in tile_ids], cfg.min_traversals]).fetchall()
        for t in tile_ids:
            out[int(t)] = np.full(tiles.CELLS_IN_TILE, np.nan)
        for tid, cell, _, err, tot in rows:
            if tot > 0:
                out[int(tid)][int(cell)] = err / tot
        return cls(out)

    def at(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) points -> (N,) mean P(erroneous) of their cells (NaN: unseen or outside the tiles)."""
        tid, cell = tiles.cell_of(xy[:, 0], xy[:, 1])
        out = np.full(len(xy), np.nan)
        for t in np.unique(tid):
            grid = self.err.get(int(t))
            if grid is not None:
                k = tid == t
                out[k] = grid[cell[k]]
        return out


def forward_only(pts: np.ndarray, along: LineString, backtrack_m: float) -> np.ndarray:
    """(P, 2) points of a line -> those not behind the way so far along the open line `along` (by more than
    backtrack_m of arc length: a hook or fold is dropped, along-line jitter is kept); all when < 2 would stay."""
    if len(pts) <= 2:
        return pts
    s = shapely.line_locate_point(along, shapely.points(pts))  # (P,) arc length along `along`
    ahead = s >= np.maximum.accumulate(s) - backtrack_m
    return pts[ahead] if ahead.sum() >= 2 else pts


def _normals(pts: np.ndarray) -> np.ndarray:
    """(P, 2) points along a line -> (P, 2) unit normals (left of the direction of travel)."""
    d = np.gradient(pts, axis=0)  # (P, 2)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return np.column_stack([-d[:, 1], d[:, 0]])


def _running_median(s: np.ndarray, v: np.ndarray, ok: np.ndarray, where: np.ndarray, window: float,
                    min_share: float) -> np.ndarray:
    """Per point of `where`: median of v over the points with ok within window/2 of arc length s; NaN where
    fewer than min_share of the points in the window are ok, and off `where`."""
    out = np.full(len(s), np.nan)
    for i in np.flatnonzero(where):
        w = np.abs(s - s[i]) <= window / 2
        if ok[w].sum() >= min_share * w.sum():
            out[i] = np.median(v[w & ok])
    return out


def refine_to_paint(new: LineString, old: BaseGeometry, others: BaseGeometry, area: BaseGeometry,
                    cells: PaintCells, cfg: RefineConfig = RefineConfig()) -> tuple[LineString, dict[str, Any]]:
    """The fused `new` line with its points inside `area` moved onto the new paint PACE sees (module doc).

    Returns the line (unchanged where nothing was found) and {"refined_share": share of its points inside the
    area that moved, "refined_median_m": their median move}."""
    length = new.length
    n = max(2, int(np.ceil(length / cfg.spacing_m)) + 1)
    s = np.linspace(0.0, length, n)  # (P,) arc length
    pts = shapely.get_coordinates(shapely.line_interpolate_point(new, s))  # (P, 2)
    inside = shapely.contains_xy(area, pts[:, 0], pts[:, 1])  # (P,)
    if not inside.any():
        return new, {"refined_share": 0.0, "refined_median_m": 0.0}
    offsets = np.arange(-cfg.search_m, cfg.search_m + cfg.step_m / 2, cfg.step_m)  # (K,)
    nrm = _normals(pts)
    flat = (pts[inside, None, :] + offsets[None, :, None] * nrm[inside, None, :]).reshape(-1, 2)  # (Q * K, 2)
    # a cell counts when its centre is farther than exclude_m from the old line and the other prior elements
    cx, cy = tiles.cell_center(*tiles.cell_of(flat[:, 0], flat[:, 1]))
    excl = shapely.union_all([old, others])
    far = (shapely.distance(shapely.points(np.column_stack([cx, cy])), excl) > cfg.exclude_m
           if not excl.is_empty else np.ones(len(flat), bool))
    err = np.full((len(pts), len(offsets)), np.nan)  # (P, K): NaN outside the area
    err[inside] = np.where(far, cells.at(flat), np.nan).reshape(-1, len(offsets))
    peak = np.where(np.isfinite(err).any(axis=1), np.nanmax(np.where(np.isfinite(err), err, -1.0), axis=1), 0.0)
    # of the offsets as strong as the peak (cells are 2 offsets wide), the one nearest the fused line
    near_peak = np.isfinite(err) & (err >= peak[:, None] - cfg.tie_err)
    best = np.argmin(np.where(near_peak, np.abs(offsets)[None, :], np.inf), axis=1)  # (P,)
    # a point already within one cell of paint stays: the cells cannot place a line more finely than that
    found = inside & (peak >= cfg.min_err)
    offset = np.where(np.abs(offsets[best]) >= cfg.min_move_m, offsets[best], 0.0)  # (P,)
    shift = _running_median(s, offset, found, inside, cfg.window_m, cfg.min_support_share)  # (P,) NaN: no evidence
    ok = np.isfinite(shift)
    if not (ok & (shift != 0)).any():
        return new, {"refined_share": 0.0, "refined_median_m": 0.0}
    # between stretches with evidence the shift is interpolated; past the first and last it tapers to 0 over a
    # window, so the refined stretch joins the fused line without a step
    a, b = s[ok][0], s[ok][-1]
    full = np.interp(s, np.concatenate([[a - cfg.window_m], s[ok], [b + cfg.window_m]]),
                     np.concatenate([[0.0], shift[ok], [0.0]]))
    full[~inside] = 0.0
    refined = pts[inside] + full[inside, None] * nrm[inside]  # (Q, 2)
    # outside the area the line keeps its own course (the prior's, spliced): its vertices there, and the points where
    # it crosses the area's edge, merged in by arc length (without the crossings, the chord from the last refined
    # point to the next vertex outside, on a long prior segment tens of metres away, moved tiles no patch covers)
    verts = shapely.get_coordinates(new)
    keep = ~shapely.contains_xy(area, verts[:, 0], verts[:, 1])
    edge = shapely.get_coordinates(new.intersection(area.boundary))  # (E, 2) on the line, at the area's edge
    out = np.concatenate([verts[keep], edge])
    at = np.concatenate([shapely.line_locate_point(new, shapely.points(out)), s[inside]])
    xy = np.concatenate([out, refined])[np.argsort(at, kind="stable")]
    line = LineString(xy)
    if new.is_simple and not line.is_simple and not old.is_ring:
        # a shift where the spliced line zig-zags (a fused piece ending beside the prior's stretch) turns its
        # normals and folds the line: the points left behind the way so far along the old line are dropped
        line = LineString(forward_only(xy, old, cfg.backtrack_m))
    if new.is_simple and not line.is_simple:  # still folded (a sharp bend): keep the fused line
        return new, {"refined_share": 0.0, "refined_median_m": 0.0}
    moved = inside & (np.abs(full) > 0)
    return line, {"refined_share": round(float(moved.sum() / inside.sum()), 3),
                  "refined_median_m": round(float(np.median(np.abs(full[moved]))), 3)}
