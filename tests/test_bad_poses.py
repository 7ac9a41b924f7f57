"""`changedet logs import av2` refuses a pose table whose timestamps go backwards or repeat (issue 29): before,
such a log was converted (exit 0) with a frame placed ~20 m off. One line naming the file and the row, exit 1,
no log folder written, the store unchanged (the check itself is changedet.sensor.poses.read_av2_pose_table).
Skips without the shared AV2 data."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pytest
from pyarrow import feather
from test_av2_logs import LOG_ADCF, _copy_log, _import, _one_line_failure, av2_store  # noqa: F401 (fixture)
from test_bad_inputs import checksum

POSE_FILE = "city_SE3_egovehicle.feather"


def _rewrite_timestamps(path, change) -> None:
    t = feather.read_table(path)
    ts = t.column("timestamp_ns").to_numpy().astype(np.int64).copy()
    change(ts)
    i = t.column_names.index("timestamp_ns")
    feather.write_feather(t.set_column(i, "timestamp_ns", pa.array(ts, t.schema.field(i).type)), path)


def _swap_rows(ts: np.ndarray) -> None:
    k = len(ts) // 2
    ts[k], ts[k + 1] = ts[k + 1], ts[k]


def _repeat_row(ts: np.ndarray) -> None:
    k = len(ts) // 2
    ts[k + 1] = ts[k]


@pytest.mark.parametrize("change,words", [(_swap_rows, "goes back in time"), (_repeat_row, "repeats")],
                         ids=["backwards", "duplicated"])
def test_unordered_pose_timestamps_are_refused(av2_dir, av2_store, tmp_path, capsys, change, words):  # noqa: F811
    log = _copy_log(av2_dir / LOG_ADCF, tmp_path / LOG_ADCF)
    _rewrite_timestamps(log / POSE_FILE, change)
    db = av2_store["both"]
    before = checksum(db)
    out_dir = tmp_path / "logs"
    res = _import(capsys, log, db, out_dir)
    _one_line_failure(*res, str(log / POSE_FILE), words, "strictly ordered in time")
    assert not out_dir.exists() or not any(out_dir.iterdir())
    assert checksum(db) == before
