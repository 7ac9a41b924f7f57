"""Sensor: lidar-style BEV frames rendered from the TRUE map around a pose.

A frame is a (3, H, W) float32 raster on the BEV grid of ``models.bev`` (200 x 100 cells of 0.3 m):
  0  return intensity: mean point intensity of the cell, normalised like the AV2 adapter
     (raw uint8 / ``intensity_scale``): asphalt dark, painted dividers and crosswalk stripes bright,
     dashed dividers dashed, concrete sidewalks a little brighter than asphalt;
  1  height above ground (metres): curbs as a step on the outside of every road boundary, vehicles tall;
  2  point density: log1p(points in cell) / log1p(density_full_count), falling with range from the
     sensor, zero in the blind zone around the ego vehicle and in occlusion shadows behind vehicles.
A cell that received no point is 0 in every channel; ``observed_mask`` gives the cells that did.

What makes it hard (and how it stays learnable): points fall on the ground rings of a spinning lidar
(ring radii measured on a real AV2 sweep), a few sweeps accumulated while the car moves, so cells
between rings are empty and far cells sparse and noisy; random vehicles cast polar shadows; paint is
faded in ~10 m stretches and worn away in ~1 m patches; asphalt has a patchy texture and per-point noise; a few
cells hold spurious bright returns. The map still shows: paint is many times brighter than asphalt
(as in the AV2 sweeps, see ``changedet.sensor.av2``), curbs stand out in height.

When the pose (region frame) is given, paint fade and wear, dash phase and crosswalk stripe phase are fixed
in the world, so repeated traversals of a street see the same worn patches and dashes; without it
they are drawn per frame. Everything is vectorised numpy/OpenCV (no per-cell Python loops).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np

from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, MapElement
from models.bev import DEFAULT_GRID, BEVGrid

from changedet.sensor.channels import (  # noqa: F401  (observed_mask: re-exported for the renderer's callers)
    CH_DENSITY,
    CH_HEIGHT,
    CH_INTENSITY,
    DENSITY_FULL_COUNT,
    NUM_CHANNELS,
    IntensityNorm,
    normalise_intensity,
    observed_mask,
)
_HASH_MUL = (np.uint64(0x9E3779B97F4A7C15), np.uint64(0xC2B2AE3D27D4EB4F), np.uint64(0xFF51AFD7ED558CCD))


@dataclass(frozen=True)
class SensorConfig:
    # --- point density: ground rings of a spinning lidar, several sweeps accumulated per frame
    sensor_x_m: float = 1.35  # lidar position ahead of the ego origin (AV2 calibration: up/down lidar at x = 1.35 m)
    # ground-ring radii (m) of the beams that hit the ground: median ground range per laser_number in the
    # real AV2 sweep of log adcf7d18 (64 beams, two VLP-32C); rings past 30 m still reach the window corners
    ring_radii_m: tuple[float, ...] = (4.3, 7.0, 7.0, 9.9, 10.2, 12.5, 13.1, 13.8, 17.9, 21.3, 22.6, 24.2, 24.5,
                                       27.8, 29.8, 31.9, 32.6, 37.9, 40.2)
    points_per_ring: float = 1800.0  # points per beam per revolution (VLP-32C at 10 Hz: 0.2 deg azimuth step)
    sweeps_per_frame: int = 5  # sweeps accumulated into one 2 Hz frame (all 10 Hz sweeps between keyframes)
    sweep_step_m: tuple[float, float] = (0.4, 1.4)  # ego travel between sweeps: 4-14 m/s at 10 Hz
    ego_footprint_m: tuple[float, float, float] = (-1.0, 3.9, 1.0)  # x from, x to, half width: the car's own body
    density_full_count: float = DENSITY_FULL_COUNT  # count that maps to 1.0 in the density channel (log1p scale)
    vehicle_density_gain: float = 3.0  # vertical vehicle faces collect several beams: more points than a ring cell
    # --- intensity, normalised as raw AV2 uint8 / intensity_scale (changedet.sensor.av2)
    asphalt_intensity: float = 0.065  # AV2 BEV of adcf7d18 (av2_lidar adapter): ground cells median 0.068
    asphalt_texture_std: float = 0.025  # patchy asphalt (repairs, wet spots), low-frequency
    asphalt_texture_cell_m: float = 3.0  # size of those patches
    point_intensity_std: float = 0.09  # per-point spread (cell std / sqrt(n)); AV2 ground cells p10-p90 0.035-0.14
    paint_intensity: float = 0.7  # AV2 BEV of adcf7d18: the top 1% of ground cells (on paint) are >= 0.56
    paint_fade: tuple[float, float] = (0.35, 1.0)  # paint age: fraction of full brightness, uniform in this range
    paint_fade_cell_m: float = 10.0  # paint is renewed by stretches: the fade is constant over ~10 m patches
    paint_wear_frac: float = 0.25  # fraction of paint patches worn away (gaps in lines)
    paint_wear_cell_m: float = 1.2  # size of a worn patch
    paint_width_px: int = 1  # painted lines are 0.10-0.20 m wide: one 0.3 m cell
    dash_length_m: float = 3.0  # dashed lane lines: 3 m dash, 6 m gap (European urban; US 10 ft / 30 ft)
    dash_gap_m: float = 6.0
    stripe_width_m: float = 0.5  # zebra bars 0.5 m wide, 0.5-0.8 m apart (Vienna Convention practice)
    stripe_gap_m: float = 0.7
    sidewalk_intensity: float = 0.13  # concrete returns brighter than asphalt
    vehicle_intensity: float = 0.3  # car paint, plates, lights
    speckle_prob: float = 0.003  # cells with a spurious bright return (reflectors, debris, glass)
    speckle_intensity: float = 0.7
    # --- height above ground (metres)
    curb_height_m: float = 0.15  # standard curb (US/EU 0.10-0.18 m)
    curb_band_m: float = 2.0  # raised sidewalk band behind the curb
    vehicle_height_m: float = 1.0  # mean height of the points on a car body
    height_noise_m: float = 0.04  # per-point height noise (lidar range noise ~2-3 cm + road roughness)
    height_clip_m: tuple[float, float] = (-0.5, 3.0)
    # --- vehicles (occluders)
    vehicles_mean: float = 5.0  # Poisson mean of other vehicles in the 60 m x 30 m window (urban traffic)
    vehicle_length_m: tuple[float, float] = (4.0, 5.5)
    vehicle_width_m: tuple[float, float] = (1.7, 2.1)
    vehicle_lane_step_m: float = 3.5  # vehicles sit on lanes: lateral offsets are multiples of a lane width
    vehicle_lateral_jitter_m: float = 0.4
    vehicle_yaw_std_rad: float = 0.05
    ego_clearance_m: tuple[float, float] = (6.0, 2.5)  # no vehicle within |x| < 6, |y| < 2.5 of the ego
    azimuth_bins: int = 720  # 0.5 deg polar bins for shadow casting: 0.26 m at 30 m, under one cell
    world_seed: int = 0  # seeds the world-fixed fade and wear patterns (used when a pose is given)
    # --- the world around the road (issue 28): on the real AV2 sweeps 51-53 % of the observed cells are
    # above ground (buildings, trees, cars, poles); they stand beyond the kerb and cast shadows on the ground
    facade_prob: float = 0.75  # share of the 10 deg azimuth sectors with a wall, fence, building or trees behind the kerb
    facade_sector_deg: float = 10.0  # a facade (or a gap between buildings) spans one sector
    facade_setback_m: tuple[float, float] = (0.5, 6.0)  # from the far edge of the sidewalk band to the facade
    facade_depth_m: float = 1.5  # returns from the face of a wall / the crown of a tree: this deep in range
    facade_height_m: tuple[float, float] = (1.2, 3.0)  # mean height of those returns (points above 4 m are dropped)
    vegetation_frac: float = 0.3  # facades that are trees or hedges: they let part of the beams through
    vegetation_transmit: float = 0.3  # share of the points that pass a tree to the ground behind it
    facade_density_gain: float = 2.0  # a vertical face collects several beams: more points than a ring cell
    facade_intensity: tuple[float, float] = (0.05, 0.35)  # brick, glass, leaves: raw / 100, per sector
    parked_per_100m: float = 6.0  # parked cars per 100 m of kerb (urban street parking, gaps for drives)
    parked_offset_m: float = 1.1  # centre of a parked car from the kerb line, toward the road
    poles_per_100m: float = 4.0  # poles, signs, trunks per 100 m of kerb, on the sidewalk band
    pole_size_m: float = 0.4
    pole_height_m: float = 2.5
    pole_offset_m: float = 0.8  # from the kerb line, away from the road
    pedestrians_mean: float = 1.0  # Poisson mean of pedestrians on the sidewalks of the window
    pedestrian_size_m: float = 0.6
    pedestrian_height_m: float = 1.1
    # --- ground-height error: the ground the heights are taken against is off by a smooth field
    ground_error_std_m: float = 0.03  # AV2 ground raster vs. the sweep's ground returns: a few cm
    ground_error_cell_m: float = 8.0  # size of the error's patches
    # --- the sensor's own scale (removed again by changedet.sensor.channels.normalise_intensity)
    intensity_gain: float = 1.0  # raw intensity scale of this lidar relative to the AV2 Pittsburgh units
    paint_visibility: float = 1.0  # paint contrast the lidar sees (0: no line shows, as in AV2 log 7fab2350)


# ---------------------------------------------------------------- cached geometry of the grid


@dataclass(frozen=True)
class _Geometry:
    xy: np.ndarray  # (H, W, 2) ego cell centres
    rng_m: np.ndarray  # (H, W) range from the sensor
    az_bin: np.ndarray  # (H, W) int azimuth bin around the sensor
    ring_lam: np.ndarray  # (H + M, W) expected points per cell of ONE sweep, sensor up to M rows behind
    margin: int  # M: rows of sweep offset the extended ring map allows
    footprint: np.ndarray  # (H, W) bool: under the ego vehicle (never observed)
    vehicle_lam: np.ndarray  # (H, W) expected points per cell on a vehicle body (all beams, all sweeps)
    sensor: np.ndarray  # (2,) sensor position in the ego frame


@lru_cache(maxsize=8)
def _geometry(grid: BEVGrid, cfg: SensorConfig) -> _Geometry:
    xy = grid.cell_centres()
    sensor = np.array([cfg.sensor_x_m, 0.0])
    rel = xy - sensor
    r = np.hypot(rel[..., 0], rel[..., 1])
    az = np.arctan2(rel[..., 1], rel[..., 0])
    a = cfg.azimuth_bins
    az_bin = (np.floor((az + math.pi) / (2 * math.pi) * a).astype(np.int64)) % a
    # one sweep's rings on a grid extended by M rows at the top, so that a sweep taken k metres
    # behind is the slice starting M - k / res rows down (the pattern moves back with the sensor)
    margin = math.ceil(cfg.sweep_step_m[1] * max(cfg.sweeps_per_frame - 1, 0) / grid.res)
    ext_x = grid.x_max - (np.arange(-margin, grid.rows) + 0.5) * grid.res  # (H + M,)
    ext_y = grid.y_max - (np.arange(grid.cols) + 0.5) * grid.res  # (W,)
    er = np.hypot(ext_x[:, None] - cfg.sensor_x_m, ext_y[None, :])  # (H + M, W)
    radii = np.sort(np.asarray(cfg.ring_radii_m, dtype=np.float64))
    ring_lam = np.zeros_like(er)
    for rk in np.unique(radii):  # a cell is on a ring when the ring passes within half a cell of its centre
        mult = int(np.sum(radii == rk))
        ring_lam += mult * (np.abs(er - rk) < grid.res / 2) * (cfg.points_per_ring * grid.res / (2 * math.pi * rk))
    x0, x1, hw = cfg.ego_footprint_m
    foot = (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (np.abs(xy[..., 1]) <= hw)
    veh = cfg.vehicle_density_gain * cfg.points_per_ring * grid.res / (2 * math.pi) / np.maximum(r, 1.0)
    return _Geometry(xy=xy, rng_m=r.astype(np.float32), az_bin=az_bin, ring_lam=ring_lam.astype(np.float32),
                     margin=margin, footprint=foot, vehicle_lam=veh.astype(np.float32), sensor=sensor)


def expected_points(rng: np.random.Generator, cfg: SensorConfig, grid: BEVGrid = DEFAULT_GRID) -> np.ndarray:
    """(H, W) float32 expected ground points per cell of one frame: ``sweeps_per_frame`` sweeps taken
    while the ego drove forward by a random step per sweep, before occlusion."""
    geo = _geometry(grid, cfg)
    step = float(rng.uniform(*cfg.sweep_step_m))
    lam = np.zeros(grid.shape, dtype=np.float32)
    for k in range(cfg.sweeps_per_frame):
        shift = min(round(k * step / grid.res), geo.margin)
        lam += geo.ring_lam[geo.margin - shift: geo.margin - shift + grid.rows]
    lam[geo.footprint] = 0.0
    return lam


def _cv(grid: BEVGrid, pts: np.ndarray) -> np.ndarray:
    """(..., 2) ego metres -> (..., 2) int32 fixed-point (col, row) for OpenCV with grid.shift_bits
    (same mapping as ``BEVGrid.ego_to_pixel``, minus 0.5 because OpenCV puts integers at pixel centres)."""
    k = (1 << grid.shift_bits) / grid.res
    out = np.empty(pts.shape, dtype=np.float64)
    out[..., 0] = (grid.y_max - grid.res / 2 - pts[..., 1]) * k
    out[..., 1] = (grid.x_max - grid.res / 2 - pts[..., 0]) * k
    return np.rint(out).astype(np.int32)


def _hash_uniform(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic uniform [0, 1) per integer lattice cell (splitmix-style mixing)."""
    h = ix.astype(np.int64).view(np.uint64) * _HASH_MUL[0]
    h ^= iy.astype(np.int64).view(np.uint64) * _HASH_MUL[1]
    h ^= np.uint64((int(seed) * int(_HASH_MUL[2])) & 0xFFFFFFFFFFFFFFFF)
    h ^= h >> np.uint64(33)
    h *= _HASH_MUL[2]
    h ^= h >> np.uint64(29)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


# ---------------------------------------------------------------- noise bank

_BANK_SIZE = 1 << 22  # 4 M draws per bank (16 MB each): a frame takes 80 k, so frames rarely share a slice
_BANK_SEED = 0x5EED


@lru_cache(maxsize=1)
def _bank() -> tuple[np.ndarray, np.ndarray]:
    """(N,) float32 standard normals and (N,) float32 uniforms, drawn once per process.

    Generating 80 k fresh random numbers per frame costs more than the rest of the frame; each frame
    instead reads slices at offsets drawn from its own rng, so frames stay reproducible from that rng.
    """
    g = np.random.default_rng(_BANK_SEED)
    return g.standard_normal(_BANK_SIZE, dtype=np.float32), g.random(_BANK_SIZE, dtype=np.float32)


def _bank_slice(bank: np.ndarray, rng: np.random.Generator, n: int) -> np.ndarray:
    a = int(rng.integers(0, len(bank) - n))
    return bank[a:a + n]


# ---------------------------------------------------------------- vectors in


def dashed_flags(vectors: Sequence, elements: dict[str, MapElement] | Sequence[MapElement]) -> list[bool]:
    """Per ego vector: is it a dashed line? From the element attrs ``dashed`` / ``solid`` (AV2, Lanelet2).

    A line that is both (DASH_SOLID) is rendered solid: its solid half is always visible.
    """
    by_id = elements if isinstance(elements, dict) else {e.id: e for e in elements}
    out = []
    for v in vectors:
        el = by_id.get(getattr(v, "element_id", None))
        a = el.attrs if el is not None else {}
        out.append(bool(a.get("dashed", False)) and not bool(a.get("solid", False)))
    return out


def _items(ego_vectors: Sequence, dashed: Sequence[bool] | None) -> list[tuple[int, np.ndarray, bool]]:
    if dashed is not None and len(dashed) != len(ego_vectors):
        raise ValueError(f"dashed has {len(dashed)} flags for {len(ego_vectors)} vectors")
    out = []
    for k, v in enumerate(ego_vectors):
        cls, pts = (v.cls, v.pts) if hasattr(v, "pts") else (v[0], v[1])
        pts = np.asarray(pts, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or not np.isfinite(pts).all():
            raise ValueError(f"vector {k} ({getattr(v, 'element_id', '?')}): needs finite (P, 2) points, got {pts.shape}")
        if len(pts) >= 2:
            out.append((int(cls), pts, bool(dashed[k]) if dashed is not None else False))
    return out


# ---------------------------------------------------------------- surfaces


def _dash_runs(pts: np.ndarray, period_on: float, period: float, phase: float, step: float) -> list[np.ndarray]:
    """Split a (P, 2) polyline into its painted dashes: list of (Q, 2) pieces."""
    d = np.diff(pts, axis=0)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(d[:, 0], d[:, 1]))])
    if s[-1] <= 0:
        return []
    t = np.arange(0.0, s[-1] + step, step)
    t[-1] = min(t[-1], s[-1])
    on = ((t + phase) % period) < period_on
    q = np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=-1)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    return [q[a:b] for a, b in zip(edges[::2], edges[1::2]) if b - a >= 2]


def _to_world(pts: np.ndarray, pose: tuple[float, float, float]) -> np.ndarray:
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([x + c * pts[..., 0] - s * pts[..., 1], y + s * pts[..., 0] + c * pts[..., 1]], axis=-1)


def _paint_layer(items, grid: BEVGrid, cfg: SensorConfig, rng: np.random.Generator,
                 pose: tuple[float, float, float] | None, geo: _Geometry) -> np.ndarray:
    """(H, W) float32 paint in [0, 1]: lines (dashed ones dashed) and crosswalk bars, faded and worn."""
    mask = np.zeros(grid.shape, dtype=np.uint8)
    period = cfg.dash_length_m + cfg.dash_gap_m
    stripe_period = cfg.stripe_width_m + cfg.stripe_gap_m
    lines: list[np.ndarray] = []
    xings: list[np.ndarray] = []
    for cls, pts, dashed in items:
        if cls == DIVIDER:
            if not dashed:
                lines.append(pts)
                continue
            if pose is not None:  # world-fixed phase: arc position of the first point along the line
                d0 = pts[1] - pts[0]
                d0 = d0 / max(math.hypot(d0[0], d0[1]), 1e-9)
                w0, w1 = _to_world(pts[0], pose), _to_world(pts[0] + d0, pose)
                phase = float(np.dot(w0, w1 - w0)) % period
            else:
                phase = float(rng.uniform(0, period))
            lines.extend(_dash_runs(pts, cfg.dash_length_m, period, phase, grid.res / 2))
        elif cls == PED_CROSSING:
            xings.append(pts)
    if xings:  # all crossings at once: each filled with its own index, bars from its own long axis
        ids = np.zeros(grid.shape, dtype=np.uint8)
        xings = xings[:255]  # uint8 ids
        axes = np.empty((len(xings), 2))
        qs = np.split(_cv(grid, np.concatenate(xings)).reshape(-1, 1, 2), np.cumsum([len(p) for p in xings])[:-1])
        for j, (pts, q) in enumerate(zip(xings, qs)):
            cv2.fillPoly(ids, [q], j + 1, lineType=cv2.LINE_8, shift=grid.shift_bits)
            e = pts[1:] - pts[:-1]
            axes[j] = e[int(np.argmax(e[:, 0] ** 2 + e[:, 1] ** 2))]  # long axis = walking direction
        axes /= np.maximum(np.hypot(axes[:, 0], axes[:, 1]), 1e-9)[:, None]
        rr, cc = np.nonzero(ids)
        j = ids[rr, cc].astype(np.int64) - 1
        cell = geo.xy[rr, cc]  # (K, 2)
        if pose is not None:  # bars fixed in the world: world axis with a canonical sign
            ax_w = _to_world(axes, (0.0, 0.0, pose[2]))
            ax_w *= np.where((ax_w[:, 1] < 0) | ((ax_w[:, 1] == 0) & (ax_w[:, 0] < 0)), -1.0, 1.0)[:, None]
            proj = np.sum(_to_world(cell, pose) * ax_w[j], axis=1)
        else:
            proj = np.sum(cell * axes[j], axis=1) + rng.uniform(0, stripe_period, len(xings))[j]
        on = (proj % stripe_period) < cfg.stripe_width_m
        mask[rr[on], cc[on]] = 1
    if lines:  # one coordinate conversion and one draw call for every line and dash
        q = _cv(grid, np.concatenate(lines)).reshape(-1, 1, 2)
        cuts = np.cumsum([len(p) for p in lines])[:-1]
        cv2.polylines(mask, np.split(q, cuts), False, 1, thickness=cfg.paint_width_px, lineType=cv2.LINE_8,
                      shift=grid.shift_bits)
    paint = np.zeros(grid.shape, dtype=np.float32)
    rr, cc = np.nonzero(mask)
    if rr.size == 0:
        return paint
    # fade and wear are properties of the world (fixed there when the pose is known)
    xy = geo.xy[rr, cc]
    if pose is not None:
        xy, seed = _to_world(xy, pose), cfg.world_seed
    else:
        xy, seed = xy + rng.uniform(0, 1e4, 2), int(rng.integers(1 << 31))
    fc = np.floor(xy / cfg.paint_fade_cell_m).astype(np.int64)
    lo, hi = cfg.paint_fade
    value = lo + (hi - lo) * _hash_uniform(fc[:, 0], fc[:, 1], seed)
    if cfg.paint_wear_frac > 0:
        wc = np.floor(xy / cfg.paint_wear_cell_m).astype(np.int64)
        value[_hash_uniform(wc[:, 0], wc[:, 1], seed + 1) < cfg.paint_wear_frac] = 0.0
    paint[rr, cc] = value
    return paint


def paint_layer(
    ego_vectors: Sequence,
    rng: np.random.Generator,
    cfg: SensorConfig = SensorConfig(),
    pose: tuple[float, float, float] | None = None,
    dashed: Sequence[bool] | None = None,
    grid: BEVGrid = DEFAULT_GRID,
) -> np.ndarray:
    """(H, W) float32 in [0, 1]: the paint the sensor could see (dashes, stripes, fade, wear), before sampling."""
    return _paint_layer(_items(ego_vectors, dashed), grid, cfg, rng, pose, _geometry(grid, cfg))


def _curb_band(items, grid: BEVGrid, cfg: SensorConfig) -> np.ndarray:
    """(H, W) uint8: 1 on the raised side of every boundary (the side away from the sensor), curb_band_m wide.

    Every boundary is cut into pieces whose far side stays the same; each piece is offset by half the
    band along its vertex normals (pointing away from the sensor) and drawn as a thick line, all pieces
    in one OpenCV call (a thick polyline, unlike fillPoly, does not XOR where pieces overlap).
    """
    band = np.zeros(grid.shape, dtype=np.uint8)
    lines = [pts for cls, pts, _ in items if cls == BOUNDARY]
    if not lines:
        return band
    pts = np.concatenate(lines)  # (N, 2)
    vid = np.repeat(np.arange(len(lines)), [len(p) for p in lines])  # (N,) vector of each point
    d = pts[1:] - pts[:-1]  # (S, 2) segments, S = N - 1 (some join two vectors: invalid)
    ln = np.hypot(d[:, 0], d[:, 1])
    ok = (vid[1:] == vid[:-1]) & (ln > 1e-6)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(ln, 1e-9)[:, None]  # left normals
    to_sensor = np.array([cfg.sensor_x_m, 0.0]) - (pts[1:] + pts[:-1]) / 2
    n *= np.where(np.sum(n * to_sensor, axis=1) > 0, -1.0, 1.0)[:, None]  # point away from the sensor
    seg = np.flatnonzero(ok)  # valid segments, in order
    if seg.size == 0:
        return band
    ns = n[seg]
    # a piece starts where the previous valid segment is not adjacent or faces the other way
    start = np.ones(len(seg), dtype=bool)
    start[1:] = (seg[1:] != seg[:-1] + 1) | (np.sum(ns[1:] * ns[:-1], axis=1) < 0)
    vn = ns.copy()  # normal at each segment's start vertex: mean with the previous segment inside a piece
    vn[1:][~start[1:]] += ns[:-1][~start[1:]]
    vn /= np.maximum(np.hypot(vn[:, 0], vn[:, 1]), 1e-9)[:, None]
    half = cfg.curb_band_m / 2
    starts_off = pts[seg] + half * vn  # (K, 2) offset start vertex of every valid segment
    end = np.concatenate([start[1:], [True]])  # last segment of each piece: the next one starts a new piece
    ends_off = pts[seg[end] + 1] + half * ns[end]  # (pieces, 2) offset end vertex of each piece
    piece = np.cumsum(start) - 1  # (K,) piece of each segment
    n_pieces = int(piece[-1]) + 1
    sizes = np.bincount(piece, minlength=n_pieces) + 1  # vertices per piece
    out = np.empty((len(seg) + n_pieces, 2))
    pos_end = np.cumsum(sizes) - 1  # where each piece's end vertex goes
    is_end = np.zeros(len(out), dtype=bool)
    is_end[pos_end] = True
    out[~is_end] = starts_off
    out[is_end] = ends_off
    q = _cv(grid, out)
    polylines = np.split(q, pos_end[:-1] + 1)
    thick = max(1, round(cfg.curb_band_m / grid.res))
    cv2.polylines(band, [p.reshape(-1, 1, 2) for p in polylines], False, 1, thickness=thick,
                  lineType=cv2.LINE_8, shift=grid.shift_bits)
    return band


# ---------------------------------------------------------------- vehicles and shadows


def sample_vehicles(rng: np.random.Generator, cfg: SensorConfig, grid: BEVGrid = DEFAULT_GRID) -> np.ndarray:
    """(V, 5) random vehicle boxes in the ego frame: centre x, centre y, yaw, length, width."""
    n = int(rng.poisson(cfg.vehicles_mean))
    if n == 0:
        return np.zeros((0, 5))
    k_max = int(grid.y_max // cfg.vehicle_lane_step_m)
    x = rng.uniform(-grid.x_max, grid.x_max, n)
    y = rng.integers(-k_max, k_max + 1, n) * cfg.vehicle_lane_step_m + rng.normal(0, cfg.vehicle_lateral_jitter_m, n)
    yaw = rng.normal(0, cfg.vehicle_yaw_std_rad, n)
    length = rng.uniform(*cfg.vehicle_length_m, n)
    width = rng.uniform(*cfg.vehicle_width_m, n)
    cx, cy = cfg.ego_clearance_m
    keep = ~((np.abs(x) < cx) & (np.abs(y) < cy))
    return np.stack([x, y, yaw, length, width], axis=1)[keep]


def box_corners(boxes: np.ndarray) -> np.ndarray:
    """(V, 5) boxes (cx, cy, yaw, length, width) -> (V, 4, 2) corners, counter-clockwise."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 5)
    c, s = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    hl, hw = boxes[:, 3] / 2, boxes[:, 4] / 2
    local = np.stack([np.stack([hl, -hw], 1), np.stack([hl, hw], 1), np.stack([-hl, hw], 1),
                      np.stack([-hl, -hw], 1)], axis=1)  # (V, 4, 2)
    rot = np.stack([np.stack([c, -s], 1), np.stack([s, c], 1)], axis=1)  # (V, 2, 2)
    return np.einsum("vij,vkj->vki", rot, local) + boxes[:, None, :2]


def shadow_ranges(corners: np.ndarray, n_bins: int) -> np.ndarray:
    """(V, 4, 2) boxes relative to the sensor -> (n_bins,) range of the first box hit along each
    azimuth bin's centre ray (inf where no box is hit). Only the bins a box spans are cast."""
    corners = np.asarray(corners, dtype=np.float64).reshape(-1, 4, 2)
    out = np.full(n_bins, np.inf)
    if len(corners) == 0:
        return out
    ang = np.arctan2(corners[..., 1], corners[..., 0])  # (V, 4)
    rel = (ang - ang[:, :1] + math.pi) % (2 * math.pi) - math.pi  # unwrap about the first corner
    lo, hi = ang[:, 0] + rel.min(axis=1), ang[:, 0] + rel.max(axis=1)
    ok = (hi - lo) < math.pi * 0.999  # a box around the sensor spans everything: ignore it
    corners, lo, hi = corners[ok], lo[ok], hi[ok]
    scale = n_bins / (2 * math.pi)
    b0 = np.floor((lo + math.pi) * scale).astype(np.int64)
    b1 = np.floor((hi + math.pi) * scale).astype(np.int64)
    cnt = b1 - b0 + 1  # (V,)
    if cnt.sum() == 0:
        return out
    box = np.repeat(np.arange(len(cnt)), cnt)  # (K,) box of each cast ray
    first = np.concatenate([[0], np.cumsum(cnt)[:-1]])
    bins = b0[box] + np.arange(len(box)) - first[box]  # (K,) unwrapped bin index
    theta = -math.pi + (bins + 0.5) / scale
    dx, dy = np.cos(theta)[:, None], np.sin(theta)[:, None]  # (K, 1)
    a = corners[box]  # (K, 4, 2) edge starts
    e = np.roll(a, -1, axis=1) - a  # (K, 4, 2) edge vectors
    # ray t * d meets edge a + u * e:  t = cross(a, e) / cross(d, e),  u = cross(a, d) / cross(d, e)
    den = dx * e[..., 1] - dy * e[..., 0]  # (K, 4)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (a[..., 0] * e[..., 1] - a[..., 1] * e[..., 0]) / den
        u = (a[..., 0] * dy - a[..., 1] * dx) / den
    hit = (np.abs(den) > 1e-12) & (t > 0) & (u >= 0) & (u <= 1)
    np.minimum.at(out, bins % n_bins, np.where(hit, t, np.inf).min(axis=1))
    return out


# ---------------------------------------------------------------- the world around the road


@dataclass
class KerbObjects:
    """Objects along the kerbs of one frame: (V, 5) boxes (cx, cy, yaw, length, width) with (V,) heights and
    (V,) intensities (raw / 100): parked cars on the road side, poles and pedestrians on the sidewalk."""

    boxes: np.ndarray
    heights: np.ndarray
    intensities: np.ndarray


def _kerb_samples(items, rng: np.random.Generator, per_100m: float, sensor: np.ndarray, count: int | None = None
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Points drawn along every boundary, `per_100m` per 100 m (a Poisson process) or exactly `count` of them:
    (K, 2) positions, (K, 2) unit directions, (K, 2) unit normals toward the sensor's side (the road)."""
    segs = [np.stack([p[:-1], p[1:]], axis=1) for cls, p, _ in items if cls == BOUNDARY]
    if not segs or (per_100m <= 0 and not count):
        z = np.zeros((0, 2))
        return z, z, z
    seg = np.concatenate(segs)  # (S, 2, 2)
    d = seg[:, 1] - seg[:, 0]
    ln = np.hypot(d[:, 0], d[:, 1])
    n = int(rng.poisson(per_100m * ln.sum() / 100.0)) if count is None else count
    if n == 0 or ln.sum() <= 0:
        z = np.zeros((0, 2))
        return z, z, z
    k = rng.choice(len(seg), size=n, p=ln / ln.sum())
    t = rng.random(n)[:, None]
    pos = seg[k, 0] + t * d[k]
    u = d[k] / np.maximum(ln[k], 1e-9)[:, None]
    nrm = np.stack([-u[:, 1], u[:, 0]], axis=1)
    nrm *= np.where(np.sum(nrm * (sensor - pos), axis=1) < 0, -1.0, 1.0)[:, None]
    return pos, u, nrm


def kerb_objects(items, rng: np.random.Generator, cfg: SensorConfig, grid: BEVGrid = DEFAULT_GRID) -> KerbObjects:
    """Parked cars, poles and pedestrians along the boundaries of one frame (`items` from `_items`)."""
    sensor = np.array([cfg.sensor_x_m, 0.0])
    out_b, out_h, out_i = [np.zeros((0, 5))], [np.zeros(0)], [np.zeros(0)]
    pos, u, nrm = _kerb_samples(items, rng, cfg.parked_per_100m, sensor)  # parked cars: on the road side
    if len(pos):
        c = pos + nrm * cfg.parked_offset_m
        length = rng.uniform(*cfg.vehicle_length_m, len(c))
        width = rng.uniform(*cfg.vehicle_width_m, len(c))
        out_b.append(np.column_stack([c, np.arctan2(u[:, 1], u[:, 0]), length, width]))
        out_h.append(np.full(len(c), cfg.vehicle_height_m))
        out_i.append(np.full(len(c), cfg.vehicle_intensity))
    pos, _, nrm = _kerb_samples(items, rng, cfg.poles_per_100m, sensor)  # poles and signs: behind the kerb
    if len(pos):
        c = pos - nrm * cfg.pole_offset_m
        out_b.append(np.column_stack([c, np.zeros(len(c)), np.full((len(c), 2), cfg.pole_size_m)]))
        out_h.append(np.full(len(c), cfg.pole_height_m))
        out_i.append(np.full(len(c), cfg.vehicle_intensity))
    n_ped = int(rng.poisson(cfg.pedestrians_mean))
    if n_ped:
        pos, _, nrm = _kerb_samples(items, rng, 0.0, sensor, count=n_ped)
        if len(pos):  # on the sidewalk band, half a metre to its far edge behind the kerb
            c = pos - nrm * rng.uniform(cfg.pedestrian_size_m, cfg.curb_band_m, (len(pos), 1))
            out_b.append(np.column_stack([c, np.zeros(len(c)), np.full((len(c), 2), cfg.pedestrian_size_m)]))
            out_h.append(np.full(len(c), cfg.pedestrian_height_m))
            out_i.append(np.full(len(c), cfg.vehicle_intensity))
    boxes = np.concatenate(out_b)
    cx, cy = cfg.ego_clearance_m
    keep = ~((np.abs(boxes[:, 0]) < cx) & (np.abs(boxes[:, 1]) < cy))
    return KerbObjects(boxes[keep], np.concatenate(out_h)[keep], np.concatenate(out_i)[keep])


def _facades(items, rng: np.random.Generator, cfg: SensorConfig, grid: BEVGrid, geo: _Geometry,
             lam: np.ndarray, surf_i: np.ndarray, surf_h: np.ndarray) -> None:
    """Walls, fences, buildings and trees behind the kerb, in place on lam, surf_i, surf_h (H, W).

    Along each azimuth ray from the sensor the first boundary it crosses is the kerb; a sector of the sky
    (facade_sector_deg) holds a facade with probability facade_prob, facade_setback_m behind the sidewalk
    band: its face returns points facade_depth_m deep, and the ground behind it is dark (trees let
    vegetation_transmit of the points through)."""
    if cfg.facade_prob <= 0:
        return
    lines = [p for cls, p, _ in items if cls == BOUNDARY]
    if not lines:
        return
    kerb = np.zeros(grid.shape, dtype=np.uint8)
    q = _cv(grid, np.concatenate(lines)).reshape(-1, 1, 2)
    cv2.polylines(kerb, np.split(q, np.cumsum([len(p) for p in lines])[:-1]), False, 1, thickness=1,
                  lineType=cv2.LINE_8, shift=grid.shift_bits)
    kr, kc = np.nonzero(kerb)
    n_bins = cfg.azimuth_bins
    first = np.full(n_bins, np.inf, dtype=np.float32)  # (A,) range of the kerb along each azimuth bin
    np.minimum.at(first, geo.az_bin[kr, kc], geo.rng_m[kr, kc])
    # a far kerb cell spans about one bin: close the bins its centre missed with their neighbours' range
    first = np.minimum(first, np.minimum(np.roll(first, 1), np.roll(first, -1)))
    n_sec = max(1, round(360.0 / cfg.facade_sector_deg))
    sec = (np.arange(n_bins) * n_sec) // n_bins  # (A,) sector of each bin
    present = rng.random(n_sec) < cfg.facade_prob
    setback = rng.uniform(*cfg.facade_setback_m, n_sec).astype(np.float32)
    height = rng.uniform(*cfg.facade_height_m, n_sec).astype(np.float32)
    colour = rng.uniform(*cfg.facade_intensity, n_sec).astype(np.float32)
    transmit = np.where(rng.random(n_sec) < cfg.vegetation_frac, cfg.vegetation_transmit, 0.0).astype(np.float32)
    face = np.where(present[sec], first + np.float32(cfg.curb_band_m) + setback[sec], np.inf)  # (A,)
    f = face[geo.az_bin]  # (H, W) range of the facade along each cell's ray
    s_cell = sec[geo.az_bin]
    on_face = (geo.rng_m >= f) & (geo.rng_m < f + np.float32(cfg.facade_depth_m))
    behind = geo.rng_m >= f + np.float32(cfg.facade_depth_m)
    lam[behind] *= transmit[s_cell[behind]]
    gain = np.float32(cfg.facade_density_gain / cfg.vehicle_density_gain)
    lam[on_face] = np.maximum(lam[on_face], geo.vehicle_lam[on_face] * gain)
    surf_i[on_face] = colour[s_cell[on_face]]
    surf_h[on_face] = height[s_cell[on_face]]


# ---------------------------------------------------------------- the frame


def render_frame(
    ego_vectors: Sequence,
    rng: np.random.Generator,
    cfg: SensorConfig = SensorConfig(),
    occluders: np.ndarray | None = None,
    pose: tuple[float, float, float] | None = None,
    dashed: Sequence[bool] | None = None,
    grid: BEVGrid = DEFAULT_GRID,
    norm: IntensityNorm = IntensityNorm(),
) -> np.ndarray:
    """Render one lidar-style BEV frame of the true map.

    ego_vectors: true vectors in the ego frame, each an object with ``cls`` and ``pts`` ((P, 2) metres;
      e.g. ``mapstore.window.EgoVector``) or a (cls, pts) pair.
    occluders: (V, 5) vehicle boxes (cx, cy, yaw, length, width) in the ego frame; None draws random ones.
    pose: (x, y, yaw) of the ego in the region frame; fixes wear, dashes and stripes in the world.
    dashed: one flag per vector (see ``dashed_flags``); None = all solid.
    Returns (3, H, W) float32: intensity, height above ground, density (0 where nothing was observed).
    """
    geo = _geometry(grid, cfg)
    items = _items(ego_vectors, dashed)
    h, w = grid.shape

    # true surfaces
    paint = _paint_layer(items, grid, cfg, rng, pose, geo)  # (H, W) in [0, 1]
    band = _curb_band(items, grid, cfg).view(bool)  # (H, W) raised sidewalk
    ch = max(1, round(h * grid.res / cfg.asphalt_texture_cell_m))
    cw = max(1, round(w * grid.res / cfg.asphalt_texture_cell_m))
    texture = cv2.resize(rng.standard_normal((ch, cw), dtype=np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    surf_i = texture * np.float32(cfg.asphalt_texture_std)  # (H, W) surface intensity, in place from here
    surf_i += np.float32(cfg.asphalt_intensity)
    surf_i[band] = cfg.sidewalk_intensity
    surf_i += (np.float32(cfg.paint_intensity) - surf_i) * paint * np.float32(cfg.paint_visibility)
    surf_h = band * np.float32(cfg.curb_height_m)  # (H, W) surface height

    # vehicles, parked cars, poles, pedestrians and their shadows; walls and trees behind the kerb
    boxes = sample_vehicles(rng, cfg, grid) if occluders is None else np.asarray(occluders, dtype=np.float64).reshape(-1, 5)
    heights = np.full(len(boxes), cfg.vehicle_height_m)
    colours = np.full(len(boxes), cfg.vehicle_intensity)
    kerb = kerb_objects(items, rng, cfg, grid)
    boxes = np.concatenate([boxes, kerb.boxes])
    heights = np.concatenate([heights, kerb.heights])
    colours = np.concatenate([colours, kerb.intensities])
    lam = expected_points(rng, cfg, grid)  # (H, W)
    if len(boxes):
        corners = box_corners(boxes)  # (V, 4, 2)
        obj = np.zeros(grid.shape, dtype=np.uint8)  # box index + 1 (later boxes over earlier ones)
        for k, q in enumerate(_cv(grid, corners)):  # one call per box (fillPoly XORs overlapping polygons)
            cv2.fillConvexPoly(obj, q.reshape(-1, 1, 2), (k % 255) + 1, lineType=cv2.LINE_8, shift=grid.shift_bits)
        veh = obj > 0
        which = (obj[veh].astype(np.int64) - 1)
        first_hit = shadow_ranges(corners - geo.sensor, cfg.azimuth_bins).astype(np.float32)[geo.az_bin]  # (H, W)
        # behind the first hit is dark; an object's own cells up to one car length deep return points
        first_hit[veh] += cfg.vehicle_length_m[1]
        lam[veh] = geo.vehicle_lam[veh]
        lam[geo.rng_m > first_hit] = 0.0
        surf_i[veh] = colours[which % len(colours)]
        surf_h[veh] = heights[which % len(heights)]
    _facades(items, rng, cfg, grid, geo, lam, surf_i, surf_h)
    if cfg.ground_error_std_m > 0:  # the ground the heights are measured against is off by a smooth field
        gh = max(1, round(h * grid.res / cfg.ground_error_cell_m))
        gw = max(1, round(w * grid.res / cfg.ground_error_cell_m))
        err = cv2.resize(rng.standard_normal((gh, gw), dtype=np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
        surf_h += err * np.float32(cfg.ground_error_std_m)

    # sampling: points per cell (P(0) = exp(-lam) exactly, then mean and spread of a Poisson count),
    # cell means with per-point noise averaged over the count
    h_w = h * w
    z = _bank_slice(_bank()[0], rng, 3 * h_w).reshape(3, h, w)  # (3, H, W) standard normals
    u = _bank_slice(_bank()[1], rng, h_w).reshape(h, w)  # (H, W) uniforms
    p_seen = -np.expm1(-lam)  # (H, W) P(count > 0)
    seen = u < p_seen
    mean_seen = lam / np.maximum(p_seen, np.float32(1e-9))  # E[count | count > 0]
    count = np.sqrt(lam) * z[0]
    count += mean_seen
    np.rint(count, out=count)
    np.maximum(count, np.float32(1.0), out=count)
    count *= seen  # (H, W) float32 points per cell
    inv_sqrt = 1.0 / np.sqrt(np.maximum(count, np.float32(1.0)))
    intensity = z[1] * inv_sqrt
    intensity *= np.float32(cfg.point_intensity_std)
    intensity += surf_i
    n_speckle = int(rng.binomial(h_w, cfg.speckle_prob))
    if n_speckle:
        intensity.reshape(-1)[rng.integers(0, h_w, n_speckle)] = cfg.speckle_intensity
    height = z[2] * inv_sqrt
    height *= np.float32(cfg.height_noise_m)
    height += surf_h
    out = np.empty((NUM_CHANNELS, h, w), dtype=np.float32)
    np.maximum(intensity, 0.0, out=out[CH_INTENSITY])
    out[CH_INTENSITY] *= np.float32(cfg.intensity_gain)  # this lidar's raw scale ...
    np.clip(height, *cfg.height_clip_m, out=out[CH_HEIGHT])
    out[:2] *= seen
    out[CH_DENSITY] = np.log1p(count) * np.float32(1.0 / math.log1p(cfg.density_full_count))
    normalise_intensity(out, norm)  # ... removed by the rule the real adapter applies (unseen cells stay 0)
    return out


def road_only(cfg: SensorConfig = SensorConfig()) -> SensorConfig:
    """`cfg` without the world around the road (no facades, parked cars, poles, pedestrians, ground-height
    error): the road surface alone, for measuring what the renderer draws of the map itself."""
    return replace(cfg, facade_prob=0.0, parked_per_100m=0.0, poles_per_100m=0.0, pedestrians_mean=0.0,
                   ground_error_std_m=0.0)
