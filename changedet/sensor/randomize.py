"""Domain randomisation of the synthetic sensor: one `SensorConfig` drawn per training frame.

A network trained on one sensor setting learns that setting (issue 28: dense, nearly empty above the
ground, one intensity scale, paint always there) and fails on a real lidar. Each training frame draws
its own: raw intensity scale (removed again by the shared normalisation, so the network learns the
normalised picture), paint contrast and whether the paint shows at all, clutter density, sweeps per frame,
ring radii, ground-height error, whether the kerb shows as a height step and whether the ground beyond the
boundary differs from the road at all. The ranges bracket what the shared real sweeps show (AV2 PIT: one sweep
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
    # of the frames without a kerb step, those whose ground beyond the boundary reads as the road (parking,
    # driveways, a sidewalk of asphalt: on the choice log the ground runs on past most map boundaries): then
    # nothing on the ground marks the boundary (`kerb_seen` False, the label rule of `models.pace`)
    p_flush_ground: float = 0.5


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
    sweeps = int(rng.integers(rnd.sweeps[0], rnd.sweeps[1] + 1))
    ground_error = float(rng.uniform(*rnd.ground_error_std_m))
    no_kerb = rng.random() < rnd.p_no_kerb
    flush = no_kerb and rng.random() < rnd.p_flush_ground
    return dataclasses.replace(
        base, intensity_gain=gain, paint_visibility=vis,
        facade_prob=min(1.0, base.facade_prob * c), parked_per_100m=base.parked_per_100m * c,
        poles_per_100m=base.poles_per_100m * c, pedestrians_mean=base.pedestrians_mean * c,
        vehicles_mean=base.vehicles_mean * c,
        sweeps_per_frame=sweeps, ring_radii_m=tuple(round(float(r), 2) for r in kept),
        ground_error_std_m=ground_error, curb_height_m=0.0 if no_kerb else float(rng.uniform(*rnd.kerb_height_m)),
        sidewalk_intensity=base.asphalt_intensity if flush else base.sidewalk_intensity)


def paint_seen(cfg: SensorConfig) -> bool:
    """Does a frame rendered with `cfg` show paint at all (the label rule of `models.pace`)?"""
    return cfg.paint_visibility > 0


def kerb_seen(cfg: SensorConfig) -> bool:
    """Does the ground of a frame rendered with `cfg` mark the road boundary at all: a kerb step in the height
    channel, or a sidewalk that reads brighter than the road (the label rule of `models.pace`)?"""
    return cfg.curb_height_m > 0 or cfg.sidewalk_intensity != cfg.asphalt_intensity


__all__ = ["SensorRandomization", "draw_sensor", "kerb_seen", "paint_seen"]
