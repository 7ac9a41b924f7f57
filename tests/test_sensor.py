"""Synthetic lidar BEV frames show the true map: paint on dividers, stripes, dashes, curbs, shadows."""

from __future__ import annotations

import math

import numpy as np
import pytest
import shapely

from changedet.sensor.synthetic import (
    CH_DENSITY,
    CH_HEIGHT,
    CH_INTENSITY,
    SensorConfig,
    box_corners,
    observed_mask,
    paint_layer,
    render_frame,
    road_only,
    shadow_ranges,
)
from models.bev import DEFAULT_GRID as G

LANE_W = 3.5
NO_VEHICLES = np.zeros((0, 5))


def _road(yaw: float = 0.2, curve: float = 0.004, n_lanes: int = 3, crossing: bool = False):
    """Ego vectors of a gently curved road rotated by yaw: (vectors, dashed flags, divider lines, boundary lines)."""
    s = np.linspace(-45, 45, 91)
    c, sn = math.cos(yaw), math.sin(yaw)
    vecs, dashed, divs, bnds = [], [], [], []
    for k in range(n_lanes + 1):
        off = (k - n_lanes / 2) * LANE_W
        x, y = s, off + curve * s ** 2
        pts = np.stack([c * x - sn * y, sn * x + c * y], axis=1)
        if k in (0, n_lanes):
            vecs.append((2, pts)), dashed.append(False), bnds.append(pts)
        else:
            vecs.append((0, pts)), dashed.append(k == 1), divs.append(pts)
    if crossing:
        half = n_lanes / 2 * LANE_W
        poly = np.array([[12, -half], [12, half], [16, half], [16, -half], [12, -half]], float)
        vecs.append((1, poly)), dashed.append(False)
    return vecs, dashed, divs, bnds


def _dist_map(lines) -> np.ndarray:
    """(H, W) distance (m) of every cell centre to the nearest of the lines."""
    ml = shapely.MultiLineString([shapely.LineString(p) for p in lines])
    return shapely.distance(shapely.points(G.cell_centres().reshape(-1, 2)), ml).reshape(G.shape)


def test_frame_format_and_observed_mask() -> None:
    vecs, dashed, _, _ = _road(crossing=True)
    f = render_frame(vecs, np.random.default_rng(0), dashed=dashed)
    assert f.shape == (3, 200, 100) and f.dtype == np.float32 and np.isfinite(f).all()
    obs = observed_mask(f)
    assert obs.dtype == bool and 0.3 < obs.mean() < 0.95
    assert (f[:, ~obs] == 0).all()  # nothing is reported where no point fell
    assert (f[CH_INTENSITY] >= 0).all() and (f[CH_INTENSITY] <= 1).all()
    f2 = render_frame(vecs, np.random.default_rng(0), dashed=dashed)
    np.testing.assert_array_equal(f, f2)  # reproducible from the rng


def test_bright_cells_concentrate_on_true_dividers() -> None:
    vecs, dashed, divs, _ = _road()
    near = _dist_map(divs) < 0.45  # within 1.5 cells of a painted line
    enrich = []
    for seed in range(6):
        f = render_frame(vecs, np.random.default_rng(seed), dashed=dashed)
        obs = observed_mask(f)
        vals = f[CH_INTENSITY][obs]
        top = obs & (f[CH_INTENSITY] >= np.quantile(vals, 0.98))
        enrich.append(near[top].mean() / near[obs].mean())
    assert np.median(enrich) > 5.0, enrich  # many times more than chance


def test_dashed_lines_are_dashed_and_fixed_in_the_world() -> None:
    cfg = SensorConfig(paint_wear_frac=0.0, paint_fade=(1.0, 1.0))
    vecs, dashed, divs, _ = _road(yaw=0.0, curve=0.0)
    pose = (500.0, 200.0, 0.0)
    paint = paint_layer(vecs, np.random.default_rng(0), cfg, pose=pose, dashed=dashed)
    d_dash, d_solid = _dist_map([divs[0]]) < 0.15, _dist_map([divs[1]]) < 0.15  # the one column each line is in
    frac = paint[d_dash].astype(bool).mean() / paint[d_solid].astype(bool).mean()
    want = cfg.dash_length_m / (cfg.dash_length_m + cfg.dash_gap_m)
    assert abs(frac - want) < 0.08, frac
    # drive 3 m forward: the world (and its dashes) stays put, so the ego picture moves back by 10 rows
    moved = [(c, p - np.array([3.0, 0.0])) for c, p in vecs]
    paint2 = paint_layer(moved, np.random.default_rng(1), cfg, pose=(503.0, 200.0, 0.0), dashed=dashed)
    np.testing.assert_array_equal(paint2[10:], paint[:-10])


def test_crosswalk_stripes() -> None:
    cfg = SensorConfig(paint_wear_frac=0.0, paint_fade=(1.0, 1.0))
    vecs, dashed, _, _ = _road(yaw=0.0, curve=0.0, crossing=True)
    paint = paint_layer(vecs, np.random.default_rng(0), cfg, pose=(0.0, 0.0, 0.0), dashed=dashed)
    (c0, r0), (c1, r1) = G.ego_to_pixel(np.array([[15.5, 4.8], [12.5, -4.8]])).astype(int)  # inside the crossing
    profile = (paint[r0:r1 + 1, c0:c1 + 1] > 0).mean(axis=0)  # across the road (along the walking direction)
    on = profile > 0.5
    want = cfg.stripe_width_m / (cfg.stripe_width_m + cfg.stripe_gap_m)
    assert abs(on.mean() - want) < 0.1, on.mean()  # bars and gaps
    assert 2 * 9.6 / 1.2 - 3 <= np.count_nonzero(np.diff(on.astype(int))) <= 2 * 9.6 / 1.2 + 3  # one bar per 1.2 m


def test_curbs_in_height_channel() -> None:
    vecs, dashed, _, bnds = _road()
    cfg = road_only()  # the road surface alone: no parked cars on the kerb band
    road_poly = shapely.Polygon(np.concatenate([bnds[0], bnds[1][::-1]]))
    cells = shapely.points(G.cell_centres().reshape(-1, 2))
    inside = shapely.contains(road_poly, cells).reshape(G.shape)
    d = _dist_map(bnds)
    outside_band = ~inside & (d > 0.4) & (d < cfg.curb_band_m - 0.4)
    inside_band = inside & (d > 0.4) & (d < 2.0)
    hs_out, hs_in = [], []
    for seed in range(3):
        f = render_frame(vecs, np.random.default_rng(seed), cfg, occluders=NO_VEHICLES, dashed=dashed)
        obs = observed_mask(f)
        hs_out.append(f[CH_HEIGHT][outside_band & obs])
        hs_in.append(f[CH_HEIGHT][inside_band & obs])
    h_out, h_in = np.median(np.concatenate(hs_out)), np.median(np.concatenate(hs_in))
    assert abs(h_out - cfg.curb_height_m) < 0.03 and abs(h_in) < 0.03, (h_out, h_in)


def test_vehicles_cast_shadows() -> None:
    vecs, dashed, _, _ = _road()
    cfg = road_only()
    car = np.array([[12.0, 0.0, 0.0, 4.5, 1.9]])  # 12 m ahead, in our lane
    f = render_frame(vecs, np.random.default_rng(0), cfg, occluders=car, dashed=dashed)
    obs = observed_mask(f)
    xy = G.cell_centres()
    rel = xy - np.array([cfg.sensor_x_m, 0.0])
    r, az = np.hypot(rel[..., 0], rel[..., 1]), np.arctan2(rel[..., 1], rel[..., 0])
    corners = box_corners(car)[0] - np.array([cfg.sensor_x_m, 0.0])
    half = np.max(np.abs(np.arctan2(corners[:, 1], corners[:, 0])))
    behind = (np.abs(az) < half * 0.8) & (r > 20.0)
    assert behind.sum() > 100 and not obs[behind].any()  # the whole shadow is unobserved
    beside = (np.abs(az - math.pi / 2) < 0.5) & (r > 9.0) & (r < 14.0)  # same range, not shadowed
    free = render_frame(vecs, np.random.default_rng(0), cfg, occluders=NO_VEHICLES, dashed=dashed)
    assert obs[beside].mean() > 0.3 and observed_mask(free)[behind].mean() > 0.3
    on_car = shapely.contains(shapely.Polygon(box_corners(car)[0]), shapely.points(xy.reshape(-1, 2))).reshape(G.shape)
    assert np.median(f[CH_HEIGHT][on_car & obs]) > 0.5  # the car itself is tall


def test_random_vehicles_hide_cells_and_density_falls_with_range() -> None:
    vecs, dashed, _, _ = _road()
    cfg = SensorConfig(vehicles_mean=8.0)
    xy = G.cell_centres()
    r = np.hypot(xy[..., 0] - cfg.sensor_x_m, xy[..., 1])
    lost, near_d, far_d = [], [], []
    for seed in range(4):
        with_cars = render_frame(vecs, np.random.default_rng(seed), cfg, dashed=dashed)
        free = render_frame(vecs, np.random.default_rng(seed), cfg, occluders=NO_VEHICLES, dashed=dashed)
        lost.append(observed_mask(free).mean() - observed_mask(with_cars).mean())
        near_d.append(free[CH_DENSITY][(r > 5) & (r < 12)].mean())
        far_d.append(free[CH_DENSITY][r > 25].mean())
    assert np.mean(lost) > 0.03  # shadows leave unobserved cells
    assert np.mean(near_d) > 1.5 * np.mean(far_d)


def test_shadow_ranges_matches_geometry() -> None:
    car = box_corners(np.array([[10.0, 0.0, 0.0, 4.0, 2.0]]))  # near face at x = 8, |y| <= 1
    rng_first = shadow_ranges(car, 720)
    ahead = 360  # bin of azimuth 0 (bins start at -pi)
    assert rng_first[ahead] == pytest.approx(8.0, abs=0.01)
    assert np.isinf(rng_first[0]) and np.isinf(rng_first[ahead + 90])
    n_hit = np.isfinite(rng_first).sum()
    assert abs(n_hit - 2 * math.degrees(math.atan(1 / 8)) * 2) <= 2  # 0.5 deg bins over +-7.1 deg


def test_bad_vectors_are_refused() -> None:
    with pytest.raises(ValueError, match="vector 0"):
        render_frame([(0, np.zeros((3, 3)))], np.random.default_rng(0))
    with pytest.raises(ValueError, match="dashed has 2 flags for 1 vectors"):
        render_frame([(0, np.zeros((3, 2)))], np.random.default_rng(0), dashed=[True, False])
