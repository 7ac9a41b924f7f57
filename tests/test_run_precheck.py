"""`changedet run` checks the store's lock before Prefect starts (issue 29): a second writer hears at once, in one
line, which process holds the store, instead of after the temporary Prefect server's start-up (~46 s on the
shared machine); with --wait it waits for the holder and then goes on to the flow."""

from __future__ import annotations

import sys
import time
import types

from cli_run import run
from test_concurrency import db, hold  # noqa: F401 (db: a fixture)

FAST_S = 5.0  # the whole command, imports included; Prefect's start-up alone takes 20-80 s here


class FlowStarted(Exception):
    pass


def _no_flow(monkeypatch) -> None:
    """Stand-in for flows.nightly: the test fails if the command gets as far as importing or starting the flow."""
    fake = types.ModuleType("flows.nightly")

    def run_nightly(*_, **__):
        raise FlowStarted("the Prefect flow was started")

    fake.run_nightly = run_nightly
    monkeypatch.setitem(sys.modules, "flows.nightly", fake)


def test_a_second_run_fails_at_once_naming_the_writer(monkeypatch, capsys, tmp_path, db):  # noqa: F811
    _no_flow(monkeypatch)
    (tmp_path / "logs").mkdir()
    p = hold(db, 30.0)
    try:
        t0 = time.monotonic()
        code, _, err = run(monkeypatch, capsys, "run", "--db", db, "--logs", tmp_path / "logs", "--frames", "oracle")
        dt = time.monotonic() - t0
    finally:
        p.kill()
        p.join()
    assert code == 1 and err.startswith("error: ") and err.count("\n") == 1, err
    assert f"store {db} is locked by another process: a writer `changedet run --db" in err, err
    assert f"pid {p.pid}" in err and "--wait" in err, err
    assert dt < FAST_S, dt


def test_run_with_wait_waits_for_the_writer_then_starts_the_flow(monkeypatch, capsys, tmp_path, db):  # noqa: F811
    _no_flow(monkeypatch)
    (tmp_path / "logs").mkdir()
    p = hold(db, 1.5)
    try:
        code, _, err = run(monkeypatch, capsys, "run", "--db", db, "--logs", tmp_path / "logs", "--frames", "oracle",
                           "--wait", "60")
    except FlowStarted:
        code, err = None, "flow started"
    finally:
        p.join()
    assert code is None, err  # it got past the lock (the stand-in flow raised)
