"""Drives: ego trajectories along a map's lane graph, and the real AV2 ego poses resampled.

A synthetic drive follows lane centrelines (driving direction = point order) from lane to lane
through the successor graph, at a speed drawn from the road type's range, and is sampled at
``rate_hz`` (2 Hz by default, issue 3). Where a map gives no successors, a lane is linked to
every lane whose start lies within ``link_gap_m`` of its end with a heading that differs by less
than ``link_heading_deg``. Each drive keeps its true poses (the sensor renders from them) and
the reported poses with localisation noise (what the log stores).

``plan_traversals`` makes many drives on different routes and "days" that each pass over a given
area, so that every changed street is seen several times. ``av2_poses`` reads the real ego poses
of an Argoverse 2 log (``city_SE3_egovehicle.feather``) and resamples them to the drive rate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import shapely
from shapely.geometry import LineString, Point
from shapely.geometry.base import BaseGeometry

from changedet.frames.logs import Poses
from changedet.sensor.channels import FRAME_RATE_HZ
from changedet.sensor.poses import NS_PER_S, interpolate_poses, read_av2_pose_table
from mapstore.elements import Lane

NS_PER_DAY = 86_400 * NS_PER_S


@dataclass
class DriveConfig:
    rate_hz: float = FRAME_RATE_HZ  # frames per second (issue 3: 2 Hz, the keyframe rate of nuScenes/AV2 map benchmarks)
    duration_s: float = 60.0  # length of one drive in time; a dead end in the lane graph ends it earlier
    max_length_m: float | None = None  # optional cap on driven distance
    # speed ranges (m/s) by road type (lane.attrs "road" or OSM "highway"); urban 8-14 m/s = 29-50 km/h
    speed_ranges: dict[str, tuple[float, float]] = field(default_factory=lambda: {
        "motorway": (22.0, 30.0), "trunk": (18.0, 26.0), "primary": (10.0, 16.0), "secondary": (9.0, 14.0),
        "tertiary": (8.0, 13.0), "urban": (8.0, 14.0), "residential": (5.0, 9.0), "service": (3.0, 6.0),
    })
    default_road: str = "urban"  # road type of lanes that carry none (AV2, Lanelet2)
    speed_wobble: float = 0.08  # relative slow speed variation (standard deviation) along a drive
    speed_wobble_corr_s: float = 8.0  # correlation time of that variation
    pose_noise_xy_m: float = 0.0  # sigma of reported-position error (GNSS/INS-grade: 0.1-0.3 m)
    pose_noise_yaw_rad: float = 0.0  # sigma of reported-heading error (0.002-0.01 rad typical)
    pose_noise_corr_s: float = 5.0  # localisation error is slowly varying: AR(1) correlation time
    link_gap_m: float = 3.0  # max end->start distance to infer a missing successor link
    link_heading_deg: float = 30.0  # max heading change for an inferred link
    heading_span_m: float = 1.0  # yaw is the chord direction over +-heading_span_m of arc length
    start_time_ns: int = 1_700_000_000 * NS_PER_S  # day 0 of a simulated fleet (2023-11-14 UTC)
    day_hours: tuple[float, float] = (7.0, 19.0)  # drives start between these hours of their day
    cover_tolerance_m: float = 2.0  # a planned traversal must pass within this of its target area
    approach_frac: tuple[float, float] = (0.1, 0.9)  # a traversal reaches its target this far into the drive
    cover_tries: int = 20  # attempts per traversal to find a route over its target area
    min_frames: int = 2  # a drive shorter than this is re-planned
    # a planned traversal should see its target: this many frames within target_view_m of it (evidence counts a
    # cell seen in >= 14 BEV samples, ~5 frames x 2.8: changedet.evidence EvidenceConfig.occupied_min_samples).
    # Near the edge of a cropped map a route can dead-end a frame or two past the target; of the cover_tries
    # routes the first that reaches this is taken, else the one with the most such frames
    min_target_frames: int = 5
    target_view_m: float = 15.0  # the sensor's half-width (models.bev BEVGrid.y_max)


@dataclass
class Drive:
    """One drive: true and reported poses at the drive rate, and the lanes it followed."""

    drive_id: str
    true_poses: Poses  # where the vehicle really was (the sensor renders from these)
    poses: Poses  # what the vehicle reported (true + localisation noise); stored in the log
    lane_ids: list[str]  # lane under the vehicle at each frame
    route: list[str]  # lane ids in driving order
    day: int = 0

    def __len__(self) -> int:
        return len(self.poses)


# ---------------------------------------------------------------- lane graph


def _heading(coords: np.ndarray, at_end: bool, span: float) -> float:
    """Heading (rad) of a polyline over its first/last ``span`` metres."""
    c = coords[::-1] if at_end else coords
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    k = min(int(np.searchsorted(s, span)), len(c) - 1)
    k = max(k, 1)
    d = c[k] - c[0]
    if at_end:
        d = -d
    return math.atan2(d[1], d[0])


def _angle_diff(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


class LaneGraph:
    """Successor/predecessor links between lanes (given ones, plus inferred ones where none are given)."""

    def __init__(self, lanes: Sequence[Lane], cfg: DriveConfig | None = None):
        cfg = cfg or DriveConfig()
        self.cfg = cfg
        self.lanes: dict[str, Lane] = {}
        for ln in lanes:
            if ln.centerline is None or ln.centerline.is_empty or ln.centerline.length <= 0:
                raise ValueError(f"lane {ln.id}: empty or zero-length centreline")
            self.lanes[ln.id] = ln
        if not self.lanes:
            raise ValueError("no lanes to drive on")
        self.ids = list(self.lanes)
        self.coords = {i: np.asarray(self.lanes[i].centerline.coords, dtype=np.float64)[:, :2] for i in self.ids}
        self.length = {i: float(self.lanes[i].centerline.length) for i in self.ids}
        self.succ: dict[str, list[str]] = {i: [s for s in self.lanes[i].successors if s in self.lanes and s != i]
                                           for i in self.ids}
        self._infer_links()
        self.pred: dict[str, list[str]] = {i: [] for i in self.ids}
        for i, ss in self.succ.items():
            for s in ss:
                self.pred[s].append(i)
        self._tree = shapely.STRtree([self.lanes[i].centerline for i in self.ids])

    def _infer_links(self) -> None:
        starts = np.array([self.coords[i][0] for i in self.ids])  # (L, 2)
        start_tree = shapely.STRtree(shapely.points(starts))
        span = self.cfg.heading_span_m * 2
        max_turn = math.radians(self.cfg.link_heading_deg)
        for i in self.ids:
            if self.succ[i]:
                continue
            end = self.coords[i][-1]
            h_end = _heading(self.coords[i], True, span)
            near = start_tree.query(Point(end).buffer(self.cfg.link_gap_m))
            cands = []
            for k in near:
                j = self.ids[int(k)]
                if j == i or np.linalg.norm(starts[k] - end) > self.cfg.link_gap_m:
                    continue
                if _angle_diff(h_end, _heading(self.coords[j], False, span)) <= max_turn:
                    cands.append(j)
            self.succ[i] = sorted(cands)

    def lanes_near(self, geom: BaseGeometry) -> list[str]:
        return [self.ids[int(k)] for k in self._tree.query(geom, predicate="intersects")]

    def nearest_lane(self, geom: BaseGeometry) -> str:
        return self.ids[int(self._tree.nearest(geom))]

    def walk(self, start: str, rng: np.random.Generator, length: float, forward: bool = True) -> list[str]:
        """Lane ids after (or, backwards, before) ``start`` until ``length`` metres or a dead end."""
        out: list[str] = []
        cur, got = start, 0.0
        nxt = self.succ if forward else self.pred
        while got < length:
            options = nxt[cur]
            if not options:
                break
            cur = options[int(rng.integers(len(options)))]
            out.append(cur)
            got += self.length[cur]
        return out


# ---------------------------------------------------------------- one drive along a route


def _route_polyline(graph: LaneGraph, route: list[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 2) points, (N,) arc length, (N,) index into route of the lane each point belongs to."""
    pts, owner = [], []
    for k, lid in enumerate(route):
        c = graph.coords[lid]
        if pts and np.linalg.norm(pts[-1][-1] - c[0]) < 1e-6:
            c = c[1:]
        pts.append(c)
        owner.append(np.full(len(c), k))
    p = np.concatenate(pts)
    o = np.concatenate(owner)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    keep = np.concatenate([[True], seg > 1e-9])  # drop repeated points
    p, o = p[keep], o[keep]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
    return p, s, o


def _road_speed(graph: LaneGraph, lane_id: str, u: float) -> float:
    cfg = graph.cfg
    attrs = graph.lanes[lane_id].attrs
    road = str(attrs.get("road") or attrs.get("highway") or cfg.default_road)
    lo, hi = cfg.speed_ranges.get(road, cfg.speed_ranges[cfg.default_road])
    return lo + u * (hi - lo)


def _ar1(rng: np.random.Generator, n: int, sigma: float, dt: float, corr_s: float) -> np.ndarray:
    """(n,) stationary AR(1) noise with standard deviation sigma and correlation time corr_s."""
    if sigma <= 0 or n == 0:
        return np.zeros(n)
    a = math.exp(-dt / corr_s) if corr_s > 0 else 0.0
    w = rng.normal(0.0, sigma * math.sqrt(1 - a * a), n)
    e = np.empty(n)
    e[0] = rng.normal(0.0, sigma)
    for k in range(1, n):
        e[k] = a * e[k - 1] + w[k]
    return e


def _drive_on_route(graph: LaneGraph, route: list[str], s0: float, rng: np.random.Generator, drive_id: str,
                    day: int) -> Drive:
    cfg = graph.cfg
    pts, s, owner = _route_polyline(graph, route)
    dt = 1.0 / cfg.rate_hz
    n_max = math.floor(cfg.duration_s * cfg.rate_hz) + 1
    u = float(rng.uniform())  # how briskly this driver drives within the speed range
    wobble = 1.0 + _ar1(rng, n_max, cfg.speed_wobble, dt, cfg.speed_wobble_corr_s)
    s_end = s[-1] if cfg.max_length_m is None else min(s[-1], s0 + cfg.max_length_m)
    pos = [s0]
    last = len(s) - 1
    while len(pos) < n_max:
        k = int(owner[min(np.searchsorted(s, pos[-1], side="right"), last)])  # a segment belongs to its end's lane
        nxt = pos[-1] + max(_road_speed(graph, route[k], u) * wobble[len(pos)], 0.0) * dt
        if nxt > s_end:
            break
        pos.append(nxt)
    sp = np.asarray(pos)  # (F,) arc length of each frame
    x, y = np.interp(sp, s, pts[:, 0]), np.interp(sp, s, pts[:, 1])
    h = cfg.heading_span_m
    sa, sb = np.clip(sp - h, 0, s[-1]), np.clip(sp + h, 0, s[-1])
    yaw = np.arctan2(np.interp(sb, s, pts[:, 1]) - np.interp(sa, s, pts[:, 1]),
                     np.interp(sb, s, pts[:, 0]) - np.interp(sa, s, pts[:, 0]))
    lane_idx = owner[np.clip(np.searchsorted(s, sp, side="right"), 0, last)]
    lo_h, hi_h = cfg.day_hours
    t0 = cfg.start_time_ns + day * NS_PER_DAY + int(rng.uniform(lo_h, hi_h) * 3600 * NS_PER_S)
    ts = t0 + np.round(np.arange(len(sp)) * dt * NS_PER_S).astype(np.int64)
    true = Poses(ts, x, y, yaw)
    n = len(sp)
    ex = _ar1(rng, n, cfg.pose_noise_xy_m, dt, cfg.pose_noise_corr_s)
    ey = _ar1(rng, n, cfg.pose_noise_xy_m, dt, cfg.pose_noise_corr_s)
    eyaw = _ar1(rng, n, cfg.pose_noise_yaw_rad, dt, cfg.pose_noise_corr_s)
    reported = Poses(ts, x + ex, y + ey, np.angle(np.exp(1j * (yaw + eyaw))))
    return Drive(drive_id=drive_id, true_poses=true, poses=reported,
                 lane_ids=[route[int(k)] for k in lane_idx], route=list(route), day=day)


# ---------------------------------------------------------------- planning many drives


def _cover_parts(cover: BaseGeometry, tol: float) -> list[BaseGeometry]:
    parts = list(getattr(cover, "geoms", [cover]))
    return [p if p.geom_type in ("Polygon",) else p.buffer(tol) for p in parts if not p.is_empty]


def plan_traversals(
    lanes: Sequence[Lane] | LaneGraph,
    rng: np.random.Generator,
    n: int,
    cover: BaseGeometry | None = None,
    cfg: DriveConfig | None = None,
    id_prefix: str = "drive",
) -> list[Drive]:
    """``n`` drives on random routes, each on its own day.

    cover: optional area(s) (region frame). Drive i then passes over part ``i % len(parts)`` of it
    (round robin over the parts of a multi-geometry), so that every part gets about n / parts
    traversals, on different routes (random branch choices, random approach distance).
    """
    graph = lanes if isinstance(lanes, LaneGraph) else LaneGraph(lanes, cfg)
    cfg = graph.cfg
    weights = np.array([graph.length[i] for i in graph.ids])
    weights = weights / weights.sum()
    horizon = cfg.duration_s * max(hi for _, hi in cfg.speed_ranges.values())  # metres a drive may need
    parts = _cover_parts(cover, cfg.cover_tolerance_m) if cover is not None else []
    drives: list[Drive] = []
    for i in range(n):
        drive_id = f"{id_prefix}-{i:04d}"
        if not parts:
            for _ in range(cfg.cover_tries):
                start = graph.ids[int(rng.choice(len(graph.ids), p=weights))]
                route = [start] + graph.walk(start, rng, horizon)
                d = _drive_on_route(graph, route, float(rng.uniform(0, graph.length[start])), rng, drive_id, i)
                if len(d) >= cfg.min_frames:
                    break
            drives.append(d)
            continue
        part = parts[i % len(parts)]
        target_zone = part.buffer(cfg.cover_tolerance_m)
        best: Drive | None = None
        best_seen = -1
        for _ in range(cfg.cover_tries):
            cands = graph.lanes_near(part) or [graph.nearest_lane(part)]
            lane = cands[int(rng.integers(len(cands)))]
            line: LineString = graph.lanes[lane].centerline
            hit = line.intersection(part)
            s_c = line.project(hit.centroid if not hit.is_empty else part.centroid)
            back = graph.walk(lane, rng, horizon, forward=False)[::-1]
            fwd = graph.walk(lane, rng, horizon)
            route = back + [lane] + fwd
            s_target = sum(graph.length[b] for b in back) + s_c
            # approach from a random distance: the target is reached somewhere inside the drive
            lo_v = _road_speed(graph, lane, 0.0)  # slowest speed on the target lane's road type
            lead = float(rng.uniform(*cfg.approach_frac)) * cfg.duration_s * lo_v
            d = _drive_on_route(graph, route, max(0.0, s_target - lead), rng, drive_id, i)
            pts = shapely.points(d.true_poses.xy())
            if len(d) < cfg.min_frames or not shapely.intersects(target_zone, pts).any():
                continue
            seen = int((shapely.distance(part, pts) <= cfg.target_view_m).sum())
            if seen > best_seen:
                best, best_seen = d, seen
            if seen >= cfg.min_target_frames:
                break
        if best is None:
            raise ValueError(f"could not plan a traversal over cover part {i % len(parts)} "
                             f"(bounds {tuple(round(b, 1) for b in part.bounds)}): no lane passes near it")
        drives.append(best)
    return drives


# ---------------------------------------------------------------- real AV2 poses


def pose_table_at(table: dict[str, np.ndarray], timestamps_ns: np.ndarray) -> Poses:
    """The poses of a `read_av2_pose_table` table at (F,) timestamps (`changedet.sensor.poses.interpolate_poses`)."""
    q = np.asarray(timestamps_ns, dtype=np.int64)
    return Poses(q, *interpolate_poses(table, q))


def av2_poses(log_dir: Path | str, rate_hz: float = 2.0) -> Poses:
    """The real ego poses of an AV2 log in its city frame, resampled to ``rate_hz`` (linear x, y, unwrapped yaw)."""
    c = read_av2_pose_table(log_dir)
    ts = c["timestamp_ns"].astype(np.int64)
    return pose_table_at(c, np.arange(ts[0], ts[-1] + 1, round(NS_PER_S / rate_hz), dtype=np.int64))
