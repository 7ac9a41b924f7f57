"""Drives: trajectories stay on lanes, follow the lane graph, pass over requested areas; real AV2 poses."""

from __future__ import annotations

import itertools
import math
from pathlib import Path

import numpy as np
import pytest
import shapely
import shapely.ops
from shapely.geometry import LineString, Point, box

from changedet.synth.drives import DriveConfig, LaneGraph, av2_poses, plan_traversals, read_av2_pose_table
from mapstore.elements import Lane

LANE_W = 3.5


def _ring_lanes(with_successors: bool = True) -> list[Lane]:
    """Two-way ring road (200 m x 100 m, rounded corners r = 20 m) cut into lanes of ~30 m.

    Counter-clockwise lanes on the outer line carry successors (when asked); clockwise lanes on the inner
    line never do, so their links must be inferred.
    """
    rect = box(-100, -50, 100, 50).buffer(-20).buffer(20, quad_segs=16).exterior  # CCW ring, r = 20 m corners
    lanes: list[Lane] = []
    for name, ring, reverse in (("ccw", rect.offset_curve(-LANE_W / 2), False), ("cw", rect.offset_curve(LANE_W / 2), True)):
        line = LineString(ring.coords)
        if reverse:
            line = line.reverse()
        n = int(line.length // 30)
        cuts = np.linspace(0, line.length, n + 1)
        pieces = [shapely.ops.substring(line, a, b) for a, b in itertools.pairwise(cuts)]
        for k, p in enumerate(pieces):
            succ = [f"{name}{(k + 1) % n}"] if (with_successors and name == "ccw") else []
            lanes.append(Lane(id=f"{name}{k}", centerline=p, width=LANE_W, successors=succ))
    return lanes



def _lane_tangent_yaw(line: LineString, p: np.ndarray) -> float:
    s = line.project(Point(p))
    a, b = line.interpolate(max(s - 0.5, 0)), line.interpolate(min(s + 0.5, line.length))
    return math.atan2(b.y - a.y, b.x - a.x)


def _ang(a: float, b: float) -> float:
    return abs((a - b + math.pi) % (2 * math.pi) - math.pi)


def test_inferred_links_follow_heading() -> None:
    g = LaneGraph(_ring_lanes(), DriveConfig())
    n_cw = sum(1 for i in g.ids if i.startswith("cw"))
    for i in g.ids:
        assert len(g.succ[i]) == 1, (i, g.succ[i])
        if i.startswith("cw"):  # inferred: the next clockwise piece, never an opposite-direction lane
            k = int(i[2:])
            assert g.succ[i] == [f"cw{(k + 1) % n_cw}"]


def test_drives_stay_on_lanes() -> None:
    lanes = _ring_lanes()
    by_id = {ln.id: ln for ln in lanes}
    cfg = DriveConfig(duration_s=40.0)
    drives = plan_traversals(lanes, np.random.default_rng(1), 6, cfg=cfg)
    tree = shapely.STRtree([ln.centerline for ln in lanes])
    g = LaneGraph(lanes, cfg)
    for d in drives:
        p = d.true_poses
        assert len(p) >= 40  # 2 Hz x 40 s (a ring never dead-ends)
        np.testing.assert_array_equal(np.diff(p.timestamp_ns), 500_000_000)
        np.testing.assert_allclose(p.xy(), d.poses.xy())  # no pose noise by default
        dist = tree.query_nearest(shapely.points(p.xy()), return_distance=True)[1]
        assert dist.max() <= LANE_W / 2, dist.max()
        for k in range(len(p)):
            lane = by_id[d.lane_ids[k]]
            assert lane.centerline.distance(Point(p.xy()[k])) < 0.5
            assert _ang(p.yaw[k], _lane_tangent_yaw(lane.centerline, p.xy()[k])) < math.radians(8)
        for a, b in itertools.pairwise(d.route):  # routes follow the lane graph
            assert b in g.succ[a]
        speed = np.linalg.norm(np.diff(p.xy(), axis=0), axis=1) * cfg.rate_hz
        assert 6.0 < np.median(speed) < 16.0  # urban 8-14 m/s, slow speed wobble, chord on curves
    assert len({d.day for d in drives}) == len(drives)


def test_pose_noise_is_applied_to_reported_poses() -> None:
    cfg = DriveConfig(duration_s=60.0, pose_noise_xy_m=0.3, pose_noise_yaw_rad=0.01)
    drives = plan_traversals(_ring_lanes(), np.random.default_rng(2), 8, cfg=cfg)
    err = np.concatenate([d.poses.xy() - d.true_poses.xy() for d in drives])
    yaw_err = np.concatenate([np.angle(np.exp(1j * (d.poses.yaw - d.true_poses.yaw))) for d in drives])
    assert 0.15 < err.std() < 0.45
    assert 0.004 < yaw_err.std() < 0.02


def test_traversals_cover_each_part() -> None:
    lanes = _ring_lanes(with_successors=False)
    parts = shapely.MultiPolygon([box(-10, 45, 10, 55), box(95, -5, 105, 5)])  # top street, right street
    drives = plan_traversals(lanes, np.random.default_rng(3), 8, cover=parts, cfg=DriveConfig(duration_s=30.0))
    assert len(drives) == 8
    hits = np.zeros(2, int)
    for d in drives:
        pts = shapely.points(d.true_poses.xy())
        for j, part in enumerate(parts.geoms):
            hits[j] += bool(shapely.intersects(part.buffer(2.0), pts).any())
    assert (hits >= 4).all(), hits
    starts = {tuple(np.round(d.true_poses.xy()[0], 1)) for d in drives}
    assert len(starts) == 8  # different routes / approach distances
    both_dirs = {d.route[0][:2] for d in drives}
    assert both_dirs == {"cc", "cw"}  # both directions of the street are driven


def test_a_planned_traversal_sees_its_target_not_a_stub_that_dead_ends_on_it() -> None:
    # a long street over the target, and beside it a 10 m lane with no links (a cropped map's edge): a drive
    # on the stub touches the target in 2 frames (1 s) and ends; evidence needs ~5 frames over a cell
    long = Lane(id="long", centerline=LineString([(-300, 0), (300, 0)]), width=LANE_W)
    stub = Lane(id="stub", centerline=LineString([(-5, LANE_W), (5, LANE_W)]), width=LANE_W)
    target = box(-3, -2, 3, 5)
    cfg = DriveConfig(duration_s=30.0)
    drives = plan_traversals([long, stub], np.random.default_rng(4), 8, cover=target, cfg=cfg)
    near = [int((shapely.distance(target, shapely.points(d.true_poses.xy())) <= cfg.target_view_m).sum())
            for d in drives]
    assert min(near) >= cfg.min_target_frames, near
    assert {d.route[0] for d in drives} == {"long"}


def test_bad_lanes_are_refused() -> None:
    with pytest.raises(ValueError, match="no lanes"):
        LaneGraph([])
    with pytest.raises(ValueError, match="lane z: empty or zero-length"):
        LaneGraph([Lane(id="z", centerline=LineString([(0, 0), (0, 0)]))])
    with pytest.raises(ValueError, match="could not plan a traversal"):
        plan_traversals(_ring_lanes(), np.random.default_rng(0), 1, cover=box(1000, 1000, 1010, 1010),
                        cfg=DriveConfig(duration_s=10.0, cover_tries=3))


def test_av2_poses_resampled_to_2hz(av2_dir: Path) -> None:
    for log in sorted(p for p in av2_dir.iterdir() if (p / "city_SE3_egovehicle.feather").is_file()):
        raw = read_av2_pose_table(log)
        p = av2_poses(log, rate_hz=2.0)
        span_s = (raw["timestamp_ns"][-1] - raw["timestamp_ns"][0]) / 1e9
        assert len(p) == int(span_s * 2) + 1
        np.testing.assert_array_equal(np.diff(p.timestamp_ns), 500_000_000)
        assert np.isfinite(p.xy()).all() and np.isfinite(p.yaw).all()
        step = np.diff(p.xy(), axis=0)
        moving = np.linalg.norm(step, axis=1) > 1.0  # > 2 m/s: heading of motion is well defined
        if moving.any():
            motion_yaw = np.arctan2(step[moving, 1], step[moving, 0])
            mid_yaw = np.angle(np.exp(1j * p.yaw[:-1][moving]) + np.exp(1j * p.yaw[1:][moving]))
            err = np.abs(np.angle(np.exp(1j * (motion_yaw - mid_yaw))))
            assert np.median(err) < math.radians(5), (log.name, np.degrees(err))
