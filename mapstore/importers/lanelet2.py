"""Lanelet2 OSM XML importer: a Lanelet2 map in WGS84 lat/lon -> ImportResult in a UTM region.

The file is streamed with ``xml.etree.ElementTree.iterparse`` (each node / way / relation is cleared
once read). The region is ``utm_region_at(region_name, lon, lat)`` at the centroid (mean lon/lat) of the
map's nodes: the UTM zone containing that point, with the frame origin offset to the point itself, so
region coordinates are small metres around the map (like the AV2 city frames).

What becomes what (Lanelet2 line types, MapTR classes):
  * ways ``type=line_thin|line_thick`` (any subtype: ``dashed``, ``solid``, ``solid_solid``,
    ``solid_dashed``, ``dashed_solid``; attrs ``type``, ``subtype``, ``dashed``, ``solid``, ``color`` when
    tagged) -> divider;
  * ways ``type=curbstone|road_border`` -> boundary (open polylines, attrs ``type``, ``subtype``);
  * pedestrian crossings -> ped_crossing polygons, by this rule (no crossing counted twice):
      1. every lanelet ``subtype=crosswalk``: the polygon between its left and right bounds;
      2. every other lanelet whose left AND right bounds are both ``zebra_marking`` ways: the polygon
         between the two (a zebra crossing drawn as its two edges gives one crossing, not two);
      3. a ``zebra_marking`` way used by neither rule that is a closed ring: that ring;
    a crossing from rule 1 or 2 keeps its bound ways and which ring points were its right bound (attrs
    ``left_way``, ``right_way``, ``right_bound``), so that
    `mapstore.lanelet2_export` can write it back as the same lanelet;
    a polygon from rule 2 or 3 overlapping an earlier one by more than ``Lanelet2Config.duplicate_overlap``
    of the smaller area is the same crossing drawn twice and is dropped; an open zebra way left over
    cannot be given an area and is skipped (counted);
  * everything else (``virtual``, ``stop_line``, ``pedestrian_marking`` outside a crosswalk polygon, walls,
    signs, ...) is skipped and counted by type in the summary of `read_lanelet2_with_summary`.
Lanes: every lanelet of a vehicle subtype (``road``, ``highway``): centreline = mean of the left and right
bounds, the left bound first oriented along the right (OSM stores ways in either direction; the right bound's
order is the direction of travel), width = their mean separation; successors = lanelets whose start nodes are
this lanelet's end nodes. A lane keeps the lanelet's tags (attrs ``tags``) and, per side, its bound way
(attrs ``bounds``: way id, tags, node ids and coordinates in the way's order), so `mapstore.lanelet2_export` can
write the lanelet back with its ids, shared nodes and virtual bounds (which are not map elements). Malformed
input raises ImportFormatError naming the file and the place (the XML line for a parse error, the way / node /
relation id otherwise).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.geometry.polygon import orient

from mapstore.crs import CRSError, utm_region_at
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, Lane, MapElement
from mapstore.importers import ImportFormatError, ImportResult
from mapstore.importers.av2 import centerline_between

ZEBRA = "zebra_marking"


@dataclass
class Lanelet2Config:
    """Which Lanelet2 tags become which class (Lanelet2 docs, LinestringTagging.md / LaneletAndAreaTagging.md)."""

    divider_types: tuple[str, ...] = ("line_thin", "line_thick")  # painted lines
    boundary_types: tuple[str, ...] = ("curbstone", "road_border")  # edges of the drivable surface
    crosswalk_subtypes: tuple[str, ...] = ("crosswalk",)  # lanelet subtypes that are pedestrian crossings
    lane_subtypes: tuple[str, ...] = ("road", "highway")  # lanelet subtypes that are vehicle lanes
    # A second drawing of the same crossing overlaps the first almost entirely; distinct neighbouring
    # crossings touch along an edge (overlap ~0). Half the smaller area separates the two cases.
    duplicate_overlap: float = 0.5
    # Decimals of the bound coordinates a lane keeps (attrs["bounds"]): 1 nm. Touching lanelets (a lane beside a
    # crossing lane) overlap or not by fractions of a millimetre, so the export needs their points as read.
    bound_decimals: int = 9


@dataclass
class _Raw:
    """What the stream pass collected, before geometry is built."""

    node_ids: list[str] = field(default_factory=list)
    lon: list[float] = field(default_factory=list)
    lat: list[float] = field(default_factory=list)
    ways: dict[str, tuple[list[str], dict[str, str]]] = field(default_factory=dict)  # id -> (node refs, tags)
    lanelets: dict[str, tuple[dict[str, str], dict[str, str]]] = field(
        default_factory=dict
    )  # id -> (role->way, tags)


def _tags(el: ET.Element) -> dict[str, str]:
    return {t.get("k", ""): t.get("v", "") for t in el.iter("tag")}


def _coord(path: Path, el: ET.Element, key: str, limit: float) -> float:
    nid = el.get("id")
    raw = el.get(key)
    try:
        v = float(raw)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ImportFormatError(f"{path}: node {nid}: {key}={raw!r} is not a number") from None
    if not math.isfinite(v) or abs(v) > limit:
        raise ImportFormatError(
            f"{path}: node {nid}: {key}={raw} is out of range (WGS84 degrees, |{key}| <= {limit:g})"
        )
    return v


def _stream(path: Path) -> _Raw:
    """One iterparse pass; each node / way / relation is cleared once read, and the root forgets each
    top-level element, so the parser's memory does not grow with the file (what `_Raw` keeps does)."""
    raw = _Raw()
    root: ET.Element | None = None
    depth = 0
    try:
        for event, el in ET.iterparse(path, events=("start", "end")):
            if event == "start":
                root = el if root is None else root
                depth += 1
                continue
            depth -= 1
            if el.tag == "node":
                if el.get("action") != "delete":  # JOSM marks deleted objects instead of dropping them
                    raw.node_ids.append(el.get("id", ""))
                    raw.lat.append(_coord(path, el, "lat", 90.0))
                    raw.lon.append(_coord(path, el, "lon", 180.0))
                el.clear()
            elif el.tag == "way":
                if el.get("action") != "delete":
                    raw.ways[el.get("id", "")] = ([nd.get("ref", "") for nd in el.iter("nd")], _tags(el))
                el.clear()
            elif el.tag == "relation":
                tags = _tags(el)
                if el.get("action") != "delete" and tags.get("type") == "lanelet":
                    members = {
                        m.get("role", ""): m.get("ref", "")
                        for m in el.iter("member")
                        if m.get("type") == "way"
                    }
                    raw.lanelets[el.get("id", "")] = (members, tags)
                el.clear()
            if depth == 1 and root is not None:
                root.clear()  # the top-level element just read (the root's attributes are not used)
    except ET.ParseError as e:
        line, col = e.position
        raise ImportFormatError(
            f"{path}: line {line} column {col}: malformed XML ({getattr(e, 'msg', e)})"
        ) from None
    if not raw.node_ids:
        raise ImportFormatError(f"{path}: file: no OSM nodes (empty or not a Lanelet2 map)")
    return raw


def _orient_like(left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """`left` (N, 2) reversed when that makes it run the same way as `right` (M, 2)."""
    same = np.linalg.norm(left[0] - right[0]) + np.linalg.norm(left[-1] - right[-1])
    flipped = np.linalg.norm(left[0] - right[-1]) + np.linalg.norm(left[-1] - right[0])
    return left[::-1] if flipped < same else left


def _between(path: Path, left: np.ndarray, right: np.ndarray, where: str) -> Polygon:
    """The valid counter-clockwise polygon between two bounds."""
    left = _orient_like(left, right)
    poly = Polygon(np.vstack([right, left[::-1]]))
    if not poly.is_valid or poly.area <= 0:
        raise ImportFormatError(f"{path}: {where}: its bounds do not enclose a valid polygon")
    return orient(poly, sign=1.0)


def _ring_indices(poly: Polygon, right: np.ndarray) -> list[int]:
    """Indices into `poly`'s exterior ring (without its closing point) of the right bound (R, 2), in its order:
    `_between` starts the ring at the right bound's first point, running along it or (re-oriented) against it."""
    ring = np.asarray(poly.exterior.coords)[:-1]  # (n, 2)
    n, r = len(ring), len(right)
    forward = bool(np.array_equal(ring[1], right[1]))
    return list(range(r)) if forward else [0] + [n - k for k in range(1, r)]


def _bound(raw: _Raw, wid: str, xy: np.ndarray, index: dict[str, int], cfg: Lanelet2Config) -> dict:
    """What a lanelet's bound way is, for writing the lanelet back (`mapstore.lanelet2_export`): its way id,
    tags, node ids and node coordinates (region metres, in the way's own order)."""
    refs, tags = raw.ways[wid]
    pts = np.round(xy[[index[r] for r in refs]], cfg.bound_decimals)  # (n, 2)
    return {"way": wid, "type": tags.get("type", ""), "subtype": tags.get("subtype", ""),
            "tags": dict(tags), "nodes": list(refs), "xy": pts.tolist()}


def read_lanelet2_with_summary(
    path: str | Path, region_name: str = "lanelet2", config: Lanelet2Config | None = None
) -> tuple[ImportResult, dict[str, int]]:
    """`read_lanelet2`, plus a count of what was skipped, by way type (e.g. {"virtual": 187, ...})."""
    cfg = config or Lanelet2Config()
    path = Path(path)
    if not path.is_file():
        raise ImportFormatError(f"{path}: no such file")
    raw = _stream(path)
    lon, lat = np.asarray(raw.lon), np.asarray(raw.lat)  # (N,) degrees
    try:
        region = utm_region_at(region_name, float(lon.mean()), float(lat.mean()))
        x, y = region.from_wgs84(lon, lat)  # (N,) region metres
    except CRSError as e:
        raise ImportFormatError(f"{path}: nodes: {e}") from None
    index = {nid: i for i, nid in enumerate(raw.node_ids)}
    xy = np.stack([x, y], axis=1)  # (N, 2)
    stem = path.stem
    pre = f"lanelet2:{stem}"

    def way_xy(wid: str, where: str) -> np.ndarray:
        if wid not in raw.ways:
            raise ImportFormatError(f"{path}: {where}: references missing way {wid}")
        refs = raw.ways[wid][0]
        return xy[[index[r] for r in refs]]  # (n, 2); refs checked below

    for wid, (refs, _) in raw.ways.items():
        missing = next((r for r in refs if r not in index), None)
        if missing is not None:
            raise ImportFormatError(f"{path}: way {wid}: references missing node {missing}")

    elements: list[MapElement] = []
    skipped: Counter[str] = Counter()
    for wid, (refs, tags) in raw.ways.items():
        typ, sub = tags.get("type", ""), tags.get("subtype", "")
        if typ in cfg.divider_types or typ in cfg.boundary_types:
            pts = way_xy(wid, f"way {wid}")
            line = LineString(pts) if len(pts) >= 2 else None
            if line is None or line.length <= 0:
                raise ImportFormatError(f"{path}: way {wid}: a {typ} line needs two distinct nodes")
            attrs = {"source": "lanelet2", "way": wid, "type": typ, "subtype": sub}
            if typ in cfg.divider_types:
                attrs |= {"dashed": "dashed" in sub, "solid": "solid" in sub}
                if "color" in tags:
                    attrs["color"] = tags["color"]
            cls = DIVIDER if typ in cfg.divider_types else BOUNDARY
            elements.append(MapElement(id=f"{pre}:w{wid}", cls=cls, geom=line, attrs=attrs))
        elif typ != ZEBRA:
            skipped[typ or "untyped"] += 1

    # Pedestrian crossings, by the rule in the module docstring.
    crossings: list[MapElement] = []
    used_zebra: set[str] = set()

    def add_crossing(eid: str, poly: Polygon, attrs: dict, dedupe: bool) -> None:
        if dedupe:
            for other in crossings:
                inter = poly.intersection(other.geom).area
                if inter > cfg.duplicate_overlap * min(poly.area, other.geom.area):
                    skipped[f"{ZEBRA} (same crossing as {other.attrs['rule']})"] += 1
                    return
        crossings.append(MapElement(id=eid, cls=PED_CROSSING, geom=poly, attrs=attrs))

    bounds: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for rid, (members, tags) in raw.lanelets.items():
        where = f"lanelet relation {rid}"
        if "left" not in members or "right" not in members:
            raise ImportFormatError(f"{path}: {where}: needs a left and a right way member")
        bounds[rid] = (way_xy(members["left"], where), way_xy(members["right"], where))
    for want_crosswalk in (True, False):  # crosswalk lanelets first, so a zebra pair is checked against them
        for rid, (members, tags) in raw.lanelets.items():
            sub = tags.get("subtype", "")
            left_t = raw.ways[members["left"]][1].get("type", "")
            right_t = raw.ways[members["right"]][1].get("type", "")
            is_crosswalk = sub in cfg.crosswalk_subtypes
            if is_crosswalk != want_crosswalk or not (is_crosswalk or (left_t == ZEBRA and right_t == ZEBRA)):
                continue
            rule = "crosswalk lanelet" if is_crosswalk else "zebra pair"
            poly = _between(path, *bounds[rid], where=f"lanelet relation {rid}")
            right_bound = _ring_indices(poly, bounds[rid][1])
            add_crossing(
                f"{pre}:ll{rid}",
                poly,
                {
                    "source": "lanelet2",
                    "lanelet": rid,
                    "subtype": sub,
                    "rule": rule,
                    "left_type": left_t,
                    "right_type": right_t,
                    "right_bound": right_bound,
                    "left_way": members["left"],
                    "right_way": members["right"],
                },
                dedupe=not is_crosswalk,
            )
            used_zebra.update(
                m for m, t in ((members["left"], left_t), (members["right"], right_t)) if t == ZEBRA
            )
    for wid, (refs, tags) in raw.ways.items():
        if tags.get("type") != ZEBRA or wid in used_zebra:
            continue
        poly = Polygon(way_xy(wid, f"way {wid}")) if len(refs) >= 4 and refs[0] == refs[-1] else None
        if poly is None or not poly.is_valid or poly.area <= 0:
            skipped[f"{ZEBRA} (open, no partner)"] += 1
            continue
        add_crossing(
            f"{pre}:w{wid}",
            orient(poly, sign=1.0),
            {"source": "lanelet2", "way": wid, "rule": "zebra ring"},
            dedupe=True,
        )
    elements.extend(crossings)

    # Lanes: vehicle lanelets, successors by shared end/start nodes.
    lanes: list[Lane] = []
    ends: dict[tuple[str, str], list[str]] = {}  # (left start node, right start node) -> lanelet ids
    oriented: dict[str, tuple[list[str], list[str]]] = {}
    for rid, (members, tags) in raw.lanelets.items():
        if tags.get("subtype", "") not in cfg.lane_subtypes:
            continue
        lrefs, rrefs = raw.ways[members["left"]][0], raw.ways[members["right"]][0]
        left, right = bounds[rid]
        left_o = _orient_like(left, right)
        if left_o is not left:
            lrefs = lrefs[::-1]
        oriented[rid] = (lrefs, rrefs)
        ends.setdefault((lrefs[0], rrefs[0]), []).append(rid)
        center, width = centerline_between(left_o, right)
        attrs = {
            "source": "lanelet2",
            "lanelet": rid,
            "subtype": tags.get("subtype", ""),
            "one_way": tags.get("one_way", ""),
            "location": tags.get("location", ""),
            "tags": dict(tags),
            "bounds": {side: _bound(raw, members[side], xy, index, cfg) for side in ("left", "right")},
        }
        lanes.append(Lane(id=f"{pre}:ll{rid}", centerline=LineString(center), width=width, attrs=attrs))
    for lane in lanes:
        lrefs, rrefs = oriented[lane.attrs["lanelet"]]
        lane.successors = [f"{pre}:ll{s}" for s in ends.get((lrefs[-1], rrefs[-1]), [])]

    if not elements and not lanes:
        raise ImportFormatError(
            f"{path}: file: no dividers, boundaries, crossings or lanes (not a Lanelet2 map?)"
        )
    return ImportResult(region=region, elements=elements, lanes=lanes, source=f"lanelet2:{stem}"), dict(
        skipped
    )


def read_lanelet2(
    path: str | Path, region_name: str = "lanelet2", config: Lanelet2Config | None = None
) -> ImportResult:
    """Read a Lanelet2 OSM XML map (WGS84) into a UTM region centred on the map (UTM zone of the node
    centroid, with the origin offset to that centroid). See the module docstring for the class rules."""
    return read_lanelet2_with_summary(path, region_name, config)[0]


__all__ = ["Lanelet2Config", "read_lanelet2", "read_lanelet2_with_summary"]
