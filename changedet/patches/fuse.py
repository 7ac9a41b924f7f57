"""Fuse the vectors that many traversals observed in one area into one robust element each.

Input: the observations (`observations` table rows: one traversal-level local map per drive log,
already in the region frame) that fall into a group of tiles. Output: `FusedElement`s, each with
its support = the number of DISTINCT drive logs behind it.

Lines (dividers, boundaries), per class:
  1. cluster greedily, longest first: a line joins the cluster whose reference (its longest
     member) is nearest by the one-sided chamfer distance - the median distance of the shorter
     line's points (resampled every `spacing_m`) to the longer line - when that is <=
     `cluster_tol_m`. One-sided, because traversals see different extents of the same paint;
  2. robust average along the reference: the reference is resampled every `spacing_m`; for each of
     its points every other member contributes its nearest point (when it lies strictly inside
     that member within `cluster_tol_m`, or at its end within `end_tol_m`); one contribution per log (the
     nearest); the fused point is the per-coordinate median of the contributions, so a single bad
     traversal cannot pull it;
  3. extent: only points covered by >= `min_cover_share` of the cluster's logs are kept (the
     longest such run), so what only one traversal saw beyond the others is trimmed;
  4. spread = 90th percentile over the kept points of the median distance of the contributions to
     the fused point: how well the traversals agree (vetting reads it).
Crossings (polygons): cluster by centroid distance <= `crossing_cluster_tol_m`; outlines are
resampled to `ring_points`, oriented counter-clockwise, cyclically aligned to the reference (the
largest outline) and averaged per point with the median.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon
from shapely.geometry.base import BaseGeometry

from mapstore.elements import PED_CROSSING
from models.bev import resample_polyline


@dataclass(frozen=True)
class FuseConfig:
    spacing_m: float = 1.0  # resampling of lines for distances and fusion (evidence.line_spacing_m)
    cluster_tol_m: float = 1.0  # same-element distance (evidence.merge_tol_m; half a lane width is 1.75 m)
    min_cover_share: float = 0.5  # a fused point needs contributions from >= half of the cluster's logs
    min_line_length_m: float = 1.0  # shorter observed pieces (after clipping to the group) are ignored
    crossing_cluster_tol_m: float = 2.0  # centroids of one crossing seen by two traversals (it is ~4 m wide)
    ring_points: int = 40  # outline resampling for fusion: 20 (DESIGN.md's vector size) cuts the corners of a
    #                        4 m x 10 m crossing by another ~0.1 m; collinear points are dropped afterwards
    simplify_tol_m: float = 0.02  # drop collinear points of fused outlines (evidence.simplify_tol_m)
    spread_quantile: float = 0.9  # spread = this quantile of the per-point disagreement
    end_eps_m: float = 1e-6  # a nearest point this close to a member's end counts as "at the end"
    end_tol_m: float = 0.5  # ... and then contributes only when this near (half of spacing_m): members
    #                         clipped at the same tile edge end together, a shorter member does not


@dataclass
class ObservedVector:
    """One observation of one traversal, clipped to the area being fused."""

    obs_id: str
    log_id: str
    cls: int
    geom: LineString | Polygon
    score: float = 1.0


@dataclass
class FusedElement:
    """One element as the traversals agree on it."""

    cls: int
    geom: LineString | Polygon
    support: int  # distinct drive logs in the cluster
    logs: list[str]
    obs_ids: list[str]
    score: float  # mean detection score of the members
    spread_m: float  # disagreement between traversals (see module docstring)
    coverage: list[int] = field(default_factory=list)  # logs contributing to each fused point (lines)


def _line_points(g: LineString, spacing: float) -> np.ndarray:
    """(P, 2) points every <= `spacing` metres along a line, end points kept."""
    n = max(2, int(np.ceil(g.length / spacing)) + 1)
    return resample_polyline(np.asarray(g.coords)[:, :2], n)


def one_sided_chamfer(a: LineString, b: LineString, spacing: float) -> float:
    """Median distance of the shorter line's points to the longer line (metres)."""
    short, long_ = (a, b) if a.length <= b.length else (b, a)
    pts = shapely.points(_line_points(short, spacing))
    return float(np.median(shapely.distance(pts, long_)))


def _cluster_lines(members: list[ObservedVector], cfg: FuseConfig) -> list[list[ObservedVector]]:
    """Greedy clustering, longest first; each cluster's first member is its reference."""
    clusters: list[list[ObservedVector]] = []
    for m in sorted(members, key=lambda o: (-o.geom.length, o.obs_id)):
        best, best_d = None, cfg.cluster_tol_m
        for c in clusters:
            d = one_sided_chamfer(m.geom, c[0].geom, cfg.spacing_m)
            if d <= best_d:
                best, best_d = c, d
        if best is None:
            clusters.append([m])
        else:
            best.append(m)
    return clusters


def _fuse_line(cluster: list[ObservedVector], cfg: FuseConfig) -> FusedElement | None:
    ref = cluster[0]
    pts = _line_points(ref.geom, cfg.spacing_m)  # (K, 2)
    k = len(pts)
    logs = sorted({m.log_id for m in cluster})
    log_ix = {lg: i for i, lg in enumerate(logs)}
    # best contribution per (log, point): (L, K, 2) coordinates and (L, K) distances
    contrib = np.full((len(logs), k, 2), np.nan)
    dist = np.full((len(logs), k), np.inf)
    ref_pts = shapely.points(pts)
    for m in cluster:
        li = log_ix[m.log_id]
        if m is ref:
            d = np.zeros(k)
            q = pts
        else:
            s = shapely.line_locate_point(m.geom, ref_pts)  # (K,)
            qg = shapely.line_interpolate_point(m.geom, s)
            q = shapely.get_coordinates(qg)  # (K, 2)
            d = np.linalg.norm(q - pts, axis=1)
            inside = (s > cfg.end_eps_m) & (s < m.geom.length - cfg.end_eps_m)
            d = np.where((inside & (d <= cfg.cluster_tol_m)) | (d <= cfg.end_tol_m), d, np.inf)
        better = d < dist[li]
        dist[li] = np.where(better, d, dist[li])
        contrib[li][better] = q[better]
    valid = np.isfinite(dist)  # (L, K)
    cover = valid.sum(axis=0)  # (K,)
    need = max(1, int(np.ceil(cfg.min_cover_share * len(logs))))
    keep = cover >= need
    run = _longest_run(keep)
    if run is None or run[1] - run[0] < 2:
        return None
    a, b = run
    fused = np.nanmedian(contrib[:, a:b], axis=0)  # (K', 2)
    dev = np.linalg.norm(contrib[:, a:b] - fused[None], axis=2)  # (L, K'), NaN where no contribution
    per_point = np.nanmedian(np.where(valid[:, a:b], dev, np.nan), axis=0)
    geom = LineString(fused)
    if geom.length <= 0:
        return None
    return FusedElement(cls=ref.cls, geom=geom, support=len(logs), logs=logs,
                        obs_ids=sorted(m.obs_id for m in cluster),
                        score=float(np.mean([m.score for m in cluster])),
                        spread_m=float(np.quantile(per_point, cfg.spread_quantile)),
                        coverage=[int(c) for c in cover[a:b]])


def _longest_run(mask: np.ndarray) -> tuple[int, int] | None:
    """[start, stop) of the longest run of True in a (K,) bool array, None if there is none."""
    best, start = None, None
    for i, v in enumerate(list(mask) + [False]):
        if v and start is None:
            start = i
        elif not v and start is not None:
            if best is None or i - start > best[1] - best[0]:
                best = (start, i)
            start = None
    return best


def _ring(poly: Polygon, n: int) -> np.ndarray:
    """(n, 2) counter-clockwise outline points, equally spaced, without the closing repeat."""
    ring = np.asarray(shapely.orient_polygons(poly, exterior_cw=False).exterior.coords)[:, :2]
    return resample_polyline(ring, n + 1)[:-1]


def _align(ring: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """Cyclic shift of `ring` (n, 2) that best matches `ref` (n, 2)."""
    costs = [np.sum((np.roll(ring, -s, axis=0) - ref) ** 2) for s in range(len(ring))]
    return np.roll(ring, -int(np.argmin(costs)), axis=0)


def _fuse_crossings(members: list[ObservedVector], cfg: FuseConfig) -> list[FusedElement]:
    clusters: list[list[ObservedVector]] = []
    for m in sorted(members, key=lambda o: (-o.geom.area, o.obs_id)):
        c_m = m.geom.centroid
        best, best_d = None, cfg.crossing_cluster_tol_m
        for c in clusters:
            d = c_m.distance(c[0].geom.centroid)
            if d <= best_d:
                best, best_d = c, d
        if best is None:
            clusters.append([m])
        else:
            best.append(m)
    out = []
    for c in clusters:
        ref = _ring(c[0].geom, cfg.ring_points)
        per_log: dict[str, np.ndarray] = {}
        for m in c:  # one outline per log: the one nearest the reference
            r = _align(_ring(m.geom, cfg.ring_points), ref)
            if m.log_id not in per_log or np.sum((r - ref) ** 2) < np.sum((per_log[m.log_id] - ref) ** 2):
                per_log[m.log_id] = r
        stack = np.stack(list(per_log.values()))  # (L, n, 2)
        fused = np.median(stack, axis=0)  # (n, 2)
        dev = np.median(np.linalg.norm(stack - fused[None], axis=2), axis=0)  # (n,)
        poly = Polygon(fused).simplify(cfg.simplify_tol_m)
        if not poly.is_valid or not isinstance(poly, Polygon):
            poly = shapely.make_valid(poly)
            if not isinstance(poly, Polygon):
                poly = Polygon(fused).convex_hull
        if not isinstance(poly, Polygon) or poly.area <= 0:
            continue  # outlines that collapse to a point or a line (degenerate observations) are no crossing
        out.append(FusedElement(cls=PED_CROSSING, geom=poly, support=len(per_log), logs=sorted(per_log),
                                obs_ids=sorted(m.obs_id for m in c),
                                score=float(np.mean([m.score for m in c])),
                                spread_m=float(np.quantile(dev, cfg.spread_quantile))))
    return out


def clip_to_area(obs: list[ObservedVector], area: BaseGeometry, cfg: FuseConfig) -> list[ObservedVector]:
    """Lines clipped to `area` (each piece >= min_line_length_m kept); crossings kept whole when their
    centroid lies in `area`."""
    out = []
    shapely.prepare(area)
    for o in obs:
        if o.cls == PED_CROSSING:
            if isinstance(o.geom, Polygon) and area.contains(o.geom.centroid):
                out.append(o)
            continue
        piece = o.geom.intersection(area)
        if isinstance(piece, MultiLineString):
            piece = shapely.line_merge(piece)
        parts = [p for p in shapely.get_parts(piece)
                 if isinstance(p, LineString) and p.length >= cfg.min_line_length_m]
        for j, p in enumerate(parts):
            out.append(ObservedVector(o.obs_id if len(parts) == 1 else f"{o.obs_id}#{j}", o.log_id, o.cls, p,
                                      o.score))
    return out


def fuse(observations: list[ObservedVector], cfg: FuseConfig = FuseConfig()) -> list[FusedElement]:
    """Fuse observations of many traversals (already clipped to one area) into elements, per class.

    Deterministic: the result does not depend on the order of `observations`."""
    out: list[FusedElement] = []
    for cls in sorted({o.cls for o in observations}):
        members = [o for o in observations if o.cls == cls]
        if cls == PED_CROSSING:
            out += _fuse_crossings(members, cfg)
            continue
        for c in _cluster_lines(members, cfg):
            f = _fuse_line(c, cfg)
            if f is not None:
                out.append(f)
    return out
