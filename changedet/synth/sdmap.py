"""An SD (OpenStreetMap-like) road map derived from an HD map's lane graph, for maps without OSM.

PGMapNet's SD prior is the region's road centrelines. The OSM-generated worlds carry the OSM ways
they were built from (``OSMWorld.sd_roads``); the real HD-only maps (AV2, Lanelet2) and the
procedural junctions have only a lane graph, so an SD layer is derived from it here, the way a
mapper would draw OSM from above:

1. **Road lanes only.** Turn connectors are dropped: a lane whose heading changes by more than
   ``turn_deg`` and that is flagged as a junction lane (AV2 ``is_intersection``, procedural
   ``junction``, OSM-world ``connector``) or branches off / merges into another lane (its
   predecessor has several successors or its successor several predecessors: Lanelet2 has no
   junction flag). Straight lanes through junctions stay: OSM ways run through junctions.
2. **Merge the parallel lanes of one road.** Every lane centreline is sampled every ``sample_m``;
   at each sample the *cross-section* is the chain of parallel lane samples (direction within
   ``max_angle_deg``, either travel direction) beside it whose lateral gaps are at most
   ``max_gap_m`` (a lane width plus tolerance: a median wider than that splits a dual carriageway
   into two ways, as OSM maps it). The road centre there is the middle of the outermost lane
   centres. Every lane of a road gives (nearly) the same centre curve; lanes are walked longest
   first and only the stretches of their centre curve farther than ``dedupe_m`` from the curves
   already taken become road pieces; pieces whose ends meet are joined.
3. **Coarsen.** Douglas-Peucker with ``coarsen_m`` (OSM ways are drawn with few nodes).
4. **GPS-like error.** One offset for the whole map (a GPS bias: uniform direction, magnitude in
   [``gps_min_m``, ``gps_max_m``]) plus a small offset per road (uniform in a disc of radius
   ``road_jitter_m``), seeded. Each road records the total offset it got in ``attrs["offset_m"]``;
   its magnitude never exceeds ``SDMapConfig.max_offset_m``.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree
from shapely.geometry import LineString

from mapstore.elements import Lane, SDRoad


@dataclass(frozen=True)
class SDMapConfig:
    """How an SD map is derived from a lane graph (values: typical OSM / lane geometry, ours)."""

    sample_m: float = 2.0  # ours: lane sampling step (finer than any road feature an SD map keeps)
    max_angle_deg: float = 20.0  # ours: lanes within this direction of each other are parallel (lanegroups: 15 + curves)
    max_gap_m: float = 5.5  # ours: widest lateral step between neighbouring lane centres of one road (AV2 lanes ~5 m)
    max_half_width_m: float = 25.0  # ours: lanes farther than this aside are never one road (7 lanes each way)
    dedupe_m: float = 2.5  # ours: a centre curve within this of one already taken is the same road
    join_m: float = 1.5  # ours: road pieces whose end points are this close are joined
    turn_deg: float = 60.0  # ours: a junction / branching lane turning more than this is a turn connector
    coarsen_m: float = 2.0  # ours: Douglas-Peucker tolerance (OSM ways: a node every few to tens of metres)
    min_road_m: float = 6.0  # ours: shorter pieces are slivers of lane starts and ends, dropped
    gps_min_m: float = 1.0  # ours: consumer-GPS bias of an OSM trace, a few metres (OSM wiki: 2-5 m)
    gps_max_m: float = 3.0  # ours
    road_jitter_m: float = 0.5  # ours: per-way drawing error on top of the map-wide bias

    def __post_init__(self) -> None:
        if self.sample_m <= 0 or self.max_gap_m <= 0 or self.dedupe_m <= 0:
            raise ValueError("SDMapConfig: sample_m, max_gap_m and dedupe_m must be positive")
        if not 0 <= self.gps_min_m <= self.gps_max_m or self.road_jitter_m < 0:
            raise ValueError("SDMapConfig: need 0 <= gps_min_m <= gps_max_m and road_jitter_m >= 0")

    @property
    def max_offset_m(self) -> float:
        """The largest offset any derived road can have."""
        return self.gps_max_m + self.road_jitter_m


NO_OFFSET = SDMapConfig(gps_min_m=0.0, gps_max_m=0.0, road_jitter_m=0.0)  # the derivation without GPS error


def _heading_change_deg(line: LineString) -> float:
    c = np.asarray(line.coords)[:, :2]
    if len(c) < 2:
        return 0.0
    a, b = c[1] - c[0], c[-1] - c[-2]
    ang = math.atan2(a[0] * b[1] - a[1] * b[0], float(a @ b))
    return abs(math.degrees(ang))


def _is_flagged_junction(lane: Lane) -> bool:
    a = lane.attrs
    return bool(a.get("is_intersection") or a.get("junction") or a.get("connector"))


def road_lanes(lanes: Sequence[Lane], cfg: SDMapConfig = SDMapConfig()) -> list[Lane]:
    """The lanes that belong to roads: turn connectors (see module doc) dropped."""
    ids = {ln.id for ln in lanes}
    preds: dict[str, list[str]] = {ln.id: [] for ln in lanes}
    for ln in lanes:
        for s in ln.successors:
            if s in preds:
                preds[s].append(ln.id)
    succ = {ln.id: [s for s in ln.successors if s in ids] for ln in lanes}
    out = []
    for ln in lanes:
        if ln.centerline.length <= 0:
            continue
        if _heading_change_deg(ln.centerline) > cfg.turn_deg:
            branching = any(len(succ[p]) > 1 for p in preds[ln.id]) or any(len(preds[s]) > 1 for s in succ[ln.id])
            if _is_flagged_junction(ln) or branching:
                continue
        out.append(ln)
    return out


def _sample_lanes(lanes: Sequence[Lane], step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """-> points (S, 2), unit tangents (S, 2), lane index (S,) of samples every `step` metres."""
    pts, tan, owner = [], [], []
    for k, ln in enumerate(lanes):
        line = LineString(np.asarray(ln.centerline.coords)[:, :2])
        n = max(2, int(math.ceil(line.length / step)) + 1)
        d = np.linspace(0.0, line.length, n)
        p = np.asarray([line.interpolate(float(v)).coords[0] for v in d])  # (n, 2)
        t = np.gradient(p, axis=0)
        t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
        pts.append(p)
        tan.append(t)
        owner.append(np.full(n, k))
    return np.concatenate(pts), np.concatenate(tan), np.concatenate(owner)


def _road_centres(pts: np.ndarray, tan: np.ndarray, owner: np.ndarray, cfg: SDMapConfig) -> tuple[np.ndarray, np.ndarray]:
    """Per sample the road centre (S, 2) of its cross-section and the number of lanes in it (S,)."""
    tree = cKDTree(pts)
    cos_max = math.cos(math.radians(cfg.max_angle_deg))
    along_tol = 0.75 * cfg.sample_m  # a parallel lane has a sample within half a step along the road
    centres = pts.copy()
    counts = np.ones(len(pts), np.int64)
    for s, nb in enumerate(tree.query_ball_point(pts, cfg.max_half_width_m)):
        nb = np.asarray(nb)
        t = tan[s]
        n = np.array([-t[1], t[0]])  # left normal
        d = pts[nb] - pts[s]
        keep = (np.abs(tan[nb] @ t) >= cos_max) & (np.abs(d @ t) <= along_tol)
        nb, off = nb[keep], (d[keep] @ n)
        order = np.argsort(off)
        off, nb = off[order], nb[order]
        zero = int(np.searchsorted(off, 0.0))
        lo = hi = 0.0
        for v in off[zero:]:  # chain to the left (positive offsets)
            if v - hi > cfg.max_gap_m:
                break
            hi = max(hi, v)
        for v in off[:zero][::-1]:  # chain to the right (negative offsets)
            if lo - v > cfg.max_gap_m:
                break
            lo = min(lo, v)
        inside = (off >= lo - 1e-9) & (off <= hi + 1e-9)
        centres[s] = pts[s] + n * 0.5 * (lo + hi)
        counts[s] = len(np.unique(owner[nb[inside]])) if inside.any() else 1
    return centres, counts


def _pieces(centres: np.ndarray, counts: np.ndarray, owner: np.ndarray, lengths: np.ndarray,
            cfg: SDMapConfig) -> list[tuple[np.ndarray, int]]:
    """Road pieces (P, 2) with their lane count: each lane's centre curve minus what is already taken."""
    order = np.argsort(-lengths, kind="stable")  # longest lane first
    rank = np.empty(len(lengths), np.int64)
    rank[order] = np.arange(len(order))
    tree = cKDTree(centres)  # one tree: a point is taken when a lane earlier in the order lies within dedupe_m
    by_owner = np.argsort(owner, kind="stable")  # point indices grouped by lane, each group in curve order
    starts = np.searchsorted(owner[by_owner], np.arange(len(lengths) + 1))
    out = []
    for k in order:
        idx = by_owner[starts[k]:starts[k + 1]]
        c = centres[idx]
        near = tree.query_ball_point(c, cfg.dedupe_m)
        free = np.array([not np.any(rank[owner[np.asarray(nb, np.int64)]] < rank[k]) for nb in near], bool)
        j = 0
        while j < len(c):
            if not free[j]:
                j += 1
                continue
            a = j
            while j < len(c) and free[j]:
                j += 1
            lo, hi = max(0, a - 1), min(len(c), j + 1)  # include the neighbours on the taken curve: pieces connect
            if hi - lo >= 2:
                out.append((c[lo:hi], int(np.median(counts[idx[lo:hi]]))))
    return out


def _join(pieces: list[tuple[np.ndarray, int]], join_m: float) -> list[tuple[np.ndarray, int]]:
    """Join pieces end to end where an end of one meets an end of another (greedy, closest first)."""
    pieces = [(p.copy(), n) for p, n in pieces]
    merged = True
    while merged and len(pieces) > 1:
        merged = False
        ends = np.asarray([[p[0], p[-1]] for p, _ in pieces])  # (N, 2, 2)
        flat = ends.reshape(-1, 2)
        pairs = cKDTree(flat).query_pairs(join_m, output_type="ndarray")
        pairs = [(a, b) for a, b in pairs if a // 2 != b // 2]
        if not pairs:
            break
        a, b = min(pairs, key=lambda ab: float(np.linalg.norm(flat[ab[0]] - flat[ab[1]])))
        i, ei, j, ej = a // 2, a % 2, b // 2, b % 2
        pi, pj = pieces[i][0], pieces[j][0]
        pi = pi if ei == 1 else pi[::-1]  # i's joining end last
        pj = pj if ej == 0 else pj[::-1]  # j's joining end first
        joined = np.concatenate([pi[:-1], [0.5 * (pi[-1] + pj[0])], pj[1:]])
        n = max(pieces[i][1], pieces[j][1])
        pieces = [q for k, q in enumerate(pieces) if k not in (i, j)] + [(joined, n)]
        merged = True
    return pieces


def derive_sd_roads(lanes: Sequence[Lane], seed: int | Sequence[int], cfg: SDMapConfig = SDMapConfig(),
                    name: str = "hd") -> list[SDRoad]:
    """The SD road centrelines of an HD lane graph (region frame), coarsened and offset (module doc).

    lanes: the map's lane graph; seed: the GPS error's seed; name: used in the road ids
    (``sd:<name>:<k>``). Raises ValueError naming the map when it has no road lane.
    """
    keep = road_lanes(lanes, cfg)
    if not keep:
        raise ValueError(f"map {name!r}: no road lanes to derive an SD map from ({len(lanes)} lanes, all turn connectors)")
    pts, tan, owner = _sample_lanes(keep, cfg.sample_m)
    centres, counts = _road_centres(pts, tan, owner, cfg)
    lengths = np.asarray([ln.centerline.length for ln in keep])
    pieces = _join(_pieces(centres, counts, owner, lengths, cfg), cfg.join_m)
    rng = np.random.default_rng(seed)
    ang = rng.uniform(0.0, 2.0 * math.pi)
    mag = rng.uniform(cfg.gps_min_m, cfg.gps_max_m)
    bias = mag * np.array([math.cos(ang), math.sin(ang)])
    roads = []
    for p, n_lanes in sorted(pieces, key=lambda pn: (float(pn[0][0][0]), float(pn[0][0][1]))):  # stable ids
        line = LineString(p).simplify(cfg.coarsen_m, preserve_topology=False)
        if line.length < cfg.min_road_m:
            continue
        r, a = cfg.road_jitter_m * math.sqrt(rng.uniform()), rng.uniform(0.0, 2.0 * math.pi)
        off = bias + r * np.array([math.cos(a), math.sin(a)])
        coords = np.asarray(line.coords) + off
        roads.append(SDRoad(id=f"sd:{name}:{len(roads)}", geom=LineString(coords), lanes=int(n_lanes),
                            highway="derived", attrs={"source": "derived from the HD lane graph",
                                                      "offset_m": [float(off[0]), float(off[1])]}))
    if not roads:
        raise ValueError(f"map {name!r}: the lane graph gave no road longer than {cfg.min_road_m} m")
    return roads


def map_sd_roads(name: str, lanes: Sequence[Lane], seed: int, cfg: SDMapConfig = SDMapConfig()) -> list[SDRoad]:
    """`derive_sd_roads` of a named map with its GPS error seeded by (seed, the map's name), so the same map
    gets the same SD layer wherever it is derived (training sets, the night's region context, benchmarks)."""
    return derive_sd_roads(lanes, [seed, zlib.crc32(name.encode("utf-8"))], cfg, name=name)


__all__ = ["NO_OFFSET", "SDMapConfig", "derive_sd_roads", "map_sd_roads", "road_lanes"]
