"""Lanelet2 export: a region's map at a version, written through the `lanelet2` package (OSM XML, WGS84).

What becomes what:
  * every lane of the region -> a lanelet whose left / right bounds are linestrings:
      - a lane imported from Lanelet2 (it keeps its bound ways, `mapstore.importers.lanelet2`): its own lanelet
        id and tags, and per side its bound way with the way's id, tags and node ids (so neighbours share a
        bound and successors share their end nodes, as in the source). A bound way that is a map element takes
        the element's geometry and tags at the version (a replaced element keeps its id: it is the same element
        with new geometry; its ends within `end_snap_m` of the way's end nodes stay on them, so joints hold). A bound element retired at the version is gone: the lanelet gets the new element
        that lies along it (a new id, clipped to the lanelet and ended at its nodes) or, when there is none, a
        `virtual` bound with a new id. Bounds that are no map element (virtual lines, zebra markings, ...) keep
        their ids as they were read;
      - any other lane (AV2, OpenDRIVE): bounds at +-width/2 of its centreline, each tagged with the line type
        of the divider or boundary it runs along (dashed / solid / kerb), else `virtual`; successors share
        their end points (joined through the lane graph), so the routing graph has its successor edges;
  * crossings -> crosswalk lanelets (their polygon split into two bounds along the walking direction); a crossing
    that a Lanelet2 road lanelet between zebra markings carried is that lanelet, and a zebra ring stays its way;
  * dividers and boundaries that bound no lanelet -> linestrings (`line_thin` dashed / solid, `road_border` or
    their Lanelet2 type).
Ids: an element or lane read from Lanelet2 keeps its OSM id; anything else gets a new id derived from its stored
id (a hash, so the same element has the same id in every export); points without a source node get fresh ids.
The projector is the region's own: a UTM projector at the region's origin for UTM and AV2 city frames (the
region frame is then the projector's frame), a local Cartesian one at a transverse Mercator region's origin.
Not in the store, so not exported: regulatory elements, areas, lanelets of non-vehicle subtypes other than
crosswalks (bicycle lanes, walkways, rails). Lanes are not versioned: the lanes stored now are exported.
"""

from __future__ import annotations

import hashlib
import itertools
from dataclasses import dataclass, field
from pathlib import Path

import lanelet2
import numpy as np
import shapely
import shapely.ops
from lanelet2.core import AttributeMap, GPSPoint, Lanelet, LaneletMap, LineString3d, Point3d
from lanelet2.io import Origin
from lanelet2.projection import LocalCartesianProjector, UtmProjector
from shapely.geometry import LineString, Polygon

from mapstore.crs import Region
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, Lane, MapElement
from mapstore.importers.lanelet2 import Lanelet2Config

LANELET2_SOURCE = "lanelet2"


class Lanelet2ExportError(ValueError):
    """A region that cannot be written as Lanelet2 (one line saying what is missing)."""


@dataclass(frozen=True)
class Lanelet2ExportConfig:
    """Tolerances and defaults of the export."""

    # New ids live in [new_id_base, new_id_base + new_id_span), fresh points above it: above openstreetmap.org's
    # ids (< 2 * 10^10), below 2^63. Lanelet2 maps may use any int64 (mapping_example.osm's reach 9.2 * 10^18), so
    # the source ids an export keeps are reserved first and a new id never takes one.
    new_id_base: int = 10**12
    new_id_span: int = 1 << 39
    same_point_m: float = 1e-3  # points closer than this are one node (stored coordinates keep 0.1 mm)
    mark_match_m: float = 0.5  # an offset bound takes the type of a line whose mean distance to it is below this
    mark_cover: float = 0.5  # ... and that lies within mark_match_m of at least this share of the bound's points
    replacement_match_m: float = 1.0  # a new element this close (mean distance) to a retired bound replaces it
    end_snap_m: float = 1.0  # a re-drawn bound's ends this near its way's end nodes stay on them (= snap_tol_m of
    #                          changedet.patches.build: patch lines end on prior end points within 1 m)
    default_lane_width_m: float = 3.5  # a lane stored without a width (a common urban lane width)
    lane_tags: tuple[tuple[str, str], ...] = (("subtype", "road"), ("location", "urban"), ("one_way", "yes"))
    crosswalk_tags: tuple[tuple[str, str], ...] = (("subtype", "crosswalk"), ("one_way", "no"),
                                                   ("participant:pedestrian", "yes"))
    crosswalk_bound_type: str = "pedestrian_marking"


@dataclass
class Lanelet2Export:
    """What one export wrote."""

    out: str
    region: str
    version: int
    lanelets: int = 0  # vehicle lanelets (one per lane)
    crosswalks: int = 0  # crosswalk lanelets
    linestrings: int = 0
    points: int = 0
    kept_ids: int = 0  # lanelets and linestrings under their source's id
    new_ids: int = 0
    projector: str = ""
    notes: list[str] = field(default_factory=list)
    lanelet_of: dict[str, int] = field(default_factory=dict, repr=False)  # lane id -> its lanelet's id


def region_projector(region: Region, fallback_lonlat: tuple[float, float] | None = None):
    """(lanelet2 projector, description) for the region's frame: UTM at the region's origin for UTM / AV2 city
    frames (a UTM region without offset: plain UTM, origin `fallback_lonlat` for the zone), local Cartesian at
    the origin of a transverse Mercator frame."""
    if region.kind == "tmerc":
        op = region.base_crs.coordinate_operation
        params = {q.name: float(q.value) for q in (op.params if op is not None else [])}
        lat, lon = params.get("Latitude of natural origin", 0.0), params.get("Longitude of natural origin", 0.0)
        return LocalCartesianProjector(Origin(lat, lon)), f"LocalCartesian origin lat {lat:.9f} lon {lon:.9f}"
    if region.offset_x == 0.0 and region.offset_y == 0.0:
        lon, lat = fallback_lonlat if fallback_lonlat is not None else region.wgs84_origin()
        return UtmProjector(Origin(lat, lon), False, False), f"UTM (no offset) zone of lat {lat:.6f} lon {lon:.6f}"
    lon, lat = region.wgs84_origin()
    return UtmProjector(Origin(lat, lon)), f"UTM origin lat {lat:.9f} lon {lon:.9f}"


def _orient_like(left: np.ndarray, right: np.ndarray) -> bool:
    """Whether `left` (N, 2) must be reversed to run the same way as `right` (M, 2)."""
    same = np.linalg.norm(left[0] - right[0]) + np.linalg.norm(left[-1] - right[-1])
    flipped = np.linalg.norm(left[0] - right[-1]) + np.linalg.norm(left[-1] - right[0])
    return bool(flipped < same)


def _offset(center: np.ndarray, d: float) -> np.ndarray:
    """(N, 2) polyline moved `d` metres to its left (negative: right) along the vertex normals -> (N, 2)."""
    t = np.gradient(center, axis=0)  # (N, 2) tangents (one-sided at the ends)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    return center + d * np.stack([-t[:, 1], t[:, 0]], axis=1)


def split_crossing(poly: Polygon) -> tuple[np.ndarray, np.ndarray]:
    """A crossing polygon -> (left, right) bounds, (L, 2) and (R, 2), both along its long (walking) axis: the
    two ring edges at the ends of that axis are the ends of the lanelet."""
    ring = np.asarray(shapely.orient_polygons(poly).exterior.coords)[:-1]  # (n, 2), counter-clockwise
    n = len(ring)
    rect = np.asarray(poly.minimum_rotated_rectangle.exterior.coords)[:4]
    sides = [rect[1] - rect[0], rect[2] - rect[1]]
    u = max(sides, key=lambda s: float(np.hypot(*s)))
    u = u / max(float(np.hypot(*u)), 1e-12)
    mid = (ring + np.roll(ring, -1, axis=0)) / 2.0 @ u  # (n,) edge i = ring[i] -> ring[i + 1]
    lo, hi = int(np.argmin(mid)), int(np.argmax(mid))
    if n < 4 or (hi - lo) % n in (0, 1, n - 1):
        h = n // 2
        a, b = ring[: h + 1], np.vstack([ring[h:], ring[:1]])
    else:
        a = ring[[(lo + 1 + k) % n for k in range((hi - lo) % n)]]  # from the end of edge lo to the start of hi
        b = ring[[(hi + 1 + k) % n for k in range((lo - hi) % n)]]
    # Counter-clockwise: along `a` the inside is on the left, so `a` is the right bound and `b`, reversed, the left.
    return b[::-1], a


def _same_line(a: np.ndarray, b: np.ndarray, tol: float) -> bool:
    """Whether polylines (N, 2) and (M, 2) have the same points, in either direction, within `tol` metres."""
    return a.shape == b.shape and (bool(np.all(np.linalg.norm(a - b, axis=1) < tol))
                                   or bool(np.all(np.linalg.norm(a[::-1] - b, axis=1) < tol)))


def crossing_bounds(el: MapElement) -> tuple[np.ndarray, np.ndarray]:
    """(left, right) bounds, (L, 2) and (R, 2), of a crossing polygon: those it was read with (a Lanelet2 crossing
    keeps its right bound's ring indices, attrs ``right_bound``), else `split_crossing`."""
    ring = np.asarray(el.geom.exterior.coords)[:-1, :2]  # (n, 2)
    idx, n = el.attrs.get("right_bound"), len(ring)
    if isinstance(idx, list) and len(idx) >= 2 and all(isinstance(k, int) and 0 <= k < n for k in idx):
        rest = [k for k in range(n) if k not in set(idx)]
        forward = (idx[1] - idx[0]) % n == 1
        steps = {(q - p) % n for p, q in itertools.pairwise(idx)}
        if len(rest) >= 2 and steps == ({1} if forward else {n - 1}):
            left = ring[rest][::-1] if forward else ring[rest]
            return left, ring[idx]
    return split_crossing(el.geom)


class _Builder:
    """Points, linestrings and ids of one export (lanelet2 objects in the projector's frame)."""

    def __init__(self, region: Region, proj, cfg: Lanelet2ExportConfig):
        self.region, self.proj, self.cfg = region, proj, cfg
        self.used: dict[str, set[int]] = {"point": set(), "line": set(), "lanelet": set()}  # ids per OSM kind
        self.reserved: dict[str, set[int]] = {k: set() for k in self.used}
        self.nodes: dict[str, tuple[Point3d, np.ndarray]] = {}  # source node id -> (point, region xy)
        self.by_cell: dict[tuple[int, int], Point3d] = {}
        self.lines: dict[str, LineString3d] = {}
        self.line_xy: dict[str, np.ndarray] = {}
        self.next_point = cfg.new_id_base + cfg.new_id_span
        self.kept = self.new = 0

    def claim(self, want: int | None, key: str, kind: str = "line") -> int:
        """`want` (a source id) when no primitive of this kind has it yet, else a new id derived from `key`
        (the same key gets the same id in every export)."""
        used = self.used[kind]
        if want is not None and want not in used:
            used.add(want)
            self.kept += 1
            return want
        h = int.from_bytes(hashlib.sha256(key.encode()).digest()[:8], "little")
        i = self.cfg.new_id_base + h % self.cfg.new_id_span
        while i in used or i in self.reserved[kind]:
            i += 1
        used.add(i)
        self.new += 1
        return i

    def reserve(self, kind: str, ids) -> None:
        """Source ids (strings or ints) the export keeps: no new id of this kind may take them."""
        self.reserved[kind].update(i for i in map(_int_id, ids) if i is not None)

    def _cell(self, xy: np.ndarray) -> tuple[int, int]:
        c = np.rint(xy / self.cfg.same_point_m)
        return int(c[0]), int(c[1])

    def _project(self, xy: np.ndarray) -> np.ndarray:
        """(N, 2) region metres -> (N, 2) projector metres (through WGS84)."""
        lon, lat = self.region.to_wgs84(xy[:, 0], xy[:, 1])
        out = np.empty_like(xy)
        for i, (lo, la) in enumerate(zip(lon, lat)):
            p = self.proj.forward(GPSPoint(float(la), float(lo), 0.0))
            out[i] = (p.x, p.y)
        return out

    def points(self, xy: np.ndarray, node_ids: list[str] | None = None) -> list[Point3d]:
        """Points at (N, 2) region-frame `xy`: a source node id keeps its point while its position holds, any
        other point is the one already at that spot or a new one."""
        xy = np.asarray(xy, dtype=np.float64)
        proj = self._project(xy)
        out = []
        for i in range(len(xy)):
            nid = None if node_ids is None else node_ids[i]
            if nid is not None and nid in self.nodes:
                p, at = self.nodes[nid]
                if np.linalg.norm(at - xy[i]) < self.cfg.same_point_m:
                    out.append(p)
                    continue
                nid = None  # the node moved in this line only: it leaves the shared node
            cell = self._cell(xy[i])
            if nid is None and cell in self.by_cell:
                out.append(self.by_cell[cell])
                continue
            if nid is not None and _int_id(nid) is not None and int(nid) not in self.used["point"]:
                pid = int(nid)
                self.used["point"].add(pid)
            else:
                while self.next_point in self.used["point"] or self.next_point in self.reserved["point"]:
                    self.next_point += 1
                pid = self.next_point
                self.next_point += 1
            p = Point3d(pid, float(proj[i, 0]), float(proj[i, 1]), 0.0)
            if nid is not None:
                self.nodes[nid] = (p, xy[i].copy())
            self.by_cell.setdefault(cell, p)
            out.append(p)
        return out

    def line(self, key: str, want: int | None, pts: list[Point3d], tags: dict[str, str],
             xy: np.ndarray | None = None) -> LineString3d:
        """The linestring made under `key` (made now from `pts` when there is none); `xy` (N, 2) its region-frame
        points, for `line_along`."""
        if key not in self.lines:
            self.lines[key] = LineString3d(self.claim(want, key), pts, AttributeMap(_str_tags(tags)))
            if xy is not None:
                self.line_xy[key] = np.asarray(xy, dtype=np.float64)
        return self.lines[key]

    def line_along(self, key: str, xy: np.ndarray) -> LineString3d | None:
        """The linestring made under `key` when it runs through the points `xy` (N, 2) in either direction, turned
        to run along them; else None."""
        have = self.line_xy.get(key)
        if key not in self.lines or have is None or not _same_line(have, xy, self.cfg.same_point_m):
            return None
        line = self.lines[key]
        return line if np.linalg.norm(have[0] - xy[0]) < self.cfg.same_point_m else line.invert()


def _str_tags(tags: dict) -> dict[str, str]:
    return {str(k): ("yes" if v is True else "no" if v is False else str(v)) for k, v in tags.items()
            if v is not None and v != ""}


def _int_id(s) -> int | None:
    s = str(s)
    return int(s) if s.lstrip("-").isdigit() else None


def line_tags(el: MapElement) -> dict[str, str]:
    """Lanelet2 linestring tags of a divider or boundary: its own Lanelet2 type when it came from Lanelet2, else
    `line_thin` dashed / solid (solid_solid, dashed_solid) with its colour, or `road_border` for a boundary."""
    a = el.attrs
    if a.get("source") == LANELET2_SOURCE and a.get("type"):
        tags = {"type": a["type"], "subtype": a.get("subtype", "")}
        if a.get("color"):
            tags["color"] = a["color"]
        return tags
    if el.cls == BOUNDARY:
        return {"type": "road_border"}
    dashed, solid = bool(a.get("dashed")), bool(a.get("solid"))
    mt = str(a.get("mark_type", "")).upper()
    if not (dashed or solid):
        return {"type": "virtual"}
    sub = ("solid_solid" if "DOUBLE_SOLID" in mt else "dashed_solid" if dashed and solid else
           "dashed" if dashed else "solid")
    tags = {"type": "line_thin", "subtype": sub}
    if a.get("color") and a["color"] != "white":
        tags["color"] = a["color"]
    return tags


def _densify(xy: np.ndarray, n: int = 8) -> np.ndarray:
    """(N, 2) -> (>= n, 2) points along the polyline, for distance tests."""
    line = LineString(xy)
    return shapely.get_coordinates(shapely.line_interpolate_point(line, np.linspace(0, 1, n), normalized=True))


class _Lines:
    """The region's dividers and boundaries at the version, searchable by place."""

    def __init__(self, elements: list[MapElement]):
        self.els = [e for e in elements if e.cls in (DIVIDER, BOUNDARY)]
        self.tree = shapely.STRtree([e.geom for e in self.els])

    def along(self, xy: np.ndarray, tol: float, cover: float, exclude: set[str] = frozenset()) -> MapElement | None:
        """The line that runs along the polyline `xy` (N, 2): mean distance < tol over the line's span, at least
        `cover` of the polyline's points within tol; the closest such line."""
        probe = _densify(xy)
        best, best_d = None, tol
        for i in self.tree.query(LineString(xy).buffer(tol)):
            el = self.els[int(i)]
            if el.id in exclude:
                continue
            d = shapely.distance(shapely.points(probe), el.geom)  # (n,)
            near = d < tol
            if near.mean() >= cover and float(d[near].mean()) < best_d:
                best, best_d = el, float(d[near].mean())
        return best


def no_lanes_message(region: str, version: int, elements: list[MapElement], sd_roads: int = 0) -> str:
    """The one line for a region that has no lane to make a lanelet of (an OSM-only region has SD roads)."""
    n = {c: sum(e.cls == c for e in elements) for c in (DIVIDER, PED_CROSSING, BOUNDARY)}
    return (f"region {region} has no lanes, and Lanelet2 lanelets are built from lanes (centrelines with widths): "
            f"its map at version {version} has {sd_roads} SD roads, {n[DIVIDER]} dividers, {n[PED_CROSSING]} crossings "
            f"and {n[BOUNDARY]} boundaries; import a lane-level map (AV2, Lanelet2, OpenDRIVE) into it first")


def _lanelet2_prefix(lane: Lane) -> str:
    return lane.id.rsplit(":ll", 1)[0]


def build_lanelet2_map(region: Region, version: int, elements: list[MapElement], lanes: list[Lane],
                       cfg: Lanelet2ExportConfig | None = None) -> tuple[LaneletMap, Lanelet2Export, object]:
    """(lanelet2 map, summary, projector) of the region at `version` from its live `elements` and its `lanes`
    (region frame). Raises Lanelet2ExportError when there is no lane to build a lanelet from."""
    cfg = cfg or Lanelet2ExportConfig()
    if not lanes:
        raise Lanelet2ExportError(no_lanes_message(region.name, version, elements))
    l2cfg = Lanelet2Config()
    element_types = set(l2cfg.divider_types) | set(l2cfg.boundary_types)
    live = {e.id: e for e in elements}
    all_xy = np.vstack([np.asarray(ln.centerline.coords)[:, :2] for ln in lanes])
    lon, lat = region.to_wgs84(all_xy[:, 0].mean(keepdims=True), all_xy[:, 1].mean(keepdims=True))
    proj, proj_desc = region_projector(region, (float(lon[0]), float(lat[0])))
    b = _Builder(region, proj, cfg)
    lines = _Lines(elements)
    summary = Lanelet2Export(out="", region=region.name, version=version, projector=proj_desc)
    lmap = LaneletMap()
    used_elements: set[str] = set()

    l2_lanes = [ln for ln in lanes if ln.attrs.get("source") == LANELET2_SOURCE and "bounds" in ln.attrs]
    other_lanes = [ln for ln in lanes if ln.attrs.get("source") != LANELET2_SOURCE or "bounds" not in ln.attrs]
    for ln in l2_lanes:
        b.reserve("lanelet", [ln.attrs.get("lanelet")])
        for d in ln.attrs["bounds"].values():
            b.reserve("line", [d["way"]])
            b.reserve("point", d["nodes"])
    for el in (e for e in elements if e.attrs.get("source") == LANELET2_SOURCE):
        b.reserve("line", [el.attrs.get(k) for k in ("way", "left_way", "right_way")])
        b.reserve("lanelet", [el.attrs.get("lanelet")])

    def l2_bound(ln: Lane, side: str) -> LineString3d:
        pre, d = _lanelet2_prefix(ln), ln.attrs["bounds"][side]
        wid, key = str(d["way"]), f"{_lanelet2_prefix(ln)}:w{d['way']}"
        if key in b.lines:
            return b.lines[key]
        xy, nodes = np.asarray(d["xy"], dtype=np.float64), list(d["nodes"])
        if d["type"] not in element_types:  # a way that is no map element: as it was read
            return b.line(key, _int_id(wid), b.points(xy, nodes), d.get("tags") or {"type": d["type"]}, xy)
        el = live.get(key)
        if el is not None:
            used_elements.add(el.id)
            g = np.asarray(el.geom.coords)[:, :2].copy()
            if _orient_like(g, xy):  # a re-drawn line may run the other way: keep the way's direction
                g = g[::-1].copy()
            for end in (0, -1):  # a moved line's ends near the way's end nodes stay on them: the joints hold
                if np.linalg.norm(g[end] - xy[end]) < cfg.end_snap_m:
                    g[end] = xy[end]
            ids = nodes if len(g) == len(nodes) else [nodes[0]] + [None] * (len(g) - 2) + [nodes[-1]]
            return b.line(key, _int_id(wid), b.points(g, ids), line_tags(el), g)
        # Retired at this version: the way is gone. A new line along it takes its place, between its end nodes.
        new = lines.along(xy, cfg.replacement_match_m, cfg.mark_cover,
                          exclude={k for k in live if k.startswith(f"{pre}:w")})
        if new is not None:
            used_elements.add(new.id)
            s0, s1 = sorted(shapely.line_locate_point(new.geom, shapely.points(xy[[0, -1]])))
            inner = np.asarray(shapely.ops.substring(new.geom, s0, s1).coords)[1:-1, :2] if s1 > s0 else np.empty((0, 2))
            if len(inner) and np.linalg.norm(inner[0] - xy[0]) > np.linalg.norm(inner[-1] - xy[0]):
                inner = inner[::-1]
            g = np.vstack([xy[:1], inner.reshape(-1, 2), xy[-1:]])
            ids = [nodes[0]] + [None] * len(inner) + [nodes[-1]]
            return b.line(key, None, b.points(g, ids), line_tags(new) | {"replaces": wid}, g)
        return b.line(key, None, b.points(xy, nodes), {"type": "virtual"}, xy)

    # Lanes read from Lanelet2: their own ways, nodes and ids.
    lanelet_of: dict[str, Lanelet] = {}
    for ln in l2_lanes:
        left, right = l2_bound(ln, "left"), l2_bound(ln, "right")
        lxy = np.asarray(ln.attrs["bounds"]["left"]["xy"])
        rxy = np.asarray(ln.attrs["bounds"]["right"]["xy"])
        if _orient_like(lxy, rxy):
            left = left.invert()
        tags = dict(ln.attrs.get("tags") or {"type": "lanelet", "subtype": ln.attrs.get("subtype", "road")})
        ll = Lanelet(b.claim(_int_id(ln.attrs.get("lanelet")), ln.id, "lanelet"), left, right,
                     AttributeMap(_str_tags(tags)))
        lanelet_of[ln.id] = ll
        lmap.add(ll)

    # Other lanes: offset bounds, ends joined along the lane graph.
    if other_lanes:
        _offset_lanelets(other_lanes, b, lines, cfg, lmap, lanelet_of, used_elements)
    summary.lanelets = len(lanelet_of)

    # Crossings.
    l2_lanelet_ids = {(_lanelet2_prefix(ln), str(ln.attrs.get("lanelet"))) for ln in l2_lanes}
    for el in (e for e in elements if e.cls == PED_CROSSING):
        a = el.attrs
        if a.get("source") == LANELET2_SOURCE and a.get("rule") == "zebra ring" and "way" in a:
            ring = np.asarray(el.geom.exterior.coords)[:, :2]
            pts = b.points(ring[:-1])
            lmap.add(b.line(el.id, _int_id(a["way"]), pts + pts[:1], {"type": "zebra_marking"}))
            continue
        if a.get("source") == LANELET2_SOURCE and (el.id.rsplit(":ll", 1)[0], str(a.get("lanelet"))) in l2_lanelet_ids:
            continue  # the road lanelet between its zebra markings is the crossing
        from_l2 = a.get("source") == LANELET2_SOURCE
        sides = dict(zip(("left", "right"), crossing_bounds(el)))
        bound = {}
        for side, xy in sides.items():
            way = a.get(f"{side}_way") if from_l2 else None
            key = f"{el.id.rsplit(':ll', 1)[0]}:w{way}"
            line = b.line_along(key, xy) if way is not None else None
            if line is None and way is not None and key not in b.lines:
                wel = live.get(key)
                same = wel is None or _same_line(np.asarray(wel.geom.coords)[:, :2], xy, cfg.same_point_m)
                if same and (wel is not None or a.get(f"{side}_type") not in element_types):
                    if wel is not None:
                        used_elements.add(wel.id)
                    tags = line_tags(wel) if wel is not None else {"type": a.get(f"{side}_type")}
                    line = b.line(key, _int_id(way), b.points(xy), tags, xy)
            if line is None:
                tags = {"type": a.get(f"{side}_type") or cfg.crosswalk_bound_type}
                line = b.line(f"{el.id}:{side}", None, b.points(xy), tags, xy)
            bound[side] = line
        left, right = bound["left"], bound["right"]
        want = _int_id(a.get("lanelet")) if from_l2 else None
        tags = {"type": "lanelet"} | dict(cfg.crosswalk_tags)
        lmap.add(Lanelet(b.claim(want, el.id, "lanelet"), left, right, AttributeMap(tags)))
        summary.crosswalks += 1

    # Dividers and boundaries that bound no lanelet.
    for el in (e for e in elements if e.cls in (DIVIDER, BOUNDARY) and e.id not in used_elements):
        want = _int_id(el.attrs.get("way")) if el.attrs.get("source") == LANELET2_SOURCE else None
        lmap.add(b.line(el.id, want, b.points(np.asarray(el.geom.coords)[:, :2]), line_tags(el)))
    summary.lanelet_of = {k: ll.id for k, ll in lanelet_of.items()}
    summary.linestrings = len(lmap.lineStringLayer)
    summary.points = len(lmap.pointLayer)
    summary.kept_ids, summary.new_ids = b.kept, b.new
    return lmap, summary, proj


def _offset_lanelets(lanes: list[Lane], b: _Builder, lines: _Lines, cfg: Lanelet2ExportConfig, lmap: LaneletMap,
                     lanelet_of: dict[str, Lanelet], used_elements: set[str]) -> None:
    """Lanelets of lanes without stored bounds: +-width/2 of the centreline; a lane's end points and its
    successors' start points (same side) are one point, placed at their mean."""
    idx = {ln.id: i for i, ln in enumerate(lanes)}
    bounds: dict[tuple[int, str], np.ndarray] = {}
    for i, ln in enumerate(lanes):
        c = np.asarray(ln.centerline.coords)[:, :2]
        w = ln.width if ln.width and ln.width > 0 else cfg.default_lane_width_m
        bounds[(i, "left")], bounds[(i, "right")] = _offset(c, w / 2.0), _offset(c, -w / 2.0)
    parent: dict[tuple, tuple] = {}

    def find(k: tuple) -> tuple:
        parent.setdefault(k, k)
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for i, ln in enumerate(lanes):
        for s in ln.successors:
            j = idx.get(s)
            if j is None:
                continue
            for side in ("left", "right"):
                parent[find((i, side, -1))] = find((j, side, 0))
    groups: dict[tuple, list[np.ndarray]] = {}
    for (i, side), xy in bounds.items():
        for end in (0, -1):
            groups.setdefault(find((i, side, end)), []).append(xy[end].copy())
    at = {k: np.mean(v, axis=0) for k, v in groups.items()}
    for (i, side), xy in bounds.items():
        for end in (0, -1):
            xy[end] = at[find((i, side, end))]
    for i, ln in enumerate(lanes):
        sides = {}
        for side in ("left", "right"):
            xy = bounds[(i, side)]
            along = lines.along(xy, cfg.mark_match_m, cfg.mark_cover)
            tags = line_tags(along) if along is not None else {"type": "virtual"}
            sides[side] = b.line(f"{ln.id}:{side}", None, b.points(xy), tags)
        tags = {"type": "lanelet"} | dict(cfg.lane_tags)
        ll = Lanelet(b.claim(None, ln.id, "lanelet"), sides["left"], sides["right"], AttributeMap(tags))
        lanelet_of[ln.id] = ll
        lmap.add(ll)


def write_lanelet2(region: Region, version: int, elements: list[MapElement], lanes: list[Lane], out: str | Path,
                   cfg: Lanelet2ExportConfig | None = None) -> Lanelet2Export:
    """Write the region at `version` as a Lanelet2 OSM file `out` (see the module docstring)."""
    lmap, summary, proj = build_lanelet2_map(region, version, elements, lanes, cfg)
    out = Path(out)
    lanelet2.io.write(str(out), lmap, proj)
    summary.out = str(out)
    return summary


def export_lanelet2(store, region: str, out: str | Path, version: int | None = None,
                    cfg: Lanelet2ExportConfig | None = None) -> Lanelet2Export:
    """`write_lanelet2` for a region of an open `MapStore` (default version: current)."""
    reg = store.get_region(region)
    v = store.current_version(region) if version is None else int(version)
    elements, lanes = store.elements(region, version=v), store.lanes(region)
    if not lanes:
        raise Lanelet2ExportError(no_lanes_message(region, v, elements, len(store.sd_roads(region))))
    return write_lanelet2(reg, v, elements, lanes, out, cfg)


__all__ = ["Lanelet2Export", "Lanelet2ExportConfig", "Lanelet2ExportError", "build_lanelet2_map", "export_lanelet2",
           "line_tags", "no_lanes_message", "region_projector", "split_crossing", "write_lanelet2"]
