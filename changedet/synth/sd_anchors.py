"""Anchors for PGMapNet's queries: candidate map vectors from the SD road layer and the map memory.

PriorMaskMap starts query i at prior instance i (models/priormaskmap.py `_anchors`). PGMapNet has no HD
prior, but it has two priors that can be turned into candidate vectors the same way:

* **SD anchors** (`sd_anchor_elements`, region frame, built once per map): each SD road centreline
  offset sideways, as the OSM world generator (changedet/synth/osm_world.py) draws a road from its way:
  candidate *boundaries* at +/- half the road width, candidate *dividers* at the lane lines between
  the lanes (-w/2 + j w/n, j = 1..n-1 for n lanes; on a two-way road these include the line between
  the two directions, which is the centreline itself for an even lane count). The road width is the
  OSM ``width`` tag where the way has one, else lanes x ``lane_width_m`` (a two-way road tagged with one
  lane: ``single_track_width_m``, and no divider). The boundaries are the outline of the union of the
  roads' areas (round caps), so they run around junctions instead of across them, cut into pieces of
  at most ``boundary_piece_m``; the dividers are clipped out of the other roads' areas (flat caps), so
  they stop where a crossing road begins. The SD layer has no crossing tags (the OSM importer keeps
  ways, not ``highway=crossing`` nodes; derived SD maps have none), so there are no crossing anchors.
* **Memory anchors**: the map memory's vectors as they are (the fleet's earlier predictions at night,
  the simulated memory in training, changedet.synth.pg_inputs).

`anchor_arrays` puts a frame's anchors into fixed slots: memory first (closer to HD), then SD, each
nearest to the ego vehicle first when they do not all fit, resampled to the network's points per
vector and normalised like PriorMaskMap's prior_pts (``BEVGrid.normalize``, clipped to [0, 1]).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString
from shapely.ops import substring

from changedet.synth.osm_world import OSMWorldConfig
from mapstore.elements import BOUNDARY, DIVIDER, MapElement, SDRoad
from mapstore.window import WindowIndex
from models.bev import BEVGrid, nearest_first, resample_polyline
from models.pgmapnet import ANCHOR_MEMORY, ANCHOR_SD

ANCHOR_KEYS: tuple[str, ...] = ("anchor_pts", "anchor_cls", "anchor_valid", "anchor_src")  # batch keys (PGMapNet use_anchors)
JOIN_TOL_M = 1e-6  # consecutive window pieces whose ends meet this closely are one line (cut boundary rings)


@dataclass(frozen=True)
class AnchorConfig:
    """How SD roads become anchors and how many anchor slots a frame has (ours unless said)."""

    lane_width_m: float = OSMWorldConfig.lane_width_m  # as the OSM world generator: 3.5 m per lane
    single_track_width_m: float = OSMWorldConfig.single_track_width_m  # two-way road tagged lanes=1 (4.5 m)
    boundary_piece_m: float = OSMWorldConfig.boundary_piece_m  # boundary outline cut into pieces this long
    min_hole_area_m2: float = OSMWorldConfig.min_hole_area_m2  # smaller holes of the road area are artefacts
    min_anchor_m: float = 1.0  # ours: shorter (clipped) pieces are no anchor
    slots: int = 40  # ours: anchor slots per frame (= PGMapNetConfig.num_anchors)

    def __post_init__(self) -> None:
        if self.lane_width_m <= 0 or self.single_track_width_m <= 0:
            raise ValueError("AnchorConfig: lane widths must be positive")
        if self.slots < 0:
            raise ValueError(f"AnchorConfig.slots must be >= 0, got {self.slots}")


def road_width(road: SDRoad, cfg: AnchorConfig = AnchorConfig()) -> float:
    """Metres between the road's two edges: its ``width`` tag, else lanes x lane width (module doc)."""
    tag = road.attrs.get("width")
    if tag is not None:
        try:
            w = float(str(tag).split()[0])
            if w > 0:
                return w
        except ValueError:
            pass
    if road.lanes <= 1 and road.attrs.get("oneway") is False:
        return cfg.single_track_width_m
    return max(1, road.lanes) * cfg.lane_width_m


def _offset(line: LineString, d: float) -> list[LineString]:
    """Parts of the curve at signed distance d (positive = left of the point order)."""
    if abs(d) < 1e-9:
        return [line]
    g = shapely.offset_curve(line, d, join_style="round")
    return [p for p in getattr(g, "geoms", [g]) if p.geom_type == "LineString" and not p.is_empty]


def _line_parts(g, min_len: float) -> list[LineString]:
    parts = []
    for p in getattr(g, "geoms", [g]):
        if p.geom_type == "LineString" and p.length >= min_len:
            parts.append(p)
        elif p.geom_type == "MultiLineString":
            parts.extend(q for q in p.geoms if q.length >= min_len)
    return parts


def _ring_pieces(ring, piece_m: float, min_len: float) -> list[LineString]:
    line = LineString(np.asarray(ring.coords)[:, :2])
    n = max(1, math.ceil(line.length / piece_m))
    step = line.length / n
    pieces = [substring(line, k * step, (k + 1) * step) for k in range(n)]
    return [p for p in pieces if p.geom_type == "LineString" and p.length >= min_len]


def sd_anchor_elements(roads: Sequence[SDRoad], cfg: AnchorConfig = AnchorConfig()) -> list[MapElement]:
    """SD roads (region frame) -> candidate boundaries (cls 2) and dividers (cls 0), region frame (module doc)."""
    roads = [r for r in roads if r.geom.length > 0]
    if not roads:
        return []
    widths = [road_width(r, cfg) for r in roads]
    out: list[MapElement] = []
    flat = [r.geom.buffer(w / 2, cap_style="flat", join_style="round") for r, w in zip(roads, widths)]
    tree = shapely.STRtree(flat)
    for k, (r, w) in enumerate(zip(roads, widths)):
        n = max(1, r.lanes)
        if n < 2:
            continue  # one lane (one-way or single track): no lane line
        others = [flat[i] for i in tree.query(r.geom.buffer(w / 2)) if i != k]
        cut = shapely.union_all(others) if others else None
        for j in range(1, n):
            for part in _offset(r.geom, -w / 2 + j * (w / n)):
                g = part.difference(cut) if cut is not None else part
                for p_i, piece in enumerate(_line_parts(g, cfg.min_anchor_m)):
                    out.append(MapElement(id=f"anchor:div:{r.id}:{j}:{p_i}", cls=DIVIDER, geom=piece))
    area = shapely.union_all([r.geom.buffer(w / 2, cap_style="round", join_style="round")
                              for r, w in zip(roads, widths)])
    ring_no = 0
    for poly in getattr(area, "geoms", [area]):
        if poly.geom_type != "Polygon" or poly.is_empty:
            continue
        rings = [poly.exterior] + [h for h in poly.interiors if shapely.Polygon(h).area >= cfg.min_hole_area_m2]
        for ring in rings:
            for i, piece in enumerate(_ring_pieces(ring, cfg.boundary_piece_m, cfg.min_anchor_m)):
                out.append(MapElement(id=f"anchor:bnd:{ring_no}:{i}", cls=BOUNDARY, geom=piece))
            ring_no += 1
    return out


def window_vectors(index: WindowIndex | None, pose: Sequence[float], n_points: int,
                   min_len_m: float = AnchorConfig.min_anchor_m) -> list[tuple[int, np.ndarray]]:
    """The index's elements around pose (x, y, yaw), ego frame, clipped: [(cls, (n_points, 2) metres)];
    consecutive pieces that meet end to start (a boundary ring cut into pieces) are joined into one."""
    if index is None:
        return []
    x, y, yaw = map(float, pose[:3])
    joined: list[tuple[int, np.ndarray]] = []
    for v in index.query(x, y, yaw):  # in index order: the pieces of one boundary ring follow each other
        if joined and joined[-1][0] == v.cls and np.allclose(joined[-1][1][-1], v.pts[0], atol=JOIN_TOL_M):
            joined[-1] = (joined[-1][0], np.concatenate([joined[-1][1], v.pts[1:]]))  # the next piece of one line
        else:
            joined.append((int(v.cls), v.pts))
    return [(c, resample_polyline(p, n_points)) for c, p in joined
            if len(p) >= 2 and float(np.sum(np.hypot(*np.diff(p, axis=0).T))) >= min_len_m]


def anchor_arrays(memory: Sequence[tuple[int, np.ndarray]], sd: Sequence[tuple[int, np.ndarray]], slots: int,
                  grid: BEVGrid, n_points: int) -> dict[str, np.ndarray]:
    """Ego-frame vectors [(cls, (P_i, 2) metres)] of the memory and the SD layer -> one frame's anchors:

    anchor_pts (A, n_points, 2) float32 normalised (grid.normalize, clipped to [0, 1]), anchor_cls (A,)
    int64, anchor_valid (A,) bool, anchor_src (A,) int64 (models.pgmapnet ANCHOR_MEMORY / ANCHOR_SD) with
    A = slots: memory first, then SD, nearest first when they do not fit."""
    mem = nearest_first([(c, np.asarray(p, np.float64)) for c, p in memory if len(p) >= 2], slots, slots)
    rest = slots - len(mem)
    sd_kept = nearest_first([(c, np.asarray(p, np.float64)) for c, p in sd if len(p) >= 2], rest, rest) if rest else []
    pts = np.zeros((slots, n_points, 2), np.float32)
    cls = np.zeros(slots, np.int64)
    valid = np.zeros(slots, bool)
    src = np.full(slots, ANCHOR_SD, np.int64)
    src[:len(mem)] = ANCHOR_MEMORY
    for k, (c, p) in enumerate(list(mem) + list(sd_kept)):
        p = p if len(p) == n_points else resample_polyline(p, n_points)
        pts[k] = np.clip(grid.normalize(p), 0.0, 1.0)
        cls[k], valid[k] = c, True
    return {"anchor_pts": pts, "anchor_cls": cls, "anchor_valid": valid, "anchor_src": src}


__all__ = ["ANCHOR_KEYS", "AnchorConfig", "anchor_arrays", "road_width", "sd_anchor_elements", "window_vectors"]
