"""Domain randomisation of the synthetic sensor: one `SensorConfig` drawn per training frame.

A network trained on one sensor setting learns that setting (issue 28: dense, nearly empty above the
ground, one intensity scale, paint always there) and fails on a real lidar. Each training frame draws
its own: raw intensity scale (removed again by the shared normalisation, so the network learns the
normalised picture), paint contrast and whether the paint shows at all, clutter density, sweeps per frame,
ring radii, ground-height error, and whether the kerb shows as a height step. The ranges bracket what the shared real sweeps show (AV2 PIT: one sweep
per frame in the shared logs, paint visible in adcf7d18 and not in 7fab2350).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from changedet.sensor.synthetic import SensorConfig


@dataclass(frozen=True)
class SensorRandomization:
    intensity_gain: tuple[float, float] = (0.3, 3.0)  # raw scale, log-uniform (other cities read several times PIT's)
    p_no_paint: float = 0.25  # frames whose lidar shows no paint at all (AV2 7fab2350: almost no line shows)
    paint_visibility: tuple[float, float] = (0.3, 1.0)  # paint contrast of the other frames
    clutter_scale: tuple[float, float] = (0.3, 1.6)  # scales facades, parked cars, poles, pedestrians, traffic
    sweeps: tuple[int, int] = (1, 5)  # sweeps accumulated per frame, uniform (the shared logs give 1-2; a full log 5)
    ring_scale: tuple[float, float] = (0.93, 1.07)  # all ring radii scaled: sensor height and pitch
    ring_drop: float = 0.15  # each ring missing with this probability (blocked beams, dark ground)
    ground_error_std_m: tuple[float, float] = (0.0, 0.08)
    # kerbs that do not show in the height channel: the real adapter measures height against the log's ground
    # surface raster, which follows the sidewalk, and parked cars hide the kerb face; on the choice log's
    # sweeps 1-4 % of the observed cells within 1.5 m of a map boundary are a 0.08-0.3 m step (synthetic: 14-21 %)
    p_no_kerb: float = 0.5
    kerb_height_m: tuple[float, float] = (0.08, 0.18)  # the other frames' kerb (US / EU 0.10-0.18 m)


def draw_sensor(rng: np.random.Generator, base: SensorConfig = SensorConfig(),
                rnd: SensorRandomization = SensorRandomization()) -> SensorConfig:
    """One frame's sensor: `base` with every randomised field drawn from `rnd`."""
    lo, hi = np.log(rnd.intensity_gain)
    gain = float(np.exp(rng.uniform(lo, hi)))
    vis = 0.0 if rng.random() < rnd.p_no_paint else float(rng.uniform(*rnd.paint_visibility))
    c = float(rng.uniform(*rnd.clutter_scale))
    radii = np.asarray(base.ring_radii_m) * rng.uniform(*rnd.ring_scale)
    kept = radii[rng.random(len(radii)) >= rnd.ring_drop]
    if len(kept) == 0:
        kept = radii[:1]
    return dataclasses.replace(
        base, intensity_gain=gain, paint_visibility=vis,
        facade_prob=min(1.0, base.facade_prob * c), parked_per_100m=base.parked_per_100m * c,
        poles_per_100m=base.poles_per_100m * c, pedestrians_mean=base.pedestrians_mean * c,
        vehicles_mean=base.vehicles_mean * c,
        sweeps_per_frame=int(rng.integers(rnd.sweeps[0], rnd.sweeps[1] + 1)),
        ring_radii_m=tuple(round(float(r), 2) for r in kept),
        ground_error_std_m=float(rng.uniform(*rnd.ground_error_std_m)),
        curb_height_m=0.0 if rng.random() < rnd.p_no_kerb else float(rng.uniform(*rnd.kerb_height_m)))


def paint_seen(cfg: SensorConfig) -> bool:
    """Does a frame rendered with `cfg` show paint at all (the label rule of `models.pace`)?"""
    return cfg.paint_visibility > 0


__all__ = ["SensorRandomization", "draw_sensor", "paint_seen"]
