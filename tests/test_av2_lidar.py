"""The AV2 lidar adapter keeps what the raw sweep shows: bright returns on painted lines, flat road.

Enrichment = (fraction of the brightest ground returns within 0.5 m of a painted divider of the true
map) / (fraction of all ground returns within 0.5 m). Measured on the raw points and on the BEV cells
of the same sweep (top 1% each), it must agree: |BEV - raw| <= 0.3 raw + 0.5. Measured values
(adcf7d18): raw 10.0, BEV 9.8; 7fab2350 has no visible paint: raw 0.0, BEV 0.0 on both sweeps.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely

from changedet.sensor.av2 import GroundRaster, av2_frame, sweep_timestamps
from changedet.synth.drives import read_av2_pose_table
from changedet.sensor.synthetic import CH_HEIGHT, CH_INTENSITY, observed_mask
from mapstore.importers.av2 import read_av2
from mapstore.window import WindowIndex
from models.bev import DEFAULT_GRID as G

NEAR_M = 0.5  # "on a divider": within 0.5 m of its line
TOP_FRAC = 0.01  # the brightest 1% of ground returns / cells
GROUND_BAND_M = 0.3  # |height above ground| below this: a ground return
REL_TOL, ABS_TOL = 0.3, 0.5


def _sweeps(av2_dir: Path) -> list[tuple[Path, int]]:
    out = [(log, ts) for log in sorted(av2_dir.iterdir()) if log.is_dir() for ts in sweep_timestamps(log)]
    if not out:
        pytest.skip(f"no lidar sweeps under {av2_dir}")
    return out


def _enrichment(bright: np.ndarray, near: np.ndarray) -> float:
    """bright, near: (N,) bool over ground returns -> P(near | bright) / P(near)."""
    return float(near[bright].mean() / max(near.mean(), 1e-9))


def test_adapter_keeps_the_raw_enrichment(av2_dir: Path) -> None:
    got = {}
    for log, ts in _sweeps(av2_dir):
        fr = av2_frame(log, ts)
        dividers = [e for e in read_av2(log).elements if e.cls == 0]
        ego = WindowIndex(dividers, x_max=G.x_max + 5, y_max=G.y_max + 5).query(*fr.pose)
        lines = shapely.MultiLineString([v.pts for v in ego])
        # raw: ground points inside the BEV window
        p = fr.points
        in_win = (np.abs(p[:, 0]) < G.x_max) & (np.abs(p[:, 1]) < G.y_max) & (np.abs(fr.hag) < GROUND_BAND_M)
        near_pts = shapely.distance(shapely.points(p[in_win, :2]), lines) < NEAR_M
        inten = p[in_win, 3]
        raw = _enrichment(inten >= np.quantile(inten, 1 - TOP_FRAC), near_pts)
        # BEV: observed ground cells
        f = fr.frame
        cells = observed_mask(f) & (np.abs(f[CH_HEIGHT]) < GROUND_BAND_M)
        near_cells = (shapely.distance(shapely.points(G.cell_centres().reshape(-1, 2)), lines) < NEAR_M).reshape(G.shape)
        ci = f[CH_INTENSITY][cells]
        bev = _enrichment(ci >= np.quantile(ci, 1 - TOP_FRAC), near_cells[cells])
        got[(log.name[:8], ts)] = (raw, bev)
        assert abs(bev - raw) <= REL_TOL * raw + ABS_TOL, (log.name, ts, raw, bev)
    painted = [v for (name, _), v in got.items() if name == "adcf7d18"]
    if painted:  # the log whose paint is visible: a strong effect that the adapter keeps
        assert all(raw > 5 and bev > 5 for raw, bev in painted), got


def test_frame_format_and_flat_road(av2_dir: Path) -> None:
    log, ts = _sweeps(av2_dir)[0]
    fr = av2_frame(log, ts)
    f = fr.frame
    assert f.shape == (3, G.rows, G.cols) and f.dtype == np.float32 and np.isfinite(f).all()
    obs = observed_mask(f)
    assert (f[:, ~obs] == 0).all() and 0.05 < obs.mean() < 0.9
    assert 0.0 <= f[CH_INTENSITY].min() and f[CH_INTENSITY].max() <= 1.0
    # the lane the car drives on is flat ground: cells within 1.5 m left/right, 5-20 m ahead
    xy = G.cell_centres()
    lane = obs & (np.abs(xy[..., 1]) < 1.5) & (xy[..., 0] > 5) & (xy[..., 0] < 20)
    assert lane.sum() > 20 and abs(np.median(f[CH_HEIGHT][lane])) < 0.1
    assert 0.03 < np.median(f[CH_INTENSITY][lane]) < 0.15  # asphalt: the synthetic sensor's asphalt level


def test_ground_raster_sits_under_the_car(av2_dir: Path) -> None:
    for log in sorted(p for p in av2_dir.iterdir() if p.is_dir()):
        g = GroundRaster.from_log(log)
        if g is None:
            continue
        c = read_av2_pose_table(log)
        xy = np.stack([c["tx_m"], c["ty_m"]], axis=1)[::50]
        gz = g.height_at(xy)
        ok = np.isfinite(gz)
        assert ok.mean() > 0.8, log.name
        # the ego origin (rear axle) is ~0.33 m above the road surface
        clearance = c["tz_m"][::50][ok] - gz[ok]
        assert 0.1 < np.median(clearance) < 0.6, (log.name, np.median(clearance))
