"""Argoverse 2 map archive importer: `log_map_archive_*.json` -> ImportResult in the AV2 city frame.

What becomes what (MapTR ground-truth form, mapstore/elements.py):
  * a lane boundary with a painted mark type (anything but ``NONE``) -> divider, attrs ``mark_type``,
    ``dashed``, ``solid``, ``color``; a boundary shared by two neighbouring lane segments (the left
    boundary of one is the right boundary of the other, possibly reversed) appears once: boundaries are
    deduplicated by their coordinates rounded to ``AV2Config.dedupe_decimals``, in either direction;
  * a drivable-area outline (``area_boundary``) -> boundary, a closed LineString ring (first == last);
  * a pedestrian crossing (``edge1``, ``edge2``) -> ped_crossing, a valid counter-clockwise Polygon;
  * every lane segment -> a Lane: centreline = mean of its left and right boundaries after resampling
    both to a common number of points by arc length (point order = direction of travel, as in AV2),
    width = mean separation of the boundaries across the lane, successors kept.

Geometry is the archive's own city-frame x, y (z dropped): the region is `av2_city_region(city)`, the city
read from the archive's file name (``..____PIT_city_71109.json`` -> PIT). Element ids are stable and
unique across archives: ``av2:<log8>:ls<id>:left|right``, ``av2:<log8>:xw<id>``, ``av2:<log8>:da<id>``;
lanes ``av2:<log8>:ls<id>``. Malformed input raises ImportFormatError naming the file and the place.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.geometry.polygon import orient

from mapstore.crs import AV2_CITY_ORIGINS, CRSError, av2_city_region
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, Lane, MapElement
from mapstore.importers import ImportFormatError, ImportResult

ARCHIVE_GLOB = "log_map_archive_*.json"
# av2 devkit file naming: log_map_archive_<log_id>____<CITY>_city_<city_id>.json
ARCHIVE_NAME = re.compile(
    r"^log_map_archive_(?P<log>[0-9A-Za-z-]+)____(?P<city>[A-Za-z]+)_city_(?P<cid>\d+)\.json$"
)
UNPAINTED = "NONE"  # av2 LaneMarkType.NONE: no painted line
COLORS = ("WHITE", "YELLOW", "BLUE")  # colours in av2 LaneMarkType names (e.g. DOUBLE_SOLID_YELLOW)
SIDES = ("left", "right")


@dataclass
class AV2Config:
    """Knobs of the AV2 importer."""

    # AV2 archives store coordinates in centimetres (two decimals); rounding to 1 cm makes the two copies
    # of a shared lane boundary compare equal.
    dedupe_decimals: int = 2
    # A city frame spans one city: AV2 maps lie within a few tens of km of the city origin. Coordinates
    # beyond this are not city-frame metres (e.g. raw UTM eastings or lat/lon mixed up).
    max_abs_coord_m: float = 100_000.0
    log_id_chars: int = 8  # element ids use the first 8 characters of the log id, as the data README does
    # A drivable-area outline inside the union of the drivable areas is a seam between two adjacent polygons,
    # not a road boundary (4-7 % of the outline length of the shared logs): parts of an outline further than
    # this inside the union are dropped (0.2 m: the outlines of two touching polygons differ by centimetres).
    seam_inset_m: float = 0.2
    min_boundary_piece_m: float = 1.0  # shorter outline pieces left between seams are dropped as slivers


def _fail(path: Path, where: str, what: str) -> ImportFormatError:
    return ImportFormatError(f"{path}: {where}: {what}")


def find_archive(path: str | Path) -> Path:
    """The archive JSON of an AV2 log folder (``<log>/map/log_map_archive_*.json``), or `path` itself."""
    p = Path(path)
    if p.is_file():
        return p
    if not p.is_dir():
        raise ImportFormatError(f"{p}: no such file or folder")
    found = sorted(p.glob(f"map/{ARCHIVE_GLOB}")) or sorted(p.glob(ARCHIVE_GLOB))
    if len(found) != 1:
        raise ImportFormatError(f"{p}: expected one map/{ARCHIVE_GLOB} in the log folder, found {len(found)}")
    return found[0]


def parse_archive_name(path: Path) -> tuple[str, str]:
    """(log id, city code) from an archive file name; ImportFormatError for a name without a known city."""
    m = ARCHIVE_NAME.match(path.name)
    if not m:
        raise _fail(path, "file name", f"not an AV2 map archive name (expected {ARCHIVE_NAME.pattern})")
    city = m.group("city").upper()
    if city not in AV2_CITY_ORIGINS:
        raise _fail(
            path,
            "file name",
            f"unknown Argoverse 2 city {city!r}; known: {', '.join(sorted(AV2_CITY_ORIGINS))}",
        )
    return m.group("log"), city


def _load_json(path: Path) -> dict[str, Any]:
    text = path.read_text(encoding="utf-8")
    if not text.strip():
        raise _fail(path, "file", "empty file")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise _fail(
            path, f"line {e.lineno} column {e.colno}", f"invalid JSON ({e.msg}; truncated file?)"
        ) from None
    if not isinstance(data, dict):
        raise _fail(path, "top level", f"expected a JSON object, got {type(data).__name__}")
    return data


def _records(path: Path, data: dict[str, Any], key: str) -> list[tuple[str, dict[str, Any]]]:
    """The records under `key` (AV2 stores them as {id: record}; a list is accepted too)."""
    if key not in data:
        raise _fail(path, key, "missing key")
    raw = data[key]
    items = raw.items() if isinstance(raw, dict) else enumerate(raw) if isinstance(raw, list) else None
    if items is None:
        raise _fail(path, key, f"expected an object or a list, got {type(raw).__name__}")
    out = []
    for k, rec in items:
        if not isinstance(rec, dict):
            raise _fail(path, f"{key}[{k}]", f"expected an object, got {type(rec).__name__}")
        out.append((str(rec.get("id", k)), rec))
    return out


def _field(path: Path, rec: dict[str, Any], key: str, where: str) -> Any:
    if key not in rec:
        raise _fail(path, where, f"missing key {key!r}")
    return rec[key]


def _xy(path: Path, pts: Any, where: str, cfg: AV2Config, min_points: int = 2) -> np.ndarray:
    """City-frame points [{x, y, z}, ...] -> (N, 2) float64 array (z dropped), checked."""
    if not isinstance(pts, list) or len(pts) < min_points:
        n = len(pts) if isinstance(pts, list) else type(pts).__name__
        raise _fail(path, where, f"expected a list of at least {min_points} points, got {n}")
    out = np.empty((len(pts), 2), dtype=np.float64)  # (N, 2)
    for i, p in enumerate(pts):
        if not isinstance(p, dict) or "x" not in p or "y" not in p:
            raise _fail(path, f"{where}[{i}]", "expected a point {x, y, z}")
        for j, k in enumerate(("x", "y")):
            v = p[k]
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise _fail(path, f"{where}[{i}].{k}", f"not a finite number: {v!r}")
            if abs(v) > cfg.max_abs_coord_m:
                raise _fail(
                    path,
                    f"{where}[{i}].{k}",
                    f"{v} m is not an AV2 city-frame coordinate "
                    f"(more than {cfg.max_abs_coord_m:.0f} m from the city origin)",
                )
            out[i, j] = v
    return out


def mark_attrs(mark_type: str) -> dict[str, Any]:
    """Attributes of a painted AV2 lane mark type, e.g. DASH_SOLID_YELLOW -> dashed, solid, yellow."""
    mt = mark_type.upper()
    color = next((c.lower() for c in COLORS if c in mt), "")
    return {"mark_type": mark_type, "dashed": "DASH" in mt, "solid": "SOLID" in mt, "color": color}


def resample_by_length(pts: np.ndarray, n: int) -> np.ndarray:
    """(N, 2) polyline -> (n, 2) points evenly spaced by arc length, keeping both ends."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)  # (N-1,)
    s = np.concatenate([[0.0], np.cumsum(seg)])  # (N,)
    if s[-1] <= 0:
        return np.repeat(pts[:1], n, axis=0)
    t = np.linspace(0.0, s[-1], n)  # (n,)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)


def centerline_between(left: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, float]:
    """Centreline and mean width of a lane from its (Nl, 2) left and (Nr, 2) right bounds, both oriented
    along the direction of travel: both resampled to max(Nl, Nr) points, then averaged -> ((n, 2), width).

    The width is the mean separation of the bounds measured across the lane (each resampled point's distance
    to the other bound's polyline, both ways), so bounds whose ends are staggered along the lane (a skewed
    stop line) do not inflate it as point-to-point pairs would."""
    n = max(len(left), len(right), 2)
    lr, rr = resample_by_length(left, n), resample_by_length(right, n)  # (n, 2) each
    if len(left) >= 2 and len(right) >= 2:
        lline, rline = LineString(left), LineString(right)
        across = np.concatenate(
            [shapely.distance(shapely.points(lr), rline), shapely.distance(shapely.points(rr), lline)]
        )  # (2n,)
        width = float(np.mean(across))
    else:
        width = float(np.mean(np.linalg.norm(lr - rr, axis=1)))
    return (lr + rr) / 2.0, width


def _boundaries_without_seams(outlines: list[tuple[Any, LineString]], pre: str, log_id: str,
                              cfg: AV2Config) -> list[MapElement]:
    """Boundary elements of the drivable-area outlines, without the seams between adjacent areas.

    An outline that lies on the edge of the union of all drivable areas stays one closed element
    ``<log8>:da<id>``; one cut by seams becomes its pieces along the edge, ``<log8>:da<id>.<k>``."""
    union = shapely.union_all([shapely.make_valid(Polygon(line.coords)) for _, line in outlines]) if outlines else None
    inner = union.buffer(-cfg.seam_inset_m) if union is not None else None
    out = []
    for aid, line in outlines:
        attrs = {"source": "av2", "log": log_id, "drivable_area": aid}
        if inner is None or inner.is_empty or not line.intersects(inner):
            out.append(MapElement(id=f"{pre}:da{aid}", cls=BOUNDARY, geom=line, attrs=attrs))
            continue
        rest = shapely.line_merge(line.difference(inner))
        pieces = [g for g in getattr(rest, "geoms", [rest]) if isinstance(g, LineString)
                  and g.length >= cfg.min_boundary_piece_m]
        for k, g in enumerate(pieces):
            out.append(MapElement(id=f"{pre}:da{aid}.{k}", cls=BOUNDARY, geom=g, attrs=dict(attrs, seam_cut=True)))
    return out


def _crossing_polygon(path: Path, e1: np.ndarray, e2: np.ndarray, where: str) -> Polygon:
    """Polygon of a crossing from its two edges (either may run either way): a valid CCW polygon."""
    same = np.linalg.norm(e1[0] - e2[0]) + np.linalg.norm(e1[-1] - e2[-1])
    flipped = np.linalg.norm(e1[0] - e2[-1]) + np.linalg.norm(e1[-1] - e2[0])
    if flipped < same:
        e2 = e2[::-1]
    poly = Polygon(np.vstack([e1, e2[::-1]]))
    if not poly.is_valid or poly.area <= 0:
        raise _fail(path, where, f"edges do not form a valid polygon ({shapely.is_valid_reason(poly)})")
    return orient(poly, sign=1.0)


def read_av2(
    path: str | Path, region_name: str | None = None, config: AV2Config | None = None
) -> ImportResult:
    """Read an AV2 log folder or map archive JSON into an ImportResult in the AV2 city frame of its city.

    region = av2_city_region(city, region_name or f"av2_{city.lower()}"); coordinates are the archive's
    city-frame x, y unchanged. Raises ImportFormatError (naming the file and place) for an unreadable,
    truncated or empty file, missing keys, non-numeric coordinates, an unknown city, or an empty archive.
    """
    cfg = config or AV2Config()
    archive = find_archive(path)
    log_id, city = parse_archive_name(archive)
    try:
        region = av2_city_region(city, region_name or f"av2_{city.lower()}")
    except CRSError as e:  # cannot happen for a name parse_archive_name accepted; kept for a clear message
        raise _fail(archive, "file name", str(e)) from None
    data = _load_json(archive)
    log8 = log_id[: cfg.log_id_chars]
    pre = f"av2:{log8}"

    elements: list[MapElement] = []
    lanes: list[Lane] = []
    seen_bounds: dict[tuple, str] = {}  # rounded coords (canonical direction) -> element id kept
    for sid, seg in _records(archive, data, "lane_segments"):
        where = f"lane_segments[{sid}]"
        bounds = {}
        for side in SIDES:
            bounds[side] = _xy(
                archive,
                _field(archive, seg, f"{side}_lane_boundary", where),
                f"{where}.{side}_lane_boundary",
                cfg,
            )
            mt = _field(archive, seg, f"{side}_lane_mark_type", where)
            if not isinstance(mt, str):
                raise _fail(archive, f"{where}.{side}_lane_mark_type", f"expected a string, got {mt!r}")
            if mt.upper() == UNPAINTED:
                continue
            key = tuple(map(tuple, np.round(bounds[side], cfg.dedupe_decimals)))
            key = min(key, key[::-1])
            if key in seen_bounds:
                continue
            eid = f"{pre}:ls{sid}:{side}"
            seen_bounds[key] = eid
            attrs = mark_attrs(mt) | {"source": "av2", "log": log_id, "lane_segment": sid, "side": side}
            elements.append(MapElement(id=eid, cls=DIVIDER, geom=LineString(bounds[side]), attrs=attrs))
        center, width = centerline_between(bounds["left"], bounds["right"])
        succ = _field(archive, seg, "successors", where)
        if not isinstance(succ, list):
            raise _fail(archive, f"{where}.successors", f"expected a list, got {succ!r}")
        attrs = {
            "source": "av2",
            "log": log_id,
            "lane_type": seg.get("lane_type", ""),
            "is_intersection": bool(seg.get("is_intersection", False)),
            "predecessors": [f"{pre}:ls{p}" for p in seg.get("predecessors") or []],
            "left_neighbor": None
            if seg.get("left_neighbor_id") is None
            else f"{pre}:ls{seg['left_neighbor_id']}",
            "right_neighbor": None
            if seg.get("right_neighbor_id") is None
            else f"{pre}:ls{seg['right_neighbor_id']}",
        }
        lanes.append(
            Lane(
                id=f"{pre}:ls{sid}",
                centerline=LineString(center),
                width=width,
                successors=[f"{pre}:ls{s}" for s in succ],
                attrs=attrs,
            )
        )

    for cid, xw in _records(archive, data, "pedestrian_crossings"):
        where = f"pedestrian_crossings[{cid}]"
        e1 = _xy(archive, _field(archive, xw, "edge1", where), f"{where}.edge1", cfg)
        e2 = _xy(archive, _field(archive, xw, "edge2", where), f"{where}.edge2", cfg)
        poly = _crossing_polygon(archive, e1, e2, where)
        elements.append(
            MapElement(
                id=f"{pre}:xw{cid}",
                cls=PED_CROSSING,
                geom=poly,
                attrs={"source": "av2", "log": log_id, "crossing": cid},
            )
        )

    outlines: list[tuple[Any, LineString]] = []
    for aid, da in _records(archive, data, "drivable_areas"):
        where = f"drivable_areas[{aid}]"
        ring = _xy(
            archive, _field(archive, da, "area_boundary", where), f"{where}.area_boundary", cfg, min_points=3
        )
        if not np.array_equal(ring[0], ring[-1]):
            ring = np.vstack([ring, ring[:1]])  # (N+1, 2): closed outline
        line = LineString(ring)
        if line.length <= 0 or Polygon(ring).area <= 0:
            raise _fail(archive, where, "degenerate drivable-area outline (zero area)")
        outlines.append((aid, line))
    elements += _boundaries_without_seams(outlines, pre, log_id, cfg)

    if not elements and not lanes:
        raise _fail(
            archive, "archive", "empty archive: no lane segments, pedestrian crossings or drivable areas"
        )
    return ImportResult(region=region, elements=elements, lanes=lanes, source=f"av2:{log8}")


__all__ = [
    "AV2Config",
    "centerline_between",
    "find_archive",
    "mark_attrs",
    "parse_archive_name",
    "read_av2",
    "resample_by_length",
]
