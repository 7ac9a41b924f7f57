"""Ordered streaming merge of a night (`changedet.night.stream_merge`, used by `flows.nightly`).

Logs start at most `window` ahead of the merge front, each is merged (one transaction) as soon as it and
every earlier log have finished, and the store ends up exactly as when every result is collected first
and merged by `merge_results` (the store checksum, `changedet store checksum`, is the judge). Synthetic
evidence keeps these tests fast; the last test runs the real flow on the session's scenario.
"""

from __future__ import annotations

import random
import time
import tracemalloc
from concurrent.futures import ThreadPoolExecutor
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from changedet import night
from changedet.evidence.ingest import IngestMeta, ingest_traversal
from changedet.evidence.traversal import TraversalEvidence
from mapstore import tiles
from mapstore.checksum import store_checksum
from mapstore.crs import tmerc_region
from mapstore.store import MapStore

REGION = "stream"
T0 = datetime(2024, 5, 1, 2, 0, tzinfo=UTC)
CELLS = 3000  # cells per synthetic log (a real 60-frame log has ~25,000: docs/scaling.md)
TILES_PER_LOG = 4
QUARANTINE_EVERY = 5  # every 5th synthetic log comes back as a quarantine verdict


def _evidence(seed: int, cells: int = CELLS) -> TraversalEvidence:
    """One log's evidence: `cells` cells over TILES_PER_LOG tiles of a small area (logs overlap)."""
    rng = np.random.default_rng([11, seed])
    tx0 = int(rng.integers(0, 6))
    tids = tiles.tile_id(np.arange(tx0, tx0 + TILES_PER_LOG), np.zeros(TILES_PER_LOG, np.int64))  # (T,)
    per = cells // TILES_PER_LOG
    cell = np.concatenate([np.sort(rng.choice(tiles.CELLS_IN_TILE, per, replace=False)) for _ in tids])
    n = len(cell)
    p = rng.dirichlet(np.ones(3), n).astype(np.float32)  # (N, 3)
    return TraversalEvidence(
        frames=20, tile_id=np.repeat(tids, per).astype(np.int64), cell=cell.astype(np.int32), mean_rel=p[:, 0],
        mean_err=p[:, 1], mean_empty=p[:, 2], prior_occupied=rng.random(n) < 0.2, samples=np.ones(n, np.int32),
        tile_ids=tids.astype(np.int64), tile_cells_observed=np.full(TILES_PER_LOG, per, np.int32),
        tile_prior_occupied=np.full(TILES_PER_LOG, per // 5, np.int32),
        tile_err_mass=rng.random(TILES_PER_LOG) * 10, tile_rel_mass=rng.random(TILES_PER_LOG) * 300)


def _pending(n: int) -> list[night.PendingLog]:
    return [night.PendingLog(f"log-{k:03d}", f"/logs/log-{k:03d}", REGION, T0 + timedelta(minutes=k))
            for k in range(n)]


def _result(p: night.PendingLog, cells: int = CELLS) -> night.LogResult:
    """What a worker would hand back for this log (made on demand, as a worker makes it)."""
    k = int(p.log_id.split("-")[1])
    if k % QUARANTINE_EVERY == QUARANTINE_EVERY - 1:
        return night.LogResult(p.log_id, p.region, "quarantined", reason=f"log {p.log_id}: sensor.npy truncated")
    ev = _evidence(k, cells)
    return night.LogResult(p.log_id, p.region, "processed", evidence=ev, observed_at=p.observed_at,
                           checksum=f"sha-{k}", frames=ev.frames)


def _store(path: Path) -> Path:
    with MapStore.open(path) as st:
        st.add_region(tmerc_region(REGION, 24.94, 60.17))
        # one log an earlier night ingested: both ways must skip it the same way
        ingest_traversal(st, REGION, "log-002", _evidence(2), IngestMeta(T0, "sha-2"))
    return path


def _digest(db: Path):
    with MapStore.open(db, read_only=True) as st:
        return store_checksum(st.con)


def _collect_all(db: Path, pending: list[night.PendingLog]) -> list[night.LogOutcome]:
    with MapStore.open(db) as st:
        return night.merge_results(st, [_result(p) for p in pending])


def test_streamed_night_equals_collect_all_in_any_completion_order(tmp_path):
    pending = _pending(10)
    ref_db, db = _store(tmp_path / "collect.db"), _store(tmp_path / "stream.db")
    ref = _collect_all(ref_db, pending)
    shuffled = random.Random(5).sample(pending, len(pending))
    n = len(pending)
    with ThreadPoolExecutor(max_workers=4) as pool, MapStore.open(db) as st:
        def start(p):  # later logs finish first: each waits for the logs before it only
            k = int(p.log_id.split("-")[1])
            fut = pool.submit(lambda: (time.sleep(0.002 * (n - k)), _result(p))[1])
            return fut.result

        got = night.stream_merge(st, shuffled, start, window=4)
    assert [o.log_id for o in got.outcomes] == [p.log_id for p in pending]  # merged in log-id order
    assert [(o.log_id, o.status, o.cells, o.tiles) for o in got.outcomes] == \
           [(o.log_id, o.status, o.cells, o.tiles) for o in ref]
    assert {o.status for o in got.outcomes} == {"ingested", "skipped", "quarantined"}
    a, b = _digest(ref_db), _digest(db)
    assert a.digest == b.digest, a.differing_tables(b)
    assert got.peak_unmerged == 4 and got.merge_s > 0


@pytest.mark.parametrize("window", [1, 3])
def test_window_bounds_the_logs_in_flight(tmp_path, window):
    pending = _pending(9)
    started: list[str] = []
    merged: list[str] = []
    handed: list[night.LogResult] = []
    with MapStore.open(_store(tmp_path / "w.db")) as st:
        def start(p):
            started.append(p.log_id)
            assert len(started) - len(merged) <= window, (started, merged)  # never more than `window` ahead

            def wait():
                assert merged == [q.log_id for q in pending[:len(merged)]]  # every earlier log is merged
                handed.append(_result(p))
                return handed[-1]

            return wait

        got = night.stream_merge(st, pending, start, window, on_done=lambda k, o: merged.append(o.log_id))
    assert merged == started == [p.log_id for p in pending]
    assert got.peak_unmerged == window
    # a merged result lets go of its evidence, even while someone (a runner's future) still holds the result
    assert all(r.evidence is None for r in handed) and any(r.status == "processed" for r in handed)


def test_a_failed_log_merges_nothing_and_blocks_nobody(tmp_path):
    pending = _pending(6)
    bad = pending[1]
    ref_db, db = _store(tmp_path / "collect.db"), _store(tmp_path / "stream.db")
    _collect_all(ref_db, [p for p in pending if p is not bad])
    with MapStore.open(db) as st:
        def start(p):
            if p is bad:
                return lambda: night.LogOutcome(p.log_id, p.region, "failed", "OSError: disk gone")
            return lambda: _result(p)

        got = night.stream_merge(st, pending, start, window=2)
    assert [o.status for o in got.outcomes][:2] == ["ingested", "failed"]
    assert got.outcomes[1].reason == "OSError: disk gone"
    assert _digest(ref_db).digest == _digest(db).digest


def test_bad_window_and_duplicate_logs_are_refused(tmp_path):
    with MapStore.open(_store(tmp_path / "x.db")) as st:
        with pytest.raises(ValueError, match="at least 1"):
            night.stream_merge(st, _pending(2), lambda p: lambda: _result(p), window=0)
        twice = _pending(2) + _pending(1)
        with pytest.raises(ValueError, match="log-000 is pending twice"):
            night.stream_merge(st, twice, lambda p: lambda: _result(p), window=2)


BIG_CELLS = 12_000  # ~0.35 MB of evidence per log
MEMORY_LOGS = (5, 15)


def _night_peak(db: Path, n: int, stream: bool) -> int:
    """tracemalloc peak (bytes) of a night of n big logs, streamed (window 2) or collected first."""
    pending = _pending(n)
    with MapStore.open(db) as st:
        tracemalloc.start()
        try:
            if stream:
                night.stream_merge(st, pending, lambda p: (lambda: _result(p, BIG_CELLS)), window=2)
            else:
                night.merge_results(st, [_result(p, BIG_CELLS) for p in pending])
            return tracemalloc.get_traced_memory()[1]
        finally:
            tracemalloc.stop()


def test_streamed_memory_does_not_grow_with_the_night(tmp_path):
    per_log = _evidence(0, BIG_CELLS).nbytes()
    small, big = MEMORY_LOGS
    s_small = _night_peak(_store(tmp_path / "s1.db"), small, stream=True)
    s_big = _night_peak(_store(tmp_path / "s2.db"), big, stream=True)
    c_big = _night_peak(_store(tmp_path / "c2.db"), big, stream=False)
    # collecting holds every processed log (4 in 5) at once; streaming holds ~window logs whatever the night
    assert c_big > 0.8 * (big * (QUARANTINE_EVERY - 1) // QUARANTINE_EVERY) * per_log, (c_big, per_log)
    assert s_big < s_small + 2 * per_log, (s_small, s_big, per_log)
    assert s_big < 0.4 * c_big, (s_big, c_big)


@pytest.mark.slow
def test_flow_streams_to_the_collect_all_store(flow_world, prefect_harness, tmp_path):
    """The real flow (thread runner, window 1: the strictest streaming) leaves the collect-all store."""
    from crash_worker import run_night
    from flow_world import snapshot

    from flows.nightly import run_nightly

    ref_db, ref_logs = flow_world.copy(tmp_path / "ref")
    run_night(ref_db, ref_logs)  # every log's evidence first, then merge_results (tests/crash_worker.py)
    db, logs = flow_world.copy(tmp_path / "flow")
    rep = run_nightly(db, logs, frames="oracle", workers=2, window=1, out=tmp_path / "run")
    assert rep["logs"]["ingested"] == len(list(logs.iterdir())) and rep["logs"]["failed"] == 0
    assert [o["log_id"] for o in rep["log_outcomes"]] == sorted(p.name for p in logs.iterdir())
    assert snapshot(db) == snapshot(ref_db)
    assert _digest(db).digest == _digest(ref_db).digest
    assert set(rep["timings_s"]) >= {"process", "merge"} and rep["timings_s"]["merge"] <= rep["timings_s"]["process"]
