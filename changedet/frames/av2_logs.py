"""Real Argoverse 2 sensor logs -> the pipeline's drive-log format (`changedet logs import av2`).

An AV2 log folder (the format of AV2 and of the TbV change data set) holds
  * ``city_SE3_egovehicle.feather``  ego poses in the AV2 city frame (~200 Hz);
  * ``sensors/lidar/<timestamp_ns>.feather``  lidar sweeps in the ego frame (10 Hz in a full log);
  * ``map/*_ground_height_surface____<CITY>.npy`` + ``*___img_Sim2_city.json``  the ground raster
    (optional), and ``map/log_map_archive_*____<CITY>_city_*.json``, whose name gives the city;
  * ``calibration/`` (optional; the BEV frame needs only the ego-frame points, so it is recorded, not used).

Every sweep kept becomes one frame: its BEV picture from the lidar adapter
(`changedet.sensor.av2.av2_frame`, the same binning the sensor calibration measured) and the ego
pose at the sweep's timestamp, moved from the AV2 city frame into the store region's frame (an identity
when the region is that city frame). Sweeps are thinned to the pipeline's frame rate (a sweep closer in
time than 1 / rate to the last kept one is skipped).

Everything is read and checked before anything is written: missing or unreadable poses, a truncated
feather, a sweep with no pose near its timestamp, a sweep whose pose is outside the region's map; each
is one `AV2LogError` line naming the file, and no log folder is written. The write itself is atomic
(`changedet.frames.logs.write_log`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pyarrow as pa
from pyarrow import feather

import sql as sql_files
from changedet.frames.logs import LogError, LogMeta, Poses, check_log_id, write_log
from changedet.sensor.av2 import GroundRaster, av2_frame, sweep_timestamps
from changedet.sensor.channels import FRAME_RATE_HZ
from changedet.sensor.poses import NS_PER_S, POSE_FILE, interpolate_poses, read_av2_pose_table
from mapstore.crs import AV2_CITY_ORIGINS, Region, av2_city_region
from mapstore.importers.av2 import parse_archive_name
from models.bev import DEFAULT_GRID

SENSOR_KIND = "av2_lidar_bev"  # one of changedet.frames.logs.REAL_SENSOR_KINDS: frames from a real AV2 lidar
CALIBRATION_FILE = Path("calibration") / "egovehicle_SE3_sensor.feather"


class AV2LogError(ValueError):
    """An AV2 log that cannot be converted; the message names the log folder or file."""


@dataclass(frozen=True)
class AV2LogConfig:
    rate_hz: float = FRAME_RATE_HZ  # the pipeline's frame rate (2 Hz); the sweeps between keyframes are
    #                                 accumulated into the next one (changedet.sensor.av2.frame_sweeps)
    max_pose_gap_ms: float = 50.0  # a sweep needs a pose row this close in time (AV2 poses come every ~5 ms)
    region_margin_m: float = DEFAULT_GRID.x_max  # a pose may lie this far outside the region's map extent
    #                                              (half the perception range: the frame still sees the map)


@dataclass
class ConvertedLog:
    log_id: str
    path: Path
    sweeps: int  # lidar sweeps in the AV2 log
    frames: int  # frames written (sweeps kept at the pipeline rate)
    skipped: int  # sweeps closer in time than 1 / rate_hz to the last kept one
    city: str
    region: str
    ground_raster: bool
    calibration: bool

    def summary(self) -> dict:
        return {"log_id": self.log_id, "path": str(self.path), "sweeps": self.sweeps, "frames": self.frames,
                "skipped_by_rate": self.skipped, "city": self.city, "region": self.region,
                "sensor_kind": SENSOR_KIND, "ground_raster": self.ground_raster, "calibration": self.calibration}


def keep_at_rate(timestamps_ns: list[int], rate_hz: float) -> list[int]:
    """The sweeps kept at `rate_hz`: the first, then each one at least 1 / rate_hz after the last kept."""
    if rate_hz <= 0:
        raise ValueError(f"rate must be > 0 Hz, got {rate_hz}")
    period = NS_PER_S / rate_hz
    kept: list[int] = []
    for t in sorted(timestamps_ns):
        if not kept or t - kept[-1] >= period - 1:  # 1 ns slack: sweep clocks are not exact multiples
            kept.append(t)
    return kept


def log_city(log_dir: Path, city: str | None = None) -> str:
    """The AV2 city of a log: `city` when given, else from its map archive's file name."""
    if city is not None:
        c = city.upper()
        if c not in AV2_CITY_ORIGINS:
            raise AV2LogError(f"unknown Argoverse 2 city {city!r}; known: {', '.join(sorted(AV2_CITY_ORIGINS))}")
        return c
    archives = sorted((log_dir / "map").glob("log_map_archive_*.json"))
    if not archives:
        raise AV2LogError(f"{log_dir}: no map/log_map_archive_*.json to tell the city frame of its poses; "
                          f"give the city (--city, one of {', '.join(sorted(AV2_CITY_ORIGINS))})")
    try:
        return parse_archive_name(archives[0])[1]
    except ValueError as e:
        raise AV2LogError(str(e)) from None


def _pose_table(log_dir: Path) -> dict[str, np.ndarray]:
    try:
        table = read_av2_pose_table(log_dir)
    except (OSError, pa.ArrowException) as e:  # before ValueError: pyarrow's ArrowInvalid is one
        raise AV2LogError(f"{log_dir / POSE_FILE}: not a readable feather file ({e})") from None
    except ValueError as e:
        raise AV2LogError(str(e)) from None
    if len(table["timestamp_ns"]) == 0:
        raise AV2LogError(f"{log_dir / POSE_FILE}: holds no poses")
    return table


def poses_at(table: dict[str, np.ndarray], timestamps_ns: list[int], max_gap_ms: float,
             where: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """City-frame x, y, yaw at each timestamp, interpolated between the pose rows around it.

    Returns three (F,) arrays; AV2LogError naming the sweep when no pose row lies within max_gap_ms."""
    ts = table["timestamp_ns"].astype(np.int64)
    q = np.asarray(timestamps_ns, dtype=np.int64)
    k = np.clip(np.searchsorted(ts, q), 1, max(len(ts) - 1, 1))
    lo, hi = ts[k - 1], ts[np.minimum(k, len(ts) - 1)]
    gap_ns = np.minimum(np.abs(q - lo), np.abs(q - hi))
    bad = np.flatnonzero(gap_ns > max_gap_ms * 1e6)
    if len(bad):
        i = int(bad[0])
        if q[i] < ts[0] or q[i] > ts[-1]:
            raise AV2LogError(f"{where / 'sensors' / 'lidar' / f'{int(q[i])}.feather'}: the sweep is outside the "
                              f"pose table's time range ({int(ts[0])}..{int(ts[-1])} ns in {where / POSE_FILE})")
        raise AV2LogError(f"{where / 'sensors' / 'lidar' / f'{int(q[i])}.feather'}: no ego pose within "
                          f"{max_gap_ms:g} ms of the sweep (nearest {gap_ns[i] / 1e6:.0f} ms away; poses cover "
                          f"{int(ts[0])}..{int(ts[-1])} ns)")
    return interpolate_poses(table, q)


def to_region(city: str, region: Region, x: np.ndarray, y: np.ndarray,
              yaw: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """City-frame poses (F,) -> the region's frame: positions through WGS84, yaw from a point 1 m ahead
    (so grid convergence between two projections is kept). Identity when the region is the city frame."""
    src = av2_city_region(city, region.name)
    if src == region:
        return x, y, yaw
    lon, lat = src.to_wgs84(x, y)
    ahead_lon, ahead_lat = src.to_wgs84(x + np.cos(yaw), y + np.sin(yaw))
    rx, ry = region.from_wgs84(lon, lat)
    ax, ay = region.from_wgs84(ahead_lon, ahead_lat)
    return np.asarray(rx), np.asarray(ry), np.arctan2(np.asarray(ay) - ry, np.asarray(ax) - rx)


def region_extent(store, region: str) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of the region's live prior elements; AV2LogError when it has none."""
    xmin, ymin, xmax, ymax, n = store.con.execute(sql_files.query("region_extent"), {"region": region}).fetchone()
    if not n:
        raise AV2LogError(f"region {region!r} has no map elements; import its map first (changedet import)")
    return float(xmin), float(ymin), float(xmax), float(ymax)


def _check_inside(x: np.ndarray, y: np.ndarray, stamps: list[int], extent, margin: float, region: str,
                  log_dir: Path) -> None:
    xmin, ymin, xmax, ymax = extent
    out = np.flatnonzero((x < xmin - margin) | (x > xmax + margin) | (y < ymin - margin) | (y > ymax + margin))
    if len(out):
        i = int(out[0])
        raise AV2LogError(f"{log_dir / 'sensors' / 'lidar' / f'{stamps[i]}.feather'}: the sweep's pose "
                          f"({x[i]:.1f}, {y[i]:.1f}) in region {region!r}'s frame is outside its map "
                          f"(x {xmin:.0f}..{xmax:.0f}, y {ymin:.0f}..{ymax:.0f}, +{margin:g} m); wrong region or city?")


def _check_calibration(log_dir: Path) -> None:
    """A log may come without calibration (the frames need only ego-frame points), but a calibration folder
    without a readable egovehicle_SE3_sensor.feather is a damaged copy: AV2LogError naming the file."""
    if not (log_dir / "calibration").is_dir():
        return
    path = log_dir / CALIBRATION_FILE
    if not path.is_file():
        raise AV2LogError(f"{path}: missing (the log has a calibration folder, so its copy is incomplete)")
    try:
        t = feather.read_table(path)
    except (OSError, pa.ArrowException) as e:
        raise AV2LogError(f"{path}: not a readable feather file ({e})") from None
    missing = [c for c in ("sensor_name", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m") if c not in t.column_names]
    if missing:
        raise AV2LogError(f"{path}: lacks columns {', '.join(missing)}")


def convert_av2_log(log_dir: Path | str, region: Region, extent: tuple[float, float, float, float],
                    out_root: Path | str, cfg: AV2LogConfig = AV2LogConfig(), city: str | None = None,
                    progress: Callable[[int, int], None] | None = None) -> ConvertedLog:
    """One AV2 log folder -> ``out_root/<log id>/`` in the pipeline's log format (see the module docstring).

    region: the store region the frames are for; extent: its map's (xmin, ymin, xmax, ymax);
    progress(k, n) after each sweep is read. Raises AV2LogError (nothing written) for bad input."""
    log_dir = Path(log_dir)
    if not log_dir.is_dir():
        raise AV2LogError(f"{log_dir}: no such AV2 log folder")
    try:
        log_id = check_log_id(log_dir.resolve().name, str(log_dir))
    except LogError as e:
        raise AV2LogError(str(e)) from None
    table = _pose_table(log_dir)
    sweeps = sweep_timestamps(log_dir)
    if not sweeps:
        raise AV2LogError(f"{log_dir}: no lidar sweeps (sensors/lidar/<timestamp_ns>.feather)")
    kept = keep_at_rate(sweeps, cfg.rate_hz)
    c = log_city(log_dir, city)
    x, y, yaw = poses_at(table, kept, cfg.max_pose_gap_ms, log_dir)
    rx, ry, ryaw = to_region(c, region, x, y, yaw)
    _check_inside(rx, ry, kept, extent, cfg.region_margin_m, region.name, log_dir)
    _check_calibration(log_dir)
    try:
        ground = GroundRaster.from_log(log_dir)
    except (OSError, ValueError) as e:
        raise AV2LogError(f"{log_dir / 'map'}: unreadable ground-height raster ({e})") from None
    frames = np.zeros((len(kept), 3, DEFAULT_GRID.rows, DEFAULT_GRID.cols), np.float32)  # (F, 3, H, W)
    for i, ts in enumerate(kept):
        path = log_dir / "sensors" / "lidar" / f"{ts}.feather"
        try:
            frames[i] = av2_frame(log_dir, ts, ground=ground, poses=table, timestamps=sweeps).frame
        except (OSError, pa.ArrowException) as e:  # before ValueError: pyarrow's ArrowInvalid is one
            raise AV2LogError(f"{path}: not a readable feather file ({e})") from None
        except ValueError as e:
            raise AV2LogError(str(e)) from None
        if progress is not None:
            progress(i + 1, len(kept))
    start = datetime.fromtimestamp(kept[0] / NS_PER_S, UTC).isoformat()
    calib = (log_dir / CALIBRATION_FILE).is_file()
    meta = LogMeta(log_id=log_id, region=region.name, vehicle=f"av2-{c.lower()}", start_time=start,
                   sensor_kind=SENSOR_KIND,
                   extra={"source": "argoverse2", "city": c, "av2_log": log_id, "sweeps": len(sweeps),
                          "rate_hz": cfg.rate_hz, "ground_raster": ground is not None, "calibration": calib})
    try:
        path = write_log(Path(out_root) / log_id, meta, Poses(np.asarray(kept, np.int64), rx, ry, ryaw), frames)
    except LogError as e:
        raise AV2LogError(str(e)) from None
    return ConvertedLog(log_id, path, len(sweeps), len(kept), len(sweeps) - len(kept), c, region.name,
                        ground is not None, calib)


__all__ = [
    "SENSOR_KIND",
    "AV2LogConfig",
    "AV2LogError",
    "ConvertedLog",
    "convert_av2_log",
    "keep_at_rate",
    "log_city",
    "poses_at",
    "region_extent",
    "to_region",
]
