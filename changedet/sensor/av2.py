"""AV2 lidar adapter: real Argoverse 2 sweeps -> the (3, H, W) BEV frame of ``changedet.sensor.channels``.

A frame is the keyframe's sweep and the sweeps before it within one frame interval (up to
``sweeps_per_frame``: at 10 Hz and the pipeline's 2 Hz, five), each moved into the keyframe's ego frame
with the log's poses (motion compensation), as the synthetic renderer accumulates its sweeps. The points
(``sensors/lidar/<timestamp_ns>.feather``, columns x, y, z, intensity, ... in the ego frame of their
sweep) are binned on the BEV grid of ``models.bev``:
  0  intensity: mean raw intensity of the cell's points / ``intensity_scale`` (the AV2 uint8 scale / 100),
     then normalised against the frame's own road (``changedet.sensor.channels.normalise_intensity``, the
     rule the renderer applies too);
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

from changedet.sensor.channels import (
    CH_DENSITY,
    CH_HEIGHT,
    CH_INTENSITY,
    FRAME_RATE_HZ,
    NUM_CHANNELS,
    IntensityNorm,
    normalise_intensity,
)
from changedet.sensor.poses import NS_PER_S, quat_to_yaw, read_av2_pose_table
from changedet.sensor.synthetic import SensorConfig
from models.bev import DEFAULT_GRID, BEVGrid

LIDAR_DIR = Path("sensors") / "lidar"


@dataclass(frozen=True)
class AV2BEVConfig:
    intensity_scale: float = 100.0  # raw uint8 / 100: AV2 paint returns (~90-115) -> ~1, asphalt (~8) -> 0.08
    norm: IntensityNorm = IntensityNorm()  # then the road median -> one level, whatever the lidar's scale
    sweeps_per_frame: int = SensorConfig().sweeps_per_frame  # as the renderer: the sweeps of one frame interval
    frame_rate_hz: float = FRAME_RATE_HZ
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
    bad = ~np.isfinite(pts).all(axis=1)
    if bad.any():
        raise ValueError(f"{path}: {int(bad.sum())} of {len(pts)} points have a non-finite x, y, z or intensity "
                         f"(first at row {int(np.flatnonzero(bad)[0])})")
    return pts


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
    out[CH_INTENSITY] = np.where(seen, s_int / denom / cfg.intensity_scale, 0.0).reshape(grid.shape)
    out[CH_HEIGHT] = np.where(seen, np.clip(s_h / denom, *cfg.height_clip_m), 0.0).reshape(grid.shape)
    out[CH_DENSITY] = (np.log1p(count) / math.log1p(cfg.density_full_count)).reshape(grid.shape)
    return out


@dataclass
class AV2Frame:
    frame: np.ndarray  # (3, H, W) float32
    pose: tuple[float, float, float]  # ego x, y, yaw in the city frame (of the keyframe's sweep)
    timestamp_ns: int
    points: np.ndarray  # (N, 4) x, y, z, intensity of every accumulated point, in the keyframe's ego frame
    hag: np.ndarray  # (N,) height above ground of each point
    sweeps: int = 1  # sweeps accumulated
    intensity_gain: float = 1.0  # raw intensity -> channel 0 (1 / intensity_scale times the normalisation's gain)


def frame_sweeps(timestamps_ns: list[int], timestamp_ns: int, cfg: AV2BEVConfig = AV2BEVConfig()) -> list[int]:
    """The sweeps of the frame whose keyframe is `timestamp_ns`: up to sweeps_per_frame - 1 sweeps before it
    within one frame interval (1 / frame_rate_hz), oldest first, then the keyframe."""
    period = NS_PER_S / cfg.frame_rate_hz
    before = sorted(t for t in timestamps_ns if timestamp_ns - period < t < timestamp_ns)
    keep = max(cfg.sweeps_per_frame - 1, 0)
    return (before[len(before) - keep:] if keep else []) + [int(timestamp_ns)]


def av2_frame(log_dir: Path | str, timestamp_ns: int, cfg: AV2BEVConfig = AV2BEVConfig(),
              grid: BEVGrid = DEFAULT_GRID, ground: GroundRaster | None = None,
              poses: dict[str, np.ndarray] | None = None, timestamps: list[int] | None = None) -> AV2Frame:
    """One frame of an AV2 log: the keyframe sweep `timestamp_ns` with the sweeps before it in its interval
    (`frame_sweeps`), motion-compensated into the keyframe's ego frame, binned and normalised.

    ground, poses, timestamps: the log's raster, pose table and sweep list when the caller holds them (a log's
    frames read them once). IntensityScaleWarning when the road reads far off the expected scale."""
    table = poses if poses is not None else read_av2_pose_table(log_dir)
    stamps = timestamps if timestamps is not None else sweep_timestamps(log_dir)
    g = ground if ground is not None else GroundRaster.from_log(log_dir)
    rot_k, t_k = ego_pose_at(log_dir, timestamp_ns, table)
    pts_all, hag_all = [], []
    used = frame_sweeps(stamps, int(timestamp_ns), cfg)
    for ts in used:
        pts = read_sweep(log_dir, ts)
        rot, t = ego_pose_at(log_dir, ts, table)
        hag_all.append(height_above_ground(pts, rot, t, g, cfg, grid))
        if ts != int(timestamp_ns):  # ego(ts) -> city -> ego(keyframe): city = R @ ego + t
            xyz = (pts[:, :3] @ rot.T + t - t_k) @ rot_k
            pts = np.column_stack([xyz, pts[:, 3]])
        pts_all.append(pts)
    pts, hag = np.concatenate(pts_all), np.concatenate(hag_all)
    frame = points_to_bev(pts, hag, cfg, grid)
    where = str(Path(log_dir) / LIDAR_DIR / f"{int(timestamp_ns)}.feather")
    gain = normalise_intensity(frame, cfg.norm, where)
    return AV2Frame(frame=frame, pose=pose_xy_yaw(rot_k, t_k), timestamp_ns=int(timestamp_ns), points=pts, hag=hag,
                    sweeps=len(used), intensity_gain=gain / cfg.intensity_scale)


__all__ = ["AV2BEVConfig", "AV2Frame", "GroundRaster", "av2_frame", "ego_pose_at", "fit_ground_plane", "frame_sweeps",
           "height_above_ground", "points_to_bev", "pose_xy_yaw", "quat_to_yaw", "read_sweep", "sweep_timestamps"]
