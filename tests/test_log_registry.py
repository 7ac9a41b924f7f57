"""Quarantine has a way back (issue 29): `changedet logs list` shows each registered log's state and reason,
`changedet logs retry LOG_ID | --all` releases quarantined logs for the next run, a quarantined log whose files
changed since (its fingerprint differs) is retried by the next run on its own, and `changedet run` exits non-zero
when every new log of the night was quarantined. Schema migration 006 adds the fingerprint; an older store's
quarantined rows keep working (retried by hand only).

The nights here are the plain functions of `changedet.night` (tests/crash_worker.run_night) - the Prefect flow
calls the same ones (`register_discovery` included) - so no Prefect server is started.
"""

from __future__ import annotations

import json
from pathlib import Path

import crash_worker
import numpy as np
import pytest
from cli_run import run
from test_bad_inputs import F, _log, checksum, one_line_error, proc_db  # noqa: F401 (fixture)

from changedet import night
from changedet.frames.logs import SENSOR_FILE, GroundTruth, write_ground_truth
from changedet.frames.network import OracleFrameSource
from changedet.frames.snapshot import PriorSnapshot
from mapstore.store import MapStore


def _good_log(root: Path, name: str) -> Path:
    """A hand-made log (tests/test_bad_inputs._log) with its (empty) ground truth, so oracle frames ingest it."""
    d = _log(root, name)
    write_ground_truth(d, GroundTruth(name, [[] for _ in range(F)]))
    return d


def _truncate(path: Path) -> bytes:
    """Cut a file to half its size (a copy that was still running); returns the whole bytes."""
    whole = path.read_bytes()
    path.write_bytes(whole[: len(whole) // 2])
    return whole


def _registry(db: Path) -> dict[str, tuple[str, str]]:
    with MapStore.open(db, read_only=True) as store:
        rows = store.con.execute("SELECT log_id, status, reason FROM logs").fetchall()
    return {r[0]: (r[1], r[2] or "") for r in rows}


@pytest.fixture()
def night_db(tmp_path, proc_db) -> tuple[Path, Path, bytes]:  # noqa: F811
    """A store after one night over two logs: drive-ok ingested, drive-cut quarantined (truncated sensor.npy)."""
    db = tmp_path / "m.db"
    db.write_bytes(proc_db.read_bytes())
    logs = tmp_path / "logs"
    _good_log(logs, "drive-ok")
    whole = _truncate(_good_log(logs, "drive-cut") / SENSOR_FILE)
    crash_worker.run_night(db, logs)
    reg = _registry(db)
    assert reg["drive-ok"][0] == "ingested" and reg["drive-cut"][0] == "quarantined"
    return db, logs, whole


def test_logs_list_shows_state_and_reason(monkeypatch, capsys, night_db):
    db, _, _ = night_db
    before = checksum(db)
    code, out, _ = run(monkeypatch, capsys, "logs", "list", "--db", db, "--json")
    assert code == 0
    recs = {r["log_id"]: r for r in json.loads(out)}
    assert recs["drive-ok"]["status"] == "ingested" and recs["drive-ok"]["reason"] == ""
    assert recs["drive-cut"]["status"] == "quarantined"
    assert "sensor.npy" in recs["drive-cut"]["reason"] and recs["drive-cut"]["fingerprint"]
    code, out, _ = run(monkeypatch, capsys, "logs", "list", "--db", db, "--status", "quarantined")
    assert code == 0 and "drive-cut" in out and "drive-ok" not in out and "logs retry" in out
    code, _, err = run(monkeypatch, capsys, "logs", "list", "--db", db, "--status", "broken")
    assert code == 2 and err.startswith("error: --status must be one of") and err.count("\n") == 1, err  # usage
    assert checksum(db) == before  # listing is read-only


def test_unchanged_quarantined_log_stays_quarantined(night_db):
    db, logs, _ = night_db
    before = checksum(db)
    with MapStore.open(db, read_only=True) as store:
        disc = night.discover_logs(store, logs)
    assert disc.pending == [] and disc.retried == [] and disc.known == 2
    crash_worker.run_night(db, logs)
    assert checksum(db) == before


def test_quarantined_log_whose_files_changed_is_retried_on_the_next_run(night_db):
    db, logs, whole = night_db
    (logs / "drive-cut" / SENSOR_FILE).write_bytes(whole)  # the copy has finished
    with MapStore.open(db, read_only=True) as store:
        disc = night.discover_logs(store, logs)
    assert disc.retried == ["drive-cut"] and [p.log_id for p in disc.pending] == ["drive-cut"]
    res = crash_worker.run_night(db, logs)
    assert res["ingested"] == 1
    assert _registry(db)["drive-cut"] == ("ingested", "")


def test_a_log_still_broken_after_a_change_is_quarantined_again_with_the_new_reason(night_db):
    db, logs, _ = night_db
    (logs / "drive-cut" / SENSOR_FILE).write_bytes(b"not a numpy file")
    crash_worker.run_night(db, logs)
    status, reason = _registry(db)["drive-cut"]
    assert status == "quarantined" and "sensor.npy" in reason
    before = checksum(db)
    crash_worker.run_night(db, logs)  # nothing changed since: not judged again
    assert checksum(db) == before


def test_logs_retry_releases_a_quarantined_log_for_the_next_run(monkeypatch, capsys, night_db):
    db, logs, whole = night_db
    code, out, _ = run(monkeypatch, capsys, "logs", "retry", "drive-cut", "--db", db)
    assert code == 0 and "released 1" in out and "drive-cut" in out
    assert "drive-cut" not in _registry(db)
    crash_worker.run_night(db, logs)  # still truncated: judged again, quarantined again
    assert _registry(db)["drive-cut"][0] == "quarantined"
    (logs / "drive-cut" / SENSOR_FILE).write_bytes(whole)
    code, out, _ = run(monkeypatch, capsys, "logs", "retry", "--all", "--db", db, "--json")
    assert code == 0 and json.loads(out)["released"] == ["drive-cut"]
    assert crash_worker.run_night(db, logs)["ingested"] == 1
    assert _registry(db)["drive-cut"][0] == "ingested"


def test_logs_retry_refuses_unknown_and_ingested_logs(monkeypatch, capsys, night_db):
    db, _, _ = night_db
    before = checksum(db)
    code, _, err = run(monkeypatch, capsys, "logs", "retry", "drive-nope", "--db", db)
    one_line_error(code, err, "'drive-nope'", "not in the registry", str(db))
    code, _, err = run(monkeypatch, capsys, "logs", "retry", "drive-cut", "drive-ok", "--db", db)
    one_line_error(code, err, "'drive-ok'", "ingested, not quarantined")
    assert checksum(db) == before  # all or nothing: drive-cut stays quarantined too
    for args in ((), ("drive-cut", "--all")):
        code, _, err = run(monkeypatch, capsys, "logs", "retry", *args, "--db", db)
        assert code == 2 and "LOG_ID" in err, err
    assert checksum(db) == before


def test_a_quarantine_from_before_the_fingerprint_is_retried_by_hand_only(tmp_path, night_db):
    """Rows from before migration 006 have no fingerprint (the migration itself: tests/test_damaged_store.py,
    test_an_older_schema_is_a_note_not_a_problem): the next run cannot tell whether the files changed."""
    db, logs, whole = night_db
    with MapStore.open(db) as store:
        store.con.execute("UPDATE logs SET fingerprint = NULL")
    assert _registry(db)["drive-cut"][0] == "quarantined"
    (logs / "drive-cut" / SENSOR_FILE).write_bytes(whole)
    crash_worker.run_night(db, logs)
    assert _registry(db)["drive-cut"][0] == "quarantined"  # no fingerprint to compare: not retried on its own
    with MapStore.open(db) as store:
        from changedet.evidence.registry import retry_logs

        assert retry_logs(store, ["drive-cut"]) == ["drive-cut"]
    crash_worker.run_night(db, logs)
    assert _registry(db)["drive-cut"][0] == "ingested"


def _plain_run_nightly(db, logs, out=None, **_) -> dict:
    """`flows.nightly.run_nightly` without Prefect: the same night functions and the same report."""
    with MapStore.open(db) as store:
        disc = night.discover_logs(store, logs)
        night.register_discovery(store, disc)
        priors = {r: PriorSnapshot.from_store(store, r) for r in {p.region for p in disc.pending}}
        results = [night.run_log(priors[p.region], p, OracleFrameSource()) for p in disc.pending]
        outcomes = night.merge_results(store, results)
        outcomes += [night.LogOutcome(q[0], q[1], "quarantined", q[2]) for q in disc.quarantine]
    report = night.build_report({"db": str(db)}, disc, outcomes, {}, {"total": 0.0})
    report["run"]["report_files"] = [str(p) for p in night.write_report(report, out)]
    return report


def test_run_exits_non_zero_when_every_new_log_is_quarantined(monkeypatch, capsys, tmp_path, proc_db):  # noqa: F811
    import flows.nightly

    monkeypatch.setattr(flows.nightly, "run_nightly", _plain_run_nightly)
    db = tmp_path / "m.db"
    db.write_bytes(proc_db.read_bytes())
    logs = tmp_path / "logs"
    for name in ("drive-a", "drive-b"):
        _truncate(_good_log(logs, name) / SENSOR_FILE)
    code, out, err = run(monkeypatch, capsys, "run", "--db", db, "--logs", logs, "--frames", "oracle",
                         "--out", tmp_path / "run1")
    one_line_error(code, err, "every new log (2) was quarantined", "changedet logs list")
    assert "quarantined drive-a" in out
    _good_log(logs, "drive-c")  # one good log among them: the run succeeds
    code, _, err = run(monkeypatch, capsys, "run", "--db", db, "--logs", logs, "--frames", "oracle",
                       "--out", tmp_path / "run2")
    assert code == 0, err
    assert np.array_equal(sorted(_registry(db)), ["drive-a", "drive-b", "drive-c"])
