"""Vector evidence of one traversal: where its local map and the prior disagree, per tile, in metres.

The cell evidence (`changedet.evidence.traversal`) says how erroneous PACE found a tile's prior cells. The
network's vectors say the same thing a second way, and often more clearly: an anchored query whose
prior element is gone gets a low score and leaves no vector (a deleted crosswalk), a free query
finds a line or crossing the prior lacks (an inserted crosswalk), a moved line is seen where the
prior is not. Per (tile, traversal):

* `vec_prior_m`   - length of the prior elements (lines; crossing outlines) inside cells the traversal
                    saw well (>= `vec_seen_share` of the BEV samples of its typical cell, and >=
                    `occupied_min_samples`: not only at the windows' far edges);
* `vec_missing_m` - the part of that length with no traversal vector of the same class within
                    `vec_match_tol_m` (the drive looked and did not see it);
* `vec_new_m`     - length of the traversal's vectors in well-seen cells with no prior element of the
                    same class within `vec_match_tol_m` (the drive saw something the prior lacks).

The first two are also kept per (tile, prior element) (`ElementEvidence`): patches retire a prior element
that several drives looked at and did not see (`changedet.patches.build`), not only one whose cells PACE found
erroneous. Beside them, per (tile, prior element), what PACE said on the element's *own* well-seen length (its
points farther than `own_margin_m` from any other prior element): `err_m` / `rel_m`, each point adding its
length times its cell's mean P(erroneous) when that is >= `err_dominance` x mean P(reliable) (the tile masses'
rule, `changedet.evidence.traversal`), else times mean P(reliable). A deleted crossing in a tile with four long
lines is ~8 % of the tile's occupied mass and 60-80 % of its own; `changedet.decide` votes on the element share
(`DecisionConfig.elem_vote_share`).

Lengths are measured on points resampled every `vec_spacing_m` along each geometry (each point stands
for its share of the length), matched by nearest point of the other set (a KD-tree per class). The
traversal's vectors are its merged local map (`Observation`s, region frame). `changedet.decide`
turns (missing + new) into a vote beside the erroneous share (`DecisionConfig.vec_min_m`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import shapely
from scipy.spatial import cKDTree
from shapely.geometry.base import BaseGeometry

from changedet.evidence.traversal import ElementEvidence, EvidenceConfig, Observation, TraversalEvidence
from mapstore import tiles
from mapstore.elements import MapElement
from models.bev import NUM_CLASSES


def outlines(geoms: Sequence[BaseGeometry], box: tuple[float, float, float, float] | None = None) -> np.ndarray:
    """(G,) object: lines as they are, polygons as their exterior rings; clipped to `box` (xmin, ymin, xmax, ymax)
    when given, so a 1 km prior line driven for 200 m is not sampled over its whole length."""
    g = np.array(list(geoms), dtype=object)
    if len(g) == 0:
        return g
    lines = np.where(shapely.get_type_id(g) == 3, shapely.get_exterior_ring(g), g)  # 3: Polygon
    return shapely.clip_by_rect(lines, *box) if box is not None else lines


def sample_points(geoms: Sequence[BaseGeometry], spacing: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Evenly spaced points along lines (LineString / MultiLineString) and polygon outlines.

    Returns pts (P, 2) region metres, weight (P,) metres of length each point stands for,
    owner (P,) index into `geoms`. Empty / zero-length geometries give no points.
    """
    parts, owner_of_part = shapely.get_parts(outlines(geoms), return_index=True)  # (K,): MultiLineStrings split
    length = shapely.length(parts) if len(parts) else np.zeros(0)  # (K,)
    ok = length > 0
    parts, owner_of_part, length = parts[ok], owner_of_part[ok], length[ok]
    if len(parts) == 0:
        return np.zeros((0, 2)), np.zeros(0), np.zeros(0, np.int64)
    xy, part = shapely.get_coordinates(parts, return_index=True)  # (V, 2), (V,) part of each vertex
    # one monotone arc-length axis over all parts, a 1 m gap between parts so no sample falls between them
    start = np.concatenate([[0.0], np.cumsum(length + 1.0)[:-1]])  # (K,) axis position of each part's start
    seg = np.hypot(*np.diff(xy, axis=0).T) * (np.diff(part) == 0)  # (V-1,) 0 across part boundaries
    along = np.concatenate([[0.0], np.cumsum(seg)])  # (V,) arc length from the first vertex
    first_vertex = np.searchsorted(part, np.arange(len(parts)))  # (K,)
    axis = start[part] + along - along[first_vertex][part]  # (V,) non-decreasing
    n = np.ceil(length / spacing).astype(np.int64) + 1  # points per part, ends included
    k = np.repeat(np.arange(len(parts)), n)  # (P,) part of each point
    d = (np.arange(len(k)) - np.repeat(np.cumsum(n) - n, n)) * np.repeat(length / (n - 1), n)  # (P,) along the part
    q = start[k] + d
    pts = np.column_stack([np.interp(q, axis, xy[:, 0]), np.interp(q, axis, xy[:, 1])])  # (P, 2)
    return pts, np.repeat(length / n, n), owner_of_part[k].astype(np.int64)


def traversal_box(ev: TraversalEvidence) -> tuple[float, float, float, float] | None:
    """(xmin, ymin, xmax, ymax) region metres of the tiles the traversal observed; None when it observed none.
    Only these tiles can hold its evidence, so only prior inside this box matters."""
    if len(ev.tile_ids) == 0:
        return None
    x0, y0, x1, y1 = tiles.tile_bounds(ev.tile_ids)  # (T,) each
    return float(x0.min()), float(y0.min()), float(x1.max()), float(y1.max())


def min_seen_samples(ev: TraversalEvidence, config: EvidenceConfig = EvidenceConfig()) -> float:
    """BEV samples a cell of this traversal needs to count as seen well (module docstring)."""
    if len(ev.samples) == 0:
        return np.inf
    typical = float(np.quantile(ev.samples, config.vec_seen_quantile))
    return max(config.vec_seen_share * typical, float(config.occupied_min_samples))


def _well_seen(ev: TraversalEvidence, keys: np.ndarray, pts: np.ndarray, min_samples: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(P,) tile id of each point, (P,) bool: its global cell was seen in >= min_samples BEV samples, (P,) the
    row of ev holding that cell (meaningful where seen). keys: (N,) sorted global cell keys of ev's rows
    (tile_id * CELLS_IN_TILE + cell)."""
    tid, cell = tiles.cell_of(pts[:, 0], pts[:, 1])
    q = tid * tiles.CELLS_IN_TILE + cell
    j = np.clip(np.searchsorted(keys, q), 0, max(len(keys) - 1, 0))
    seen = np.zeros(len(q), dtype=bool)
    if len(keys):
        seen = (keys[j] == q) & (ev.samples[j] >= min_samples)
    return tid, seen, j


def own_points(pts: np.ndarray, owner: np.ndarray, margin: float) -> np.ndarray:
    """(P,) bool: no point of another owner lies within `margin` metres. pts (P, 2), owner (P,)."""
    own = np.ones(len(pts), dtype=bool)
    if len(pts) < 2:
        return own
    pairs = cKDTree(pts).query_pairs(margin, output_type="ndarray")  # (K, 2) point pairs closer than margin
    shared = pairs[owner[pairs[:, 0]] != owner[pairs[:, 1]]]
    own[shared.ravel()] = False
    return own


def pace_masses(ev: TraversalEvidence, rows: np.ndarray, w: np.ndarray, config: EvidenceConfig = EvidenceConfig()
                ) -> tuple[np.ndarray, np.ndarray]:
    """(P,) erroneous and (P,) reliable mass of points standing for `w` (P,) metres each, in ev's cells `rows`
    (P,): a point adds w x mean P(err) when that is >= err_dominance x mean P(rel), else w x mean P(rel)."""
    err = ev.mean_err[rows].astype(np.float64)
    rel = ev.mean_rel[rows].astype(np.float64)
    dominant = err >= config.err_dominance * rel
    return w * err * dominant, w * rel * ~dominant


def _unmatched(a_pts: np.ndarray, a_cls: np.ndarray, b_pts: np.ndarray, b_cls: np.ndarray, tol: float) -> np.ndarray:
    """(A,) bool: no point of b with the same class lies within tol of the point of a."""
    out = np.ones(len(a_pts), dtype=bool)
    for c in range(NUM_CLASSES):
        ia, ib = np.flatnonzero(a_cls == c), np.flatnonzero(b_cls == c)
        if len(ia) == 0 or len(ib) == 0:
            continue
        d, _ = cKDTree(b_pts[ib]).query(a_pts[ia], k=1, distance_upper_bound=tol)
        out[ia] = ~np.isfinite(d)
    return out


def vector_disagreement(ev: TraversalEvidence, prior: Sequence[MapElement], observations: Sequence[Observation],
                        config: EvidenceConfig = EvidenceConfig()) -> TraversalEvidence:
    """Fill ev.tile_vec_prior_m / tile_vec_missing_m / tile_vec_new_m ((T,) metres, aligned with ev.tile_ids).

    prior: the live prior elements around the traversal (region frame; others are ignored: their
    points fall in no observed cell); observations: the traversal's local map. Also fills ev.elements
    (per (tile, prior element) seen / missing metres, rows with seen > 0 only). Returns `ev`.
    """
    cfg = config
    t = len(ev.tile_ids)
    ev.tile_vec_prior_m, ev.tile_vec_missing_m, ev.tile_vec_new_m = np.zeros(t), np.zeros(t), np.zeros(t)
    ev.elements = ElementEvidence.empty()
    if t == 0:
        return ev
    box = traversal_box(ev)
    p_pts, p_w, p_own = sample_points(outlines([e.geom for e in prior], box), cfg.vec_spacing_m)  # (P, 2) (P,) (P,)
    p_cls = np.array([e.cls for e in prior], dtype=np.int64)[p_own] if len(p_own) else np.zeros(0, np.int64)
    o_pts, o_w, o_own = sample_points([o.geom for o in observations], cfg.vec_spacing_m)  # (O, 2) ...
    o_cls = (np.array([o.cls for o in observations], dtype=np.int64)[o_own] if len(o_own)
             else np.zeros(0, np.int64))
    need = min_seen_samples(ev, cfg)
    keys = ev.tile_id * tiles.CELLS_IN_TILE + ev.cell  # (N,) sorted: rows are sorted by (tile_id, cell)
    p_tid, p_seen, p_row = _well_seen(ev, keys, p_pts, need)
    o_tid, o_seen, _ = _well_seen(ev, keys, o_pts, need)
    missing, new = p_seen.copy(), o_seen.copy()  # only well-seen points are asked (a KD query each)
    missing[p_seen] = _unmatched(p_pts[p_seen], p_cls[p_seen], o_pts, o_cls, cfg.vec_match_tol_m)  # (P,)
    new[o_seen] = _unmatched(o_pts[o_seen], o_cls[o_seen], p_pts, p_cls, cfg.vec_match_tol_m)  # (O,)

    def per_tile(tid: np.ndarray, w: np.ndarray, mask: np.ndarray) -> np.ndarray:
        j = np.searchsorted(ev.tile_ids, tid[mask])  # well-seen points lie in observed tiles
        return np.bincount(j, weights=w[mask], minlength=t)[:t].astype(np.float64)  # (an empty bincount is int)

    ev.tile_vec_prior_m = per_tile(p_tid, p_w, p_seen)
    ev.tile_vec_missing_m = per_tile(p_tid, p_w, missing)
    ev.tile_vec_new_m = per_tile(o_tid, o_w, new)
    alone = own_points(p_pts, p_own, cfg.own_margin_m)  # (P,)
    err_w, rel_w = pace_masses(ev, p_row[p_seen], p_w[p_seen], cfg)  # (S,) each
    alone_seen = alone[p_seen]
    ev.elements = _per_element(prior, p_tid[p_seen], p_own[p_seen], p_w[p_seen], missing[p_seen],
                               err_w * alone_seen, rel_w * alone_seen)
    return ev


def _per_element(prior: Sequence[MapElement], tid: np.ndarray, owner: np.ndarray, w: np.ndarray,
                 missing: np.ndarray, err_w: np.ndarray, rel_w: np.ndarray) -> ElementEvidence:
    """Seen / missing metres and own PACE masses per (tile, element) from the well-seen prior points (each
    (S,); err_w / rel_w are 0 on points that are not the element's own)."""
    if len(tid) == 0:
        return ElementEvidence.empty()
    n = len(prior)
    tiles_u, t_inv = np.unique(tid, return_inverse=True)
    keys, inv = np.unique(t_inv.ravel() * n + owner, return_inverse=True)  # (E,) one key per (tile, element)
    inv = inv.ravel()

    def per_key(x: np.ndarray) -> np.ndarray:
        return np.bincount(inv, weights=x, minlength=len(keys)).astype(np.float64)

    return ElementEvidence(tile_id=tiles_u[keys // n].astype(np.int64),
                           element_id=np.array([str(prior[i].id) for i in keys % n], dtype=object),
                           seen_m=per_key(w), missing_m=per_key(w * missing),
                           cls=np.array([prior[i].cls for i in keys % n], dtype=np.int64),
                           err_m=per_key(err_w), rel_m=per_key(rel_w))
