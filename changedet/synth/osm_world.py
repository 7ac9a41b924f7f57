"""An HD map generated from an OpenStreetMap road graph alone: the built-in default world.

From the drivable ways of an OSM extract (``mapstore.importers.osm``) this builds, in the extract's
UTM region frame:
  * lanes from the ``lanes`` tag (the importer's per-class default where it is missing), right-hand
    traffic: on a two-way road the forward lanes lie right of the way, the backward ones left;
  * dividers by offsetting the centreline (``shapely.offset_curve``) at every lane edge: the edge
    between the two directions ``SOLID_YELLOW``, edges between lanes of one direction ``DASHED_WHITE``;
  * the drivable area as the union of the roads buffered to their width, with each junction filled to
    the convex hull of its arms near the junction node; its outline, in pieces, is the set of
    boundaries, so no boundary crosses a road;
  * dividers clipped out of the junction disks (a disk around each node where three or more way ends
    meet), so no marking runs through a junction;
  * pedestrian crossings from ``highway=crossing`` nodes and ``footway=crossing`` ways: rectangles a few
    metres wide, oriented across the road and spanning its width;
  * a lane graph: a centreline per lane (point order = driving direction), trimmed at junctions and
    joined through them by Bezier connector lanes; successors by shared graph node.

Ways are split at junction nodes into *edges* (one road piece between junctions); HD ids name the
edge: ``osmw:div:<edge>:<j>``, ``osmw:bnd:<ring>:<piece>``, ``osmw:xing:<node|way><osm id>``,
``osmw:lane:<edge>:<k>``, ``osmw:conn:<from lane>><to lane>``. Lane attrs: ``sd_road`` (the OSM way),
``edge``, ``index`` (lane k from the right of the way's point order), ``direction`` (fwd / bwd),
``highway`` (what drives pick a speed by), ``connector``; a lane of a two-way single-track road has a
reversed twin (``twin_of``) for the other direction.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPolygon, Point, Polygon, box
from shapely.ops import substring

from changedet.synth.world import World
from mapstore.crs import Region
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, Lane, MapElement, SDRoad
from mapstore.importers.av2 import mark_attrs
from mapstore.importers.osm import OSMExtract, load_osm, project_line, region_for, sd_roads_from


@dataclass
class OSMWorldConfig:
    lane_width_m: float = 3.5  # common urban/arterial lane width (Finnish road design guides: 3.0-3.75 m)
    single_track_width_m: float = 4.5  # a two-way road tagged lanes=1: narrow residential street, no marking
    junction_margin_m: float = 1.5  # junction disk radius = widest arm's half width + this (stop-line setback)
    direction_mark: str = "SOLID_YELLOW"  # mark between the two directions (AV2 mark-type names)
    lane_mark: str = "DASHED_WHITE"  # mark between lanes of one direction
    crossing_width_m: float = 4.0  # along-road width of a zebra crossing (typically 3-5 m)
    crossing_overhang_m: float = 0.3  # a crossing reaches this far past each road edge, so it meets the boundaries
    crossing_snap_m: float = 3.0  # a crossing node further than this from every driving road is not on one
    crossing_dedupe_m: float = 3.0  # node + way of one crossing: keep one when their centres are this close
    boundary_piece_m: float = 100.0  # boundaries are cut into pieces at most this long (keeps changes local)
    min_piece_m: float = 1.0  # shorter divider / boundary pieces are dropped as slivers
    min_hole_area_m2: float = 10.0  # smaller holes in the drivable area are artefacts between near-parallel ways
    straight_deg: float = 30.0  # a heading change below this through a junction counts as going straight
    max_turn_deg: float = 150.0  # larger heading changes are U-turns: not linked (except at dead ends)
    connector_points: int = 12  # points per Bezier connector lane
    connector_fit_tries: int = 4  # halvings of a connector's control arms before it must fit its junction
    connector_min_gap_m: float = 0.3  # outside junctions, lanes whose ends are further apart get a connector
    bbox: tuple[float, float, float, float] | None = None  # region frame (xmin, ymin, xmax, ymax) to keep
    extent_m: float | None = None  # else: keep a square of this side centred at the region origin (None: all)


@dataclass
class OSMWorld(World):
    """A World (elements, lanes, name) plus the SD layer it was generated from and how it was built."""

    sd_roads: list[SDRoad] = field(default_factory=list)  # region frame, cut to the configured box
    drivable: Polygon | MultiPolygon | None = None  # region frame; its outline is the boundaries
    junctions: list[tuple[float, float, float]] = field(default_factory=list)  # (x, y, disk radius)
    stats: dict[str, Any] = field(default_factory=dict)  # counts of roads, edges, elements, lanes, area


@dataclass
class _Edge:
    id: str
    road: SDRoad
    line: LineString
    start: tuple[int, int]  # node keys (mm grid)
    end: tuple[int, int]
    n_fwd: int
    n_bwd: int
    width: float
    single_track: bool
    buffer: Polygon | None = None


CONTAIN_TOL_M = 0.01  # a connector may graze its junction area's outline by this much (float slack)
_KEY_SCALE = 1000.0  # node keys on a 1 mm grid: coincident OSM nodes project to identical coordinates


def _key(x: float, y: float) -> tuple[int, int]:
    return round(x * _KEY_SCALE), round(y * _KEY_SCALE)


def _clip_roads(roads: list[SDRoad], cfg: OSMWorldConfig) -> list[SDRoad]:
    """Roads cut to the configured box; a road leaving and re-entering it becomes several parts."""
    if cfg.bbox is not None:
        area = box(*cfg.bbox)
    elif cfg.extent_m is not None:
        h = cfg.extent_m / 2
        area = box(-h, -h, h, h)
    else:
        return roads
    out: list[SDRoad] = []
    for r in roads:
        if not r.geom.intersects(area):
            continue
        clipped = r.geom.intersection(area)
        parts = [g for g in getattr(clipped, "geoms", [clipped]) if g.geom_type == "LineString" and g.length > 0]
        for i, g in enumerate(parts):
            out.append(SDRoad(id=r.id if len(parts) == 1 else f"{r.id}#{i}", geom=g, lanes=r.lanes,
                              highway=r.highway, attrs=dict(r.attrs)))
    return out


def _lane_split(road: SDRoad) -> tuple[int, int, bool]:
    """(forward lanes, backward lanes, single_track) of a road; forward = along its point order."""
    n = road.lanes
    if road.attrs.get("oneway"):
        return n, 0, False
    if n == 1:
        return 1, 0, True
    try:
        f, b = int(road.attrs["lanes:forward"]), int(road.attrs["lanes:backward"])
        if f >= 1 and b >= 1 and f + b == n:
            return f, b, False
    except (KeyError, ValueError):
        pass
    f = (n + 1) // 2
    return f, n - f, False


def _split_edges(roads: list[SDRoad], cfg: OSMWorldConfig) -> tuple[list[_Edge], dict[tuple[int, int], int]]:
    """Ways cut at junction nodes (degree >= 3: a way end counts 1, a pass-through 2)."""
    degree: dict[tuple[int, int], int] = {}
    coords = [np.asarray(r.geom.coords) for r in roads]  # each (N, 2)
    for xy in coords:
        for i, (x, y) in enumerate(xy):
            k = _key(x, y)
            degree[k] = degree.get(k, 0) + (1 if i in (0, len(xy) - 1) else 2)
    edges: list[_Edge] = []
    for r, xy in zip(roads, coords):
        n_f, n_b, single = _lane_split(r)
        width = cfg.single_track_width_m if single else r.lanes * cfg.lane_width_m
        cuts = [0] + [i for i in range(1, len(xy) - 1) if degree[_key(*xy[i])] >= 3] + [len(xy) - 1]
        for s, (a, b) in enumerate(itertools.pairwise(cuts)):
            piece = xy[a:b + 1]
            line = LineString(piece)
            if line.length <= 0:
                continue
            edges.append(_Edge(id=f"{r.id.removeprefix('osm:')}s{s}", road=r, line=line,
                               start=_key(*piece[0]), end=_key(*piece[-1]), n_fwd=n_f, n_bwd=n_b,
                               width=width, single_track=single))
    return edges, degree


def _offset(line: LineString, d: float) -> list[LineString]:
    """Parts of the curve at signed distance d (positive = left of the point order), same direction."""
    if abs(d) < 1e-9:
        return [line]
    g = shapely.offset_curve(line, d, join_style="round")
    return [p for p in getattr(g, "geoms", [g]) if p.geom_type == "LineString" and not p.is_empty]


def _pieces(g: Any, min_len: float) -> list[LineString]:
    parts = getattr(g, "geoms", [g])
    out = []
    for p in parts:
        if p.geom_type == "LineString" and p.length >= min_len and p.length > 0:
            out.append(p)
        elif p.geom_type == "MultiLineString":
            out.extend(q for q in p.geoms if q.length >= min_len and q.length > 0)
    return out


def _heading(line: LineString, at_end: bool) -> float:
    xy = np.asarray(line.coords)
    d = xy[-1] - xy[-2] if at_end else xy[1] - xy[0]
    return math.atan2(d[1], d[0])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def _bezier(p0: np.ndarray, t0: np.ndarray, p3: np.ndarray, t3: np.ndarray, d: float, n: int) -> LineString:
    """Cubic Bezier from p0 (leaving along t0) to p3 (arriving along t3), control arms of length d."""
    u = np.linspace(0.0, 1.0, n)[:, None]  # (n, 1)
    c1, c2 = p0 + d * t0, p3 - d * t3
    pts = (1 - u) ** 3 * p0 + 3 * (1 - u) ** 2 * u * c1 + 3 * (1 - u) * u ** 2 * c2 + u ** 3 * p3  # (n, 2)
    return LineString(pts)


def _rectangle(c: np.ndarray, along: np.ndarray, half_along: float, half_across: float) -> Polygon:
    """Rectangle centred at c with one axis along the unit vector `along`."""
    across = np.array([-along[1], along[0]])
    corners = [c + sa * half_along * along + sc * half_across * across
               for sa, sc in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
    return Polygon(corners)


def _tangent(line: LineString, s: float) -> np.ndarray:
    a = np.asarray(line.interpolate(max(s - 1.0, 0.0)).coords[0])
    b = np.asarray(line.interpolate(min(s + 1.0, line.length)).coords[0])
    t = b - a
    return t / (np.linalg.norm(t) or 1.0)


def _crossings(ext: OSMExtract, region: Region, edges: list[_Edge], cfg: OSMWorldConfig) -> list[MapElement]:
    """Crossing rectangles at highway=crossing nodes and where footway=crossing ways cut a road."""
    lines = [e.line for e in edges]
    tree = shapely.STRtree(lines)
    cands: list[tuple[str, int, np.ndarray]] = []  # (osm ref, edge index, point)
    if ext.crossing_nodes:
        ll = np.array([(lon, lat) for _, lon, lat in ext.crossing_nodes])  # (M, 2)
        x, y = region.from_wgs84(ll[:, 0], ll[:, 1])
        pts = shapely.points(np.stack([x, y], axis=1))
        idx_in, idx_edge = tree.query_nearest(pts, max_distance=cfg.crossing_snap_m)
        seen: set[int] = set()
        for i, j in zip(idx_in.tolist(), idx_edge.tolist()):
            if i not in seen:  # ties: the first nearest edge
                seen.add(i)
                cands.append((f"node{ext.crossing_nodes[i][0]}", j, np.array([x[i], y[i]])))
    for w in ext.crossing_ways:
        xy = project_line(region, w.lonlat)
        if len(xy) < 2:
            continue
        foot = LineString(xy)
        for j in tree.query(foot, predicate="intersects").tolist():
            hit = foot.intersection(lines[j])
            for p in getattr(hit, "geoms", [hit]):
                if p.geom_type == "Point":
                    cands.append((f"way{w.id}", j, np.array([p.x, p.y])))
    out: list[MapElement] = []
    kept: dict[int, list[np.ndarray]] = {}
    used_ids: set[str] = set()
    for ref, j, p in cands:
        e = edges[j]
        s = e.line.project(Point(p))
        c = np.asarray(e.line.interpolate(s).coords[0])
        if any(np.linalg.norm(c - q) < cfg.crossing_dedupe_m for q in kept.get(j, [])):
            continue
        kept.setdefault(j, []).append(c)
        poly = _rectangle(c, _tangent(e.line, s), cfg.crossing_width_m / 2, e.width / 2 + cfg.crossing_overhang_m)
        eid = f"osmw:xing:{ref}"
        k = 1
        while eid in used_ids:  # a crossing way cutting several roads
            eid, k = f"osmw:xing:{ref}:{k}", k + 1
        used_ids.add(eid)
        out.append(MapElement(id=eid, cls=PED_CROSSING, geom=poly,
                              attrs={"osm": ref, "sd_road": e.road.id, "edge": e.id, "mark_type": "ZEBRA"}))
    return out


def _split_line(xy: np.ndarray, n: int) -> list[np.ndarray]:
    """A polyline (N, 2) cut into n pieces of equal length; each piece (M, 2) keeps the vertices inside it."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)  # (N-1,)
    cum = np.concatenate([[0.0], np.cumsum(seg)])  # (N,)
    cuts = np.linspace(0.0, cum[-1], n + 1)
    cx, cy = np.interp(cuts, cum, xy[:, 0]), np.interp(cuts, cum, xy[:, 1])
    out = []
    for i in range(n):
        inner = (cum > cuts[i]) & (cum < cuts[i + 1])
        out.append(np.vstack([[cx[i], cy[i]], xy[inner], [cx[i + 1], cy[i + 1]]]))
    return out


def _boundaries(drivable: Polygon | MultiPolygon, cfg: OSMWorldConfig) -> list[MapElement]:
    """The drivable area's rings (outer and holes), cut into pieces of at most boundary_piece_m."""
    out: list[MapElement] = []
    ring_no = 0
    for poly in getattr(drivable, "geoms", [drivable]):
        rings = [("exterior", poly.exterior)] + [("interior", r) for r in poly.interiors]
        for kind, ring in rings:
            xy = np.asarray(ring.coords)[:, :2]  # (N, 2), closed
            n = max(1, math.ceil(ring.length / cfg.boundary_piece_m))
            for i, piece in enumerate(_split_line(xy, n)):
                line = LineString(piece)
                if line.length >= cfg.min_piece_m:
                    out.append(MapElement(id=f"osmw:bnd:{ring_no}:{i}", cls=BOUNDARY, geom=line,
                                          attrs={"ring": kind, "mark_type": "ROAD_EDGE"}))
            ring_no += 1
    return out


def _drop_small_holes(geom: Polygon | MultiPolygon, min_area: float) -> Polygon | MultiPolygon:
    polys = [Polygon(p.exterior, [r for r in p.interiors if Polygon(r).area >= min_area])
             for p in getattr(geom, "geoms", [geom])]
    return polys[0] if len(polys) == 1 else MultiPolygon(polys)


def osm_source(spec: str) -> str | Path:
    """``osm:NAME`` of a shipped extract -> itself; ``osm:PATH`` -> the extract file, a relative PATH also looked
    up under the shared data (``osm:osm/krems.osm.gz``). ValueError naming the spec when there is no such file."""
    from changedet.paths import shared_data_dir
    from mapstore.importers.osm import SHIPPED_EXTRACTS

    name = spec.removeprefix("osm:")
    if name.strip().lower() in SHIPPED_EXTRACTS:
        return spec
    src = Path(name)
    if not src.is_absolute() and not src.exists():
        src = shared_data_dir() / name
    if not src.is_file():
        raise ValueError(f"{spec}: no such OSM extract (nor under {shared_data_dir()})")
    return src


def build_osm_world(source: str | Path, region_name: str = "osm",
                    cfg: OSMWorldConfig | None = None) -> tuple[Region, OSMWorld]:
    """Generate the HD world of an OSM source (``osm:helsinki``, a .pbf / .osm path); see module docstring.

    Raises FileNotFoundError / ImportFormatError (from the importer) for a missing or corrupt file,
    ValueError when the configured box holds no road. ``cfg`` None: ``OSMWorldConfig()``.
    """
    cfg = cfg or OSMWorldConfig()
    ext = load_osm(source)
    region = region_for(ext, region_name)
    roads = _clip_roads(sd_roads_from(ext, region), cfg)
    if not roads:
        raise ValueError(f"{ext.path}: no drivable road inside the configured box "
                         f"(bbox={cfg.bbox}, extent_m={cfg.extent_m})")
    edges, degree = _split_edges(roads, cfg)
    for e in edges:
        e.buffer = e.line.buffer(e.width / 2, cap_style="round", join_style="round")

    # Junctions: nodes where three or more way ends / pass-throughs meet.
    incident: dict[tuple[int, int], list[int]] = {}
    for i, e in enumerate(edges):
        incident.setdefault(e.start, []).append(i)
        incident.setdefault(e.end, []).append(i)
    junction_disk: dict[tuple[int, int], Polygon] = {}
    junction_patch: dict[tuple[int, int], Polygon] = {}
    junctions: list[tuple[float, float, float]] = []
    for k, idx in incident.items():
        if degree.get(k, 0) < 3:
            continue
        c = Point(k[0] / _KEY_SCALE, k[1] / _KEY_SCALE)
        r = max(edges[i].width / 2 for i in idx) + cfg.junction_margin_m
        disk = c.buffer(r)
        arms = shapely.union_all([edges[i].buffer for i in idx])
        junction_disk[k] = disk
        junction_patch[k] = arms.intersection(disk).convex_hull
        junctions.append((c.x, c.y, r))
    drivable = shapely.union_all([e.buffer for e in edges] + list(junction_patch.values()))
    drivable = _drop_small_holes(drivable, cfg.min_hole_area_m2)

    elements: list[MapElement] = []
    # Dividers at the inner lane edges, clipped out of every junction disk and kept on their own road.
    disks = list(junction_disk.values())
    disk_tree = shapely.STRtree(disks)
    for e in edges:
        n = e.n_fwd + e.n_bwd
        if e.single_track or n < 2:
            continue
        cut = shapely.union_all([disks[i] for i in disk_tree.query(e.buffer, predicate="intersects")])
        for j in range(1, n):
            d = -e.width / 2 + j * (e.width / n)
            direction_edge = e.n_bwd > 0 and j == e.n_fwd
            mark = cfg.direction_mark if direction_edge else cfg.lane_mark
            for part in _offset(e.line, d):
                g = part.intersection(e.buffer)
                if not cut.is_empty:
                    g = g.difference(cut)
                for p_i, piece in enumerate(_pieces(g, cfg.min_piece_m)):
                    elements.append(MapElement(
                        id=f"osmw:div:{e.id}:{j}" + (f":{p_i}" if p_i else ""), cls=DIVIDER, geom=piece,
                        attrs={**mark_attrs(mark), "sd_road": e.road.id, "edge": e.id, "lane_edge": j,
                               "direction_divider": direction_edge}))
    # Dividers from one offset may share an id when offset_curve split; make ids unique.
    seen: dict[str, int] = {}
    for el in elements:
        if el.id in seen:
            seen[el.id] += 1
            el.id = f"{el.id}#{seen[el.id]}"
        else:
            seen[el.id] = 0
    elements.extend(_crossings(ext, region, edges, cfg))
    elements.extend(_boundaries(drivable, cfg))

    lanes = _lane_graph(edges, degree, junction_disk, junction_patch, cfg)
    stats = {"roads": len(roads), "edges": len(edges), "junctions": len(junctions), "lanes": len(lanes),
             "dividers": sum(el.cls == DIVIDER for el in elements),
             "ped_crossings": sum(el.cls == PED_CROSSING for el in elements),
             "boundaries": sum(el.cls == BOUNDARY for el in elements),
             "drivable_area_m2": float(drivable.area)}
    return region, OSMWorld(elements=elements, lanes=lanes, name=f"osm:{ext.path.name}", sd_roads=roads,
                            drivable=drivable, junctions=junctions, stats=stats)


@dataclass
class _LaneEnd:
    lane: Lane
    edge: int
    rank: int  # 0 = rightmost in its driving direction
    group: tuple[int, str]  # (edge index, "fwd" | "bwd"): lanes of one road direction


def _lane_graph(edges: list[_Edge], degree: dict[tuple[int, int], int],
                junction_disk: dict[tuple[int, int], Polygon], junction_patch: dict[tuple[int, int], Polygon],
                cfg: OSMWorldConfig) -> list[Lane]:
    """Lane centrelines per edge (trimmed at junction disks), successors, and junction connectors."""
    lanes: list[Lane] = []
    arriving: dict[tuple[int, int], list[_LaneEnd]] = {}
    leaving: dict[tuple[int, int], list[_LaneEnd]] = {}
    for ei, e in enumerate(edges):
        n = 1 if e.single_track else e.n_fwd + e.n_bwd
        w = e.width / n
        for k in range(n):
            fwd = k < e.n_fwd
            parts = _offset(e.line, -e.width / 2 + (k + 0.5) * w)
            if not parts:
                continue
            line = max(parts, key=lambda p: p.length)
            if not fwd:
                line = line.reverse()
            first, last = (e.start, e.end) if fwd else (e.end, e.start)
            line = _trim(line, junction_disk.get(first), junction_disk.get(last))
            rank = k if fwd else n - 1 - k
            group = (ei, "fwd" if fwd else "bwd")
            attrs = {"sd_road": e.road.id, "edge": e.id, "index": k, "direction": group[1],
                     "highway": e.road.highway, "connector": False}
            lane = Lane(id=f"osmw:lane:{e.id}:{k}", centerline=line, width=w, attrs=attrs)
            lanes.append(lane)
            arriving.setdefault(last, []).append(_LaneEnd(lane, ei, rank, group))
            leaving.setdefault(first, []).append(_LaneEnd(lane, ei, rank, group))
            if e.single_track:  # one physical lane driven both ways: a reversed twin for the other direction
                twin = Lane(id=f"osmw:lane:{e.id}:{k}r", centerline=line.reverse(), width=w,
                            attrs={**attrs, "direction": "bwd", "twin_of": lane.id})
                lanes.append(twin)
                arriving.setdefault(first, []).append(_LaneEnd(twin, ei, rank, (ei, "bwd")))
                leaving.setdefault(last, []).append(_LaneEnd(twin, ei, rank, (ei, "bwd")))

    connectors: list[Lane] = []
    for node, ins in arriving.items():
        outs = leaving.get(node, [])
        node_edges = sorted({t.edge for t in ins} | {t.edge for t in outs})
        area: Polygon | None = None  # where this node's connectors may run: its patch and its arms
        dead_end = degree.get(node, 0) == 1
        groups_in: dict[tuple[int, str], list[_LaneEnd]] = {}
        for a in ins:
            groups_in.setdefault(a.group, []).append(a)
        groups_out: dict[tuple[int, str], list[_LaneEnd]] = {}
        for b in outs:
            groups_out.setdefault(b.group, []).append(b)
        for gi, la in groups_in.items():
            la.sort(key=lambda t: t.rank)
            for go, lb in groups_out.items():
                lb.sort(key=lambda t: t.rank)
                if go[0] == gi[0] and not dead_end:
                    continue  # no U-turn onto the same road except at a dead end
                turn = math.degrees(_wrap(_heading(lb[0].lane.centerline, False) - _heading(la[0].lane.centerline, True)))
                if abs(turn) > cfg.max_turn_deg and not dead_end:
                    continue
                for a, b in _pair_lanes(la, lb, turn, cfg):
                    gap = Point(a.lane.centerline.coords[-1]).distance(Point(b.lane.centerline.coords[0]))
                    if node in junction_disk or gap > cfg.connector_min_gap_m:
                        if area is None:
                            parts = [edges[i].buffer for i in node_edges] + [junction_patch.get(node, Polygon())]
                            area = shapely.union_all(parts).buffer(CONTAIN_TOL_M)
                        conn = _connector(a.lane, b.lane, area, cfg)
                        a.lane.successors.append(conn.id)
                        conn.successors.append(b.lane.id)
                        connectors.append(conn)
                    else:
                        a.lane.successors.append(b.lane.id)
    return lanes + connectors


def _pair_lanes(la: list[_LaneEnd], lb: list[_LaneEnd], turn: float,
                cfg: OSMWorldConfig) -> list[tuple[_LaneEnd, _LaneEnd]]:
    """Which arriving lane feeds which leaving lane (ranks from the right, right-hand traffic)."""
    if abs(turn) <= cfg.straight_deg:
        pairs = [(la[min(i, len(la) - 1)], lb[i]) for i in range(len(lb))]  # extra leaving lanes fed by the leftmost
        pairs += [(la[i], lb[-1]) for i in range(len(lb), len(la))]  # merging lanes join the leftmost
        return pairs
    if turn < 0:  # right turn: rightmost to rightmost
        return [(la[0], lb[0])]
    return [(la[-1], lb[-1])]  # left turn: leftmost to leftmost


def _trim(line: LineString, disk_start: Polygon | None, disk_end: Polygon | None) -> LineString:
    """The lane without its parts inside the junction disks at its ends (the middle third if none is left)."""
    g = line
    for d in (disk_start, disk_end):
        if d is not None:
            g = g.difference(d)
    parts = _pieces(g, 0.0)
    if not parts:
        return substring(line, line.length / 3, 2 * line.length / 3)
    # Keep the piece nearest the middle of the lane (difference may leave bits beyond a disk).
    mid = line.interpolate(0.5, normalized=True)
    best = min(parts, key=lambda p: p.distance(mid))
    s0, s1 = line.project(Point(best.coords[0])), line.project(Point(best.coords[-1]))
    return best if s0 <= s1 else best.reverse()


def _connector(a: Lane, b: Lane, area: Polygon, cfg: OSMWorldConfig) -> Lane:
    """A Bezier lane from a's end to b's start inside `area` (control arms halved until it fits)."""
    p0, p3 = np.asarray(a.centerline.coords[-1]), np.asarray(b.centerline.coords[0])
    h0, h3 = _heading(a.centerline, True), _heading(b.centerline, False)
    t0, t3 = np.array([math.cos(h0), math.sin(h0)]), np.array([math.cos(h3), math.sin(h3)])
    d = float(np.linalg.norm(p3 - p0)) / 2
    line = _bezier(p0, t0, p3, t3, d, cfg.connector_points)
    for _ in range(cfg.connector_fit_tries):
        if area.contains(line):
            break
        d /= 2
        line = _bezier(p0, t0, p3, t3, d, cfg.connector_points)
    if line.length <= 0:  # arriving end and leaving start coincide
        line = LineString([p0, p0 + 0.01 * t0])
    return Lane(id=f"osmw:conn:{a.id.removeprefix('osmw:lane:')}>{b.id.removeprefix('osmw:lane:')}",
                centerline=line, width=a.width, attrs={"connector": True, "from": a.id, "to": b.id,
                                                "highway": a.attrs.get("highway", "")})


__all__ = ["OSMWorld", "OSMWorldConfig", "build_osm_world"]
