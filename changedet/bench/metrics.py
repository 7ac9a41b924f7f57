"""Change-detection metrics against ground truth, at the tile level (issue 6, "Metrics").

* Truth tiles come from the scenario's change records (`changedet.synth.changes.ChangeRecord.area`,
  the union of the changed geometry buffered by `area_buffer_m`): the area is eroded back to its
  core (the changed geometry itself), and a tile is truly changed when that core covers at least
  `min_core_m2` of it. Tiles the buffered area touches but the core does not (a buffer reaching
  across a tile edge) are *ignored*: detecting them is neither a hit nor a false alarm.
* Tile precision / recall / F1 of the detected (`changed`) tiles.
* Per change event: recall (any of its truth tiles detected) and detection delay, the number
  of traversals over the event's tiles up to and including the one after which it was detected.
* False updates: the share of truly unchanged tiles whose map an applied patch modified.
* Truth graded by what a change does (`detectable_tiles`, when the prior and the true world are
  given): a tile the change area only grazes, or where the change adds, removes or moves less than
  ~1 m of geometry by 0.5 m or more (lines of any class that stay count as unchanged: the evidence
  is class-agnostic), is ignored rather than counted as a miss.
* Map quality in the changed areas (copy-prior vs updated map, order-free chamfer AP with the
  evaluator's pair scores), patch geometry error, retire accuracy and modified tiles: see the
  section "map quality and patch geometry" below.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

from changedet.patches.moved import MovedConfig, far_points, lines_of, moved_tiles, sample_points
from mapstore import tiles


@dataclass(frozen=True)
class MetricsConfig:
    area_buffer_m: float = 1.0  # the buffer the change records put around changed geometry
    #                             (changedet.synth.changes OpConfig.area_radius_m)
    core_share: float = 0.9  # the area is eroded by core_share x area_buffer_m to recover the changed geometry
    #                          itself (a thin strip along a line; a crossing's own polygon), so a tile that only
    #                          the buffer reaches across an edge is ignored, not counted as a miss
    min_core_m2: float = 0.1  # core area in a tile for it to count: ~0.5 m of changed line (strip 0.2 m wide)
    min_detectable_m: float = 0.5  # with the prior and the true world given: a tile whose geometry the change
    #                                moves by less than this (the evaluator's tightest chamfer threshold: a
    #                                shift under it is still a match at every AP threshold; e.g. the far end
    #                                of a taper, where the change records count anything over 1 cm) is ignored
    min_detectable_len_m: float = 2.0  # ... and a tile needs this much geometry moved (added, removed) by that
    #                                    much: the decisions' noise floor (changedet.decide min_err_mass = 4 cell
    #                                    equivalents ~ 2 m of line seen gone plus 2 m seen new, at 0.5 m cells)
    detect_spacing_m: float = 0.25  # point spacing when measuring how far the change moved the geometry


@dataclass(frozen=True)
class TileScores:
    tp: int
    fp: int
    fn: int
    precision: float
    recall: float
    f1: float

    def to_dict(self) -> dict[str, float]:
        return {"tp": self.tp, "fp": self.fp, "fn": self.fn, "precision": self.precision, "recall": self.recall,
                "f1": self.f1}


@dataclass(frozen=True)
class EventScores:
    events: int
    detected: int
    recall: float
    delays: list[int | None]  # per event: traversals until detected, None when never detected
    mean_delay: float | None
    median_delay: float | None

    def to_dict(self) -> dict[str, Any]:
        return {"events": self.events, "detected": self.detected, "recall": self.recall, "delays": self.delays,
                "mean_delay": self.mean_delay, "median_delay": self.median_delay}


def _area_of(record_or_geom: Any) -> BaseGeometry:
    """The affected area of a ChangeRecord-like object (attribute `area`) or a geometry itself."""
    if isinstance(record_or_geom, BaseGeometry):  # (a geometry's own .area is its size)
        return record_or_geom
    g = getattr(record_or_geom, "area", None)
    if not isinstance(g, BaseGeometry):
        raise ValueError(f"change record without a shapely affected area: {record_or_geom!r}")
    return g


def tile_overlaps(area: BaseGeometry) -> tuple[np.ndarray, np.ndarray]:
    """Tiles an area touches and the area (m^2) it covers in each: (K,) int64, (K,) float64."""
    if area.is_empty:
        return np.zeros(0, np.int64), np.zeros(0)
    cand = tiles.tiles_for_bbox(*area.bounds)
    xmin, ymin, xmax, ymax = tiles.tile_bounds(cand)
    boxes = shapely.box(xmin, ymin, xmax, ymax)
    cover = shapely.area(shapely.intersection(area, boxes))
    keep = cover > 0
    return cand[keep], cover[keep]


def _core(area: BaseGeometry, config: MetricsConfig) -> BaseGeometry:
    """The changed geometry inside a buffered affected area: the area eroded by most of its buffer."""
    core = area.buffer(-config.core_share * config.area_buffer_m)
    return core if not core.is_empty else area


def _truth_of(area: BaseGeometry, config: MetricsConfig) -> tuple[set[int], set[int]]:
    """(truth tiles, all tiles touched) of one affected area."""
    touched, _ = tile_overlaps(area)
    ids, cover = tile_overlaps(_core(area, config))
    return {int(t) for t in ids[cover >= config.min_core_m2]}, {int(t) for t in touched}


def _point_tiles(pts: np.ndarray) -> set[int]:
    if len(pts) == 0:
        return set()
    tx, ty = tiles.tile_of(pts[:, 0], pts[:, 1])
    return {int(t) for t in np.unique(tiles.tile_id(tx, ty))}


def _point_tile_ids(pts: np.ndarray) -> np.ndarray:
    """(N,) tile id of each (N, 2) point."""
    tx, ty = tiles.tile_of(pts[:, 0], pts[:, 1])
    return np.asarray(tiles.tile_id(tx, ty), dtype=np.int64).reshape(-1)


def detectable_tiles(record: Any, prior: dict[str, Any], true: dict[str, Any],
                     config: MetricsConfig = MetricsConfig()) -> set[int]:
    """Tiles where a change record alters at least `min_detectable_len_m` of the map by `min_detectable_m`.

    prior / true: element id -> element (with `.geom`). Added and removed elements count where they are
    farther than `min_detectable_m` from the other world's lines of any class (`_visible`); a moved or
    re-attributed element where its true and prior geometry are more than `min_detectable_m` apart (both
    directions, so a moved stretch counts about twice its length)."""
    changed: list[np.ndarray] = []  # (N, 2) points of changed geometry, every detect_spacing_m
    for ids, here, there in ((getattr(record, "added", []), true, prior), (getattr(record, "removed", []), prior, true)):
        for i in ids:
            if i in here:
                changed.append(_visible(here[i].geom, there, config))
    attr = set(getattr(record, "attr_changed", []))
    for i in set(getattr(record, "moved", [])) | attr:
        a, b = prior.get(i), true.get(i)
        if a is None or b is None:
            continue
        if i in attr and a.geom.equals(b.geom):  # same geometry, other attributes (dashed <-> solid)
            changed.append(sample_points(b.geom, config.detect_spacing_m))
            continue
        for g, h in ((a.geom, b.geom), (b.geom, a.geom)):
            changed.append(far_points(g, h, config.detect_spacing_m, config.min_detectable_m))
    pts = np.concatenate(changed) if changed else np.zeros((0, 2))
    if len(pts) == 0:
        return set()
    ids, counts = np.unique(_point_tile_ids(pts), return_counts=True)
    # both directions of a move are counted, so a moved stretch of length L gives ~2 L / spacing points
    need = config.min_detectable_len_m / config.detect_spacing_m
    return {int(t) for t in ids[counts >= need]}


def _visible(g: BaseGeometry, other: dict[str, Any], config: MetricsConfig) -> np.ndarray:
    """Points of an added (removed) geometry farther than `min_detectable_m` from the other world's lines of any
    class: the evidence is class-agnostic occupancy (changedet.evidence.traversal), so a crossing outline drawn on kerbs
    and lane lines that stay (common in Lanelet2, whose crosswalk lanelets are bounded by them) is not visible."""
    pts = sample_points(g, config.detect_spacing_m)
    near = [e.geom for e in other.values() if e.geom.distance(g) <= config.min_detectable_m]
    if not near or len(pts) == 0:
        return pts
    lines = shapely.union_all([ln for h in near for ln in lines_of(h)])
    return pts[shapely.distance(shapely.points(pts), lines) > config.min_detectable_m]


def _graded(r: Any, config: MetricsConfig, prior: dict | None, true: dict | None) -> tuple[set[int], set[int]]:
    t, a = _truth_of(_area_of(r), config)
    if prior is not None and true is not None and not isinstance(r, BaseGeometry):
        t = t & detectable_tiles(r, prior, true, config)
    return t, a


def _by_id(elements: Iterable[Any] | None) -> dict[str, Any] | None:
    return None if elements is None else {e.id: e for e in elements}


def truth_tiles(records: Iterable[Any], config: MetricsConfig = MetricsConfig(), prior: Iterable[Any] | None = None,
                true_elements: Iterable[Any] | None = None) -> tuple[set[int], set[int]]:
    """(truly changed tiles, ignored tiles) from change records or affected-area geometries.

    With the prior and the true world (element lists), a tile of a record's core is truth only where the
    change moves the map by >= `min_detectable_m` (`detectable_tiles`); the rest of the area is ignored."""
    p, t_ = _by_id(prior), _by_id(true_elements)
    truth: set[int] = set()
    touched: set[int] = set()
    for r in records:
        t, a = _graded(r, config, p, t_)
        truth |= t
        touched |= a
    return truth, touched - truth


def event_tiles(records: Iterable[Any], config: MetricsConfig = MetricsConfig(), prior: Iterable[Any] | None = None,
                true_elements: Iterable[Any] | None = None) -> list[set[int]]:
    """Truth tiles of each change event, in record order (an event always keeps >= 1 tile: its most covered)."""
    p, t_ = _by_id(prior), _by_id(true_elements)
    out = []
    for r in records:
        area = _area_of(r)
        sel, _ = _graded(r, config, p, t_)
        if not sel:
            ids, cover = tile_overlaps(_core(area, config))
            sel = {int(ids[int(np.argmax(cover))])} if len(ids) else set()
        out.append(sel)
    return out


def _ratio(num: float, den: float, empty: float) -> float:
    return float(num) / float(den) if den > 0 else empty


def tile_scores(predicted: Iterable[int], truth: Iterable[int], ignore: Iterable[int] = ()) -> TileScores:
    """Precision / recall / F1 of predicted changed tiles; `ignore` tiles are left out of both sides.

    Empty cases: no truth -> recall 1; nothing predicted -> precision 1 if there is no truth, else 0.
    """
    ign = set(ignore)
    p, t = set(predicted) - ign, set(truth) - ign
    tp, fp, fn = len(p & t), len(p - t), len(t - p)
    precision = _ratio(tp, tp + fp, 1.0 if not t else 0.0)
    recall = _ratio(tp, tp + fn, 1.0)
    f1 = _ratio(2 * precision * recall, precision + recall, 0.0)
    return TileScores(tp, fp, fn, precision, recall, f1)


def event_detection(events: Sequence[set[int]], traversal_tiles: Sequence[set[int]],
                    changed_after: Sequence[set[int]]) -> EventScores:
    """Recall and detection delay per change event.

    events: truth tiles per event. traversal_tiles[k]: tiles traversal k observed (in ingest order).
    changed_after[k]: tiles in state `changed` after traversal k was ingested and decided.
    An event's delay is the number of traversals that observed any of its tiles, up to and
    including the first k after which one of its tiles is changed (None if never).
    """
    if len(traversal_tiles) != len(changed_after):
        raise ValueError(f"traversal_tiles ({len(traversal_tiles)}) and changed_after ({len(changed_after)}) "
                         f"must have one entry per traversal")
    delays: list[int | None] = []
    for ev in events:
        seen, delay = 0, None
        for obs, changed in zip(traversal_tiles, changed_after):
            if ev & obs:
                seen += 1
            if ev & changed:
                delay = seen
                break
        delays.append(delay)
    got = [d for d in delays if d is not None]
    return EventScores(events=len(events), detected=len(got), recall=_ratio(len(got), len(events), 1.0),
                       delays=delays, mean_delay=float(np.mean(got)) if got else None,
                       median_delay=float(np.median(got)) if got else None)


def false_update_share(modified: Iterable[int], truth: Iterable[int], all_tiles: Iterable[int],
                       ignore: Iterable[int] = ()) -> float:
    """Share of truly unchanged tiles (all - truth - ignore) whose map an applied patch modified."""
    unchanged = set(all_tiles) - set(truth) - set(ignore)
    return _ratio(len(set(modified) & unchanged), len(unchanged), 0.0)


def tiles_of_geometries(geoms: Iterable[BaseGeometry]) -> set[int]:
    """Tiles that any of the geometries touches (e.g. the old and new geometry of applied patch ops)."""
    out: set[int] = set()
    for g in geoms:
        ids, _ = tile_overlaps(g.buffer(1e-6) if g.area == 0 else g)
        out.update(int(t) for t in ids)
    return out


# ---------------------------------------------------------------- map quality and patch geometry (issue 6)
#
# * Map quality in the changed areas: windows (the 60 m x 30 m ego window, mapstore.window) at poses
#   along the lanes that pass through each change area; per window the map's vectors are scored
#   against the true world's with the project's evaluator's chamfer pair scores and matching rule
#   (models.evaluator); a map has no confidences, so the AP is the order-free precision x recall
#   (`map_scores`). The stored prior before any update is the copy-prior baseline; the map after the
#   applied patches is the update. Both see the same windows, so the difference is what the patches
#   bought. `change_area_quality` clips all maps to each change area (grown by a margin) first.
# * Patch geometry error: per applied add / replace, the symmetric chamfer distance between the new
#   geometry and the nearest true element of its class, both clipped to the patch's tiles (where the
#   patch claims the map), sampled densely; median and 90th percentile over ops.
# * Modified tiles (for false updates): the tiles where an applied op really moved the map, i.e.
#   where the new and old geometry are more than `modified_tol_m` apart (a replace re-estimates
#   a whole element, but only its changed stretch modifies the map).


@dataclass(frozen=True)
class QualityConfig:
    window_margin_m: float = 5.0  # lanes within this of a change area carry its windows (a lane's centre is
    #                               ~1.75 m from its dividers, so a changed divider's neighbours are within it)
    window_spacing_m: float = 5.0  # stations along those lanes: every 5 m (a window is 60 m long: heavy overlap)
    max_windows_per_change: int = 8  # evenly picked among the stations, so big changes do not dominate
    heading_span_m: float = 1.0  # yaw = chord direction over +-1 m of lane (changedet.synth.drives does so)
    geom_spacing_m: float = 0.1  # point spacing for the geometry-error chamfer (a tenth of the 1.0 m threshold)
    geom_match_radius_m: float = 2.0  # true elements this near a patch geometry are candidates (evaluator buffer)
    geom_cap_m: float = 5.0  # error of an op with no true element of its class nearby (a wrong addition)
    modified_tol_m: float = 0.25  # a map point moved by less (half an evidence cell) is not a modification
    modified_min_len_m: float = 0.5  # ... and a tile needs this much moved geometry (one evidence cell), so a
    #                                  line end touching a tile edge does not modify the tile beyond it
    retire_match_m: float = 1.0  # a retired element with a true element of its class within this chamfer
    #                              distance was still there (a wrong retire); 1.0 m is the middle AP threshold


def change_windows(areas: Sequence[BaseGeometry], lanes: Sequence[Any], config: QualityConfig = QualityConfig()
                   ) -> list[list[tuple[float, float, float]]]:
    """Per change area, window poses (x, y, yaw) along the lanes (`.centerline`) that pass through it.

    Stations every `window_spacing_m` on each lane's stretch inside the area grown by `window_margin_m`,
    heading along the lane; at most `max_windows_per_change`, evenly picked. An area no lane reaches gets
    one pose at its centroid, heading along the nearest lane."""
    cl = np.array([ln.centerline for ln in lanes], dtype=object)
    out = []
    for area in areas:
        zone = area.buffer(config.window_margin_m)
        poses: list[tuple[float, float, float]] = []
        for line in cl[shapely.intersects(cl, zone)] if len(cl) else []:
            inside = line.intersection(zone)
            for part in shapely.get_parts(inside):
                if part.geom_type != "LineString" or part.length <= 0:
                    continue
                a = line.project(shapely.Point(part.coords[0]))
                b = a + part.length
                n = max(1, int(part.length // config.window_spacing_m) + 1)
                for s in np.linspace(a, b, n) if n > 1 else [0.5 * (a + b)]:
                    poses.append(_pose_on(line, float(s), config.heading_span_m))
        if not poses and len(cl):
            c = area.centroid
            line = cl[int(np.argmin(shapely.distance(cl, c)))]
            poses.append((c.x, c.y, _pose_on(line, line.project(c), config.heading_span_m)[2]))
        if len(poses) > config.max_windows_per_change:
            pick = np.linspace(0, len(poses) - 1, config.max_windows_per_change).round().astype(int)
            poses = [poses[i] for i in pick]
        out.append(poses)
    return out


def _pose_on(line, s: float, span: float) -> tuple[float, float, float]:
    p = line.interpolate(s)
    a, b = line.interpolate(max(0.0, s - span)), line.interpolate(min(line.length, s + span))
    return float(p.x), float(p.y), float(np.arctan2(b.y - a.y, b.x - a.x))


def clip_elements(elements: Sequence[Any], zone: BaseGeometry) -> list[Any]:
    """The elements' parts inside a zone (region frame), one element per part (ids suffixed '#k')."""
    out = []
    for e in elements:
        if not e.geom.intersects(zone):
            continue
        parts = [g for g in shapely.get_parts(e.geom.intersection(zone))
                 if g.geom_type in ("LineString", "Polygon") and not g.is_empty and (g.length > 0)]
        out += [e.with_geom(g) if len(parts) == 1 else replace(e.with_geom(g), id=f"{e.id}#{k}")
                for k, g in enumerate(parts)]
    return out


def window_samples(elements: Sequence[Any], poses: Sequence[tuple[float, float, float]]
                   ) -> list[list[tuple[int, np.ndarray]]]:
    """Per pose, the map's vectors in the ego window: [(cls, (P, 2) ego metres)]."""
    from mapstore.window import WindowIndex

    index = WindowIndex(list(elements))
    return [[(v.cls, v.pts) for v in index.query(*p) if len(v.pts) >= 2] for p in poses]


def map_scores(preds: Sequence[Sequence[tuple[int, np.ndarray]]], gts: Sequence[Sequence[tuple[int, np.ndarray]]]
               ) -> dict[str, Any]:
    """Chamfer precision / recall / AP of a map (vectors without scores) against the truth, per class.

    preds, gts: per sample [(cls, (P, 2) ego metres)]. Pairs are scored exactly as the project's evaluator does
    (`models.evaluator.score_matrix`: MapTR chamfer distance where the buffers intersect), each map vector
    takes its best true vector, and a true vector within the threshold counts once (the evaluator's rule).
    A map has no confidences, so the evaluator's AP would depend on the order of tied scores; the AP here is
    the order-free one of a single operating point, precision x recall: the evaluator's AP when the map's
    wrong vectors rank first (any other order scores higher). Mean over 0.5 / 1.0 / 1.5 m per class;
    `mAP` over all classes (0 for a class without truth, as the evaluator), `mAP_present` over the classes
    present in the truth or in the map (a map vector of a class the truth lacks there, e.g. a crossing that
    was removed, scores that class 0; a class in neither is left out); `gts` and `preds` count vectors."""
    from models.evaluator import DEFAULT_CONFIG as ECFG
    from models.evaluator import resample_lines, score_matrix

    names, thr = ECFG.class_names, ECFG.thresholds
    tp = np.zeros((len(names), len(thr)))
    n_pred, n_gt = np.zeros(len(names)), np.zeros(len(names))
    for sp, sg in zip(preds, gts):
        for c in range(len(names)):
            p = [np.asarray(v, np.float64) for k, v in sp if k == c and len(v) >= 2]
            g = [np.asarray(v, np.float64) for k, v in sg if k == c and len(v) >= 2]
            n_pred[c] += len(p)
            n_gt[c] += len(g)
            if not p or not g:
                continue
            sc = score_matrix(resample_lines(p, ECFG.num_sample_points), resample_lines(g, ECFG.num_sample_points))
            best = sc.argmax(axis=1)  # (Np,) best true vector of each map vector (lowest index on ties)
            dist = -sc[np.arange(len(p)), best]  # (Np,)
            for k, t in enumerate(thr):
                tp[c, k] += len(np.unique(best[dist <= t]))
    out: dict[str, Any] = {"AP": {}, "gts": {}, "preds": {}}
    for c, name in enumerate(names):
        prec = tp[c] / n_pred[c] if n_pred[c] else np.ones(len(thr)) * (1.0 if not n_gt[c] else 0.0)
        rec = tp[c] / n_gt[c] if n_gt[c] else np.zeros(len(thr))
        ap = prec * rec
        out["AP"][name] = {**{str(float(t)): float(v) for t, v in zip(thr, ap)}, "mean": float(ap.mean()),
                           "precision": float(prec.mean()), "recall": float(rec.mean())}
        out["gts"][name], out["preds"][name] = int(n_gt[c]), int(n_pred[c])
    out["mAP"] = float(np.mean([out["AP"][n]["mean"] for n in names]))
    present = [out["AP"][n]["mean"] for n in names if out["gts"][n] > 0 or out["preds"][n] > 0]
    out["mAP_present"] = float(np.mean(present)) if present else None
    return out


def window_ap(map_elements: Sequence[Any], true_elements: Sequence[Any],
              poses: Sequence[tuple[float, float, float]]) -> dict[str, Any]:
    """`map_scores` of a map's windows at the poses against the true world's windows."""
    return map_scores(window_samples(map_elements, poses), window_samples(true_elements, poses))


def _gain(before: dict[str, Any], after: dict[str, Any]) -> dict[str, Any]:
    gp = None if before["mAP_present"] is None else 100.0 * (after["mAP_present"] - before["mAP_present"])
    return {"copy_prior": before, "updated": after, "gain_points": 100.0 * (after["mAP"] - before["mAP"]),
            "gain_points_present": gp}


def map_quality(prior: Sequence[Any], updated: Sequence[Any], true_elements: Sequence[Any],
                poses: Sequence[tuple[float, float, float]]) -> dict[str, Any]:
    """AP of the copy-prior baseline (the map before the update) and of the updated map, on the same windows.

    Returns {"windows", "copy_prior": map_scores dict, "updated": map_scores dict, "gain_points": mAP gain x 100,
    "gain_points_present": the same on `mAP_present`}."""
    if not poses:
        return {"windows": 0, "copy_prior": None, "updated": None, "gain_points": None, "gain_points_present": None}
    return {"windows": len(poses)} | _gain(window_ap(prior, true_elements, poses), window_ap(updated, true_elements, poses))


def change_area_quality(prior: Sequence[Any], updated: Sequence[Any], true_elements: Sequence[Any],
                        areas: Sequence[BaseGeometry], windows: Sequence[Sequence[tuple[float, float, float]]],
                        config: QualityConfig = QualityConfig()) -> dict[str, Any]:
    """`map_quality` on each change's windows with every map clipped to that change's area grown by
    `window_margin_m`: only the changed stretch and what lies beside it is scored (a 60 m window holds
    mostly unchanged map, which dilutes the full-window AP). All changes' samples are scored together."""
    samples: dict[str, list] = {"prior": [], "updated": [], "true": []}
    for area, poses in zip(areas, windows):
        if not poses:
            continue
        zone = area.buffer(config.window_margin_m)
        for key, els in (("prior", prior), ("updated", updated), ("true", true_elements)):
            samples[key] += window_samples(clip_elements(els, zone), poses)
    if not samples["true"]:
        return {"windows": 0, "copy_prior": None, "updated": None, "gain_points": None, "gain_points_present": None}
    return {"windows": len(samples["true"])} | _gain(map_scores(samples["prior"], samples["true"]),
                                                     map_scores(samples["updated"], samples["true"]))


def chamfer_m(a: BaseGeometry, b: BaseGeometry, spacing: float) -> float:
    """Symmetric chamfer distance (mean of both directed mean nearest distances) of two geometries' lines."""
    pa_, pb = sample_points(a, spacing), sample_points(b, spacing)
    if len(pa_) == 0 or len(pb) == 0:
        return float("inf")
    la, lb = shapely.union_all(lines_of(a)), shapely.union_all(lines_of(b))
    return 0.5 * float(shapely.distance(shapely.points(pa_), lb).mean() + shapely.distance(shapely.points(pb), la).mean())


def _true_index(true_elements: Sequence[Any]):
    geoms = np.array([e.geom for e in true_elements], dtype=object)
    return shapely.STRtree(geoms), geoms, np.array([int(e.cls) for e in true_elements], dtype=np.int64)


def _nearest_true(g: BaseGeometry, cls: int, area: BaseGeometry, index, radius: float, spacing: float) -> float:
    """Smallest chamfer distance from g (inside area) to a true element of class cls clipped to area."""
    tree, geoms, classes = index
    best = float("inf")
    for k in tree.query(g.buffer(radius)):
        if classes[k] != cls:
            continue
        t = geoms[k].intersection(area) if classes[k] != 1 else geoms[k]  # a crossing is compared whole
        if t.is_empty:
            continue
        best = min(best, chamfer_m(g, t, spacing))
    return best


def _op_area(patch: Any) -> BaseGeometry:
    from changedet.patches.build import group_area

    return group_area(list(patch.tiles))


def patch_geometry_error(patches: Sequence[Any], true_elements: Sequence[Any],
                         config: QualityConfig = QualityConfig()) -> dict[str, Any]:
    """Chamfer error of applied adds / replaces against the true world, inside each patch's tiles.

    patches: objects with `.tiles` and `.ops` (changedet.patches.model.Patch). A trimmed replace (a retire of the
    part inside the group) is not a geometry and is scored by `retire_accuracy`. An op with no true element of
    its class within `geom_match_radius_m` counts `geom_cap_m` (a wrong addition). Returns n, unmatched,
    median_m, p90_m, mean_m and the per-op errors."""
    index = _true_index(true_elements)
    errs: list[float] = []
    unmatched = 0
    for p in patches:
        area = _op_area(p)
        for op in p.ops:
            if op.kind not in ("add", "replace") or op.evidence.get("kind") == "trimmed":
                continue
            g = op.geom if int(op.cls) == 1 else op.geom.intersection(area)
            if g.is_empty:
                continue
            e = _nearest_true(g, int(op.cls), area, index, config.geom_match_radius_m, config.geom_spacing_m)
            if not np.isfinite(e) or e > config.geom_cap_m:
                unmatched += 1
                e = config.geom_cap_m
            errs.append(e)
    arr = np.array(errs)
    return {"n": len(errs), "unmatched": unmatched,
            "median_m": float(np.median(arr)) if len(arr) else None,
            "p90_m": float(np.percentile(arr, 90)) if len(arr) else None,
            "mean_m": float(arr.mean()) if len(arr) else None,
            "errors_m": [round(float(e), 4) for e in errs]}


def retire_accuracy(patches: Sequence[Any], true_elements: Sequence[Any], config: QualityConfig = QualityConfig()
                    ) -> dict[str, Any]:
    """Applied retires (and trims) whose element is really gone from the true world inside the patch's tiles."""
    index = _true_index(true_elements)
    n = correct = 0
    for p in patches:
        area = _op_area(p)
        for op in p.ops:
            trimmed = op.kind == "replace" and op.evidence.get("kind") == "trimmed"
            if op.kind != "retire" and not trimmed:
                continue
            gone = op.old_geom if int(op.cls) == 1 else op.old_geom.intersection(area)
            if trimmed:
                gone = gone.difference(op.geom.buffer(config.modified_tol_m)) if int(op.cls) != 1 else gone
            if gone.is_empty:
                continue
            n += 1
            e = _nearest_true(gone, int(op.cls), area, index, config.geom_match_radius_m, config.geom_spacing_m)
            correct += int(not e <= config.retire_match_m)
    return {"n": n, "correct": correct, "share_correct": _ratio(correct, n, 1.0)}


def modified_tiles(patches: Sequence[Any], config: QualityConfig = QualityConfig()) -> set[int]:
    """Tiles where applied ops moved the map (`changedet.patches.moved.moved_tiles`, with this config's
    `modified_tol_m`, `modified_min_len_m` and `geom_spacing_m`)."""
    moved = MovedConfig(tol_m=config.modified_tol_m, min_len_m=config.modified_min_len_m,
                        spacing_m=config.geom_spacing_m)
    return moved_tiles([op for p in patches for op in p.ops], moved)
