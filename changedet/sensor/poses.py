"""Real ego poses: the AV2 pose table (``city_SE3_egovehicle.feather``) read, checked and interpolated.

The table is what places every real sweep in the city frame and what motion-compensates the sweeps
accumulated into one frame, so a table that is not strictly ordered in time is refused: a timestamp
that goes backwards or repeats places a frame metres off without any other sign (issue 29).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from pyarrow import feather

NS_PER_S = 1_000_000_000
POSE_FILE = "city_SE3_egovehicle.feather"
POSE_COLUMNS = ("timestamp_ns", "qw", "qx", "qy", "qz", "tx_m", "ty_m", "tz_m")


def quat_to_yaw(qw: np.ndarray, qx: np.ndarray, qy: np.ndarray, qz: np.ndarray) -> np.ndarray:
    """(N,) yaw (rad, about +z) of unit quaternions (scalar first)."""
    return np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))


def read_av2_pose_table(log_dir: Path | str) -> dict[str, np.ndarray]:
    """The columns of ``city_SE3_egovehicle.feather``, each (N,); ValueError naming the file when it is
    missing, lacks a column, holds a non-finite value, or its timestamps are not strictly increasing."""
    path = Path(log_dir) / POSE_FILE
    if not path.is_file():
        raise ValueError(f"{path}: missing (an AV2 log folder holds {POSE_FILE})")
    t = feather.read_table(path)
    missing = [c for c in POSE_COLUMNS if c not in t.column_names]
    if missing:
        raise ValueError(f"{path}: lacks columns {', '.join(missing)}")
    cols = {c: t.column(c).to_numpy() for c in POSE_COLUMNS}
    for c in POSE_COLUMNS[1:]:
        bad = np.flatnonzero(~np.isfinite(cols[c].astype(np.float64)))
        if len(bad):
            raise ValueError(f"{path}: row {int(bad[0])} has a non-finite {c}")
    ts = cols["timestamp_ns"].astype(np.int64)
    step = np.diff(ts)
    bad = np.flatnonzero(step <= 0)
    if len(bad):
        k = int(bad[0]) + 1
        what = "repeats" if step[k - 1] == 0 else "goes back in time"
        raise ValueError(f"{path}: timestamp_ns {what} at row {k} ({int(ts[k - 1])} then {int(ts[k])}); "
                         f"poses must be strictly ordered in time")
    return cols


def interpolate_poses(table: dict[str, np.ndarray], timestamps_ns: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """City-frame x, y, yaw ((F,) each) of a `read_av2_pose_table` table at (F,) timestamps: x, y linear
    between rows, yaw through the unwrapped angle (no jump at +-pi)."""
    ts = table["timestamp_ns"].astype(np.int64)
    q = np.asarray(timestamps_ns, dtype=np.int64)
    yaw = np.unwrap(quat_to_yaw(table["qw"], table["qx"], table["qy"], table["qz"]))
    rel, q_rel = (ts - ts[0]).astype(np.float64), (q - ts[0]).astype(np.float64)
    x = np.interp(q_rel, rel, table["tx_m"])
    y = np.interp(q_rel, rel, table["ty_m"])
    return x, y, np.angle(np.exp(1j * np.interp(q_rel, rel, yaw)))


__all__ = ["NS_PER_S", "POSE_COLUMNS", "POSE_FILE", "interpolate_poses", "quat_to_yaw", "read_av2_pose_table"]
