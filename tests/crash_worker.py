"""One night's processing, as the crash-safety and concurrency tests run (and kill) it in a child process.

`run_night(db, logs)` does what the nightly flow (`flows.nightly`) does, stage by stage, through the
same plain functions of `changedet.night`, without Prefect (a Prefect flow starts a local server,
which a SIGKILL would orphan): discover the new logs, quarantine unreadable ones, compute each log's
evidence with the oracle frame source, merge them (one transaction per log with its registry row,
log-id order), then decide / build patches / vet for the regions that need it.

`kill_at_statement(n)` wraps every DuckDB connection the process opens so that the process sends
itself SIGKILL just before its n-th `execute` - a crash at an exact, seeded point, mid-transaction
included. `statement_count()` is the number of statements executed so far, and `run_night` reports
the count at the start of each stage, so a test can aim at a stage boundary.

Run by hand: `python tests/crash_worker.py DB LOGS` (one night), or `--hold S` (open the store as a
writer and keep it S seconds, for lock tests).
"""

from __future__ import annotations

import os
import signal
import sys
import time
from collections.abc import Callable
from pathlib import Path

import duckdb

_ROOT = Path(__file__).resolve().parents[1]
if str(_ROOT) not in sys.path:
    sys.path.insert(0, str(_ROOT))

from changedet import night
from changedet.frames.network import OracleFrameSource
from changedet.frames.snapshot import PriorSnapshot
from mapstore.store import MapStore

_COUNT = [0]  # statements executed through wrapped connections in this process
_KILL_AT: list[int | None] = [None]
_REAL_CONNECT = duckdb.connect


class _CountingConnection:
    """A DuckDB connection that counts `execute` calls and kills the process at the chosen one."""

    def __init__(self, con: duckdb.DuckDBPyConnection):
        self._con = con

    def _tick(self) -> None:
        _COUNT[0] += 1
        if _KILL_AT[0] is not None and _COUNT[0] >= _KILL_AT[0]:
            os.kill(os.getpid(), signal.SIGKILL)

    def execute(self, *args, **kwargs):
        self._tick()
        return self._con.execute(*args, **kwargs)

    def executemany(self, *args, **kwargs):
        self._tick()
        return self._con.executemany(*args, **kwargs)

    def __getattr__(self, name: str):
        return getattr(self._con, name)


def _connect(*args, **kwargs):
    return _CountingConnection(_REAL_CONNECT(*args, **kwargs))


def count_statements() -> None:
    """Wrap every DuckDB connection opened from now on in this process (counting only)."""
    duckdb.connect = _connect


def kill_at_statement(n: int) -> None:
    """SIGKILL this process just before its n-th statement (counted from now)."""
    count_statements()
    _COUNT[0] = 0
    _KILL_AT[0] = int(n)


def statement_count() -> int:
    return _COUNT[0]


def run_night(db: str | Path, logs: str | Path, stage: Callable[[str, int], None] | None = None,
              wait_s: float | None = None) -> dict:
    """One night over `logs` into the store at `db` (see the module docstring); returns counts.

    stage(name, statements_so_far) is called at the start of each stage and at the end ("done")."""
    mark = stage or (lambda name, n: None)
    source = OracleFrameSource()
    config = night.NightConfig()
    with MapStore.open(db, wait_s=wait_s) as store:
        mark("discover", statement_count())
        disc = night.discover_logs(store, logs)
        night.register_discovery(store, disc)
        priors = {r: PriorSnapshot.from_store(store, r) for r in sorted({p.region for p in disc.pending})}
        mark("process", statement_count())
        results = [night.run_log(priors[p.region], p, source, config.evidence, config.infer) for p in disc.pending]
        mark("merge", statement_count())
        outcomes = night.merge_results(store, results)
        mark("update", statement_count())
        todo = night.regions_to_update(store, outcomes, config.auto_apply)
        updates = {r: night.update_region(store, r, config, new_logs=new) for r, new in todo.items()}
        mark("close", statement_count())
    mark("done", statement_count())
    return {"pending": len(disc.pending), "ingested": sum(o.status == "ingested" for o in outcomes),
            "updated": sorted(updates)}


def hold_writer(db: str | Path, seconds: float, ready: Path | None = None) -> None:
    """Open the store writable, say so (touch `ready`), keep the lock for `seconds`, close."""
    with MapStore.open(db):
        if ready is not None:
            Path(ready).write_text(str(os.getpid()))
        time.sleep(seconds)


def main(argv: list[str]) -> int:
    if len(argv) >= 3 and argv[1] == "--hold":
        hold_writer(argv[3], float(argv[2]), Path(argv[4]) if len(argv) > 4 else None)
        return 0
    if len(argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    print(run_night(argv[1], argv[2]))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
