"""The network's BEV input: its channels and the one normalisation every source applies.

A frame is a (3, H, W) float32 raster on the BEV grid of ``models.bev`` (200 x 100 cells of 0.3 m):
  0  return intensity, normalised against the frame's own road (`normalise_intensity`);
  1  height above ground (metres);
  2  point density: log1p(points in cell) / log1p(DENSITY_FULL_COUNT).
A cell that received no point is 0 in every channel.

Why the intensity is normalised against the frame's road: real lidars differ in intensity scale by sensor,
calibration, weather and road surface (the two Pittsburgh logs read a ground median of 7 on the raw 0-255
scale; other cities and sensors several times more). Dividing by the median of the frame's own ground
cells and multiplying by `ROAD_REFERENCE` maps asphalt to one level whatever the scale, so the real
adapter and the synthetic renderer (which draws a random raw scale per frame) give the same numbers.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import numpy as np

NUM_CHANNELS = 3
CH_INTENSITY, CH_HEIGHT, CH_DENSITY = 0, 1, 2
DENSITY_FULL_COUNT = 30.0  # points per cell that map to 1.0 in the density channel (log1p scale)
SWEEP_RATE_HZ = 10.0  # AV2 lidars spin at 10 Hz
FRAME_RATE_HZ = 2.0  # the pipeline's frame rate (issue 3: 2 Hz keyframes, as nuScenes / AV2 map benchmarks)


@dataclass(frozen=True)
class IntensityNorm:
    """How `normalise_intensity` finds the road of a frame and what it maps it to."""

    road_reference: float = 0.065  # normalised asphalt level: the AV2 BEV of adcf7d18 at raw / 100 (median 0.068)
    ground_band_m: float = 0.3  # a cell with |height above ground| below this is a ground cell
    min_ground_cells: int = 200  # fewer ground cells than this (1 % of the grid): too few to trust a median
    # a road median outside this band (in raw / 100 units) is far from any lidar seen so far: warn
    expected_median: tuple[float, float] = (0.01, 0.6)


class IntensityScaleWarning(UserWarning):
    """The frame's road reads far outside the intensity scale the normalisation expects."""


def road_median(frame: np.ndarray, norm: IntensityNorm = IntensityNorm()) -> float | None:
    """(3, H, W) frame -> the median intensity of its observed ground cells, None when too few."""
    ground = (frame[CH_DENSITY] > 0) & (np.abs(frame[CH_HEIGHT]) < norm.ground_band_m)
    if int(ground.sum()) < norm.min_ground_cells:
        return None
    return float(np.median(frame[CH_INTENSITY][ground]))


def normalise_intensity(frame: np.ndarray, norm: IntensityNorm = IntensityNorm(), where: str = "frame") -> float:
    """Normalise the intensity channel of a (3, H, W) frame in place; returns the gain applied.

    frame's intensity holds cell-mean intensities on the AV2 scale (raw uint8 / 100; the renderer draws its
    own raw scale around it); afterwards the road's median is `norm.road_reference`, clipped to [0, 1].
    Warns (IntensityScaleWarning naming `where`) when the road median is outside `norm.expected_median`;
    with too few ground cells to take a median the frame is left on its scale (gain 1)."""
    inten = frame[CH_INTENSITY]
    med = road_median(frame, norm)
    gain = 1.0
    if med is not None and med > 0:
        lo, hi = norm.expected_median
        if not lo <= med <= hi:
            warnings.warn(f"{where}: road intensity median {med:.3g} (raw / 100) is outside the expected "
                          f"{lo:g}..{hi:g}; the frame is normalised to it all the same", IntensityScaleWarning,
                          stacklevel=2)
        gain = norm.road_reference / med
    inten *= np.float32(gain)
    np.clip(inten, 0.0, 1.0, out=inten)
    return float(gain)


def density_channel(count: np.ndarray) -> np.ndarray:
    """(H, W) points per cell -> the density channel."""
    return (np.log1p(count) / math.log1p(DENSITY_FULL_COUNT)).astype(np.float32)


def observed_mask(frame: np.ndarray) -> np.ndarray:
    """(3, H, W) frame -> (H, W) bool: cells that received at least one point (density > 0)."""
    return np.asarray(frame)[CH_DENSITY] > 0


__all__ = ["CH_DENSITY", "CH_HEIGHT", "CH_INTENSITY", "DENSITY_FULL_COUNT", "FRAME_RATE_HZ", "NUM_CHANNELS",
           "SWEEP_RATE_HZ", "IntensityNorm", "IntensityScaleWarning", "density_channel", "normalise_intensity",
           "observed_mask", "road_median"]
