"""Real logs end to end (issue 28): a real AV2 sweep over its own, correct map leaves every tile unchanged
and its prior cells mostly reliable; the same log over a copy of the map moved 1.2 m sideways (imported as
another region) collects erroneous evidence. Skips without the shared data.

The log is adcf7d18, the held-out one (the sensor and the recipe were chosen on 7fab2350). Its one sweep is
one frame, and a global cell becomes evidence only when about five frames saw it
(`EvidenceConfig.occupied_min_samples`), so the flow stores no cell of it: the flow's part of the test is
that the correct map leaves no tile suspect or changed. What the frames say is measured on the flow's own
frame source over the imported log: the erroneous share of the observed prior cells, correct vs moved."""

from __future__ import annotations

import math

import pytest
import shapely.affinity
from cli_run import run_cli

from changedet.sensor.av2 import av2_frame, sweep_timestamps
from mapstore.elements import MapElement
from mapstore.importers import ImportResult
from mapstore.importers.av2 import read_av2
from mapstore.store import MapStore

LOG = "adcf7d18-0510-35b0-a2fa-b4cea13a6d76"
SHIFT_M = 1.2  # the prior moved this far to the left of the ego's heading
MAX_ERR_SHARE_CORRECT = 0.10  # erroneous share of the observed prior cells with the correct map, at most
MIN_ERR_SHARE_MOVED = 0.25  # ... with the moved map, at least
MIN_RATIO = 3.0  # and the moved map reads at least this many times the correct map's share


def _moved(res: ImportResult, dx: float, dy: float) -> ImportResult:
    els = [MapElement(e.id, e.cls, shapely.affinity.translate(e.geom, dx, dy), dict(e.attrs)) for e in res.elements]
    return ImportResult(res.region, els, res.lanes, res.sd_roads, res.source + " moved")


def _run(tmp_path, av2_dir, capsys, region: str, shift_m: float) -> tuple[float, dict[str, int]]:
    """Import the (moved) map and the log as `region`, run the nightly flow; (erroneous share of the observed
    prior cells in the log's frames, {tile state: count})."""
    import numpy as np

    from changedet.frames.logs import read_log
    from changedet.frames.network import ModelFrameSource
    from changedet.frames.outputs import ERR
    from flows.nightly import run_nightly
    from mapstore.window import WindowIndex

    db, logs = tmp_path / f"{region}.duckdb", tmp_path / f"logs-{region}"
    res = read_av2(av2_dir / LOG, region)
    if shift_m:
        _, _, yaw = av2_frame(av2_dir / LOG, sweep_timestamps(av2_dir / LOG)[0]).pose
        res = _moved(res, -math.sin(yaw) * shift_m, math.cos(yaw) * shift_m)
    with MapStore.open(db) as st:
        st.import_result(res, region=region)
    code, _, err = run_cli(["logs", "import", "av2", av2_dir / LOG, "--db", db, "--region", region, "--out", logs], capsys)
    assert code == 0, err
    rep = run_nightly(db, logs, frames="model", out=tmp_path / f"run-{region}")
    assert rep["logs"]["ingested"] == 1, rep["logs"]
    with MapStore.open(db, read_only=True) as st:
        states = dict(st.con.execute("SELECT state, count(*) FROM tile_state WHERE region = ? GROUP BY state",
                                     [region]).fetchall())
    frames = ModelFrameSource().frames(read_log(logs / LOG), WindowIndex(res.elements))
    cells = [(f.pace_probs.argmax(axis=0) == ERR)[f.observed & f.prior_occupied] for f in frames]
    return float(np.concatenate(cells).mean()), states


def test_a_real_log_over_its_correct_map_changes_nothing_and_over_a_moved_map_reads_erroneous(
        av2_dir, prefect_harness, tmp_path, capsys):
    if not sweep_timestamps(av2_dir / LOG):
        pytest.skip(f"{LOG} has no lidar sweeps in the shared data")
    right, right_states = _run(tmp_path, av2_dir, capsys, "adcf_right", 0.0)
    wrong, _ = _run(tmp_path, av2_dir, capsys, "adcf_moved", SHIFT_M)
    assert set(right_states) <= {"unchanged"}, right_states  # no suspect, changed or patched tile
    assert right <= MAX_ERR_SHARE_CORRECT, right
    assert wrong >= MIN_ERR_SHARE_MOVED and wrong >= MIN_RATIO * right, (right, wrong)
