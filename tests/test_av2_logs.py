"""`changedet logs import av2`: real Argoverse 2 sensor logs into the pipeline's log format, and the
nightly flow over them (skips without the shared data).

Bad input (missing poses, a truncated sweep, a sweep with no pose near it, a log outside the region)
is one clear line, exit code 1, and no log folder is written."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
from cli_run import run_cli
from pyarrow import feather

from changedet.frames.logs import read_log
from changedet.sensor.av2 import av2_frame, ego_pose_at, pose_xy_yaw, sweep_timestamps

LOG_7FAB = "7fab2350-7eaf-3b7e-a39d-6937a4c1bede"  # 2 sweeps 0.1 s apart
LOG_ADCF = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"  # 1 sweep
REGION = "av2_pit"


@pytest.fixture(scope="module")
def av2_store(av2_dir, tmp_path_factory):
    """A store with both sensor logs' maps in the PIT city frame, and one with only adcf7d18's map."""
    base = tmp_path_factory.mktemp("av2logs")
    both, only_adcf = base / "both.duckdb", base / "adcf.duckdb"
    from mapstore.importers.av2 import read_av2
    from mapstore.store import MapStore

    for db, logs in ((both, (LOG_7FAB, LOG_ADCF)), (only_adcf, (LOG_ADCF,))):
        with MapStore.open(db) as st:
            for log in logs:
                st.import_result(read_av2(av2_dir / log, REGION), region=REGION)
    return {"both": both, "adcf": only_adcf, "base": base}


def _import(capsys, log_dir, db, out, *extra):
    return run_cli(["logs", "import", "av2", log_dir, "--db", db, "--region", REGION, "--out", out, *extra], capsys)


def _copy_log(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def test_a_real_log_becomes_one_frame_per_sweep_at_the_pipeline_rate(av2_dir, av2_store, tmp_path, capsys):
    code, out, err = _import(capsys, av2_dir / LOG_7FAB, av2_store["both"], tmp_path / "logs")
    assert code == 0, err
    assert "1 frames from 2 lidar sweeps (1 skipped at 2 Hz)" in out
    log = read_log(tmp_path / "logs" / LOG_7FAB)
    assert log.meta.sensor_kind == "av2_lidar_bev" and log.meta.region == REGION and len(log) == 1
    ts = sweep_timestamps(av2_dir / LOG_7FAB)
    assert int(log.poses.timestamp_ns[0]) == ts[0]
    # the pose is the city-frame pose at the sweep (the region is the PIT city frame) ...
    x, y, yaw = pose_xy_yaw(*ego_pose_at(av2_dir / LOG_7FAB, ts[0]))
    assert np.allclose(log.poses.pose(0)[:2], (x, y), atol=0.05) and abs(log.poses.yaw[0] - yaw) < 1e-2
    # ... and the frame is the lidar adapter's BEV of that sweep
    want = av2_frame(av2_dir / LOG_7FAB, ts[0]).frame
    assert np.allclose(log.frame(0), want, atol=2e-3)
    assert log.frame(0)[2].astype(bool).sum() > 1000  # the sweep really lands on the grid

    code, out, err = _import(capsys, av2_dir / LOG_7FAB, av2_store["both"], tmp_path / "logs10", "--rate-hz", "10")
    assert code == 0, err
    assert len(read_log(tmp_path / "logs10" / LOG_7FAB)) == 2


def _one_line_failure(code, out, err, *needles):
    assert code == 1, (out, err)
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], lines[0]


def test_missing_poses_is_one_line_and_writes_nothing(av2_dir, av2_store, tmp_path, capsys):
    log = _copy_log(av2_dir / LOG_ADCF, tmp_path / LOG_ADCF)
    (log / "city_SE3_egovehicle.feather").unlink()
    out_dir = tmp_path / "logs"
    res = _import(capsys, log, av2_store["both"], out_dir)
    _one_line_failure(*res, "city_SE3_egovehicle.feather", "missing")
    assert not out_dir.exists() or not any(out_dir.iterdir())


def test_a_truncated_sweep_is_one_line_and_writes_nothing(av2_dir, av2_store, tmp_path, capsys):
    log = _copy_log(av2_dir / LOG_ADCF, tmp_path / LOG_ADCF)
    sweep = next((log / "sensors" / "lidar").glob("*.feather"))
    data = sweep.read_bytes()
    sweep.write_bytes(data[: len(data) // 3])
    out_dir = tmp_path / "logs"
    res = _import(capsys, log, av2_store["both"], out_dir)
    _one_line_failure(*res, sweep.name)
    assert not out_dir.exists() or not any(out_dir.iterdir())


def test_a_sweep_with_no_pose_near_it_is_refused(av2_dir, av2_store, tmp_path, capsys):
    log = _copy_log(av2_dir / LOG_ADCF, tmp_path / LOG_ADCF)
    ts = sweep_timestamps(log)[0]
    table = feather.read_table(log / "city_SE3_egovehicle.feather")
    keep = np.abs(table.column("timestamp_ns").to_numpy().astype(np.int64) - ts) > 2_000_000_000  # a 4 s hole: the first sweep falls before the table
    feather.write_feather(table.filter(keep), log / "city_SE3_egovehicle.feather")
    out_dir = tmp_path / "logs"
    res = _import(capsys, log, av2_store["both"], out_dir)
    _one_line_failure(*res, f"{ts}.feather", "outside the pose table's time range")
    assert not out_dir.exists() or not any(out_dir.iterdir())


def test_a_log_outside_the_region_is_refused(av2_dir, av2_store, tmp_path, capsys):
    out_dir = tmp_path / "logs"
    res = _import(capsys, av2_dir / LOG_7FAB, av2_store["adcf"], out_dir)  # 7fab lies ~3.7 km from adcf's map
    _one_line_failure(*res, "outside its map", REGION)
    assert not out_dir.exists() or not any(out_dir.iterdir())


def test_unknown_region_and_format_are_refused(av2_dir, av2_store, tmp_path, capsys):
    code, _, err = run_cli(["logs", "import", "av2", av2_dir / LOG_ADCF, "--db", av2_store["both"], "--region",
                            "nowhere", "--out", tmp_path / "l"], capsys)
    assert code == 1 and "unknown region 'nowhere'" in err
    code, _, err = run_cli(["logs", "import", "kitti", av2_dir / LOG_ADCF, "--db", av2_store["both"], "--region",
                            REGION, "--out", tmp_path / "l"], capsys)
    assert code == 1 and "unknown log format 'kitti'" in err


@pytest.mark.slow
def test_the_nightly_flow_ingests_real_sensor_logs(av2_dir, av2_store, prefect_harness, tmp_path, capsys):
    from flows.nightly import run_nightly

    db = tmp_path / "map.duckdb"
    shutil.copy(av2_store["both"], db)
    logs = tmp_path / "logs"
    for log in (LOG_7FAB, LOG_ADCF):
        code, _, err = _import(capsys, av2_dir / log, db, logs)
        assert code == 0, err
    rep = run_nightly(db, logs, frames="model", out=tmp_path / "run")
    assert rep["logs"]["ingested"] == 2 and rep["logs"]["failed"] == 0 and rep["logs"]["quarantined"] == 0
    assert rep["logs"]["frames"] == 2 and rep["logs"]["real_frames"] == 2
    assert "real sensor frames" in (tmp_path / "run" / "report.md").read_text()
