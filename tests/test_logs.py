"""Drive-log format: writer/reader round trip, ground truth beside the log, and every kind of bad log."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from changedet.frames.logs import (
    FRAMES_FILE,
    META_FILE,
    OBSERVED_FILE,
    SENSOR_FILE,
    GroundTruth,
    LogError,
    LogMeta,
    Poses,
    ground_truth_dir,
    list_logs,
    read_ground_truth,
    read_log,
    write_ground_truth,
    write_log,
)

F, H, W = 4, 200, 100


def _poses(n: int = F) -> Poses:
    t = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 500_000_000
    return Poses(t, 100.0 + np.arange(n) * 5.0, 50.0 + np.arange(n) * 0.5, np.full(n, 0.1))


def _frames(n: int = F, seed: int = 0) -> np.ndarray:
    return np.random.default_rng(seed).random((n, 3, H, W)).astype(np.float32)


def _write(root: Path, log_id: str = "log-a", n: int = F, observed: bool = True) -> Path:
    frames = _frames(n)
    obs = frames[:, 2] > 0.5 if observed else None
    return write_log(root / log_id, LogMeta(log_id=log_id, region="test_region"), _poses(n), frames, obs)


def test_round_trip(tmp_path: Path) -> None:
    d = _write(tmp_path)
    log = read_log(d)
    assert log.log_id == "log-a" and len(log) == F
    assert log.meta.region == "test_region" and log.meta.sensor_kind == "synthetic_lidar_bev"
    assert log.meta.frame_count == F and log.meta.grid["rows"] == H and log.meta.grid["cols"] == W
    assert isinstance(log.sensor, np.memmap)  # lazy: frames stay on disk
    np.testing.assert_array_equal(log.poses.timestamp_ns, _poses().timestamp_ns)
    np.testing.assert_allclose(log.poses.xy(), _poses().xy())
    np.testing.assert_allclose(log.frame(2), _frames()[2], atol=1e-3)  # float16 storage
    assert log.frame(1).dtype == np.float32
    np.testing.assert_array_equal(log.observed_mask(3), _frames()[3, 2] > 0.5)
    assert list_logs(tmp_path) == [d]


def test_ground_truth_beside_not_inside(tmp_path: Path) -> None:
    d = _write(tmp_path / "logs")
    vecs = [[(0, np.array([[0.0, 1.0], [10.0, 1.0]]), "el-1")], [], [(2, np.array([[0.0, 0.0], [1, 1], [2, 0]]), "el-2")], []]
    gt = GroundTruth(log_id="log-a", vectors=vecs, true_poses=_poses(), changes=[{"kind": "divider_deleted", "ids": ["x"]}])
    gdir = write_ground_truth(d, gt)
    assert not str(gdir.resolve()).startswith(str((tmp_path / "logs").resolve()) + "/")  # outside the logs root
    assert gdir == ground_truth_dir(d)
    assert sorted(p.name for p in d.iterdir()) == sorted([META_FILE, FRAMES_FILE, SENSOR_FILE, OBSERVED_FILE])
    assert list_logs(tmp_path / "logs") == [d]
    back = read_ground_truth(d)
    assert back.log_id == "log-a" and len(back.vectors) == F
    assert back.vectors[0][0][0] == 0 and back.vectors[0][0][2] == "el-1"
    np.testing.assert_allclose(back.vectors[2][0][1], vecs[2][0][1])
    assert back.changes == gt.changes
    np.testing.assert_allclose(back.true_poses.x, _poses().x)
    with pytest.raises(LogError, match="log-b"):
        read_ground_truth(_write(tmp_path / "logs", "log-b"))


# ---------------------------------------------------------------- bad logs: one corruption each


def _set_meta(d: Path, **kv) -> None:
    meta = json.loads((d / META_FILE).read_text())
    meta.update(kv)
    (d / META_FILE).write_text(json.dumps(meta))


def _rewrite_table(d: Path, **cols) -> None:
    t = pq.read_table(d / FRAMES_FILE).to_pydict()
    t.update(cols)
    pq.write_table(pa.table(t), d / FRAMES_FILE)


def _nan_pose(d):
    x = np.array(pq.read_table(d / FRAMES_FILE).column("x").to_numpy())
    x[2] = np.nan
    _rewrite_table(d, x=x)


def _inf_yaw(d):
    yaw = np.array(pq.read_table(d / FRAMES_FILE).column("yaw").to_numpy())
    yaw[1] = np.inf
    _rewrite_table(d, yaw=yaw)


def _backwards_time(d):
    ts = np.array(pq.read_table(d / FRAMES_FILE).column("timestamp_ns").to_numpy())
    ts[3] = ts[1]
    _rewrite_table(d, timestamp_ns=ts)


def _drop_last_row(d):
    t = pq.read_table(d / FRAMES_FILE)
    pq.write_table(t.slice(0, F - 1), d / FRAMES_FILE)
    _set_meta(d, frame_count=F - 1)  # table and meta agree; sensor.npy still has F frames


def _truncate_npy(d):
    b = (d / SENSOR_FILE).read_bytes()
    (d / SENSOR_FILE).write_bytes(b[: len(b) // 2])


def _wrong_dtype(d):
    np.save(d / SENSOR_FILE, _frames().astype(np.float32))


def _wrong_shape(d):
    np.save(d / SENSOR_FILE, np.zeros((F, 3, H, W - 1), np.float16))


def _bad_frame_index(d):
    _rewrite_table(d, frame=np.array([0, 1, 3, 4], np.int32))


BAD_LOGS = {
    "missing meta": (lambda d: (d / META_FILE).unlink(), "missing meta.json", None),
    "meta not json": (lambda d: (d / META_FILE).write_text("{oops"), "not valid JSON", None),
    "meta lacks keys": (lambda d: (d / META_FILE).write_text(json.dumps({"log_id": "log-a"})), "lacks", None),
    "log id with separator": (lambda d: _set_meta(d, log_id="../evil"), "path separators", None),
    "log id with dots": (lambda d: _set_meta(d, log_id="a..b"), "'..'", None),
    "unknown sensor kind": (lambda d: _set_meta(d, sensor_kind="camera"), "sensor_kind", None),
    "bad start time": (lambda d: _set_meta(d, start_time="yesterday"), "ISO 8601", None),
    "missing frames table": (lambda d: (d / FRAMES_FILE).unlink(), "missing frames.parquet", None),
    "corrupt frames table": (lambda d: (d / FRAMES_FILE).write_bytes(b"PAR1 garbage garbage"), "corrupt", None),
    "nan pose": (_nan_pose, "NaN or inf", 2),
    "inf yaw": (_inf_yaw, "NaN or inf", 1),
    "timestamps not increasing": (_backwards_time, "strictly increasing", 2),
    "frame index gap": (_bad_frame_index, "frame index", 2),
    "meta count mismatch": (lambda d: _set_meta(d, frame_count=F + 2), "says 6 frames", F),
    "sensor frames do not match table": (_drop_last_row, "holds 4 frames but the frame table has 3", 3),
    "missing sensor": (lambda d: (d / SENSOR_FILE).unlink(), "missing sensor.npy", None),
    "truncated sensor": (_truncate_npy, "corrupt or truncated", None),
    "wrong sensor dtype": (_wrong_dtype, "dtype float32", None),
    "wrong sensor shape": (_wrong_shape, "shape", None),
    "wrong observed shape": (lambda d: np.save(d / OBSERVED_FILE, np.zeros((F, H, 3), bool)), "observed.npy has shape", None),
}


@pytest.mark.parametrize("kind", list(BAD_LOGS))
def test_reader_rejects_bad_log(tmp_path: Path, kind: str) -> None:
    corrupt, message, frame = BAD_LOGS[kind]
    d = _write(tmp_path)
    corrupt(d)
    with pytest.raises(LogError) as e:
        read_log(d)
    msg = str(e.value)
    assert "log-a" in msg or "evil" in msg or "a..b" in msg, msg  # names the log
    assert message in msg, msg
    if frame is not None:
        assert f"frame {frame}" in msg, msg


def test_reader_rejects_poses_outside_region(tmp_path: Path) -> None:
    d = _write(tmp_path)
    read_log(d, region_bounds=(0, 0, 1000, 1000))
    with pytest.raises(LogError, match=r"log log-a: frame 2: pose .* outside the region bounds"):
        read_log(d, region_bounds=(0, 0, 109, 1000))  # x = 100, 105, 110, ...


def test_reader_rejects_missing_folder_and_misnamed_folder(tmp_path: Path) -> None:
    with pytest.raises(LogError, match="no log folder"):
        read_log(tmp_path / "nope")
    d = _write(tmp_path)
    moved = d.rename(tmp_path / "other-name")
    with pytest.raises(LogError, match="folder must be named after the log id"):
        read_log(moved)


def test_nan_sensor_frame_named_on_access(tmp_path: Path) -> None:
    d = _write(tmp_path)
    arr = np.load(d / SENSOR_FILE)
    arr[3, 1, 5, 5] = np.nan
    np.save(d / SENSOR_FILE, arr)
    log = read_log(d)  # lazy: the header is fine
    log.frame(2)
    with pytest.raises(LogError, match="log log-a: frame 3: sensor frame holds NaN"):
        log.frame(3)


@pytest.mark.parametrize("log_id", ["a/b", "..", "x..y", "", " pad"])
def test_writer_refuses_unsafe_log_id(tmp_path: Path, log_id: str) -> None:
    with pytest.raises(LogError):
        write_log(tmp_path / "x", LogMeta(log_id=log_id, region="r"), _poses(), _frames())
    assert not any(tmp_path.iterdir())


def test_writer_validates_before_writing(tmp_path: Path) -> None:
    p = _poses()
    p.y[1] = np.nan
    with pytest.raises(LogError, match="log w: frame 1"):
        write_log(tmp_path / "w", LogMeta(log_id="w", region="r"), p, _frames())
    with pytest.raises(LogError, match="frame 3: 3 sensor frames for 4 poses"):
        write_log(tmp_path / "w", LogMeta(log_id="w", region="r"), _poses(), _frames(3))
    bad = _frames()
    bad[2, 0, 0, 0] = np.inf
    with pytest.raises(LogError, match="frame 2: sensor frame holds NaN or inf"):
        write_log(tmp_path / "w", LogMeta(log_id="w", region="r"), _poses(), bad)
    assert not any(tmp_path.iterdir())  # nothing written, not even a temporary folder
