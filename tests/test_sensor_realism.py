"""The sensor stage (issue 28): one normalisation for real and synthetic frames, the world around the road,
domain randomisation, the no-paint label rule, and the real adapter's accumulation and bad input."""

from __future__ import annotations

import dataclasses
import shutil
import warnings

import numpy as np
import pytest
import torch
from pyarrow import feather
from test_sensor import _road

from changedet.sensor.av2 import AV2BEVConfig, av2_frame, frame_sweeps, read_sweep, sweep_timestamps
from changedet.sensor.channels import (
    CH_DENSITY,
    CH_HEIGHT,
    CH_INTENSITY,
    IntensityNorm,
    IntensityScaleWarning,
    normalise_intensity,
    observed_mask,
)
from changedet.sensor.poses import read_av2_pose_table
from changedet.sensor.randomize import SensorRandomization, draw_sensor, paint_seen
from changedet.sensor.stats import frame_stats
from changedet.sensor.synthetic import SensorConfig, kerb_objects, render_frame, road_only
from models.pace import ERRONEOUS, IGNORE, RELIABLE, paint_blind_labels, tolerant_pace_labels

LOG_7FAB = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"  # 2 sweeps 0.1 s apart


def test_the_renderer_is_normalised_whatever_its_raw_scale():
    vecs, dashed, _, _ = _road(crossing=True)
    a = render_frame(vecs, np.random.default_rng(3), road_only(), dashed=dashed)
    b = render_frame(vecs, np.random.default_rng(3), dataclasses.replace(road_only(), intensity_gain=4.0), dashed=dashed)
    ground = observed_mask(a) & (np.abs(a[CH_HEIGHT]) < 0.3)
    assert np.median(a[CH_INTENSITY][ground]) == pytest.approx(IntensityNorm().road_reference, rel=1e-3)
    np.testing.assert_allclose(a[CH_INTENSITY], b[CH_INTENSITY], atol=2e-3)  # a 4x brighter lidar reads the same


def test_normalisation_warns_on_a_scale_far_off_and_maps_the_road_to_one_level():
    f = np.zeros((3, 200, 100), np.float32)
    f[CH_DENSITY, :100] = 0.5
    f[CH_INTENSITY, :100] = 40.0  # a road reading 4000 raw / 100: not a scale any lidar here has
    with pytest.warns(IntensityScaleWarning, match="sweep.feather"):
        normalise_intensity(f, where="sweep.feather")
    assert f[CH_INTENSITY, :100].max() == pytest.approx(IntensityNorm().road_reference)
    g = np.zeros((3, 200, 100), np.float32)
    g[CH_DENSITY, :100], g[CH_INTENSITY, :100] = 0.5, 0.08
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        normalise_intensity(g)  # an ordinary scale: no warning


def test_the_world_around_the_road_stands_behind_the_kerb_and_shadows_the_ground():
    vecs, dashed, _, _ = _road(yaw=0.0, curve=0.0, n_lanes=2)  # boundaries at y = +-3.5 m
    bare = road_only()
    full = SensorConfig(facade_prob=1.0, vegetation_frac=0.0)
    yy = np.linspace(15 - 0.15, -15 + 0.15, 100)[None, :].repeat(200, 0)
    beyond = np.abs(yy) > 3.5 + bare.curb_band_m + full.facade_setback_m[1] + full.facade_depth_m + 0.5
    f_bare = render_frame(vecs, np.random.default_rng(0), bare, occluders=np.zeros((0, 5)), dashed=dashed)
    f_full = render_frame(vecs, np.random.default_rng(0), full, occluders=np.zeros((0, 5)), dashed=dashed)
    s_bare, s_full = frame_stats(f_bare, []), frame_stats(f_full, [])
    assert s_full["all"]["above_ground"] > s_bare["all"]["above_ground"] + 0.08  # walls, cars, poles
    # behind the facades the ground is dark: far fewer points than the bare road gives there
    assert observed_mask(f_full)[beyond].mean() < 0.3 * observed_mask(f_bare)[beyond].mean()
    kerb = kerb_objects([(c, p, d) for (c, p), d in zip(vecs, dashed)], np.random.default_rng(1),
                        SensorConfig(parked_per_100m=20.0), )
    cars = kerb.boxes[kerb.heights == SensorConfig().vehicle_height_m]
    assert len(cars) > 5 and np.all(np.abs(np.abs(cars[:, 1]) - 3.5) < 1.5)  # parked along the kerbs


def test_domain_randomisation_draws_a_sensor_per_frame_and_knows_when_paint_shows():
    rng = np.random.default_rng(0)
    draws = [draw_sensor(rng) for _ in range(200)]
    seen = np.array([paint_seen(c) for c in draws])
    rnd = SensorRandomization()
    assert abs((~seen).mean() - rnd.p_no_paint) < 0.08
    assert {c.sweeps_per_frame for c in draws} == set(range(rnd.sweeps[0], rnd.sweeps[1] + 1))
    gains = np.array([c.intensity_gain for c in draws])
    assert gains.min() >= rnd.intensity_gain[0] and gains.max() <= rnd.intensity_gain[1] and gains.std() > 0.3


def _raster(rows_by_cls: dict[int, list[int]]) -> torch.Tensor:
    r = torch.zeros(1, 3, 40, 40)
    for c, rows in rows_by_cls.items():
        for row in rows:
            r[0, c, row, 5:35] = 1.0
    return r


def test_a_frame_without_paint_does_not_teach_that_an_unpainted_line_is_wrong():
    gt, prior = _raster({0: [10], 2: [30]}), _raster({0: [20], 2: [30]})  # a divider moved 10 cells, a kerb kept
    lab = tolerant_pace_labels(gt, prior, 1, 1)
    blind = paint_blind_labels(lab, gt, prior, torch.tensor([False]), 2)
    seen = paint_blind_labels(lab, gt, prior, torch.tensor([True]), 2)
    assert torch.equal(seen, lab)  # paint shows elsewhere: the missing paint is the evidence
    assert int((lab[0, 20] == ERRONEOUS).sum()) > 0 and bool((blind[0, 20, 5:35] == IGNORE).all())
    assert bool((blind[0, 10, 5:35] == IGNORE).all())
    assert bool((blind[0, 30, 5:35] == RELIABLE).all())  # the kerb still reads


# ---------------------------------------------------------------- the real adapter


def test_frame_sweeps_take_the_sweeps_of_one_interval():
    ts = [0, 100_000_000, 200_000_000, 300_000_000, 400_000_000, 500_000_000, 600_000_000]
    assert frame_sweeps(ts, 500_000_000) == [100_000_000, 200_000_000, 300_000_000, 400_000_000, 500_000_000]
    assert frame_sweeps(ts, 0) == [0]
    assert frame_sweeps(ts, 600_000_000, AV2BEVConfig(sweeps_per_frame=2)) == [500_000_000, 600_000_000]


def test_two_real_sweeps_accumulate_motion_compensated(av2_dir):
    log = av2_dir / LOG_7FAB
    ts = sweep_timestamps(log)
    one = av2_frame(log, ts[1], AV2BEVConfig(sweeps_per_frame=1))
    two = av2_frame(log, ts[1])
    assert two.sweeps == 2 and observed_mask(two.frame).mean() > observed_mask(one.frame).mean() * 1.15
    # the earlier sweep's walls and cars land where the keyframe's are: tall cells overlap far beyond chance
    tall = lambda f: observed_mask(f.frame) & (f.frame[CH_HEIGHT] > 1.0)  # noqa: E731
    from changedet.sensor.av2 import points_to_bev
    n = len(read_sweep(log, ts[0]))
    moved = points_to_bev(two.points[:n], two.hag[:n])  # the earlier sweep, in the keyframe's ego frame
    t_prev, t_key = observed_mask(moved) & (moved[CH_HEIGHT] > 1.0), tall(one)
    assert (t_prev & t_key).sum() / max(t_prev.sum(), 1) > 0.5


def _copy(av2_dir, tmp_path):
    return shutil.copytree(av2_dir / LOG_7FAB, tmp_path / LOG_7FAB)


def test_unordered_pose_timestamps_are_refused_naming_the_file(av2_dir, tmp_path):
    log = _copy(av2_dir, tmp_path)
    t = feather.read_table(log / "city_SE3_egovehicle.feather")
    ts = t.column("timestamp_ns").to_numpy().copy()
    ts[10], ts[11] = ts[11], ts[10]
    feather.write_feather(t.set_column(t.column_names.index("timestamp_ns"), "timestamp_ns", [ts]),
                          log / "city_SE3_egovehicle.feather")
    with pytest.raises(ValueError, match=r"city_SE3_egovehicle.feather: timestamp_ns goes back in time at row 11"):
        read_av2_pose_table(log)


def test_nan_points_are_refused_naming_the_sweep(av2_dir, tmp_path):
    log = _copy(av2_dir, tmp_path)
    ts = sweep_timestamps(log)[0]
    path = log / "sensors" / "lidar" / f"{ts}.feather"
    t = feather.read_table(path)
    z = t.column("z").to_numpy().copy()
    z[5] = np.nan
    feather.write_feather(t.set_column(t.column_names.index("z"), "z", [z]), path)
    with pytest.raises(ValueError, match=rf"{ts}.feather: 1 of \d+ points have a non-finite"):
        read_sweep(log, ts)


def test_the_realism_bench_splits_the_erroneous_share_by_prior_class():
    """A network that calls every divider cell wrong and nothing else: dividers 100 %, boundaries 0 %, and
    the overall share between them; moving the prior moves the divider cells with it."""
    from changedet.bench.sensor_realism import RealismConfig, pace_class_shares
    from mapstore.window import EgoVector

    class DividerHater:  # PACE logits: erroneous where the prior raster has a divider, reliable elsewhere
        def __call__(self, batch):
            div = batch["prior_raster"][:, 0] > 0  # (B, H, W)
            logits = torch.zeros(div.shape[0], 3, *div.shape[1:])
            logits[:, ERRONEOUS] = torch.where(div, 5.0, -5.0)
            return {"pace_logits": logits}

    frame = np.zeros((3, 200, 100), np.float32)
    frame[2] = 1.0  # every cell observed
    vectors = [EgoVector(0, np.array([[-20.0, 2.0], [20.0, 2.0]]), "div"),
               EgoVector(2, np.array([[-20.0, -6.0], [20.0, -6.0]]), "bnd")]
    shares = pace_class_shares(DividerHater(), frame, vectors, RealismConfig(shifts_m=(0.0, 1.2)))
    for d in (0.0, 1.2):
        assert shares[d]["divider"] == pytest.approx(1.0)
        assert shares[d]["boundary"] == pytest.approx(0.0)
        assert 0.2 < shares[d]["all"] < 0.8
        assert np.isnan(shares[d]["ped_crossing"])  # no crossing in the prior: no cells to judge
