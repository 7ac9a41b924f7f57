"""The nightly flow end to end on a small simulated scenario with the ORACLE frame source.

One Prefect harness for the session (tests/conftest.py). The store and logs are copies of the
session's scenario (tests/flow_world.py) plus one corrupt log (truncated sensor file)."""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from flow_world import REGION, snapshot

from changedet import cli, night
from changedet.bench import metrics
from changedet.evidence.process import process_log
from changedet.frames.logs import LogError
from changedet.frames.network import FrameSourceError, ModelFrameSource, OracleFrameSource
from changedet.frames.snapshot import PriorSnapshot
from changedet.synth.simulate import read_truth
from mapstore.store import MapStore

CORRUPT = "corrupt-log"
def _add_corrupt_log(logs: Path) -> None:
    src = min(p for p in logs.iterdir())
    dst = logs / CORRUPT
    shutil.copytree(src, dst)
    meta = json.loads((dst / "meta.json").read_text())
    meta["log_id"] = CORRUPT
    (dst / "meta.json").write_text(json.dumps(meta))
    data = (dst / "sensor.npy").read_bytes()
    (dst / "sensor.npy").write_bytes(data[: len(data) // 2])  # a truncated upload


@pytest.fixture(scope="module")
def night_run(flow_world, prefect_harness, tmp_path_factory):
    """The flow once over the scenario (+ a corrupt log), auto-apply on; then the same night again."""
    from flows.nightly import run_nightly

    base = tmp_path_factory.mktemp("night")
    db, logs = flow_world.copy(base)
    _add_corrupt_log(logs)
    first = run_nightly(db, logs, frames="oracle", auto_apply=True, out=base / "run1")
    after_first = snapshot(db)
    second = run_nightly(db, logs, frames="oracle", auto_apply=True, out=base / "run2")
    return {"db": db, "logs": logs, "base": base, "first": first, "second": second, "after_first": after_first}


def test_flow_ingests_every_good_log_and_quarantines_the_corrupt_one(night_run, flow_world):
    rep = night_run["first"]
    n_good = len(list(flow_world.logs.iterdir()))
    assert rep["logs"]["found"] == n_good + 1
    assert rep["logs"]["ingested"] == n_good and rep["logs"]["quarantined"] == 1 and rep["logs"]["failed"] == 0
    with MapStore.open(night_run["db"], read_only=True) as st:
        rows = dict(st.con.execute("SELECT log_id, status FROM logs").fetchall())
        reason = st.con.execute("SELECT reason FROM logs WHERE log_id = ?", [CORRUPT]).fetchone()[0]
    assert rows.pop(CORRUPT) == "quarantined" and "sensor.npy" in reason and CORRUPT in reason
    assert set(rows.values()) == {"ingested"} and len(rows) == n_good


def test_flow_finds_the_changes_and_applies_vetted_patches(night_run):
    rep = night_run["first"]
    reg = rep["regions"][REGION]
    info = read_truth(night_run["logs"])
    truth, ignore = metrics.truth_tiles(info["changes"])
    detected = {t["tile_id"] for t in reg["changed_tiles"]} | set(reg["patched_tiles"])
    scores = metrics.tile_scores(detected, truth, ignore)
    assert scores.precision == 1.0  # no unchanged tile flagged
    for ev in metrics.event_tiles(info["changes"]):  # every change event found
        assert ev & detected
    applied = [p for p in reg["patches"] if p["status"] == "applied"]
    assert applied and reg["version_after"] == 1 + len(applied)
    assert [v["kind"] for v in reg["versions_created"]] == ["patch"] * len(applied)
    deleted = next(c for c in info["changes"] if c.change_type == "delete_crosswalk")
    with MapStore.open(night_run["db"], read_only=True) as st:
        live = {e.id for e in st.elements(REGION)}
    assert not set(deleted.removed) & live  # the deleted crosswalk is retired from the map


def test_flow_writes_report_geojson_and_artifacts(night_run):
    rep = night_run["first"]
    j, m = (Path(p) for p in rep["run"]["report_files"])
    assert json.loads(j.read_text())["logs"] == rep["logs"]
    text = m.read_text()
    assert "quarantined" in text and CORRUPT in text and f"Region {REGION}" in text
    exports = rep["regions"][REGION]["exports"]
    assert exports
    for e in exports:
        fc = json.loads(Path(e["path"]).read_text())
        assert fc["type"] == "FeatureCollection" and len(fc["features"]) == e["features"] > 0
    assert set(rep["timings_s"]) >= {"discover", "process", "merge", "decide_patch_vet_apply", "export", "total"}
    from prefect.artifacts import Artifact

    art = Artifact.get("nightly-report")
    assert art is not None and "Nightly change detection" in art.data


def test_same_night_twice_changes_nothing(night_run):
    second = night_run["second"]
    assert second["logs"]["new"] == 0 and second["logs"]["ingested"] == 0
    assert snapshot(night_run["db"]) == night_run["after_first"]


def test_steps_are_plain_functions(flow_world, tmp_path):
    """discover / run_log / merge without Prefect; a bad log is a quarantine verdict, not an exception."""
    db, logs = flow_world.copy(tmp_path, logs=[min(p.name for p in flow_world.logs.iterdir())])
    _add_corrupt_log(logs)
    (logs / "no-meta").mkdir()
    with MapStore.open(db) as st:
        disc = night.discover_logs(st, logs)
        assert [q[0] for q in disc.quarantine] == ["no-meta"] and "meta.json" in disc.quarantine[0][2]
        assert min(p.log_id for p in disc.pending) == CORRUPT
        snap = PriorSnapshot.from_store(st, REGION)
        results = [night.run_log(snap, p, OracleFrameSource()) for p in disc.pending]
        assert sorted(r.status for r in results) == ["processed", "quarantined"]
        out = night.merge_results(st, results)
        assert sorted(o.status for o in out) == ["ingested", "quarantined"]
        again = night.merge_results(st, [r for r in results if r.status == "processed"])
        assert [o.status for o in again] == ["skipped"]
    with pytest.raises(ValueError, match="does not exist"), MapStore.open(db) as st:
        night.discover_logs(st, tmp_path / "nowhere")


def test_process_log_is_deterministic_and_pure(flow_world):
    log_dir = min(flow_world.logs.iterdir())
    with MapStore.open(flow_world.prior_db, read_only=True) as st:
        snap = PriorSnapshot.from_store(st, REGION)
    a = process_log(snap, log_dir, OracleFrameSource())
    b = process_log(snap, log_dir, OracleFrameSource())
    assert a.frames > 0 and np.array_equal(a.cell, b.cell) and np.array_equal(a.mean_err, b.mean_err)
    with pytest.raises(LogError):
        process_log(snap, log_dir.parent / "missing", OracleFrameSource())


def test_model_source_without_checkpoint_fails_clearly(tmp_path):
    with pytest.raises(FrameSourceError, match="no model checkpoint.*--frames oracle"):
        ModelFrameSource(tmp_path / "none.pt").check()


def _main(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["changedet", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        cli.main()
        raise SystemExit(0)
    out = capsys.readouterr()
    return int(e.value.code or 0), out.out, out.err


def test_cli_run_error_paths(flow_world, tmp_path, monkeypatch, capsys):
    db, logs = flow_world.prior_db, flow_world.logs
    for args, msg, want in ((["--frames", "bogus"], "--frames must be one of", 2),  # a usage error: exit 2
                            (["--runner", "bogus", "--frames", "oracle"], "unknown task runner", 1),
                            (["--model", tmp_path / "none.pt"], "no model checkpoint", 1),
                            (["--runner", "thread", "--address", "tcp://x:1", "--frames", "oracle"], "--address needs",
                             1)):
        code, _, err = _main(monkeypatch, capsys, "run", "--db", db, "--logs", logs, *args)
        assert code == want and msg in err and err.startswith("error: ") and err.count("\n") == 1, err
    code, _, err = _main(monkeypatch, capsys, "run", "--db", tmp_path / "missing.duckdb", "--logs", logs)
    assert code == 1 and "no store" in err
    code, _, _ = _main(monkeypatch, capsys, "run", "--db", db)
    assert code == 2
