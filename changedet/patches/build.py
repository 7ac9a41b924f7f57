"""Candidate map patches: fused observations of many traversals diffed against the prior.

`build_patches(store, region, cfg)`:
  1. groups the region's `changed` tiles into connected groups (8-connectivity on tile ids);
  2. per group, fuses the observations of all traversals inside the group's area
     (`changedet.patches.fuse`: support = distinct drive logs);
  3. matches every fused element to the live prior elements of its class in the group by
     geometry, never by id: a fused line is first cut into the runs that follow one prior line each
     (`split_along_prior`: a chain of prior segments, a kerb and its corner), then each piece goes to
     the prior line its points lie nearest to (median distance within `match_tol_m`; several pieces
     may fall on one long prior line), a crossing to the prior crossing whose centroid is within
     `crossing_match_tol_m`;
  4. derives operations:
       * replace - a matched prior element whose geometry, with the fused pieces spliced in
         (`_splice`), moves by more than `replace_tol_m` (90th percentile of the symmetric point
         distances inside the group, `group_displacement`: a re-striped stretch of a 400 m OSM way is
         not averaged away over the rest of the way); the prior outside the group is kept, so the new
         geometry meets the unchanged prior at the group's edge; old and new geometry are both kept in
         the op;
       * add - a fused element with no prior match; line end points are snapped to the nearest
         prior end point of the same class within `snap_tol_m` (stitching at the group's edge); and a
         crossing painted where the prior and the fused vectors have nothing, from the pooled PACE cells
         (`cell_crossings`, changedet.patches.cell_crossings; evidence `found_by: cells`);
       * retire - a prior element with no match (or a crossing matched only by a copy of itself:
         `retire_copied_crossings`) whose cells in the group were observed by
         >= `retire_min_traversals` traversals (on >= `retire_min_observed_share` of its cells, and on
         >= `retire_min_cells` own cells)
         with an erroneous share >= `retire_min_err_share` of the occupied mass, or that
         >= `retire_min_traversals` drives looked at (>= `retire_vec_seen_share` of it in cells they saw
         well) and did not see (>= `retire_vec_missing_share` of that without a vector of theirs near;
         `element_traversals`, changedet.evidence.vectors), with no more than `retire_vec_max_seen_by`
         of the drives that looked seeing it; an element
         mostly outside the group (< `retire_inside_share` of it inside) is trimmed instead
         (a replace keeping its longest part outside the group; a line running through the group keeps
         its other side as an add with its attributes, evidence `split_from`: nothing outside the group is lost);
  5. writes one `candidate` patch per group with ops, provenance (base version, logs, support,
     per-tile evidence) and confidence; pending patches of the same tiles are superseded.
Vetting (`changedet.patches.vet`) and applying (`changedet.patches.lifecycle`) come after.
"""

from __future__ import annotations

import hashlib
import json
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.ops import substring

import sql as sql_files
from changedet.frames.descriptions import NETWORKS
from changedet.patches.cell_crossings import CellCrossingConfig, painted_crossings
from changedet.patches.fuse import FuseConfig, FusedElement, ObservedVector, clip_to_area, fuse
from changedet.patches.lifecycle import save_patch, supersede
from changedet.patches.model import PATCH_STATUSES, PENDING, Patch, patch_confidence  # noqa: F401  (Patch is built here)
from changedet.patches.refine import PaintCells, RefineConfig, forward_only, refine_to_paint
from mapstore import tiles
from mapstore.elements import PED_CROSSING, MapElement
from mapstore.store import MapStore
from mapstore.versioning import Op


@dataclass(frozen=True)
class PatchConfig:
    fuse: FuseConfig = field(default_factory=FuseConfig)  # clustering / fusion (changedet.patches.fuse)
    changed_states: tuple[str, ...] = ("changed",)  # tile states that start a patch (changedet.decide)
    match_tol_m: float = 1.75  # half a lane width (3.5 m): farther lines are other elements
    crossing_match_tol_m: float = 3.0  # centroid distance of the same crossing (a crossing is ~4 m wide)
    replace_tol_m: float = 0.5  # movement worth a replace; the patch-error target is 0.3 m median
    snap_tol_m: float = 1.0  # new line ends this close to a prior end point are snapped onto it
    retire_min_traversals: int = 3  # = decide.min_traversals: a cell needs that many traversals to count
    retire_min_observed_share: float = 0.5  # ... on at least half of the element's cells
    retire_min_err_share: float = 0.6  # erroneous / (erroneous + reliable) mass on those cells
    retire_min_cells: int = 4  # ... and at least this many own cells (2 m of line): a 1 m stub's two cells beside
    #                            other lines are no evidence (the tile vote's min_err_mass is 4 cells too)
    retire_inside_share: float = 0.8  # an element mostly outside the group is trimmed, not retired
    retire_vec_seen_share: float = 0.5  # a drive "looked at" an element when it saw half of it (inside the group) well
    retire_vec_missing_share: float = 0.8  # ... and "did not see it" when >= 80 % of that had no vector of its near
    retire_vec_max_seen_by: float = 0.25  # at most a quarter of the drives that looked may have seen it
    retire_by_vectors: bool = True  # off for sources whose vectors do not decide (`patch_config_for_source`)
    # a line (not a crossing) retired on its cells also needs the drives' vectors not to contradict: when >=
    # retire_min_traversals drives looked at it, at least this share of them drew nothing there. On network
    # frames the deleted dividers of the training towns read 0.31-0.52 erroneous, below retire_min_err_share, so
    # the cells alone never retired a truly deleted line there; the line retires they did make (AV2 3bffdcff,
    # 0.61-0.62) were of lines every drive that looked still drew. None: off
    retire_line_min_unseen_share: float | None = 0.5
    # a crossing the drives' vectors still draw on the prior (an anchored query copying it) is retired when its
    # own cells say it is gone (`retire_min_*` above): PriorMaskMap's vectors keep a deleted crossing (drawn by
    # 8 of 9 and 10 of 10 drives on AV2 7fab2350) where PACE finds 70 % of its cells erroneous
    retire_copied_crossings: bool = True
    copy_iou_min: float = 0.5  # ... a drawn crossing overlapping the prior's this much is a copy of it, drifted or
    #                            not (a crossing moved by half its ~4 m width overlaps its old place by ~1/3)
    # ... and so is one drawn farther off whose new place shows no paint (fewer than this many own cells seen
    # well, or their mean P(erroneous) below the floor; = VetConfig.min_new_place_*, which would drop its move):
    # a copy drifted 1-1.7 m off a deleted crossing (AV2 3bffdcff) is a move to nowhere, not a move
    copy_new_place_cells: int = 4
    copy_new_place_err: float = 0.15
    # crossings painted where the prior has nothing, found in the pooled PACE cells (changedet.patches.cell_crossings)
    # and added when no fused crossing is there: PriorMaskMap's vectors never draw them; None = off
    cell_crossings: CellCrossingConfig | None = field(default_factory=CellCrossingConfig)
    exclusive_margin_m: float = 0.75  # an element's cells this near another prior element are not its own
    #                                   evidence: a 0.5 m cell's centre is <= 0.35 m from a line in it, plus
    #                                   one 0.3 m BEV pixel of line width
    # a moved line is slid onto the new paint the pooled cells see (changedet.patches.refine); None = off
    refine: RefineConfig | None = field(default_factory=RefineConfig)
    new_place_margin_m: float = 0.45  # a moved line's own cells at its new place: farther than this from its old
    #                                   place and the other prior elements, i.e. cells they do not pass through
    #                                   (a 0.5 m cell's centre is <= 0.35 m from a line in it) plus 0.1 m
    min_trim_length_m: float = 2.0  # a trimmed remainder shorter than this: retire the whole element
    split_min_run_m: float = 3.0  # a fused line is cut where its nearest prior line changes (a chain of prior
    #                               segments, a short corner joining a long kerb); runs shorter than this
    #                               (two fusion points) stay with their neighbour
    support_scale: float = 2.0  # op confidence grows as 1 - exp(-support / 2): 3 logs -> 0.78, 5 -> 0.92
    point_spacing_m: float = 0.5  # point spacing for displacement measures (one evidence cell)


def patch_config_for_source(name: str) -> PatchConfig:
    """The patch defaults for a frame source's `.name`: retiring by vectors off for a network whose vectors
    build patches but do not decide (`NetworkDescription.vectors_decide`, changedet.frames.descriptions: PGMapNet's,
    issue 8, and the dense network's; decisions come from PriorMaskMap's PACE); on for the others and the oracle."""
    desc = NETWORKS.get(name)
    return PatchConfig(retire_by_vectors=desc is None or desc.vectors_decide)


# ---------------------------------------------------------------- tile groups


def tile_groups(tile_ids) -> list[list[int]]:
    """Connected groups (8-connectivity) of tile ids -> sorted lists, ordered by their first id."""
    ids = sorted({int(t) for t in tile_ids})
    if not ids:
        return []
    tx, ty = tiles.tile_xy(np.array(ids, dtype=np.int64))
    pos = {(int(x), int(y)): t for x, y, t in zip(tx, ty, ids)}
    seen: set[int] = set()
    groups = []
    for (x0, y0), t0 in pos.items():
        if t0 in seen:
            continue
        seen.add(t0)
        group, queue = [], deque([(x0, y0)])
        while queue:
            x, y = queue.popleft()
            group.append(pos[(x, y)])
            for dx in (-1, 0, 1):
                for dy in (-1, 0, 1):
                    n = pos.get((x + dx, y + dy))
                    if n is not None and n not in seen:
                        seen.add(n)
                        queue.append((x + dx, y + dy))
        groups.append(sorted(group))
    return sorted(groups, key=lambda g: g[0])


def group_area(tile_ids: list[int]) -> Polygon:
    """Union of the tiles' squares (region frame)."""
    b = np.stack(tiles.tile_bounds(np.asarray(tile_ids, dtype=np.int64)), axis=1).reshape(-1, 4)  # (T, 4)
    return shapely.union_all(shapely.box(b[:, 0], b[:, 1], b[:, 2], b[:, 3]))


# ---------------------------------------------------------------- store reads


def load_observations(store: MapStore, region: str, area: BaseGeometry) -> list[ObservedVector]:
    """Observations whose bbox overlaps `area` (not yet clipped)."""
    xmin, ymin, xmax, ymax = area.bounds
    rows = store.con.execute(
        "SELECT obs_id, log_id, cls, wkb, score FROM observations WHERE region = ? AND xmax >= ? AND xmin <= ? "
        "AND ymax >= ? AND ymin <= ? ORDER BY obs_id", [region, xmin, xmax, ymin, ymax]).fetchall()
    return [ObservedVector(r[0], r[1], int(r[2]), shapely.from_wkb(r[3]), 1.0 if r[4] is None else float(r[4]))
            for r in rows]


def _cells_of(geom: BaseGeometry, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Unique (tile_id, cell) pairs the geometry passes through (a polygon: its outline)."""
    lines = geom.boundary if isinstance(geom, Polygon) else geom
    pts = []
    for part in shapely.get_parts(lines):
        if isinstance(part, LineString) and part.length > 0:
            n = max(2, int(np.ceil(part.length / spacing)) + 1)
            pts.append(shapely.get_coordinates(shapely.line_interpolate_point(part, np.linspace(0, part.length, n))))
    if not pts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    p = np.concatenate(pts)  # (P, 2)
    tid, cell = tiles.cell_of(p[:, 0], p[:, 1])
    pairs = np.unique(np.stack([tid, cell], axis=1), axis=0)
    return pairs[:, 0], pairs[:, 1]


def element_evidence(store: MapStore, region: str, geom: BaseGeometry, cfg: PatchConfig,
                     others: BaseGeometry | None = None, margin_m: float | None = None) -> dict[str, Any]:
    """What the traversals' cell evidence says about a prior element's own cells (within `geom`).

    Cells whose centre lies within `margin_m` (default `exclusive_margin_m`) of `others` (the other prior
    elements) are left out: where a crossing meets a divider the cell is reliable because of the divider.
    Returns cells, observed_cells and observed_share (cells seen by >= retire_min_traversals), traversals
    (median over the cells, 0 if unseen), err_share and rel_share of the occupied mass over the observed
    cells, and err_mean, the mean P(erroneous) over them (empty mass included)."""
    margin = cfg.exclusive_margin_m if margin_m is None else margin_m
    tid, cell = _cells_of(geom, tiles.CELL_SIZE / 2)
    if others is not None and not others.is_empty and len(tid):
        cx, cy = tiles.cell_center(tid, cell)
        own = shapely.distance(shapely.points(np.column_stack([cx, cy])), others) > margin
        tid, cell = tid[own], cell[own]
    out = {"cells": len(tid), "observed_cells": 0, "observed_share": 0.0, "traversals": 0, "err_share": 0.0,
           "rel_share": 0.0, "err_mean": 0.0}
    if len(tid) == 0:
        return out
    store.con.register("_el_cells", pa.table({"tile_id": tid, "cell": cell.astype(np.int32)}))
    try:
        rows = store.con.execute(
            "SELECT c.traversals, c.sum_rel, c.sum_err, c.sum_empty FROM _el_cells q JOIN cell_evidence c "
            "ON c.region = ? AND c.tile_id = q.tile_id AND c.cell = q.cell", [region]).fetchall()
    finally:
        store.con.unregister("_el_cells")
    trav = np.zeros(len(tid))
    if rows:
        arr = np.array(rows, dtype=np.float64)  # (R, 4): traversals, sum_rel, sum_err, sum_empty
        trav[: len(arr)] = arr[:, 0]
        seen = arr[:, 0] >= cfg.retire_min_traversals
        rel, err, empty = arr[seen, 1].sum(), arr[seen, 2].sum(), arr[seen, 3].sum()
        occ = rel + err
        out["err_share"] = float(err / occ) if occ > 0 else 0.0
        out["rel_share"] = float(rel / occ) if occ > 0 else 0.0
        out["err_mean"] = float(err / (occ + empty)) if occ + empty > 0 else 0.0
        out["observed_cells"] = int(seen.sum())
        out["observed_share"] = float(seen.sum() / len(tid))
    out["traversals"] = int(np.median(trav))
    return out


def new_place_evidence(store: MapStore, region: str, new: BaseGeometry, old: BaseGeometry,
                       others: BaseGeometry, area: BaseGeometry, cfg: PatchConfig) -> dict[str, Any]:
    """The cell evidence where a replace would move an element to (or where an add puts a new crossing; `old`
    empty): the cells of `new` (inside the group's `area`; a crossing whole) that neither its `old` geometry
    nor the `others` pass through. New paint there is what PACE calls erroneous (a true line the prior lacks);
    where the network's vector only sits off a real line, those cells read empty. Returns observed_cells and
    err_mean (`element_evidence`), which vetting checks (`changedet.patches.vet`)."""
    inside = new if isinstance(new, Polygon) else new.intersection(area)
    ev = element_evidence(store, region, inside if not inside.is_empty else new, cfg,
                          shapely.union_all([others, old]), cfg.new_place_margin_m)
    return {"observed_cells": ev["observed_cells"], "err_mean": round(ev["err_mean"], 3)}


def element_unseen(store: MapStore, region: str, element_id: str, tile_ids: list[int], length_m: float,
                   cfg: PatchConfig) -> dict[str, Any]:
    """What the drives' vectors say about a prior element inside the group's tiles: `looked` (drives that saw
    >= retire_vec_seen_share of its `length_m` well), `unseen` (of those, the ones that found no vector for
    >= retire_vec_missing_share of what they saw), and `unseen_share` = unseen / looked."""
    rows = store.con.execute(sql_files.query("evidence_element_traversals_by_log"),
                             {"region": region, "element": element_id, "tiles": [int(t) for t in tile_ids]}).fetchall()
    looked = [(s, m) for _, s, m in rows if s >= cfg.retire_vec_seen_share * length_m and s > 0]
    unseen = sum(1 for s, m in looked if m >= cfg.retire_vec_missing_share * s)
    return {"looked": len(looked), "unseen": unseen, "unseen_share": unseen / len(looked) if looked else 0.0}


def _iou(a: BaseGeometry, b: BaseGeometry) -> float:
    union = a.union(b).area
    return float(a.intersection(b).area / union) if union > 0 else 0.0


def _shows_paint(place: dict[str, Any], cfg: PatchConfig) -> bool:
    """Does a drawn crossing's new place (`new_place_evidence`) show paint: >= copy_new_place_cells seen well,
    reading >= copy_new_place_err erroneous? A crossing drawn where none shows is a copy of the prior's."""
    return place["observed_cells"] >= cfg.copy_new_place_cells and place["err_mean"] >= cfg.copy_new_place_err


def _cells_say_gone(ev: dict[str, Any], cfg: PatchConfig) -> bool:
    """An element's own cells (`element_evidence`) were seen well and are mostly erroneous."""
    return (ev["cells"] >= cfg.retire_min_cells and ev["observed_share"] >= cfg.retire_min_observed_share
            and ev["err_share"] >= cfg.retire_min_err_share)


def _retire_by_vectors(vec: dict[str, Any], cfg: PatchConfig) -> bool:
    return vec["unseen"] >= cfg.retire_min_traversals and vec["unseen_share"] >= 1.0 - cfg.retire_vec_max_seen_by


def _others_than(prior: list[MapElement], p: MapElement) -> BaseGeometry:
    """Every prior element of the group but `p`, as one geometry (the `others` of `element_evidence`)."""
    return shapely.union_all([q.geom for q in prior if q is not p])


def _vectors_still_draw(vec: dict[str, Any] | None, cfg: PatchConfig) -> bool:
    """Enough drives looked at an element (`element_unseen`) and too few of them drew nothing there."""
    return (vec is not None and cfg.retire_line_min_unseen_share is not None
            and vec["looked"] >= cfg.retire_min_traversals and vec["unseen_share"] < cfg.retire_line_min_unseen_share)


def _tile_evidence(store: MapStore, region: str, tile_ids: list[int]) -> dict[str, dict[str, Any]]:
    marks = ", ".join("?" * len(tile_ids))
    st = {int(r[0]): r[1:] for r in store.con.execute(
        f"SELECT tile_id, state, posterior, support FROM tile_state WHERE region = ? AND tile_id IN ({marks})",
        [region, *tile_ids]).fetchall()}
    tr = {int(r[0]): r[1:] for r in store.con.execute(
        f"SELECT tile_id, count(DISTINCT log_id), sum(err_mass), sum(rel_mass) FROM tile_traversals "
        f"WHERE region = ? AND tile_id IN ({marks}) GROUP BY tile_id", [region, *tile_ids]).fetchall()}
    out = {}
    for t in tile_ids:
        s, r = st.get(t, (None, None, 0)), tr.get(t, (0, 0.0, 0.0))
        out[str(t)] = {"state": s[0], "posterior": s[1], "support": int(s[2] or 0), "traversals": int(r[0]),
                       "err_mass": float(r[1] or 0.0), "rel_mass": float(r[2] or 0.0)}
    return out


def _group_logs(store: MapStore, region: str, tile_ids: list[int]) -> list[str]:
    marks = ", ".join("?" * len(tile_ids))
    return [r[0] for r in store.con.execute(
        f"SELECT DISTINCT log_id FROM tile_traversals WHERE region = ? AND tile_id IN ({marks}) ORDER BY log_id",
        [region, *tile_ids]).fetchall()]


# ---------------------------------------------------------------- geometry


def _points(g: BaseGeometry, spacing: float) -> np.ndarray:
    """(P, 2) points along a line or a polygon's outline every <= spacing metres."""
    line = g.exterior if isinstance(g, Polygon) else g
    n = max(2, int(np.ceil(line.length / spacing)) + 1)
    return shapely.get_coordinates(shapely.line_interpolate_point(line, np.linspace(0, line.length, n)))


def displacement(a: BaseGeometry, b: BaseGeometry, spacing: float, q: float = 0.9) -> float:
    """Quantile `q` of the symmetric point-to-geometry distances between two geometries (metres); lines may be
    multi-part (a line clipped to a group)."""
    la = a.exterior if isinstance(a, Polygon) else a
    lb = b.exterior if isinstance(b, Polygon) else b
    pa = np.concatenate([_points(g, spacing) for g in _line_parts(a)])
    pb = np.concatenate([_points(g, spacing) for g in _line_parts(b)])
    d = np.concatenate([shapely.distance(shapely.points(pa), lb), shapely.distance(shapely.points(pb), la)])
    return float(np.quantile(d, q))


def _line_parts(g: BaseGeometry) -> list[BaseGeometry]:
    """A geometry's parts with length (a line clipped to an area may carry points where it touches the edge)."""
    parts = [p for p in shapely.get_parts(g) if p.length > 0]
    return parts if parts else [g]


def group_displacement(new: BaseGeometry, old: BaseGeometry, area: BaseGeometry, spacing: float) -> float:
    """How far a replace moves an element: `displacement` of the two geometries clipped to the group's area
    (a line; a crossing, which is small, whole). Outside the area the spliced line is the prior itself, so
    measured over the whole element a local move on a long line would count as no move."""
    if isinstance(old, Polygon) or isinstance(new, Polygon):
        return displacement(new, old, spacing)
    a, b = new.intersection(area), old.intersection(area)
    return displacement(a if a.length > 0 else new, b if b.length > 0 else old, spacing)


SPLICE_BACKTRACK_M = 0.05  # along-line jitter of a spliced line's points that is not a hook (5 cm)
SPLICE_SIMPLIFY_M = (0.05, 0.1, 0.2)  # tolerances tried, in turn, on fused pieces whose line still crosses itself


def _splice(prior: LineString, pieces: list[LineString]) -> LineString:
    """The prior line with the stretches covered by `pieces` replaced by them (pieces oriented along it).

    Along an open prior line the result only goes forward: points of a piece that hooks back (at its end, or
    where it meets the next piece) are dropped. Pieces whose jitter of a few cm still makes the line cross itself
    are simplified by the least of `SPLICE_SIMPLIFY_M` that makes it simple; the prior's own stretches never
    are (they lie in tiles nobody changed)."""
    spans = []
    for f in pieces:
        s0, s1 = prior.project(Point(f.coords[0])), prior.project(Point(f.coords[-1]))
        if s0 > s1:
            f, s0, s1 = LineString(f.coords[::-1]), s1, s0
        spans.append((s0, s1, f))
    spans.sort(key=lambda t: t[0])
    line = _spliced(prior, spans, 0.0)
    for tol in SPLICE_SIMPLIFY_M:
        if line.is_simple:
            break
        line = _spliced(prior, spans, tol)
    return line


def _spliced(prior: LineString, spans: list[tuple[float, float, LineString]], simplify_m: float) -> LineString:
    """`_splice` with its pieces (s0, s1, piece; sorted by s0) simplified by `simplify_m` (0: as they are)."""
    coords: list[tuple] = []
    at = 0.0
    for s0, s1, f in spans:
        if s0 < at:  # overlaps the previous piece: keep the first
            continue
        if s0 > at:
            coords += list(substring(prior, at, s0).coords) if s0 - at > 0 else []
        g = f.simplify(simplify_m, preserve_topology=False) if simplify_m > 0 else f
        coords += [tuple(c[:2]) for c in g.coords]
        at = s1
    if at < prior.length:
        coords += list(substring(prior, at, prior.length).coords)
    pts = np.array([c[:2] for c in coords], dtype=np.float64)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-9])
    pts = pts[keep]
    if not prior.is_ring:
        pts = forward_only(pts, prior, SPLICE_BACKTRACK_M)  # points behind the way so far: a hook
    return LineString(pts)


def _snap_ends(line: LineString, prior_ends: np.ndarray, tol: float) -> tuple[LineString, int]:
    """Snap the line's two end points to the nearest prior end point within tol. prior_ends: (E, 2)."""
    pts = np.asarray(line.coords)[:, :2].copy()
    snapped = 0
    if len(prior_ends):
        for i in (0, -1):
            d = np.linalg.norm(prior_ends - pts[i], axis=1)
            j = int(np.argmin(d))
            if d[j] <= tol:
                pts[i] = prior_ends[j]
                snapped += 1
    return LineString(pts), snapped


def _end_points(els: list[MapElement]) -> np.ndarray:
    ends = [np.asarray(e.geom.coords)[[0, -1], :2] for e in els if isinstance(e.geom, LineString)]
    return np.concatenate(ends) if ends else np.zeros((0, 2))


# ---------------------------------------------------------------- diff of one group


def _op_confidence(support: int, score: float, cfg: PatchConfig) -> float:
    return float(score * (1.0 - np.exp(-support / cfg.support_scale)))


def _fused_evidence(fs: list[FusedElement]) -> dict[str, Any]:
    logs = sorted({lg for f in fs for lg in f.logs})
    return {"support": min(f.support for f in fs), "logs": logs, "spread_m": max(f.spread_m for f in fs),
            "score": float(np.mean([f.score for f in fs])), "observations": sum(len(f.obs_ids) for f in fs)}


def split_along_prior(fused: list[FusedElement], prior: list[MapElement], cfg: PatchConfig) -> list[FusedElement]:
    """Fused lines cut into the runs that follow one prior line each (crossings and one-run lines unchanged).

    Each point of a fused line (every `fuse.spacing_m`) is labelled with its nearest prior line of the same
    class within `match_tol_m` (or "none"; a point past a prior line's end counts for it only within
    `fuse.end_tol_m`); an unlabelled run shorter than `split_min_run_m` at either end is trimmed off (an
    overshoot), interior runs that short take their neighbour's label, and the line is cut where the label
    changes. Without this a fused line spanning a chain of prior segments,
    or a long kerb and the short corner joining it, is matched to ONE of them and spliced over it whole."""
    out: list[FusedElement] = []
    for f in fused:
        same = [p.geom for p in prior if p.cls == f.cls and isinstance(p.geom, LineString)]
        if f.cls == PED_CROSSING or not isinstance(f.geom, LineString) or len(same) < 2:
            out.append(f)
            continue
        n = max(2, int(np.ceil(f.geom.length / cfg.fuse.spacing_m)) + 1)
        s = np.linspace(0.0, f.geom.length, n)  # (n,) arc length of each point
        pts = shapely.line_interpolate_point(f.geom, s)
        lines = np.array(same, dtype=object)
        d = shapely.distance(pts[:, None], lines[None, :])  # (n, L)
        # a point past a prior line's end (its nearest point is the end) belongs to it only when very near:
        # else the run of a line overshoots onto the next (moved, or absent) element's stretch
        at = shapely.line_locate_point(lines[None, :], pts[:, None])  # (n, L)
        lens = shapely.length(lines)[None, :]  # (1, L)
        past = ((at <= 0.0) | (at >= lens)) & (d > cfg.fuse.end_tol_m)
        d = np.where(past, np.inf, d)
        label = np.where(d.min(axis=1) <= cfg.match_tol_m, d.argmin(axis=1), -1)  # (n,)
        step = f.geom.length / (n - 1)
        min_pts = max(1, int(np.ceil(cfg.split_min_run_m / step)))
        keep = np.ones(n, bool)  # a short unmatched run at either end is an overshoot: trimmed off
        runs = _runs(label)
        for a, b, lab in (runs[0], runs[-1]) if len(runs) > 1 else ():
            if lab == -1 and b - a < min_pts:
                keep[a:b] = False
        if not keep.all():
            a, b = int(np.argmax(keep)), int(n - np.argmax(keep[::-1]))
            s, label = s[a:b], label[a:b]
            pts, n = pts[a:b], b - a
        runs = _runs(label)
        while len(runs) > 2:  # absorb the shortest short interior run into its longer neighbour (an end run
            #                   keeps its own label: the start of the next element of a chain)
            k = min(range(1, len(runs) - 1), key=lambda r: runs[r][1] - runs[r][0])
            a, b, _ = runs[k]
            if b - a >= min_pts:
                break
            nb = [r for r in (k - 1, k + 1) if 0 <= r < len(runs)]
            j = max(nb, key=lambda r: runs[r][1] - runs[r][0])
            label[a:b] = runs[j][2]
            runs = _runs(label)
        if len(runs) == 1 and keep.all():
            out.append(f)
            continue
        for a, b, _ in runs:  # run [a, b) of points: the piece from point a to point b (the cut is shared)
            piece = substring(f.geom, s[a], s[min(b, n - 1)])
            if isinstance(piece, LineString) and piece.length > 0:
                out.append(FusedElement(f.cls, piece, f.support, list(f.logs), list(f.obs_ids), f.score,
                                        f.spread_m))
    return out


def _runs(label: np.ndarray) -> list[tuple[int, int, int]]:
    """Maximal runs of equal labels: [(start, end exclusive, label)]."""
    cut = np.flatnonzero(np.diff(label)) + 1
    starts = np.concatenate([[0], cut])
    ends = np.concatenate([cut, [len(label)]])
    return [(int(a), int(b), int(label[a])) for a, b in zip(starts, ends)]


def _match(fused: list[FusedElement], prior: list[MapElement], cfg: PatchConfig) -> dict[int, int]:
    """fused index -> prior index (same class, geometric; many fused may map to one prior)."""
    out = {}
    for i, f in enumerate(fused):
        best, best_d = None, None
        for j, p in enumerate(prior):
            if p.cls != f.cls:
                continue
            if f.cls == PED_CROSSING:
                d = f.geom.centroid.distance(p.geom.centroid)
                tol = cfg.crossing_match_tol_m
            else:
                # the fused piece must lie along the prior line (it is spliced into it): the median distance
                # of ITS points, even when the prior line is the shorter one (a 2 m segment lying on a 25 m
                # fused kerb must not take the kerb)
                d = float(np.median(shapely.distance(shapely.points(_points(f.geom, cfg.fuse.spacing_m)), p.geom)))
                tol = cfg.match_tol_m
            if d <= tol and (best_d is None or d < best_d):
                best, best_d = j, d
        if best is not None:
            out[i] = best
    return out


def diff_group(store: MapStore, region: str, tile_ids: list[int], cfg: PatchConfig = PatchConfig()
               ) -> tuple[list[Op], dict[str, Any]]:
    """Operations for one group of tiles and the group's provenance (ops carry element ids '@k' for adds,
    renamed by the caller). No op -> empty list."""
    area = group_area(tile_ids)
    base = store.current_version(region)
    obs = clip_to_area(load_observations(store, region, area), area, cfg.fuse)
    fused = fuse(obs, cfg.fuse)
    prior_all = store.elements(region, base, bbox=area.bounds)
    prior = [p for p in prior_all if p.geom.intersects(area)]
    fused = split_along_prior(fused, prior, cfg)
    match = _match(fused, prior, cfg)
    ops: list[Op] = []
    by_prior: dict[int, list[int]] = {}
    for i, j in match.items():
        by_prior.setdefault(j, []).append(i)
    hashes = {p.id: store.element_hash(p) for p in prior}
    # replace: matched, moved
    paint: PaintCells | None = None  # the group's pooled cells, loaded for the first line replace
    copied: dict[int, dict[str, Any]] = {}  # crossings the drives drew where the prior has them, but whose cells
    #                                        saw no paint -> their cell evidence (reused by the retire below)
    for j, fis in sorted(by_prior.items()):
        p = prior[j]
        fs = [fused[i] for i in fis]
        if p.cls == PED_CROSSING:
            new = max(fs, key=lambda f: f.support).geom
        else:
            new = _splice(p.geom, [f.geom for f in fs])
        moved = group_displacement(new, p.geom, area, cfg.point_spacing_m)
        others = _others_than(prior, p) if p.cls == PED_CROSSING or moved > cfg.replace_tol_m else None
        place = None  # the new place's cell evidence, once computed (a crossing's geometry is not refined)
        if p.cls == PED_CROSSING and cfg.retire_copied_crossings:
            # a copy: it overlaps the prior crossing, or it was drawn off it where no paint shows
            copy = _iou(new, p.geom) >= cfg.copy_iou_min
            if not copy:
                place = new_place_evidence(store, region, new, p.geom, others, area, cfg)
                copy = not _shows_paint(place, cfg)
            if copy:
                ev = element_evidence(store, region, p.geom.intersection(area), cfg, others)
                if _cells_say_gone(ev, cfg):
                    copied[j] = ev
                    continue
        if moved > cfg.replace_tol_m:
            refined = None
            if cfg.refine is not None and isinstance(new, LineString):
                if paint is None:
                    paint = PaintCells.load(store, region, tile_ids, cfg.refine)
                new, refined = refine_to_paint(new, p.geom, others, area, paint, cfg.refine)
                moved = group_displacement(new, p.geom, area, cfg.point_spacing_m)
            if place is None:
                place = new_place_evidence(store, region, new, p.geom, others, area, cfg)
            ev = _fused_evidence(fs) | {"displacement_m": moved, "kind": "moved", "new_place": place}
            if refined is not None:
                ev["refined"] = refined
            ev["confidence"] = _op_confidence(ev["support"], ev["score"], cfg)
            ops.append(Op("replace", p.id, p.cls, geom=new, attrs=None, old_geom=p.geom, base_hash=hashes[p.id],
                          evidence=ev))
    # retire (or trim): unmatched prior with erroneous evidence on its cells, and the copied crossings above
    matched = set(by_prior) - set(copied)
    retired: set[str] = set()
    split_off: list[tuple[MapElement, LineString, dict[str, Any]]] = []  # (trimmed element, its other part, evidence)
    for j, p in enumerate(prior):
        if j in matched:
            continue
        inside = p.geom.intersection(area)
        if j in copied:
            ev = copied[j]
        else:
            others = _others_than(prior, p)
            ev = element_evidence(store, region, inside, cfg, others)
        outline = (lambda g: g.boundary.length if isinstance(g, Polygon) else g.length)
        vec = element_unseen(store, region, p.id, tile_ids, outline(inside), cfg) if cfg.retire_by_vectors else None
        by_cells = _cells_say_gone(ev, cfg) and not (p.cls != PED_CROSSING and _vectors_still_draw(vec, cfg))
        if not (by_cells or (vec is not None and _retire_by_vectors(vec, cfg))):
            continue
        share = outline(inside) / max(outline(p.geom), 1e-9) if not inside.is_empty else 0.0
        conf = ev["err_share"] * ev["observed_share"] if by_cells else vec["unseen_share"]
        ev |= {"inside_share": float(share), "confidence": float(conf), "found_by": "cells" if by_cells else "vectors"}
        if j in copied:
            ev["drawn_by_drives"] = True  # the drives' vectors still drew it: a reviewer should know
        if vec is not None:
            ev["vectors"] = vec
        parts: list[LineString] = []  # what is left of a line outside the group, longest first
        if share < cfg.retire_inside_share and isinstance(p.geom, LineString):
            parts = sorted((g for g in shapely.get_parts(p.geom.difference(area))
                            if isinstance(g, LineString) and g.length >= cfg.min_trim_length_m),
                           key=lambda g: -g.length)
        if not parts:
            ops.append(Op("retire", p.id, p.cls, old_geom=p.geom, base_hash=hashes[p.id], evidence=ev))
            retired.add(p.id)
        else:  # the element keeps its longest part; a line running through the group keeps its other side too
            ops.append(Op("replace", p.id, p.cls, geom=parts[0], attrs=None, old_geom=p.geom, base_hash=hashes[p.id],
                          evidence=ev | {"kind": "trimmed"}))
            split_off.extend((p, g, ev) for g in parts[1:])
    # add: unmatched fused, stitched to the prior's end points
    keep_prior = [p for p in prior_all if p.id not in retired]
    k = 0
    for p, g, ev in split_off:  # the far side of a trimmed line: the same line, its attributes kept
        ops.append(Op("add", f"@{k}", p.cls, geom=g, attrs=dict(p.attrs),
                      evidence=ev | {"kind": "trimmed", "split_from": p.id}))
        k += 1
    for i, f in enumerate(fused):
        if i in match:
            continue
        geom, snapped = f.geom, 0
        if isinstance(geom, LineString):
            geom, snapped = _snap_ends(geom, _end_points([p for p in keep_prior if p.cls == f.cls]), cfg.snap_tol_m)
        ev = _fused_evidence([f]) | {"snapped_ends": snapped}
        if f.cls == PED_CROSSING:  # a new crossing is paint where the prior has nothing (a new line may lie on
            #                        a prior one: a lane added outside a kerb puts its divider where the kerb was)
            others = shapely.union_all([p.geom for p in keep_prior])
            ev["new_place"] = new_place_evidence(store, region, geom, shapely.GeometryCollection(), others, area, cfg)
        ev["confidence"] = _op_confidence(f.support, f.score, cfg)
        ops.append(Op("add", f"@{k}", f.cls, geom=geom, attrs={}, evidence=ev))
        k += 1
    if cfg.cell_crossings is not None:
        # crossings enough drives drew (an add or a match above); a fragment one drive drew does not count
        drawn = [f.geom for f in fused if f.cls == PED_CROSSING and f.support >= cfg.cell_crossings.min_traversals]
        # every prior element counts, those retired above too: a deleted crossing's cells read erroneous as its own
        for c in painted_crossings(store, region, tile_ids, prior_all, cfg.cell_crossings):
            if any(c.geom.intersects(g) for g in drawn):
                continue  # the drives drew it (its cells are the group's tiles', so it lies in the group)
            ev = {"found_by": "cells", "support": c.traversals, "cells": c.cells, "err_mean": round(c.err_mean, 3),
                  "confidence": _op_confidence(c.traversals, c.err_mean, cfg)}
            ops.append(Op("add", f"@{k}", PED_CROSSING, geom=c.geom, attrs={}, evidence=ev))
            k += 1
    prov = {"base_version": base, "tiles": [int(t) for t in tile_ids], "logs": _group_logs(store, region, tile_ids),
            "observation_logs": sorted({o.log_id for o in obs}), "observations": len(obs),
            "fused": len(fused), "prior_elements": len(prior),
            "support": max([f.support for f in fused], default=0),
            "evidence": _tile_evidence(store, region, tile_ids)}
    return ops, prov


def _patch_id(region: str, base: int, tile_ids: list[int], ops: list[Op]) -> str:
    h = hashlib.sha256(json.dumps([region, base, tile_ids, [o.to_json() | {"evidence": None} for o in ops]],
                                  sort_keys=True, default=str).encode())
    return "P" + h.hexdigest()[:11]


# ---------------------------------------------------------------- whole region


def refresh_tile_wgs84(store: MapStore, region: str) -> int:
    """Fill tile_wgs84 for the region's tile_state tiles that lack it; returns the number added."""
    reg = store.get_region(region)
    missing = [int(r[0]) for r in store.con.execute(
        "SELECT s.tile_id FROM tile_state s LEFT JOIN tile_wgs84 g ON g.region = s.region AND g.tile_id = s.tile_id "
        "WHERE s.region = ? AND g.tile_id IS NULL", [region]).fetchall()]
    if not missing:
        return 0
    rows = tiles.wgs84_bounds(reg, missing)
    store.con.register("_wgs", pa.table({"tile_id": np.array(missing, np.int64), "lon_min": rows[:, 0],
                                         "lat_min": rows[:, 1], "lon_max": rows[:, 2], "lat_max": rows[:, 3]}))
    try:
        store.con.execute("INSERT INTO tile_wgs84 SELECT ?, tile_id, lon_min, lat_min, lon_max, lat_max FROM _wgs",
                          [region]).fetchall()
    finally:
        store.con.unregister("_wgs")
    return len(missing)


def build_patches(store: MapStore, region: str, cfg: PatchConfig = PatchConfig(),
                  tile_ids: list[int] | None = None) -> list[Patch]:
    """Candidate patches for every connected group of changed tiles; written to `patches` (one transaction).

    tile_ids: the tiles to patch instead of the changed ones (a bootstrap region's observed tiles,
    changedet.patches.bootstrap). Returns the patches written now (a group whose identical patch is already
    stored is skipped). Pending patches that share tiles with a new one are marked rejected ("superseded by ...")."""
    store.get_region(region)
    marks = ", ".join("?" * len(cfg.changed_states))
    changed = sorted(int(t) for t in tile_ids) if tile_ids is not None else [int(r[0]) for r in store.con.execute(
        f"SELECT tile_id FROM tile_state WHERE region = ? AND state IN ({marks}) ORDER BY tile_id",
        [region, *cfg.changed_states]).fetchall()]
    out = []
    with store.transaction():
        refresh_tile_wgs84(store, region)
        for group in tile_groups(changed):
            ops, prov = diff_group(store, region, group, cfg)
            if not ops:
                continue
            pid = _patch_id(region, prov["base_version"], group, ops)
            if store.con.execute("SELECT 1 FROM patches WHERE patch_id = ?", [pid]).fetchone():
                continue
            for k, op in enumerate(o for o in ops if o.kind == "add"):
                op.element_id = f"{pid}-{k}"
                op.attrs = {"source": "changedet", "patch_id": pid}
            patch = Patch(pid, region, group, ops, prov, patch_confidence(ops, prov))
            supersede(store, patch)
            save_patch(store, patch)
            out.append(patch)
        sql_files.install_views(store.con)
    return out
