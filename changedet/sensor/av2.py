"""AV2 lidar adapter: a real Argoverse 2 sweep -> the (3, H, W) BEV frame of ``changedet.synth.sensor``.

A sweep (``sensors/lidar/<timestamp_ns>.feather``, columns x, y, z, intensity, ... in the ego frame)
is binned on the BEV grid of ``models.bev``:
  0  intensity: mean raw intensity of the cell's points / ``intensity_scale`` (clipped to [0, 1]),
     the normalisation the synthetic sensor's defaults are calibrated against;
  1  height above the local ground (metres): mean over the cell's points of z - ground(x, y), the
     ground from the log's ground-height raster (``*_ground_height_surface____*.npy`` placed in the
     city frame by ``*___img_Sim2_city.json``: image = s * (R @ city_xy + t), 0.3 m cells) where it
     is defined, else a robust plane fitted to the sweep's lowest returns;
  2  density: log1p(points in cell) / log1p(density_full_count).
Points far above the ground (trees, signs, walls) or far below it (multipath) are dropped first.

The ego pose of the sweep is the row of ``city_SE3_egovehicle.feather`` with the same timestamp
(interpolated when there is none).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pyarrow import feather

from changedet.synth.drives import quat_to_yaw, read_av2_pose_table
from changedet.synth.sensor import CH_DENSITY, CH_HEIGHT, CH_INTENSITY, NUM_CHANNELS, SensorConfig
from models.bev import DEFAULT_GRID, BEVGrid

LIDAR_DIR = Path("sensors") / "lidar"


@dataclass(frozen=True)
class AV2BEVConfig:
    intensity_scale: float = 100.0  # raw uint8 / 100: AV2 paint returns (~90-115) -> ~1, asphalt (~8) -> 0.08
    density_full_count: float = SensorConfig().density_full_count  # same density scale as the synthetic sensor
    height_clip_m: tuple[float, float] = SensorConfig().height_clip_m
    keep_height_m: tuple[float, float] = (-1.0, 4.0)  # points outside this band above ground are dropped
    plane_fit_iters: int = 4  # robust ground plane (fallback): refits on the points near the last plane
    plane_inlier_m: tuple[float, float] = (-0.3, 0.2)  # residual band of ground returns for the refit
    plane_seed_percentile: float = 20.0  # the first fit uses the lowest 20% of points in range


# ---------------------------------------------------------------- reading


def sweep_timestamps(log_dir: Path | str) -> list[int]:
    """Timestamps (ns) of the lidar sweeps of an AV2 log, sorted."""
    d = Path(log_dir) / LIDAR_DIR
    if not d.is_dir():
        return []
    return sorted(int(p.stem) for p in d.glob("*.feather") if p.stem.isdigit())


def read_sweep(log_dir: Path | str, timestamp_ns: int) -> np.ndarray:
    """(N, 4) float64 ego-frame x, y, z and raw intensity of one sweep; ValueError naming the file."""
    path = Path(log_dir) / LIDAR_DIR / f"{int(timestamp_ns)}.feather"
    if not path.is_file():
        raise ValueError(f"{path}: no such lidar sweep")
    t = feather.read_table(path)
    missing = [c for c in ("x", "y", "z", "intensity") if c not in t.column_names]
    if missing:
        raise ValueError(f"{path}: lacks columns {', '.join(missing)}")
    pts = np.stack([t.column(c).to_numpy().astype(np.float64) for c in ("x", "y", "z", "intensity")], axis=1)
    return pts[np.isfinite(pts).all(axis=1)]


def _quat_to_matrix(qw: float, qx: float, qy: float, qz: float) -> np.ndarray:
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    w, x, y, z = qw / n, qx / n, qy / n, qz / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def ego_pose_at(log_dir: Path | str, timestamp_ns: int,
                table: dict[str, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
    """city_SE3_egovehicle at a timestamp: (3, 3) rotation and (3,) translation (city = R @ ego + t).

    The exact row when the table has the timestamp, else the nearest row in time (poses run at ~20 Hz+).
    table: the log's `read_av2_pose_table`, when the caller has read it already (else it is read here).
    """
    c = table if table is not None else read_av2_pose_table(log_dir)
    ts = c["timestamp_ns"]
    k = int(np.argmin(np.abs(ts.astype(np.int64) - int(timestamp_ns))))
    rot = _quat_to_matrix(c["qw"][k], c["qx"][k], c["qy"][k], c["qz"][k])
    return rot, np.array([c["tx_m"][k], c["ty_m"][k], c["tz_m"][k]])


def pose_xy_yaw(rot: np.ndarray, t: np.ndarray) -> tuple[float, float, float]:
    """The planar pose (x, y, yaw) of a city_SE3_egovehicle (yaw of the rotation about +z)."""
    return float(t[0]), float(t[1]), float(math.atan2(rot[1, 0], rot[0, 0]))


@dataclass
class GroundRaster:
    """The AV2 ground-height surface of a log: height (m, city frame z) on a grid placed by a Sim2."""

    height: np.ndarray  # (rows, cols) float32, NaN where undefined
    rot: np.ndarray  # (2, 2) Sim2 rotation, city -> image
    t: np.ndarray  # (2,)
    s: float  # image pixels per metre

    @classmethod
    def from_log(cls, log_dir: Path | str) -> GroundRaster | None:
        """The raster of a log folder, or None when the log has none."""
        m = Path(log_dir) / "map"
        npys, sims = sorted(m.glob("*_ground_height_surface____*.npy")), sorted(m.glob("*___img_Sim2_city.json"))
        if not npys or not sims:
            return None
        sim = json.loads(sims[0].read_text())
        try:
            rot = np.asarray(sim["R"], dtype=np.float64).reshape(2, 2)
            return cls(height=np.load(npys[0]).astype(np.float32), rot=rot,
                       t=np.asarray(sim["t"], dtype=np.float64).reshape(2), s=float(sim["s"]))
        except (KeyError, ValueError) as e:
            raise ValueError(f"{sims[0]}: not a Sim2 (needs R (4 numbers), t (2), s): {e}") from None

    def height_at(self, xy_city: np.ndarray) -> np.ndarray:
        """(N, 2) city x, y -> (N,) ground height, NaN outside the raster or where it is undefined."""
        img = (np.asarray(xy_city, dtype=np.float64) @ self.rot.T + self.t) * self.s  # (N, 2) col, row
        ij = np.round(img).astype(np.int64)
        rows, cols = self.height.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < cols) & (ij[:, 1] >= 0) & (ij[:, 1] < rows)
        out = np.full(len(ij), np.nan, dtype=np.float64)
        out[ok] = self.height[ij[ok, 1], ij[ok, 0]]
        return out


# ---------------------------------------------------------------- ground and binning


def fit_ground_plane(points_ego: np.ndarray, cfg: AV2BEVConfig, grid: BEVGrid = DEFAULT_GRID) -> np.ndarray:
    """(N, >=3) ego points -> (3,) plane z = a + b x + c y fitted robustly to the ground returns in range."""
    p = points_ego
    inr = (np.abs(p[:, 0]) <= grid.x_max) & (np.abs(p[:, 1]) <= grid.y_max)
    q = p[inr] if inr.sum() >= 3 else p
    sel = q[:, 2] <= np.percentile(q[:, 2], cfg.plane_seed_percentile)
    coef = np.array([np.median(q[sel, 2]), 0.0, 0.0])
    lo, hi = cfg.plane_inlier_m
    for _ in range(cfg.plane_fit_iters):
        a = np.stack([np.ones(sel.sum()), q[sel, 0], q[sel, 1]], axis=1)
        if len(a) < 3:
            break
        coef = np.linalg.lstsq(a, q[sel, 2], rcond=None)[0]
        res = q[:, 2] - (coef[0] + coef[1] * q[:, 0] + coef[2] * q[:, 1])
        sel = (res >= lo) & (res <= hi)
    return coef


def height_above_ground(points_ego: np.ndarray, rot: np.ndarray, t: np.ndarray, ground: GroundRaster | None,
                        cfg: AV2BEVConfig, grid: BEVGrid = DEFAULT_GRID) -> np.ndarray:
    """(N,) height of each ego point above the local ground (raster where defined, else a fitted plane)."""
    xyz = points_ego[:, :3]
    coef = fit_ground_plane(points_ego, cfg, grid)
    hag = xyz[:, 2] - (coef[0] + coef[1] * xyz[:, 0] + coef[2] * xyz[:, 1])
    if ground is not None:
        city = xyz @ rot.T + t  # (N, 3)
        g = ground.height_at(city[:, :2])
        ok = np.isfinite(g)
        hag[ok] = city[ok, 2] - g[ok]
    return hag


def points_to_bev(points_ego: np.ndarray, hag: np.ndarray, cfg: AV2BEVConfig = AV2BEVConfig(),
                  grid: BEVGrid = DEFAULT_GRID) -> np.ndarray:
    """(N, 4) ego x, y, z, intensity + (N,) height above ground -> (3, H, W) float32 BEV frame."""
    lo, hi = cfg.keep_height_m
    cr = grid.ego_to_pixel(points_ego[:, :2])  # (N, 2) col, row
    col, row = np.floor(cr[:, 0]).astype(np.int64), np.floor(cr[:, 1]).astype(np.int64)
    keep = (col >= 0) & (col < grid.cols) & (row >= 0) & (row < grid.rows) & (hag >= lo) & (hag <= hi)
    flat = row[keep] * grid.cols + col[keep]
    n = grid.rows * grid.cols
    count = np.bincount(flat, minlength=n).astype(np.float64)
    s_int = np.bincount(flat, weights=points_ego[keep, 3], minlength=n)
    s_h = np.bincount(flat, weights=hag[keep], minlength=n)
    seen = count > 0
    denom = np.maximum(count, 1.0)
    out = np.zeros((NUM_CHANNELS, grid.rows, grid.cols), dtype=np.float32)
    out[CH_INTENSITY] = np.where(seen, np.clip(s_int / denom / cfg.intensity_scale, 0.0, 1.0), 0.0).reshape(grid.shape)
    out[CH_HEIGHT] = np.where(seen, np.clip(s_h / denom, *cfg.height_clip_m), 0.0).reshape(grid.shape)
    out[CH_DENSITY] = (np.log1p(count) / math.log1p(cfg.density_full_count)).reshape(grid.shape)
    return out


@dataclass
class AV2Frame:
    frame: np.ndarray  # (3, H, W) float32
    pose: tuple[float, float, float]  # ego x, y, yaw in the city frame
    timestamp_ns: int
    points: np.ndarray  # (N, 4) ego x, y, z, intensity of the sweep
    hag: np.ndarray  # (N,) height above ground of each point


def av2_frame(log_dir: Path | str, timestamp_ns: int, cfg: AV2BEVConfig = AV2BEVConfig(),
              grid: BEVGrid = DEFAULT_GRID, ground: GroundRaster | None = None,
              poses: dict[str, np.ndarray] | None = None) -> AV2Frame:
    """One real sweep of an AV2 log as a BEV frame, with its city-frame pose (ground, poses: the log's
    raster and pose table when the caller holds them, so a log's sweeps read them once)."""
    pts = read_sweep(log_dir, timestamp_ns)
    rot, t = ego_pose_at(log_dir, timestamp_ns, poses)
    g = ground if ground is not None else GroundRaster.from_log(log_dir)
    hag = height_above_ground(pts, rot, t, g, cfg, grid)
    return AV2Frame(frame=points_to_bev(pts, hag, cfg, grid), pose=pose_xy_yaw(rot, t),
                    timestamp_ns=int(timestamp_ns), points=pts, hag=hag)


__all__ = ["AV2BEVConfig", "AV2Frame", "GroundRaster", "av2_frame", "ego_pose_at", "fit_ground_plane",
           "height_above_ground", "points_to_bev", "pose_xy_yaw", "quat_to_yaw", "read_sweep", "sweep_timestamps"]
