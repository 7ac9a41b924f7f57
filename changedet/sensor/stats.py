"""Statistics of a BEV frame, the same for a real sweep and a synthetic render, per range band.

`frame_stats(frame, map_vectors)` measures what the network sees: how much of the grid has points, how
much of that is above the ground (walls, trees, cars, poles), the intensity of the ground, how much
brighter the painted lines of the map read than the asphalt around them, and how many points fall per
observed cell. `bench sensor-realism` prints them side by side for a real sweep and the synthetic frame
rendered at its pose from the same map.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely

from changedet.sensor.channels import CH_DENSITY, CH_HEIGHT, CH_INTENSITY, DENSITY_FULL_COUNT
from mapstore.elements import BOUNDARY
from models.bev import DEFAULT_GRID, BEVGrid


@dataclass(frozen=True)
class StatsConfig:
    bands_m: tuple[float, ...] = (0.0, 10.0, 20.0, 35.0)  # range bands from the ego origin (the window corner is 33.5 m)
    above_ground_m: float = 0.3  # a cell whose mean height is above this holds an object, not the ground
    paint_near_m: float = 0.2  # a ground cell this close to a painted line of the map (divider, crossing edge)
    asphalt_far_m: float = 1.0  # ... and one farther than this from every map line is asphalt
    quantiles: tuple[float, ...] = (0.1, 0.5, 0.9, 0.99)


STAT_KEYS = ("observed", "above_ground", "contrast", "points_per_cell") + tuple(f"int_q{int(q * 100)}"
                                                                                 for q in StatsConfig().quantiles)


def _distances(vectors: Sequence, grid: BEVGrid) -> tuple[np.ndarray, np.ndarray]:
    """(H, W) distance of every cell centre to the nearest painted line and to the nearest map line (m)."""
    xy = shapely.points(grid.cell_centres().reshape(-1, 2))
    lines = [np.asarray(v.pts if hasattr(v, "pts") else v[1], np.float64) for v in vectors]
    classes = [int(v.cls if hasattr(v, "cls") else v[0]) for v in vectors]
    painted = [p for c, p in zip(classes, lines) if c != BOUNDARY and len(p) >= 2]
    every = [p for p in lines if len(p) >= 2]
    inf = np.full(grid.shape, np.inf)
    dp = shapely.distance(xy, shapely.MultiLineString(painted)).reshape(grid.shape) if painted else inf
    da = shapely.distance(xy, shapely.MultiLineString(every)).reshape(grid.shape) if every else inf
    return dp, da


def frame_stats(frame: np.ndarray, vectors: Sequence, cfg: StatsConfig = StatsConfig(),
                grid: BEVGrid = DEFAULT_GRID) -> dict[str, dict[str, float]]:
    """(3, H, W) frame and the map's ego vectors (cls, pts) -> {band name: {stat: value}}, plus "all".

    observed: share of the band's cells with a point; above_ground: share of the observed cells above
    `above_ground_m`; int_qNN: quantiles of the ground cells' intensity; contrast: median intensity of the
    ground cells on painted map lines / median of the asphalt cells away from every line (1.0 = paint
    invisible); points_per_cell: mean points per observed cell (from the density channel)."""
    obs = frame[CH_DENSITY] > 0
    ground = obs & (np.abs(frame[CH_HEIGHT]) < cfg.above_ground_m)
    above = obs & (frame[CH_HEIGHT] >= cfg.above_ground_m)
    inten = frame[CH_INTENSITY]
    count = np.expm1(frame[CH_DENSITY] * np.log1p(DENSITY_FULL_COUNT))
    rng = np.hypot(*np.moveaxis(grid.cell_centres(), -1, 0))
    dp, da = _distances(vectors, grid)
    bands = list(zip(cfg.bands_m[:-1], cfg.bands_m[1:])) + [(0.0, np.inf)]
    out = {}
    for lo, hi in bands:
        m = (rng >= lo) & (rng < hi)
        name = "all" if np.isinf(hi) else f"{lo:g}-{hi:g} m"
        n_obs = int((obs & m).sum())
        g = inten[ground & m]
        paint = inten[ground & m & (dp <= cfg.paint_near_m)]
        asphalt = inten[ground & m & (da >= cfg.asphalt_far_m)]
        row = {"observed": float(n_obs / max(int(m.sum()), 1)),
               "above_ground": float((above & m).sum() / max(n_obs, 1)),
               "contrast": (float(np.median(paint) / max(np.median(asphalt), 1e-6))
                            if len(paint) and len(asphalt) else float("nan")),
               "points_per_cell": float(count[obs & m].mean()) if n_obs else 0.0}
        for q in cfg.quantiles:
            row[f"int_q{int(q * 100)}"] = float(np.quantile(g, q)) if len(g) else float("nan")
        out[name] = row
    return out


def ground_ring_radii(points: np.ndarray, laser: np.ndarray, hag: np.ndarray, sensor_xy: tuple[float, float],
                      ground_band_m: float = 0.2, min_points: int = 50) -> np.ndarray:
    """Where each beam of a spinning lidar meets the ground: the median horizontal range from the sensor of
    the ground returns (|height above ground| < ground_band_m) of every laser with >= min_points of them.

    points (N, >=2) ego x, y; laser (N,) laser number; hag (N,). Returns the radii (m), sorted: what
    `SensorConfig.ring_radii_m` models (measured on the choice log, 7fab2350; adcf7d18 agrees within ~8 %)."""
    r = np.hypot(points[:, 0] - sensor_xy[0], points[:, 1] - sensor_xy[1])
    ground = np.abs(hag) < ground_band_m
    out = [float(np.median(r[ground & (laser == k)])) for k in np.unique(laser)
           if int((ground & (laser == k)).sum()) >= min_points]
    return np.sort(np.asarray(out))


__all__ = ["STAT_KEYS", "StatsConfig", "frame_stats", "ground_ring_radii"]
