"""`changedet run` as the store's second writer: it fails at once naming the running flow, or with
`--wait S` retries for S seconds first (`flows.nightly.run_nightly`, `MapStore.open(wait_s=...)`).

The holder is a separate Python process that presents itself as a nightly flow (its sys.argv is
`changedet run --db ... --logs /fleet/2024-05-01`) and keeps the store open as a writer, so its lock
record (`<db>.writer.json`, `mapstore.lock`) names it.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_run import run_cli

from mapstore.store import MapStore

READY_TIMEOUT_S = 60.0  # the shared machine can be slow to start a Python process
FLEET = "/fleet/2024-05-01"
# The holder: open the store as a writer under a flow's command line, say so, hold it, close.
HOLDER = """
import sys, time
from pathlib import Path
db, ready, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3])
sys.argv = ["changedet", "run", "--db", db, "--logs", FLEET]
from mapstore.store import MapStore
store = MapStore.open(db)
Path(ready).write_text("ok")
time.sleep(seconds)
store.close()
""".replace("FLEET", repr(FLEET))


def hold(db: Path, seconds: float) -> subprocess.Popen:
    """Start the holder; returns once it has the lock."""
    ready = db.with_name(f"ready-{time.monotonic_ns()}")
    root = Path(__file__).resolve().parents[1]
    p = subprocess.Popen([sys.executable, "-c", HOLDER, str(db), str(ready), str(seconds)], cwd=root)
    t0 = time.monotonic()
    while not ready.exists():
        if time.monotonic() - t0 > READY_TIMEOUT_S or p.poll() is not None:
            p.kill()
            pytest.fail("the holder process did not open the store")
        time.sleep(0.05)
    return p


@pytest.fixture()
def world(tmp_path) -> tuple[Path, Path]:
    db, logs = tmp_path / "map.db", tmp_path / "logs"
    MapStore.open(db).close()
    logs.mkdir()
    return db, logs


def _run(capsys, db: Path, logs: Path, *extra) -> tuple[int, str, str, float]:
    import flows.nightly  # noqa: F401  (imported before the clock starts: Prefect's import is slow)

    t0 = time.monotonic()
    code, out, err = run_cli(["run", "--db", db, "--logs", logs, "--frames", "oracle", "--out", logs.parent / "run",
                              *extra], capsys)
    return code, out, err, time.monotonic() - t0


def test_second_run_fails_at_once_naming_the_running_flow(capsys, world):
    db, logs = world
    p = hold(db, 60.0)
    try:
        code, _, err, dt = _run(capsys, db, logs)
        assert code == 1 and dt < 5.0, (code, dt, err)
        assert err.startswith("error: ") and err.count("\n") == 1, err
        assert f"locked by another process: a writer `changedet run --db {db} --logs {FLEET}`" in err, err
        assert f"pid {p.pid}" in err and "a flow is writing" in err and "--wait" in err, err
    finally:
        p.kill()
        p.wait()


def test_second_run_with_wait_fails_after_the_wait(capsys, world):
    db, logs = world
    p = hold(db, 60.0)
    try:
        code, _, err, dt = _run(capsys, db, logs, "--wait", "2")
        assert code == 1 and 2.0 <= dt < 10.0, (code, dt, err)
        assert "a writer `changedet run" in err and f"pid {p.pid}" in err and "waited 2.0 s" in err, err
    finally:
        p.kill()
        p.wait()


def test_bad_runner_fails_before_the_lock_is_looked_at(capsys, world):
    db, logs = world
    code, _, err, _ = _run(capsys, db, logs, "--runner", "nope", "--wait", "30")
    assert code == 1 and "unknown task runner 'nope'" in err, err


@pytest.mark.slow
def test_second_run_with_wait_runs_once_the_holder_finishes(capsys, world, prefect_harness):
    db, logs = world
    p = hold(db, 2.0)
    t_hold = time.monotonic()
    assert p.poll() is None  # the holder has the store when the run starts
    try:
        code, out, err, _ = _run(capsys, db, logs, "--wait", "120", "--json")
    finally:
        p.wait()
    assert p.returncode == 0
    assert code == 0, err
    assert time.monotonic() - t_hold >= 2.0  # it waited for the holder ...
    rep = json.loads(out)  # ... and then ran the flow
    assert rep["logs"]["found"] == 0 and Path(rep["run"]["report_files"][0]).is_file()
