"""The drive-log format: what the pipeline reads from a fleet drive, and its ground truth beside it.

A log is a folder ``<root>/<log_id>/`` holding
  * ``meta.json``       log_id, region, vehicle, start_time (ISO 8601), sensor_kind, grid, frame_count,
                        format_version (and free-form ``extra``);
  * ``frames.parquet``  one row per frame: frame (0..F-1), timestamp_ns (int64, strictly increasing),
                        x, y, yaw (float64, the pose of the ego vehicle in the region frame, metres / rad);
  * ``sensor.npy``      (F, 3, H, W) float16 BEV sensor frames (channels: intensity, height, density),
                        opened memory-mapped so a reader touches only the frames it uses;
  * ``observed.npy``    optional (F, H, W) bool, the cells the sensor saw.

Ground truth of a synthetic log (true vectors per frame in the ego frame, true poses, change records) is
kept OUTSIDE the log folder, in a sibling tree ``<root>.gt/<log_id>/`` (``ground_truth_dir``), so that
nothing the pipeline reads can leak it.

Every defect the reader finds is a ``LogError`` whose message names the log and, where it applies, the
frame. Writers validate first and write into a temporary folder that is renamed at the end, so a failed
write leaves nothing behind.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass, field, is_dataclass
from datetime import datetime
from pathlib import Path
from tokenize import TokenError
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from models.bev import DEFAULT_GRID, BEVGrid

FORMAT_VERSION = 1
SENSOR_KINDS: tuple[str, ...] = ("synthetic_lidar_bev", "av2_lidar_bev")
REAL_SENSOR_KINDS: frozenset[str] = frozenset({"av2_lidar_bev"})  # kinds whose frames are real sensor data
NUM_CHANNELS = 3  # intensity, height above ground, point density (changedet.sensor.synthetic)
SENSOR_DTYPE = np.float16  # half the disk of float32; BEV channels are in [0, a few], 3 significant digits
META_FILE, FRAMES_FILE, SENSOR_FILE, OBSERVED_FILE = "meta.json", "frames.parquet", "sensor.npy", "observed.npy"
GT_SUFFIX = ".gt"  # ground-truth tree name: <logs root> + GT_SUFFIX
POSE_COLUMNS = ("frame", "timestamp_ns", "x", "y", "yaw")
META_KEYS = ("log_id", "region", "vehicle", "start_time", "sensor_kind", "grid", "frame_count", "format_version")


class LogError(ValueError):
    """A drive log that cannot be used; the message names the log and, where it applies, the frame."""


# ---------------------------------------------------------------- data classes


@dataclass
class Poses:
    """Ego poses of F frames in the region frame."""

    timestamp_ns: np.ndarray  # (F,) int64, strictly increasing
    x: np.ndarray  # (F,) float64 metres
    y: np.ndarray  # (F,) float64 metres
    yaw: np.ndarray  # (F,) float64 radians, counter-clockwise from the region's +x axis

    def __post_init__(self) -> None:
        self.timestamp_ns = np.asarray(self.timestamp_ns, dtype=np.int64).reshape(-1)
        self.x = np.asarray(self.x, dtype=np.float64).reshape(-1)
        self.y = np.asarray(self.y, dtype=np.float64).reshape(-1)
        self.yaw = np.asarray(self.yaw, dtype=np.float64).reshape(-1)

    def __len__(self) -> int:
        return len(self.timestamp_ns)

    def xy(self) -> np.ndarray:
        """(F, 2) positions."""
        return np.stack([self.x, self.y], axis=-1)

    def pose(self, i: int) -> tuple[float, float, float]:
        return float(self.x[i]), float(self.y[i]), float(self.yaw[i])


@dataclass
class LogMeta:
    log_id: str
    region: str
    vehicle: str = "sim-0"
    start_time: str = "2024-01-01T00:00:00+00:00"  # ISO 8601
    sensor_kind: str = "synthetic_lidar_bev"
    grid: dict[str, float] = field(default_factory=lambda: grid_dict(DEFAULT_GRID))
    frame_count: int = 0
    format_version: int = FORMAT_VERSION
    extra: dict[str, Any] = field(default_factory=dict)


def grid_dict(grid: BEVGrid) -> dict[str, float]:
    return {"rows": grid.rows, "cols": grid.cols, "res": grid.res, "x_max": grid.x_max, "y_max": grid.y_max}


@dataclass
class DriveLog:
    """A validated drive log; sensor frames stay on disk (memory-mapped) until asked for."""

    path: Path
    meta: LogMeta
    poses: Poses
    sensor: np.ndarray  # (F, 3, H, W) float16, memory-mapped
    observed: np.ndarray | None = None  # (F, H, W) bool, memory-mapped, when the log has it

    @property
    def log_id(self) -> str:
        return self.meta.log_id

    def __len__(self) -> int:
        return len(self.poses)

    def frame(self, i: int) -> np.ndarray:
        """(3, H, W) float32 sensor frame i; LogError naming the frame when it holds NaN/inf."""
        if not 0 <= i < len(self):
            raise LogError(f"log {self.log_id}: frame {i}: out of range (log has {len(self)} frames)")
        f = np.asarray(self.sensor[i], dtype=np.float32)
        if not np.isfinite(f).all():
            raise LogError(f"log {self.log_id}: frame {i}: sensor frame holds NaN or inf")
        return f

    def observed_mask(self, i: int) -> np.ndarray:
        """(H, W) bool: cells observed in frame i (stored mask, else density > 0)."""
        if self.observed is not None:
            return np.asarray(self.observed[i], dtype=bool)
        return self.frame(i)[2] > 0


@dataclass
class GroundTruth:
    """What a synthetic log really saw; kept beside the log, never inside it."""

    log_id: str
    vectors: list[list[tuple[int, np.ndarray, str]]]  # per frame: (cls, (P, 2) ego metres, element id)
    true_poses: Poses | None = None  # poses before pose noise
    changes: list[dict[str, Any]] = field(default_factory=list)  # change records of the world (JSON-able)


# ---------------------------------------------------------------- validation helpers


def check_log_id(log_id: Any, where: str = "") -> str:
    """The log id as a safe folder name; LogError for empty ids, path separators or '..'."""
    if not isinstance(log_id, str) or not log_id.strip():
        raise LogError(f"log {where or '?'}: log_id must be a non-empty string, got {log_id!r}")
    bad = ("/", "\\", os.sep, "\x00")
    if any(b in log_id for b in bad) or ".." in log_id or log_id in (".",) or log_id != log_id.strip():
        raise LogError(f"log {log_id!r}: log_id may not contain path separators, '..' or surrounding spaces")
    return log_id


def _check_poses(name: str, poses: Poses, region_bounds: tuple[float, float, float, float] | None) -> None:
    n = len(poses)
    for arr, col in ((poses.x, "x"), (poses.y, "y"), (poses.yaw, "yaw")):
        if len(arr) != n:
            raise LogError(f"log {name}: pose column {col} has {len(arr)} rows, timestamps have {n}")
        bad = np.flatnonzero(~np.isfinite(arr))
        if len(bad):
            raise LogError(f"log {name}: frame {int(bad[0])}: pose {col} is {arr[bad[0]]} (NaN or inf)")
    if n > 1:
        dt = np.diff(poses.timestamp_ns)
        bad = np.flatnonzero(dt <= 0)
        if len(bad):
            i = int(bad[0]) + 1
            raise LogError(
                f"log {name}: frame {i}: timestamp_ns {int(poses.timestamp_ns[i])} is not after frame {i - 1}'s "
                f"{int(poses.timestamp_ns[i - 1])} (timestamps must be strictly increasing)"
            )
    if region_bounds is not None:
        xmin, ymin, xmax, ymax = region_bounds
        out = np.flatnonzero((poses.x < xmin) | (poses.x > xmax) | (poses.y < ymin) | (poses.y > ymax))
        if len(out):
            i = int(out[0])
            raise LogError(
                f"log {name}: frame {i}: pose ({poses.x[i]:.1f}, {poses.y[i]:.1f}) is outside the region bounds "
                f"({xmin}, {ymin}, {xmax}, {ymax})"
            )


def _check_meta(name: str, meta: dict[str, Any]) -> LogMeta:
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        raise LogError(f"log {name}: {META_FILE} lacks {', '.join(missing)}")
    log_id = check_log_id(meta["log_id"], name)
    if meta["format_version"] != FORMAT_VERSION:
        raise LogError(f"log {log_id}: format_version {meta['format_version']!r} is not {FORMAT_VERSION}")
    if meta["sensor_kind"] not in SENSOR_KINDS:
        raise LogError(f"log {log_id}: sensor_kind {meta['sensor_kind']!r} is not one of {', '.join(SENSOR_KINDS)}")
    if not isinstance(meta["frame_count"], int) or isinstance(meta["frame_count"], bool) or meta["frame_count"] < 0:
        raise LogError(f"log {log_id}: frame_count {meta['frame_count']!r} is not a non-negative integer")
    grid = meta["grid"]
    if not isinstance(grid, dict) or not all(k in grid for k in ("rows", "cols", "res")):
        raise LogError(f"log {log_id}: grid {grid!r} needs rows, cols and res")
    try:
        datetime.fromisoformat(str(meta["start_time"]))
    except ValueError:
        raise LogError(f"log {log_id}: start_time {meta['start_time']!r} is not ISO 8601") from None
    if not isinstance(meta["region"], str) or not meta["region"]:
        raise LogError(f"log {log_id}: region must be a non-empty string")
    return LogMeta(
        log_id=log_id, region=meta["region"], vehicle=str(meta["vehicle"]), start_time=str(meta["start_time"]),
        sensor_kind=meta["sensor_kind"], grid=dict(grid), frame_count=int(meta["frame_count"]),
        format_version=int(meta["format_version"]), extra=dict(meta.get("extra", {})),
    )


def _check_sensor_array(name: str, arr: np.ndarray, n_frames: int, grid: dict[str, Any], what: str) -> None:
    rows, cols = int(grid["rows"]), int(grid["cols"])
    want = (n_frames, NUM_CHANNELS, rows, cols) if what == SENSOR_FILE else (n_frames, rows, cols)
    if arr.ndim != len(want) or tuple(arr.shape[1:]) != want[1:]:
        raise LogError(f"log {name}: {what} has shape {tuple(arr.shape)}, expected (F, {', '.join(map(str, want[1:]))})")
    if arr.shape[0] != n_frames:
        i = min(arr.shape[0], n_frames)
        raise LogError(
            f"log {name}: frame {i}: {what} holds {arr.shape[0]} frames but the frame table has {n_frames}"
        )
    want_dtype = np.dtype(SENSOR_DTYPE) if what == SENSOR_FILE else np.dtype(bool)
    if arr.dtype != want_dtype:
        raise LogError(f"log {name}: {what} has dtype {arr.dtype}, expected {want_dtype}")


# ---------------------------------------------------------------- writing


def _meta_json(meta: LogMeta) -> dict[str, Any]:
    return {
        "log_id": meta.log_id, "region": meta.region, "vehicle": meta.vehicle, "start_time": meta.start_time,
        "sensor_kind": meta.sensor_kind, "grid": meta.grid, "frame_count": meta.frame_count,
        "format_version": meta.format_version, "extra": meta.extra,
    }


def _atomic_dir(final: Path) -> Path:
    final.parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{final.name}.", dir=final.parent))


def _commit_dir(tmp: Path, final: Path) -> None:
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


def write_log(
    log_dir: Path | str,
    meta: LogMeta,
    poses: Poses,
    frames: np.ndarray,
    observed: np.ndarray | None = None,
) -> Path:
    """Write one drive log folder (replacing an old one); validate everything first.

    frames: (F, 3, H, W) float (stored float16). observed: optional (F, H, W) bool.
    ``meta.frame_count`` and ``meta.grid`` are set from the data. Returns the folder.
    """
    log_dir = Path(log_dir)
    name = check_log_id(meta.log_id, str(log_dir))
    if log_dir.name != name:
        raise LogError(f"log {name}: folder name {log_dir.name!r} must equal the log id")
    if meta.sensor_kind not in SENSOR_KINDS:
        raise LogError(f"log {name}: sensor_kind {meta.sensor_kind!r} is not one of {', '.join(SENSOR_KINDS)}")
    try:
        datetime.fromisoformat(meta.start_time)
    except ValueError:
        raise LogError(f"log {name}: start_time {meta.start_time!r} is not ISO 8601") from None
    _check_poses(name, poses, None)
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[1] != NUM_CHANNELS:
        raise LogError(f"log {name}: frames have shape {frames.shape}, expected (F, {NUM_CHANNELS}, H, W)")
    if frames.shape[0] != len(poses):
        raise LogError(f"log {name}: frame {min(frames.shape[0], len(poses))}: {frames.shape[0]} sensor frames "
                       f"for {len(poses)} poses")
    finite = np.isfinite(frames).reshape(len(frames), -1).all(axis=1)
    if not finite.all():
        raise LogError(f"log {name}: frame {int(np.flatnonzero(~finite)[0])}: sensor frame holds NaN or inf")
    grid = dict(meta.grid)
    grid["rows"], grid["cols"] = int(frames.shape[2]), int(frames.shape[3])
    if observed is not None:
        observed = np.asarray(observed, dtype=bool)
        if observed.shape != (frames.shape[0],) + frames.shape[2:]:
            raise LogError(f"log {name}: observed has shape {observed.shape}, expected {(frames.shape[0],) + frames.shape[2:]}")
    meta = LogMeta(**{**asdict(meta), "grid": grid, "frame_count": int(frames.shape[0])})

    tmp = _atomic_dir(log_dir)
    try:
        (tmp / META_FILE).write_text(json.dumps(_meta_json(meta), indent=2))
        table = pa.table({
            "frame": pa.array(np.arange(len(poses), dtype=np.int32)),
            "timestamp_ns": pa.array(poses.timestamp_ns, type=pa.int64()),
            "x": pa.array(poses.x), "y": pa.array(poses.y), "yaw": pa.array(poses.yaw),
        })
        pq.write_table(table, tmp / FRAMES_FILE)
        np.save(tmp / SENSOR_FILE, frames.astype(SENSOR_DTYPE, copy=False))
        if observed is not None:
            np.save(tmp / OBSERVED_FILE, observed)
        _commit_dir(tmp, log_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return log_dir


# ---------------------------------------------------------------- reading


def _load_npy(name: str, path: Path) -> np.ndarray:
    if not path.is_file():
        raise LogError(f"log {name}: missing {path.name}")
    try:
        return np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError, SyntaxError, TokenError, OverflowError, TypeError, KeyError,
            RecursionError, MemoryError) as e:  # truncated data; a bad header (numpy parses it with tokenize/ast)
        raise LogError(f"log {name}: {path.name} is corrupt or truncated ({e})") from None


def read_log(log_dir: Path | str, region_bounds: tuple[float, float, float, float] | None = None) -> DriveLog:
    """Open and validate one log folder; sensor frames are memory-mapped (read lazily).

    region_bounds: (xmin, ymin, xmax, ymax) of the region frame; poses outside are an error.
    """
    log_dir = Path(log_dir)
    name = log_dir.name or str(log_dir)
    if not log_dir.is_dir():
        raise LogError(f"log {name}: no log folder at {log_dir}")
    meta_path = log_dir / META_FILE
    if not meta_path.is_file():
        raise LogError(f"log {name}: missing {META_FILE}")
    try:
        raw = json.loads(meta_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise LogError(f"log {name}: {META_FILE} is not valid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise LogError(f"log {name}: {META_FILE} must hold a JSON object")
    meta = _check_meta(name, raw)
    if meta.log_id != log_dir.name:
        raise LogError(f"log {meta.log_id}: lives in folder {log_dir.name!r}; the folder must be named after the log id")
    name = meta.log_id

    fpath = log_dir / FRAMES_FILE
    if not fpath.is_file():
        raise LogError(f"log {name}: missing {FRAMES_FILE}")
    try:
        table = pq.read_table(fpath)
    except (pa.ArrowException, OSError) as e:
        raise LogError(f"log {name}: {FRAMES_FILE} is corrupt or truncated ({e})") from None
    missing = [c for c in POSE_COLUMNS if c not in table.column_names]
    if missing:
        raise LogError(f"log {name}: {FRAMES_FILE} lacks columns {', '.join(missing)}")
    for col in POSE_COLUMNS:
        if table.column(col).null_count:
            i = int(np.flatnonzero(table.column(col).is_null().to_numpy(zero_copy_only=False))[0])
            raise LogError(f"log {name}: frame {i}: {col} is null")
    try:
        fr = table.column("frame").to_numpy().astype(np.int64)
        ts = table.column("timestamp_ns").to_numpy()
        if not np.issubdtype(ts.dtype, np.integer):
            raise LogError(f"log {name}: {FRAMES_FILE}: timestamp_ns has type {ts.dtype}, expected int64")
        poses = Poses(ts, *(table.column(c).to_numpy().astype(np.float64) for c in ("x", "y", "yaw")))
    except (pa.ArrowException, TypeError, ValueError) as e:
        if isinstance(e, LogError):
            raise
        raise LogError(f"log {name}: {FRAMES_FILE} has unusable columns ({e})") from None
    wrong = np.flatnonzero(fr != np.arange(len(fr)))
    if len(wrong):
        i = int(wrong[0])
        raise LogError(f"log {name}: frame {i}: frame index {int(fr[i])} (frames must be numbered 0..F-1 in order)")
    if len(poses) != meta.frame_count:
        i = min(len(poses), meta.frame_count)
        raise LogError(f"log {name}: frame {i}: {META_FILE} says {meta.frame_count} frames, "
                       f"{FRAMES_FILE} has {len(poses)}")
    _check_poses(name, poses, region_bounds)

    sensor = _load_npy(name, log_dir / SENSOR_FILE)
    _check_sensor_array(name, sensor, len(poses), meta.grid, SENSOR_FILE)
    observed = None
    if (log_dir / OBSERVED_FILE).exists():
        observed = _load_npy(name, log_dir / OBSERVED_FILE)
        _check_sensor_array(name, observed, len(poses), meta.grid, OBSERVED_FILE)
    return DriveLog(path=log_dir, meta=meta, poses=poses, sensor=sensor, observed=observed)


def list_logs(root: Path | str) -> list[Path]:
    """Log folders under a logs root (folders holding meta.json), sorted by name."""
    root = Path(root)
    return sorted(p for p in root.iterdir() if p.is_dir() and (p / META_FILE).is_file() and not p.name.startswith("."))


# ---------------------------------------------------------------- ground truth (beside the log)


def ground_truth_dir(log_dir: Path | str) -> Path:
    """Where the ground truth of ``<root>/<log_id>`` lives: ``<root>.gt/<log_id>`` (outside the logs root)."""
    log_dir = Path(log_dir).resolve()
    root = log_dir.parent
    return root.parent / (root.name + GT_SUFFIX) / log_dir.name


def _jsonable(obj: Any) -> Any:
    if is_dataclass(obj) and not isinstance(obj, type):
        return _jsonable(asdict(obj))
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "__geo_interface__"):
        return obj.__geo_interface__
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


def write_ground_truth(log_dir: Path | str, gt: GroundTruth) -> Path:
    """Write a log's ground truth into ``ground_truth_dir(log_dir)``; returns that folder."""
    log_dir = Path(log_dir)
    name = check_log_id(gt.log_id, str(log_dir))
    if log_dir.name != name:
        raise LogError(f"log {name}: ground truth for folder {log_dir.name!r} must carry the same log id")
    frames, eids, classes, xs, ys = [], [], [], [], []
    for f, vecs in enumerate(gt.vectors):
        for v, (cls, pts, eid) in enumerate(vecs):
            pts = np.asarray(pts, dtype=np.float64)
            if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2 or not np.isfinite(pts).all():
                raise LogError(f"log {name}: frame {f}: ground-truth vector {v} ({eid}) needs finite (P>=2, 2) points")
            frames.append(f)
            eids.append(str(eid))
            classes.append(int(cls))
            xs.append(pts[:, 0].astype(np.float32))
            ys.append(pts[:, 1].astype(np.float32))
    final = ground_truth_dir(log_dir)
    tmp = _atomic_dir(final)
    try:
        table = pa.table({
            "frame": pa.array(frames, type=pa.int32()), "element_id": pa.array(eids, type=pa.string()),
            "cls": pa.array(classes, type=pa.int8()),
            "xs": pa.array(xs, type=pa.list_(pa.float32())), "ys": pa.array(ys, type=pa.list_(pa.float32())),
        })
        pq.write_table(table, tmp / "vectors.parquet")
        info = {"log_id": name, "frame_count": len(gt.vectors), "changes": _jsonable(gt.changes)}
        (tmp / "truth.json").write_text(json.dumps(info, indent=2))
        if gt.true_poses is not None:
            p = gt.true_poses
            pq.write_table(pa.table({"timestamp_ns": pa.array(p.timestamp_ns, type=pa.int64()), "x": p.x, "y": p.y,
                                     "yaw": p.yaw}), tmp / "true_poses.parquet")
        _commit_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_ground_truth(log_dir: Path | str) -> GroundTruth:
    """Read what ``write_ground_truth`` wrote for this log folder; LogError when it is missing or corrupt."""
    log_dir = Path(log_dir)
    d = ground_truth_dir(log_dir)
    name = log_dir.name
    if not (d / "truth.json").is_file() or not (d / "vectors.parquet").is_file():
        raise LogError(f"log {name}: no ground truth at {d}")
    try:
        info = json.loads((d / "truth.json").read_text())
        table = pq.read_table(d / "vectors.parquet").to_pydict()
    except (json.JSONDecodeError, pa.ArrowException, OSError) as e:
        raise LogError(f"log {name}: ground truth at {d} is corrupt ({e})") from None
    vectors: list[list[tuple[int, np.ndarray, str]]] = [[] for _ in range(int(info["frame_count"]))]
    for f, eid, cls, xs, ys in zip(table["frame"], table["element_id"], table["cls"], table["xs"], table["ys"]):
        if not 0 <= f < len(vectors):
            raise LogError(f"log {name}: frame {f}: ground-truth vector beyond frame_count {len(vectors)}")
        vectors[f].append((int(cls), np.stack([np.asarray(xs, np.float64), np.asarray(ys, np.float64)], -1), eid))
    true_poses = None
    if (d / "true_poses.parquet").is_file():
        t = pq.read_table(d / "true_poses.parquet").to_pydict()
        true_poses = Poses(t["timestamp_ns"], t["x"], t["y"], t["yaw"])
    return GroundTruth(log_id=info["log_id"], vectors=vectors, true_poses=true_poses, changes=info.get("changes", []))
