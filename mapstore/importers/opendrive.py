"""ASAM OpenDRIVE importer: a ``.xodr`` (or gzipped ``.xodr.gz``) road network -> ImportResult in a UTM region.

The file is streamed with ``xml.etree.ElementTree.iterparse``: each top-level element (``header``, ``road``,
``junction``, ...) is turned into compact numpy geometry as soon as it is read and then cleared, so memory
follows the output, not the XML (the 59 MB north-Bayreuth network is fine).

Region: ``header/geoReference`` must be a UTM projection (a PROJ string such as ``+proj=utm +zone=33 ...``,
an EPSG code or WKT; anything else is an ImportFormatError). ``header/offset x y`` is the UTM position of the
file's local origin: SUMO's ``netconvert`` writes the offset that is ADDED to local coordinates (checked on
the Bautzen network: local + offset lands in Bautzen old town, 51.19 N 14.41 E; local - offset lands 1.5 km
outside the extract). So the region is ``Region(kind="utm", crs=utm_proj(zone), offset_x=x, offset_y=y)`` and
the file's local x, y are region coordinates unchanged (small metres). A missing ``offset`` gives a plain
UTM frame (offset 0); an offset with ``hdg != 0`` (a rotated frame) is refused. The datum is taken as
WGS84 (ETRS89 / GRS80 files differ by well under 1 m).

Geometry: the road reference line is sampled every ``OpenDriveConfig.sample_step_m`` along s, plus at every
geometry, lane-section and road-mark start, from the planView records: ``line``, ``arc`` (curvature),
``spiral`` (clothoid, curvStart -> curvEnd, integrated numerically with Simpson's rule on
``integration_step_m`` sub-steps), ``poly3`` and ``paramPoly3`` (``pRange`` normalized or arcLength; both
are re-parametrised by arc length, so s is metres along the curve as the standard defines it).
``laneOffset`` records shift the centre lane. Lane widths are the cubic ``width`` records (several per lane,
``sOffset`` from the section start); lane borders are the cumulative widths outward from the centre lane
(left lanes positive ids, +t; right lanes negative ids, -t). ``border`` records are not supported.

What becomes what (MapTR classes):
  * divider: a lane border between two drivable lanes (types in ``OpenDriveConfig.drivable_types``), one
    element per run of one roadMark record (a lane's roadMark paints its outer border; the centre lane's
    paints the reference line). Attrs as the AV2 importer's ``mark_attrs``: ``broken`` -> ``DASHED_WHITE``
    (dashed, not solid), ``solid`` -> ``SOLID_WHITE``, ``solid solid`` -> ``DOUBLE_SOLID_*``,
    ``broken broken`` -> ``DOUBLE_DASH_*``, ``solid broken`` -> ``SOLID_DASH_*``, ``broken solid`` ->
    ``DASH_SOLID_*`` (the first word is the line nearer the reference line), ``botts dots`` -> ``DASHED_*``;
    colour ``standard`` / ``white`` -> WHITE, ``yellow`` -> YELLOW, ``blue`` -> BLUE; other types (curb,
    grass, custom, edge) -> ``UNKNOWN``. Unpainted borders (``none``, or no roadMark record at all) make no
    divider, as the AV2 importer skips ``NONE`` marks (counted as ``unpainted_border`` in the summary); the
    lanes on both sides are still lanes.
  * boundary: the outer edge of the drivable surface: a border between a drivable lane and a non-drivable
    one (sidewalk, border, shoulder, restricted, parking, biking, none, ...) or the outermost border of a
    drivable lane that has nothing beyond it within its road. Such a "free" border is probed
    ``probe_m`` outward: where another (non-junction) road's drivable lane lies there and runs along it
    (within ``parallel_deg``; a bridge or tunnel crossing over it does not count), the drivable surface
    continues and the border is a divider instead. This matters for SUMO's networks, which write each
    direction of a two-way street as its own road with right lanes only, both reference lines on the
    street's centre line; the two coincident dividers are kept once (``dedupe_m``).
  * junction connectors (roads with ``junction != "-1"``) give lanes but no dividers or boundaries: the
    junction interior is open drivable area (SUMO marks its connectors ``broken`` / ``none`` by its own
    turn rules, and their outer edges are not kerbs), so boundaries stop where the junction begins.
  * ped_crossing: ``objects/object`` of type ``crosswalk`` -> a polygon from its outline (``cornerLocal`` u, v
    in the object frame at (s, t), rotated by the reference-line heading plus the object's ``hdg``;
    ``cornerRoad`` s, t directly; OpenDRIVE 1.5 ``outlines`` too), or without an outline the length x width
    rectangle; lanes of type ``crosswalk`` -> the lane's area. What the SUMO files hold: no crosswalk lanes
    and no ``cornerRoad``; every crossing is an ``object type="crosswalk"`` with one ``outline`` of four
    ``cornerLocal`` corners (u +-2 m: SUMO's 4 m crossing width; v +- half the crossed road width), placed
    at ``t = 0`` and mostly ``s = 0`` of the road it crosses (bautzen 27, berlin-siegessaeule 51), so each
    straddles the street's centre line at the junction mouth (median 87 % / 50 % of a crossing's area lies
    on imported drivable lanes). They are imported as written; invalid polygons are repaired
    (``make_valid``) or skipped and counted.
Lanes: one ``Lane`` per drivable lane per lane section, centreline in the driving direction (right-hand
traffic: right lanes along +s, left lanes along -s; a road with ``rule="LHT"`` the other way round), width
= mean lane width, successors from lane ``link`` records, road ``link`` records and junction
``connection`` / ``laneLink`` records where the target is an imported lane (SUMO's own geometry is kept
as written, quirks included: a dead-end turnaround connector may loop 30 m past the road end, and a few
centimetre-long connectors carry a reversed heading, so some linked lanes are metres apart). Ids:
``opendrive:<stem>:<road>:<section>:<lane>`` for lanes, ``...:<road>:<section>:e<lane>:<piece>`` for the
border on the outer side of lane ``<lane>`` (``e0`` = the reference line), ``...:<road>:x<object id>`` for
crossings. Malformed input (bad XML or gzip, no header, a road without planView, a non-numeric attribute,
no drivable lane at all) raises ImportFormatError naming the file and the place (XML line, road id). So do
links that point at a road, junction or lane the file lacks (`missing_references`), naming their ids, unless
``OpenDriveConfig.lenient``: then they are dropped, counted (``dropped_references``) and warned about.
"""

from __future__ import annotations

import gzip
import itertools
import math
import re
import xml.etree.ElementTree as ET
import zlib
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

import numpy as np
import shapely
from pyproj import CRS
from pyproj.exceptions import CRSError as ProjCRSError
from shapely.geometry import LineString, Polygon
from shapely.geometry.polygon import orient

from mapstore.crs import Region, utm_proj
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, Lane, MapElement
from mapstore.importers import ImportFormatError, ImportResult
from mapstore.importers.av2 import mark_attrs

GZIP_MAGIC = b"\x1f\x8b"
NORMAL_ROAD = "-1"  # road@junction of a road that is not a junction connector
PREDECESSOR, SUCCESSOR = "predecessor", "successor"
UNPAINTED = "none"
# OpenDRIVE roadMark@type -> the AV2 LaneMarkType stem (mapstore.importers.av2.mark_attrs reads the name).
MARK_STEMS: dict[str, str] = {
    "solid": "SOLID",
    "broken": "DASHED",
    "solid solid": "DOUBLE_SOLID",
    "broken broken": "DOUBLE_DASH",
    "solid broken": "SOLID_DASH",
    "broken solid": "DASH_SOLID",
    "botts dots": "DASHED",  # raised dots in a broken pattern
}
MARK_COLORS: dict[str, str] = {"standard": "WHITE", "white": "WHITE", "yellow": "YELLOW", "blue": "BLUE"}
UNKNOWN_MARK = "UNKNOWN"
GEOMETRY_KINDS = ("line", "arc", "spiral", "poly3", "paramPoly3")


@dataclass
class OpenDriveConfig:
    """Knobs of the OpenDRIVE importer."""

    # Reference-line sample spacing along s. 0.5 m keeps the chord error of a 10 m radius curve at 3 mm and
    # is the project's evidence cell size (DESIGN.md, "Tiles").
    sample_step_m: float = 0.5
    # Sub-step for integrating clothoids and for the arc-length tables of poly3 / paramPoly3: 5 cm makes the
    # Simpson / chord errors sub-millimetre for urban curvatures.
    integration_step_m: float = 0.05
    # Lane types (ASAM OpenDRIVE 1.4-1.8 e_laneType, compared case-insensitively) that vehicles drive on.
    # "restricted" (no passenger cars; SUMO writes it for bus-only and service lanes) is not one of them.
    # fmt: off
    drivable_types: tuple[str, ...] = (
        "driving", "entry", "exit", "onRamp", "offRamp", "connectingRamp", "bidirectional",
        "slipLane", "mwyEntry", "mwyExit", "bus", "taxi", "HOV",
    )
    # fmt: on
    # object@type values that are pedestrian crossings, and lane types drawn as crossings (not in SUMO output)
    crosswalk_object_types: tuple[str, ...] = ("crosswalk",)
    crosswalk_lane_types: tuple[str, ...] = ("crosswalk",)
    # How far beyond a free border to look for another road's drivable lane: half a narrow (2 m) lane, well
    # clear of the few centimetres by which SUMO's back-to-back reference lines differ.
    probe_m: float = 1.0
    # Runs of "covered" / "not covered" probes shorter than this are merged into their neighbours, and
    # divider remainders shorter than this are dropped (a painted line under 1 m is noise).
    min_piece_m: float = 1.0
    # Two free-border dividers within this distance of each other are one painted line (SUMO's two
    # directions of a street share the centre line to within centimetres).
    dedupe_m: float = 0.3
    # A probed lane continues the drivable surface only where it runs along the border, within this angle
    # (a street merging at a shallow angle does; a bridge or tunnel crossing over it does not)...
    parallel_deg: float = 30.0
    # ... its direction taken over +-tangent_m along its centreline around the probe.
    tangent_m: float = 0.5
    # Lane surfaces are probed in chunks of this length along s (a few metres: cheap geometry tests).
    probe_chunk_m: float = 10.0
    # Consecutive polyline points closer than this are one point.
    min_point_gap_m: float = 1e-3
    # A lane narrower than this along its whole section does not exist (OpenDRIVE draws lanes that open or
    # close with zero width).
    min_lane_width_m: float = 0.01
    # Links (road, junction, lane) that point at a road, junction or lane the file lacks: refused in one line
    # naming them (False), or dropped and counted in the summary's ``dropped_references`` and in the result's
    # warnings (True: `changedet import opendrive --lenient`).
    lenient: bool = False
    # How many missing references the one-line refusal names before "and N more".
    max_named_references: int = 5


# ------------------------------------------------------------------ small parsed records


@dataclass
class _Geom:
    """One planView record: start (s, x, y, hdg), length and the curve kind with its parameters."""

    s: float
    x: float
    y: float
    hdg: float
    length: float
    kind: str
    params: tuple[float, ...] = ()
    normalized: bool = True  # paramPoly3 pRange


@dataclass
class _LaneRec:
    lane_id: int
    type: str
    widths: np.ndarray  # (W, 5): sOffset, a, b, c, d
    marks: list[tuple[float, str, str]]  # (sOffset, type, colour), sorted by sOffset
    pred: list[int]
    succ: list[int]


@dataclass
class _SectionRec:
    s: float
    left: list[_LaneRec]  # ids 1, 2, ... (inner to outer)
    right: list[_LaneRec]  # ids -1, -2, ...
    center_marks: list[tuple[float, str, str]]


@dataclass
class _Edge:
    """A lane border of one section, kept until free borders are probed."""

    road: str
    section: int
    key: int  # lane id whose outer border this is (0 = reference line)
    pts: np.ndarray  # (n, 2)
    s: np.ndarray  # (n,) road s of each point
    sec_s0: float
    marks: list[tuple[float, str, str]]
    left_type: str | None
    right_type: str | None
    kind: str  # "divider" | "boundary" | "free"
    outward: np.ndarray | None = None  # (n, 2) unit normals pointing away from the drivable lane (free only)


@dataclass
class _LaneOut:
    key: tuple[str, int, int]  # (road, section, lane id)
    centre: np.ndarray  # (n, 2) in driving direction
    width: float
    forward: bool
    type: str
    pred: list[int]
    succ: list[int]


@dataclass
class _Road:
    rid: str
    name: str
    junction: str
    n_sections: int
    pred: tuple[str, str, str] | None  # (elementType, elementId, contactPoint)
    succ: tuple[str, str, str] | None
    lanes: list[_LaneOut] = field(default_factory=list)
    section_lane_ids: list[frozenset[int]] = field(default_factory=list)  # every lane record per section
    lane_links: list[tuple[int, int, str, int]] = field(default_factory=list)  # (section, lane, tag, target)


@dataclass
class _Raw:
    """What the stream pass produced."""

    header: ET.Element | None = None
    roads: dict[str, _Road] = field(default_factory=dict)
    edges: list[_Edge] = field(default_factory=list)
    probe_polys: list[Polygon] = field(default_factory=list)  # drivable lanes of normal roads
    probe_roads: list[str] = field(default_factory=list)
    probe_lines: list[LineString] = field(default_factory=list)  # their centrelines
    crossings: list[MapElement] = field(default_factory=list)
    junctions: dict[str, list[tuple[str, str, str, list[tuple[int, int]]]]] = field(default_factory=dict)
    connection_ids: dict[str, list[str]] = field(default_factory=dict)  # junction id -> its connections' ids
    summary: Counter = field(default_factory=Counter)


# ------------------------------------------------------------------ XML helpers


def _fail(path: Path, where: str, what: str) -> ImportFormatError:
    return ImportFormatError(f"{path}: {where}: {what}")


def _num(path: Path, el: ET.Element, key: str, where: str, default: float | None = None) -> float:
    raw = el.get(key)
    if raw is None:
        if default is None:
            raise _fail(path, where, f"<{el.tag}> has no attribute {key}")
        return default
    try:
        v = float(raw)
    except ValueError:
        raise _fail(path, where, f"<{el.tag}> attribute {key}={raw!r} is not a number") from None
    if not math.isfinite(v):
        raise _fail(path, where, f"<{el.tag}> attribute {key}={raw!r} is not finite")
    return v


def _int(path: Path, el: ET.Element, key: str, where: str) -> int:
    v = _num(path, el, key, where)
    if v != int(v):
        raise _fail(path, where, f"<{el.tag}> attribute {key}={el.get(key)!r} is not an integer")
    return int(v)


def _open(path: Path) -> IO[bytes]:
    with open(path, "rb") as f:
        magic = f.read(len(GZIP_MAGIC))
    return gzip.open(path, "rb") if magic == GZIP_MAGIC else open(path, "rb")


def _top_elements(path: Path) -> Iterator[ET.Element]:
    """The children of the <OpenDRIVE> root, one at a time, each complete; the root forgets each once used.
    XML namespaces (OpenDRIVE 1.6+ may declare one) are stripped from tags."""
    root: ET.Element | None = None
    depth = 0
    try:
        with _open(path) as fh:
            for event, el in ET.iterparse(fh, events=("start", "end")):
                if event == "start":
                    if "}" in el.tag:
                        el.tag = el.tag.rsplit("}", 1)[1]
                    if root is None:
                        root = el
                        if el.tag != "OpenDRIVE":
                            raise _fail(
                                path, "root element", f"<{el.tag}> is not <OpenDRIVE> (not an OpenDRIVE file)"
                            )
                    depth += 1
                    continue
                depth -= 1
                if depth == 1:
                    yield el
                    root.clear()
    except ET.ParseError as e:
        line, col = e.position
        msg = re.sub(r": line \d+, column \d+$", "", str(getattr(e, "msg", e)))  # the place is said once
        raise _fail(path, f"line {line} column {col}", f"malformed XML ({msg}; truncated file?)") from None
    except (EOFError, zlib.error, gzip.BadGzipFile) as e:
        raise _fail(path, "gzip stream", f"corrupt or truncated gzip file ({e})") from None


# ------------------------------------------------------------------ region


def _region(path: Path, header: ET.Element | None, region_name: str) -> Region:
    if header is None:
        raise _fail(path, "file", "no <header> element (not an OpenDRIVE network?)")
    geo = header.find("geoReference")
    text = "".join(geo.itertext()).strip() if geo is not None else ""
    if not text:
        raise _fail(
            path, "header", "no geoReference: the network carries no projection (a UTM one is needed)"
        )
    try:
        crs = CRS.from_user_input(text)
    except ProjCRSError as e:
        raise _fail(path, "header/geoReference", f"{text!r} is not a valid CRS ({e})") from None
    zone = crs.utm_zone
    if zone is None:
        raise _fail(
            path, "header/geoReference", f"{text!r} is not a UTM projection; only UTM networks are supported"
        )
    ox = oy = 0.0
    off = header.find("offset")
    if off is not None:
        ox = _num(path, off, "x", "header/offset", 0.0)
        oy = _num(path, off, "y", "header/offset", 0.0)
        if _num(path, off, "hdg", "header/offset", 0.0) != 0.0:
            raise _fail(
                path, "header/offset", f"hdg={off.get('hdg')}: a rotated local frame is not supported"
            )
    return Region(
        name=region_name, kind="utm", crs=utm_proj(int(zone[:-1]), zone[-1] == "N"), offset_x=ox, offset_y=oy
    )


# ------------------------------------------------------------------ reference line


def _poly(c: tuple[float, ...], p: np.ndarray) -> np.ndarray:
    a, b, cc, d = c
    return a + p * (b + p * (cc + p * d))


def _dpoly(c: tuple[float, ...], p: np.ndarray) -> np.ndarray:
    _, b, cc, d = c
    return b + p * (2.0 * cc + p * 3.0 * d)


def _eval_geom(g: _Geom, ds: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points (k, 2) and headings (k,) at local arc lengths `ds` (k,), sorted, 0 <= ds <= g.length."""
    h, ch, sh = g.hdg, math.cos(g.hdg), math.sin(g.hdg)
    if g.kind == "line" or (g.kind == "arc" and g.params[0] == 0.0):
        return np.stack([g.x + ds * ch, g.y + ds * sh], axis=1), np.full(ds.shape, h)
    if g.kind == "arc":
        k = g.params[0]
        th = h + k * ds
        return np.stack([g.x + (np.sin(th) - sh) / k, g.y + (ch - np.cos(th)) / k], axis=1), th
    if g.kind == "spiral":
        c0, c1 = g.params
        cd = (c1 - c0) / g.length

        def theta(q: np.ndarray) -> np.ndarray:
            return h + c0 * q + 0.5 * cd * q * q

        n = max(math.ceil(g.length / step), 1)
        q = np.unique(np.concatenate([np.linspace(0.0, g.length, n + 1), ds]))  # (Q,)
        a, b = q[:-1], q[1:]
        ta, tm, tb = theta(a), theta((a + b) / 2.0), theta(b)
        w = (b - a) / 6.0  # Simpson's rule per sub-interval
        x = g.x + np.concatenate([[0.0], np.cumsum(w * (np.cos(ta) + 4 * np.cos(tm) + np.cos(tb)))])
        y = g.y + np.concatenate([[0.0], np.cumsum(w * (np.sin(ta) + 4 * np.sin(tm) + np.sin(tb)))])
        i = np.searchsorted(q, ds)
        return np.stack([x[i], y[i]], axis=1), theta(ds)
    # poly3 (u = p, v = cubic) and paramPoly3 (u, v cubics): tabulate arc length over p, invert it.
    if g.kind == "poly3":
        cu, cv, p_max, scale = (0.0, 1.0, 0.0, 0.0), g.params, g.length, False
    else:
        cu, cv, p_max, scale = g.params[:4], g.params[4:], (1.0 if g.normalized else g.length), True
    n = max(math.ceil(g.length / step), 8)
    p = np.linspace(0.0, p_max, n + 1)  # (n+1,)
    arc = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(_poly(cu, p)), np.diff(_poly(cv, p))))])
    target = ds * (arc[-1] / g.length) if scale and arc[-1] > 0 else ds
    pp = np.interp(target, arc, p)  # (k,)
    u, v = _poly(cu, pp), _poly(cv, pp)
    du, dv = _dpoly(cu, pp), _dpoly(cv, pp)
    ang = np.arctan2(dv, du)
    flat = np.hypot(du, dv) < 1e-12
    if flat.any() and len(pp) >= 2:  # a cusp of the parametrisation: heading of the neighbouring chord
        ang[flat] = np.arctan2(np.gradient(v), np.gradient(u))[flat]
    return np.stack([g.x + u * ch - v * sh, g.y + u * sh + v * ch], axis=1), h + ang


def _parse_geometry(path: Path, el: ET.Element, where: str) -> _Geom | None:
    """A planView <geometry>; None for a zero-length record (it draws nothing)."""
    vals = [_num(path, el, k, where) for k in ("s", "x", "y", "hdg", "length")]
    if vals[4] <= 0:
        return None
    kid = next((c for c in el if c.tag in GEOMETRY_KINDS), None)
    if kid is None:
        raise _fail(path, where, f"no curve record (expected one of {', '.join(GEOMETRY_KINDS)})")
    if kid.tag == "line":
        return _Geom(*vals, kind="line")
    if kid.tag == "arc":
        return _Geom(*vals, kind="arc", params=(_num(path, kid, "curvature", where),))
    if kid.tag == "spiral":
        return _Geom(
            *vals,
            kind="spiral",
            params=(_num(path, kid, "curvStart", where), _num(path, kid, "curvEnd", where)),
        )
    if kid.tag == "poly3":
        return _Geom(*vals, kind="poly3", params=tuple(_num(path, kid, k, where) for k in "abcd"))
    keys = ("aU", "bU", "cU", "dU", "aV", "bV", "cV", "dV")
    prange = kid.get("pRange", "normalized")
    if prange not in ("normalized", "arcLength"):
        raise _fail(path, where, f"paramPoly3 pRange={prange!r} (expected normalized or arcLength)")
    return _Geom(
        *vals,
        kind="paramPoly3",
        params=tuple(_num(path, kid, k, where) for k in keys),
        normalized=prange == "normalized",
    )


def _sample_reference(
    geoms: list[_Geom], extra: list[float], cfg: OpenDriveConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """s (N,), points (N, 2) and headings (N,) of the reference line: every sample_step_m plus `extra` s."""
    end = geoms[-1].s + geoms[-1].length
    parts = [np.arange(g.s, g.s + g.length, cfg.sample_step_m) for g in geoms]
    s = np.unique(
        np.clip(np.concatenate(parts + [np.array([g.s for g in geoms] + extra + [end])]), geoms[0].s, end)
    )
    s = s[np.concatenate([[True], np.diff(s) > 1e-9])]
    xy = np.empty((len(s), 2))
    hdg = np.empty(len(s))
    starts = np.array([g.s for g in geoms])
    which = np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(geoms) - 1)
    for gi in np.unique(which):
        g = geoms[gi]
        m = which == gi
        ds = np.clip(s[m] - g.s, 0.0, g.length)
        xy[m], hdg[m] = _eval_geom(g, ds, cfg.integration_step_m)
    return s, xy, hdg


# ------------------------------------------------------------------ lanes of a section


def _poly_records(recs: np.ndarray, x: np.ndarray, before: float | None) -> np.ndarray:
    """Piecewise cubics (R, 5: start, a, b, c, d) evaluated at x (n,); before the first start: `before`
    (None: the first cubic, from its start)."""
    if len(recs) == 0:
        return np.zeros_like(x)
    i = np.searchsorted(recs[:, 0], x, side="right") - 1
    r = recs[np.clip(i, 0, None)]
    d = np.maximum(x - r[:, 0], 0.0)
    out = r[:, 1] + d * (r[:, 2] + d * (r[:, 3] + d * r[:, 4]))
    if before is not None:
        out = np.where(i < 0, before, out)
    return out


def _parse_lane(path: Path, el: ET.Element, where: str) -> _LaneRec:
    lid = _int(path, el, "id", where)
    w = f"{where} lane {lid}"
    widths = sorted(
        (tuple(_num(path, r, k, w) for k in ("sOffset", "a", "b", "c", "d")) for r in el.iter("width")),
        key=lambda r: r[0],
    )
    if lid != 0 and not widths:
        if el.find("border") is not None:
            raise _fail(path, w, "lane <border> records are not supported (only <width>)")
        raise _fail(path, w, "no <width> record")
    marks = sorted(
        (
            (
                _num(path, m, "sOffset", w, 0.0),
                (m.get("type") or UNPAINTED).strip().lower(),
                (m.get("color") or "standard").lower(),
            )
            for m in el.iter("roadMark")
        ),
        key=lambda m: m[0],
    )
    link = el.find("link")
    pred = [_int(path, p, "id", w) for p in link.iter("predecessor")] if link is not None else []
    succ = [_int(path, p, "id", w) for p in link.iter("successor")] if link is not None else []
    return _LaneRec(
        lid, (el.get("type") or "none"), np.array(widths, dtype=np.float64).reshape(-1, 5), marks, pred, succ
    )


def _parse_section(path: Path, el: ET.Element, where: str) -> _SectionRec:
    s = _num(path, el, "s", where)
    sides: dict[str, list[_LaneRec]] = {}
    for side, sign in (("left", 1), ("right", -1)):
        node = el.find(side)
        lanes = [_parse_lane(path, ln, where) for ln in node.iter("lane")] if node is not None else []
        for ln in lanes:
            if ln.lane_id * sign <= 0:
                raise _fail(path, where, f"lane {ln.lane_id} in <{side}> has the wrong sign")
        lanes.sort(key=lambda ln: abs(ln.lane_id))
        if [abs(ln.lane_id) for ln in lanes] != list(range(1, len(lanes) + 1)):
            ids = ", ".join(str(ln.lane_id) for ln in lanes)
            raise _fail(
                path, where, f"<{side}> lane ids {ids} are not {sign:+d}, {2 * sign:+d}, ... without gaps"
            )
        sides[side] = lanes
    centre = el.find("center")
    cmarks: list[tuple[float, str, str]] = []
    if centre is not None and centre.find("lane") is not None:
        cmarks = _parse_lane(path, centre.find("lane"), where).marks
    return _SectionRec(s, sides["left"], sides["right"], cmarks)


def _dedupe_points(pts: np.ndarray, s: np.ndarray, gap: float) -> tuple[np.ndarray, np.ndarray]:
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > gap])
    return pts[keep], s[keep]


# ------------------------------------------------------------------ one road


def _read_road(path: Path, el: ET.Element, cfg: OpenDriveConfig, raw: _Raw) -> None:
    rid = el.get("id")
    if rid is None:
        raise _fail(path, "road", "a <road> without an id")
    where = f"road {rid}"
    if rid in raw.roads:
        raise _fail(path, where, "road id appears twice")
    junction = (el.get("junction") or NORMAL_ROAD).strip()
    # the sign of the lane ids that drive along +s: right lanes in right-hand traffic
    forward_sign = 1 if (el.get("rule") or "RHT").upper() == "LHT" else -1
    pv = el.find("planView")
    if pv is None:
        raise _fail(path, where, "no <planView> (a road needs a reference line)")
    geoms = [
        g
        for i, ge in enumerate(pv.iter("geometry"))
        if (g := _parse_geometry(path, ge, f"{where} planView geometry {i}"))
    ]
    if not geoms:
        raise _fail(path, where, "<planView> has no geometry of positive length")
    geoms.sort(key=lambda g: g.s)
    end = geoms[-1].s + geoms[-1].length

    lanes_el = el.find("lanes")
    offsets = np.array(
        [
            tuple(_num(path, o, k, f"{where} laneOffset") for k in ("s", "a", "b", "c", "d"))
            for o in (lanes_el.iter("laneOffset") if lanes_el is not None else [])
        ],
        dtype=np.float64,
    ).reshape(-1, 5)
    offsets = offsets[np.argsort(offsets[:, 0], kind="stable")]
    sections = sorted(
        (
            _parse_section(path, ls, f"{where} laneSection {i}")
            for i, ls in enumerate(lanes_el.iter("laneSection") if lanes_el is not None else [])
        ),
        key=lambda sec: sec.s,
    )
    extra = [sec.s for sec in sections] + list(offsets[:, 0])
    for sec in sections:
        for ln in sec.left + sec.right:
            extra += [sec.s + m[0] for m in ln.marks]
        extra += [sec.s + m[0] for m in sec.center_marks]
    s, xy, hdg = _sample_reference(geoms, [e for e in extra if 0.0 <= e <= end], cfg)
    normal = np.stack([-np.sin(hdg), np.cos(hdg)], axis=1)  # (N, 2), +t (left)

    link = el.find("link")

    def road_link(tag: str) -> tuple[str, str, str] | None:
        r = link.find(tag) if link is not None else None
        if r is None or r.get("elementId") is None:
            return None
        return (r.get("elementType") or "road", r.get("elementId", ""), r.get("contactPoint") or "")

    road = _Road(
        rid, el.get("name") or "", junction, len(sections), road_link("predecessor"), road_link("successor")
    )
    raw.roads[rid] = road
    for k, sec in enumerate(sections):
        road.section_lane_ids.append(frozenset([0] + [ln.lane_id for ln in sec.left + sec.right]))
        for ln in sec.left + sec.right:
            road.lane_links += [(k, ln.lane_id, PREDECESSOR, t) for t in ln.pred]
            road.lane_links += [(k, ln.lane_id, SUCCESSOR, t) for t in ln.succ]
    is_connector = junction != NORMAL_ROAD
    drivable = {t.lower() for t in cfg.drivable_types}
    crosswalk_lanes = {t.lower() for t in cfg.crosswalk_lane_types}

    for k, sec in enumerate(sections):
        s1 = sections[k + 1].s if k + 1 < len(sections) else end
        m = (s >= sec.s - 1e-9) & (s <= s1 + 1e-9)
        if m.sum() < 2:
            raw.summary["empty_lane_section"] += 1
            continue
        ss, p0, nn = s[m], xy[m], normal[m]
        ds = ss - sec.s
        off = _poly_records(offsets, ss, before=0.0)
        # t of every border, outward from the centre lane: borders[lane id] = t of that lane's outer border.
        borders: dict[int, np.ndarray] = {0: off}
        for side, sign in ((sec.left, 1.0), (sec.right, -1.0)):
            t = off
            for ln in side:
                t = t + sign * np.maximum(_poly_records(ln.widths, ds, before=None), 0.0)
                borders[ln.lane_id] = t
        by_id = {ln.lane_id: ln for ln in sec.left + sec.right}

        for lid, ln in by_id.items():
            typ = ln.type.lower()
            t_in, t_out = borders[lid - 1 if lid > 0 else lid + 1], borders[lid]
            width = np.abs(t_out - t_in)
            if typ in crosswalk_lanes and width.max() > cfg.min_lane_width_m:
                ring = np.vstack([p0 + t_in[:, None] * nn, (p0 + t_out[:, None] * nn)[::-1]])
                poly = _valid_polygon(Polygon(ring))
                if poly is None:
                    raw.summary["crosswalk_lane_invalid"] += 1
                else:
                    _add_crossing(
                        raw,
                        f"{rid}:{k}:l{lid}",
                        poly,
                        {"road": rid, "section": k, "lane": lid, "rule": "crosswalk lane"},
                    )
            if typ not in drivable:
                continue
            if width.max() <= cfg.min_lane_width_m:
                raw.summary["zero_width_lane"] += 1
                continue
            centre = p0 + ((t_in + t_out) / 2.0)[:, None] * nn
            centre, _ = _dedupe_points(centre, ss, cfg.min_point_gap_m)
            if len(centre) < 2:
                raw.summary["degenerate_lane"] += 1
                continue
            fwd = lid * forward_sign > 0
            road.lanes.append(
                _LaneOut(
                    (rid, k, lid),
                    centre if fwd else centre[::-1],
                    float(width.mean()),
                    fwd,
                    ln.type,
                    ln.pred,
                    ln.succ,
                )
            )
            if not is_connector:  # the lane's surface, in short chunks (fast point-in-polygon and tangents)
                p_in, p_out = p0 + t_in[:, None] * nn, p0 + t_out[:, None] * nn  # (n, 2) each
                mid = (p_in + p_out) / 2.0
                step = max(int(cfg.probe_chunk_m / cfg.sample_step_m), 1)
                for a in range(0, len(ss) - 1, step):
                    b = min(a + step, len(ss) - 1) + 1
                    poly = Polygon(np.vstack([p_in[a:b], p_out[a:b][::-1]]))
                    if not poly.is_valid:
                        poly = shapely.make_valid(poly)
                    raw.probe_polys.append(poly)
                    raw.probe_roads.append(rid)
                    raw.probe_lines.append(LineString(mid[a:b]))
        if is_connector:
            continue
        # Borders from the leftmost (+t) to the rightmost; each with the lane types on its two sides.
        order = [ln.lane_id for ln in reversed(sec.left)] + [0] + [ln.lane_id for ln in sec.right]
        for key in order:
            if key > 0:
                left, right = by_id.get(key + 1), by_id[key]
                marks = by_id[key].marks
            elif key < 0:
                left, right = by_id[key], by_id.get(key - 1)
                marks = by_id[key].marks
            else:
                left, right = by_id.get(1), by_id.get(-1)
                marks = sec.center_marks
            lt = left.type if left is not None else None
            rt = right.type if right is not None else None
            dl = lt is not None and lt.lower() in drivable
            dr = rt is not None and rt.lower() in drivable
            if not (dl or dr):
                continue
            pts = p0 + borders[key][:, None] * nn
            outward = None
            if dl and dr:
                kind = "divider"
            elif (rt if dl else lt) is not None:
                kind = "boundary"
            else:
                kind = "free"
                outward = -nn if dl else nn  # away from the drivable lane
            raw.edges.append(_Edge(rid, k, key, pts, ss, sec.s, marks, lt, rt, kind, outward))

    _read_objects(path, el, rid, s, xy, hdg, normal, cfg, raw)


def _valid_polygon(poly: Polygon) -> Polygon | None:
    """A valid counter-clockwise polygon (the largest part of a repaired one), or None when it has no area."""
    if not poly.is_valid:
        fixed = shapely.make_valid(poly)
        parts = [g for g in getattr(fixed, "geoms", [fixed]) if isinstance(g, Polygon)]
        if not parts:
            return None
        poly = max(parts, key=lambda g: g.area)
    if poly.is_empty or poly.area <= 0:
        return None
    return orient(poly, sign=1.0)


def _add_crossing(raw: _Raw, key: str, poly: Polygon, attrs: dict) -> None:
    raw.crossings.append(
        MapElement(id=key, cls=PED_CROSSING, geom=poly, attrs={"source": "opendrive"} | attrs)
    )


def _read_objects(
    path: Path,
    el: ET.Element,
    rid: str,
    s: np.ndarray,
    xy: np.ndarray,
    hdg: np.ndarray,
    normal: np.ndarray,
    cfg: OpenDriveConfig,
    raw: _Raw,
) -> None:
    """Crosswalk objects of one road -> crossing polygons (see the module docstring)."""
    objs = el.find("objects")
    if objs is None:
        return
    types = {t.lower() for t in cfg.crosswalk_object_types}
    uhdg = np.unwrap(hdg)

    def at(s_q: np.ndarray, t_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:  # (k,) each -> (k, 2), (k,)
        s_q = np.clip(s_q, s[0], s[-1])
        base = np.stack([np.interp(s_q, s, xy[:, 0]), np.interp(s_q, s, xy[:, 1])], axis=1)
        th = np.interp(s_q, s, uhdg)
        return base + t_q[:, None] * np.stack([-np.sin(th), np.cos(th)], axis=1), th

    for i, ob in enumerate(objs.iter("object")):
        if (ob.get("type") or "").lower() not in types:
            continue
        oid = ob.get("id") or str(i)
        where = f"road {rid} object {oid}"
        so, to = _num(path, ob, "s", where, 0.0), _num(path, ob, "t", where, 0.0)
        oh = _num(path, ob, "hdg", where, 0.0)
        base, th = at(np.array([so]), np.array([to]))
        rot = th[0] + oh
        c, sn = math.cos(rot), math.sin(rot)
        rings: list[np.ndarray] = []
        for outline in ob.iter("outline"):
            pts = []
            for corner in outline:
                if corner.tag == "cornerLocal":
                    u, v = _num(path, corner, "u", where), _num(path, corner, "v", where)
                    pts.append(base[0] + np.array([u * c - v * sn, u * sn + v * c]))
                elif corner.tag == "cornerRoad":
                    p, _ = at(
                        np.array([_num(path, corner, "s", where)]), np.array([_num(path, corner, "t", where)])
                    )
                    pts.append(p[0])
            if pts:
                rings.append(np.array(pts))
        if not rings:
            length, width = _num(path, ob, "length", where, 0.0), _num(path, ob, "width", where, 0.0)
            if length > 0 and width > 0:
                corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]])  # (4, 2) unit square, u then v
                uv = corners * np.array([length, width]) / 2.0
                rings.append(base[0] + uv @ np.array([[c, sn], [-sn, c]]))
        if not rings:
            raw.summary["crosswalk_without_shape"] += 1
            continue
        for j, ring in enumerate(rings):
            poly = _valid_polygon(Polygon(ring)) if len(ring) >= 3 else None
            if poly is None:
                raw.summary["crosswalk_invalid"] += 1
                continue
            key = f"{rid}:x{oid}" + (f":{j}" if len(rings) > 1 else "")
            _add_crossing(raw, key, poly, {"road": rid, "object": oid, "rule": "crosswalk object"})


def _read_junction(path: Path, el: ET.Element, raw: _Raw) -> None:
    jid = el.get("id", "")
    conns = []
    for c in el.iter("connection"):
        where = f"junction {jid} connection {c.get('id', '?')}"
        links = [(_int(path, ll, "from", where), _int(path, ll, "to", where)) for ll in c.iter("laneLink")]
        conns.append(
            (c.get("incomingRoad", ""), c.get("connectingRoad", ""), c.get("contactPoint") or "start", links)
        )
    raw.junctions.setdefault(jid, []).extend(conns)
    raw.connection_ids.setdefault(jid, []).extend(c.get("id", "?") for c in el.iter("connection"))


def _stream(path: Path, cfg: OpenDriveConfig) -> _Raw:
    raw = _Raw()
    for el in _top_elements(path):
        if el.tag == "header":
            raw.header = el
            continue  # kept (small); the root's clear() detaches it but it stays whole
        if el.tag == "road":
            _read_road(path, el, cfg, raw)
        elif el.tag == "junction":
            _read_junction(path, el, raw)
        el.clear()
    return raw


# ------------------------------------------------------------------ borders -> elements


def _runs(labels: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) index runs of equal labels (n,)."""
    cut = np.flatnonzero(labels[1:] != labels[:-1]) + 1
    bounds = np.concatenate([[0], cut, [len(labels)]])
    return [(int(a), int(b)) for a, b in itertools.pairwise(bounds)]


def _smooth(covered: np.ndarray, s: np.ndarray, min_len: float) -> np.ndarray:
    """Flip runs of `covered` (n,) shorter than min_len (metres of s) to their neighbour's value."""
    covered = covered.copy()
    while True:
        runs = _runs(covered)
        if len(runs) <= 1:
            return covered
        lengths = [s[min(b, len(s) - 1)] - s[a] for a, b in runs]
        i = int(np.argmin(lengths))
        if lengths[i] >= min_len:
            return covered
        a, b = runs[i]
        covered[a:b] = covered[a - 1] if a > 0 else covered[b]


def _pieces(labels: np.ndarray) -> list[tuple[int, int, int]]:
    """(label, first, last) point ranges of runs of equal `labels` (n,), inclusive, each run extended to the
    next run's first point so that pieces join end to end."""
    n = len(labels)
    return [(int(labels[a]), a, min(b, n - 1)) for a, b in _runs(labels)]


def _mark_index(edge: _Edge) -> np.ndarray:
    """Index into edge.marks per point (n,); -1 where no mark record applies."""
    if not edge.marks:
        return np.full(len(edge.s), -1)
    starts = np.array([edge.sec_s0 + m[0] for m in edge.marks])
    return np.searchsorted(starts, edge.s + 1e-9, side="right") - 1


def _divider_attrs(mark: tuple[float, str, str]) -> dict:
    _, typ, color = mark
    stem = MARK_STEMS.get(typ)
    mt = f"{stem}_{MARK_COLORS.get(color, color.upper())}" if stem else UNKNOWN_MARK
    return mark_attrs(mt) | {"opendrive_mark": typ, "opendrive_color": color}


def _parallel(
    e: _Edge, idx: np.ndarray, lines: np.ndarray, probes: np.ndarray, cfg: OpenDriveConfig
) -> np.ndarray:
    """Whether the lane centrelines `lines` (k,) run (anti)parallel to border `e` at its points `idx` (k,):
    a road crossing over or under the border (a bridge) does not continue its drivable surface."""
    tangent = np.gradient(e.pts, axis=0)[idx]  # (k, 2)
    d = shapely.line_locate_point(lines, probes)
    a = shapely.get_coordinates(shapely.line_interpolate_point(lines, d - cfg.tangent_m))
    b = shapely.get_coordinates(shapely.line_interpolate_point(lines, d + cfg.tangent_m))
    other = b - a  # (k, 2)
    cos = np.abs(np.sum(tangent * other, axis=1)) / np.maximum(
        np.linalg.norm(tangent, axis=1) * np.linalg.norm(other, axis=1), 1e-12
    )
    return cos >= math.cos(math.radians(cfg.parallel_deg))


def _elements(raw: _Raw, cfg: OpenDriveConfig, pre: str) -> list[MapElement]:
    """Dividers and boundaries from the collected borders (free borders probed against other roads)."""
    polys = np.array(raw.probe_polys, dtype=object)
    shapely.prepare(polys)  # point-in-polygon tests on prepared geometry
    tree = shapely.STRtree(polys) if len(polys) else None
    poly_road = np.array(raw.probe_roads, dtype=object)
    lines = np.array(raw.probe_lines, dtype=object)
    out: list[MapElement] = []
    free_dividers: list[MapElement] = []
    summary = raw.summary

    for e in raw.edges:
        pts, s = e.pts, e.s
        if e.kind == "free":
            covered = np.zeros(len(s), dtype=bool)
            if tree is not None:
                probes = shapely.points(pts + cfg.probe_m * e.outward)
                pi, ti = tree.query(probes)  # bounding boxes
                other = poly_road[ti] != e.road
                pi, ti = pi[other], ti[other]
                inside = shapely.contains(polys[ti], probes[pi])
                pi, ti = pi[inside], ti[inside]
                if len(pi):
                    covered[pi[_parallel(e, pi, lines[ti], probes[pi], cfg)]] = True
            covered = _smooth(covered, s, cfg.min_piece_m)
            cls_label = np.where(covered, DIVIDER, BOUNDARY)
        else:
            cls_label = np.full(len(s), DIVIDER if e.kind == "divider" else BOUNDARY)
        mark_i = _mark_index(e)
        # per point: 0 = boundary (marks do not split it), 2 + mark index = divider (1: no mark record)
        labels = np.where(cls_label == DIVIDER, mark_i + 2, 0)
        base = f"{pre}:{e.road}:{e.section}:e{e.key}"
        for piece, (lab, a, b) in enumerate(_pieces(labels)):
            seg, _ = _dedupe_points(pts[a : b + 1], s[a : b + 1], cfg.min_point_gap_m)
            if len(seg) < 2:
                continue
            attrs = {
                "source": "opendrive",
                "road": e.road,
                "section": e.section,
                "border": e.key,
                "left_type": e.left_type,
                "right_type": e.right_type,
            }
            eid = f"{base}:{piece}"
            if lab == 0:
                out.append(MapElement(id=eid, cls=BOUNDARY, geom=LineString(seg), attrs=attrs))
                continue
            mi = lab - 2
            if mi < 0 or e.marks[mi][1] == UNPAINTED:
                summary["unpainted_border"] += 1
                continue
            el = MapElement(
                id=eid, cls=DIVIDER, geom=LineString(seg), attrs=_divider_attrs(e.marks[mi]) | attrs
            )
            (free_dividers if e.kind == "free" else out).append(el)

    # A street drawn as two back-to-back roads has its centre line twice: keep each stretch once.
    if free_dividers:
        ftree = shapely.STRtree([d.geom for d in free_dividers])
        kept: dict[int, LineString] = {}
        for i, d in enumerate(free_dividers):
            near = [j for j in ftree.query(d.geom, predicate="dwithin", distance=cfg.dedupe_m) if j in kept]
            geom = d.geom
            if near:
                cover = shapely.union_all([shapely.buffer(kept[j], cfg.dedupe_m) for j in near])
                rest = geom.difference(cover)
                parts = [
                    g
                    for g in getattr(rest, "geoms", [rest])
                    if isinstance(g, LineString) and g.length >= cfg.min_piece_m
                ]
                if not parts:
                    summary["shared_centre_line_deduplicated"] += 1
                    continue
                for k, part in enumerate(parts):
                    out.append(
                        d.with_geom(part)
                        if len(parts) == 1
                        else MapElement(id=f"{d.id}.{k}", cls=DIVIDER, geom=part, attrs=dict(d.attrs))
                    )
                kept[i] = shapely.line_merge(shapely.union_all(parts)) if len(parts) > 1 else parts[0]
                continue
            kept[i] = geom
            out.append(d)
    return out


# ------------------------------------------------------------------ lanes and their links


def _lanes(raw: _Raw, pre: str) -> list[Lane]:
    by_key = {ln.key: ln for r in raw.roads.values() for ln in r.lanes}

    def lid(key: tuple[str, int, int]) -> str:
        return f"{pre}:{key[0]}:{key[1]}:{key[2]}"

    def section_at(road: _Road, contact: str, exit_xy: np.ndarray) -> int:
        if contact == "start":
            return 0
        if contact == "end":
            return road.n_sections - 1
        # no contactPoint: the end of that road nearer to where this lane leaves
        best, sec = math.inf, 0
        for ln in road.lanes:
            for k, pt in ((ln.key[1], ln.centre[0]), (ln.key[1], ln.centre[-1])):
                d = float(np.linalg.norm(pt - exit_xy))
                if d < best:
                    best, sec = d, k
        return sec

    out: list[Lane] = []
    for road in raw.roads.values():
        for ln in road.lanes:
            rid, k, lane_id = ln.key
            ids = ln.succ if ln.forward else ln.pred
            targets: list[tuple[str, int, int]] = []
            inner_next = k + 1 if ln.forward else k - 1
            if 0 <= inner_next < road.n_sections:
                targets = [(rid, inner_next, t) for t in ids]
            else:
                rl = road.succ if ln.forward else road.pred
                if rl is not None and rl[0] == "road" and rl[1] in raw.roads:
                    other = raw.roads[rl[1]]
                    sec = section_at(other, rl[2], ln.centre[-1])
                    targets = [(other.rid, sec, t) for t in ids]
                elif rl is not None and rl[0] == "junction":
                    for inc, conn, contact, links in raw.junctions.get(rl[1], []):
                        if inc != rid or conn not in raw.roads:
                            continue
                        other = raw.roads[conn]
                        sec = 0 if contact == "start" else other.n_sections - 1
                        targets += [(conn, sec, t) for f, t in links if f == lane_id]
            succ = list(dict.fromkeys(lid(t) for t in targets if t in by_key))
            attrs = {
                "source": "opendrive",
                "road": rid,
                "section": k,
                "lane": lane_id,
                "lane_type": ln.type,
                "junction": None if road.junction == NORMAL_ROAD else road.junction,
                "road_name": road.name,
            }
            out.append(
                Lane(
                    id=lid(ln.key),
                    centerline=LineString(ln.centre),
                    width=ln.width,
                    successors=succ,
                    attrs=attrs,
                )
            )
    return out


# ------------------------------------------------------------------ links to what the file lacks


def _contact_sections(road: _Road, contact: str) -> frozenset[int]:
    """The lane ids a link with this contact point may name: the first section's (start), the last's (end), or
    either end's when the link gives no contact point."""
    secs = road.section_lane_ids
    if not secs:
        return frozenset()
    if contact == "start":
        return secs[0]
    if contact == "end":
        return secs[-1]
    return secs[0] | secs[-1]


def missing_references(raw: _Raw) -> list[str]:
    """Every link of the network that points at a road, junction or lane the file does not have, as
    ``road 12 successor -> road 99`` (in file order). Checked: road links (elementType road / junction), a
    connector road's ``junction`` attribute, junction connections (incomingRoad, connectingRoad, laneLink
    from / to) and lane links (the next / previous section of the same road, or at a road end the lanes at the
    linked road's contact point; at a junction the junction's laneLinks decide, so lane links are not checked
    there)."""
    out: list[str] = []
    roads, junctions = raw.roads, raw.junctions
    for rid, road in roads.items():
        if road.junction != NORMAL_ROAD and road.junction not in junctions:
            out.append(f"road {rid} junction -> junction {road.junction}")
        for tag, rl in ((PREDECESSOR, road.pred), (SUCCESSOR, road.succ)):
            if rl is None:
                continue
            kind, eid = rl[0], rl[1]
            if kind == "road" and eid not in roads:
                out.append(f"road {rid} {tag} -> road {eid}")
            elif kind == "junction" and eid not in junctions:
                out.append(f"road {rid} {tag} -> junction {eid}")
        for k, lane_id, tag, target in road.lane_links:
            step = 1 if tag == SUCCESSOR else -1
            if 0 <= k + step < road.n_sections:
                other, ids = road, road.section_lane_ids[k + step]
            else:
                rl = road.succ if tag == SUCCESSOR else road.pred
                if rl is None or rl[0] != "road" or rl[1] not in roads:
                    continue  # no road beyond this end (or a junction, or a road already reported missing)
                other = roads[rl[1]]
                ids = _contact_sections(other, rl[2])
            if target not in ids:
                out.append(f"road {rid} lane {lane_id} {tag} -> lane {target} of road {other.rid}")
    for jid, conns in junctions.items():
        for cid, (inc, conn, contact, links) in zip(raw.connection_ids.get(jid, []), conns):
            where = f"junction {jid} connection {cid}"
            if inc not in roads:
                out.append(f"{where} incomingRoad -> road {inc}")
            if conn not in roads:
                out.append(f"{where} connectingRoad -> road {conn}")
            for f, t in links:
                if inc in roads and f not in _contact_sections(roads[inc], ""):
                    out.append(f"{where} laneLink from -> lane {f} of road {inc}")
                if conn in roads and t not in _contact_sections(roads[conn], contact):
                    out.append(f"{where} laneLink to -> lane {t} of road {conn}")
    return out


def _references_text(missing: list[str], cfg: OpenDriveConfig) -> str:
    named = "; ".join(missing[: cfg.max_named_references])
    more = len(missing) - cfg.max_named_references
    return named + (f"; and {more} more" if more > 0 else "")


# ------------------------------------------------------------------ entry points


def source_stem(path: Path) -> str:
    """``bautzen.xodr.gz`` -> ``bautzen``."""
    name = path.name
    for suffix in (".gz", ".xodr"):
        if name.lower().endswith(suffix):
            name = name[: -len(suffix)]
    return name


def read_opendrive_with_summary(
    path: str | Path, region_name: str | None = None, config: OpenDriveConfig | None = None
) -> tuple[ImportResult, dict[str, int]]:
    """`read_opendrive`, plus counts of what was read and skipped (roads, junction connectors, unpainted
    borders, deduplicated centre lines, invalid crosswalks, ...)."""
    cfg = config or OpenDriveConfig()
    path = Path(path)
    if not path.is_file():
        raise ImportFormatError(f"{path}: no such file")
    stem = source_stem(path)
    raw = _stream(path, cfg)
    region = _region(path, raw.header, region_name or f"opendrive_{stem}")
    missing = missing_references(raw)
    if missing and not cfg.lenient:
        raise _fail(
            path,
            "links",
            f"{len(missing)} link(s) point at roads, junctions or lanes the file lacks: "
            f"{_references_text(missing, cfg)} (--lenient imports without them)",
        )
    pre = f"opendrive:{stem}"
    lanes = _lanes(raw, pre)
    if not lanes:
        raise _fail(
            path,
            "file",
            f"no drivable lanes (types {', '.join(cfg.drivable_types)}) in {len(raw.roads)} roads",
        )
    elements = _elements(raw, cfg, pre)
    seen: Counter[str] = Counter()
    for c in raw.crossings:
        base = f"{pre}:{c.id}"
        seen[base] += 1
        c.id = base if seen[base] == 1 else f"{base}#{seen[base]}"
    elements += raw.crossings
    summary = dict(raw.summary)
    dropped = f"{path}: dropped {len(missing)} link(s) to roads, junctions or lanes the file lacks: "
    warnings = [dropped + _references_text(missing, cfg)] if missing else []
    summary |= {
        "dropped_references": len(missing),
        "roads": len(raw.roads),
        "junction_roads": sum(r.junction != NORMAL_ROAD for r in raw.roads.values()),
        "lanes": len(lanes),
        "lanes_with_successors": sum(bool(ln.successors) for ln in lanes),
        "dividers": sum(e.cls == DIVIDER for e in elements),
        "boundaries": sum(e.cls == BOUNDARY for e in elements),
        "ped_crossings": sum(e.cls == PED_CROSSING for e in elements),
    }
    return ImportResult(region=region, elements=elements, lanes=lanes, source=pre, warnings=warnings), summary


def read_opendrive(
    path: str | Path, region_name: str | None = None, config: OpenDriveConfig | None = None
) -> ImportResult:
    """Read an OpenDRIVE network (``.xodr`` or ``.xodr.gz``) into a UTM region whose origin is the file's
    header offset (see the module docstring for the frame and the class rules)."""
    return read_opendrive_with_summary(path, region_name, config)[0]


__all__ = ["OpenDriveConfig", "missing_references", "read_opendrive", "read_opendrive_with_summary", "source_stem"]
