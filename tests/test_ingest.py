"""Ingestion into the tile store: one transaction per log batch, idempotent, grouped before merging."""

from __future__ import annotations

import dataclasses
from datetime import datetime, timedelta

import numpy as np
import pytest
import shapely
from evidence_world import oracle_traversal, poses_along, road_elements

from changedet.evidence import ingest
from changedet.evidence.ingest import IngestMeta, ingest_traversal, ingest_traversals
from changedet.evidence.traversal import traversal_evidence
from mapstore.crs import tmerc_region
from mapstore.store import MapStore

REGION = "testroad"
T0 = datetime(2024, 5, 1, 8, 0)


@pytest.fixture(scope="module")
def evidences():
    """Two oracle traversals of the same road (prior has a crosswalk the world lost)."""
    out = []
    for seed, x0 in ((1, 60.0), (2, 80.0)):  # overlapping, not identical stretches
        frames = oracle_traversal(road_elements(False), road_elements(True), seed=seed,
                                  poses=poses_along(x0, x0 + 90.0, 2.0))
        out.append(traversal_evidence(frames))
    return out


@pytest.fixture()
def store(tmp_path):
    st = MapStore.open(tmp_path / "store.duckdb")
    st.add_region(tmerc_region(REGION, 24.94, 60.17))
    yield st
    st.close()


def _counts(st):
    q = ("SELECT (SELECT count(*) FROM logs), (SELECT count(*) FROM cell_evidence), "
         "(SELECT count(*) FROM tile_traversals), (SELECT count(*) FROM observations)")
    return st.con.execute(q).fetchall()[0]


def _cells(st):
    return st.con.execute("SELECT tile_id, cell, traversals, sum_rel, sum_err, sum_empty FROM cell_evidence "
                          "ORDER BY tile_id, cell").fetchall()


def test_ingest_writes_cells_tiles_observations_and_registry(store, evidences):
    ev = evidences[0]
    r = ingest_traversal(store, REGION, "log-a", ev, IngestMeta(T0, checksum="abc"))
    assert r.status == "ingested" and r.cells == ev.cells
    n_logs, n_cells, n_tiles, n_obs = _counts(store)
    assert (n_logs, n_cells, n_tiles, n_obs) == (1, ev.cells, len(ev.tile_ids), len(ev.observations))
    rows = np.array([r[2:] for r in _cells(store)])
    assert np.all(rows[:, 0] == 1)
    np.testing.assert_allclose(rows[:, 1:].sum(axis=1), 1.0, atol=1e-4)  # one traversal: sums == means
    log = store.con.execute("SELECT region, status, frames, checksum FROM logs").fetchall()[0]
    assert log == (REGION, "ingested", ev.frames, "abc")
    wkb, cls = store.con.execute("SELECT wkb, cls FROM observations ORDER BY obs_id LIMIT 1").fetchall()[0]
    assert shapely.from_wkb(wkb).equals_exact(ev.observations[0].geom, 1e-9) and cls == ev.observations[0].cls


def test_rerun_of_an_ingested_log_is_skipped_and_sums_stay(store, evidences):
    ingest_traversal(store, REGION, "log-a", evidences[0], IngestMeta(T0))
    before = _cells(store)
    r = ingest_traversal(store, REGION, "log-a", evidences[0], IngestMeta(T0))
    assert r.status == "skipped" and "already" in r.reason
    assert _cells(store) == before
    assert _counts(store)[0] == 1


def test_failure_mid_ingest_leaves_nothing(store, evidences, monkeypatch):
    def boom(*args):
        raise RuntimeError("disk full (injected)")

    monkeypatch.setattr(ingest, "_insert_observations", boom)  # after registry, cells and tiles were written
    with pytest.raises(RuntimeError, match="injected"):
        ingest_traversal(store, REGION, "log-a", evidences[0], IngestMeta(T0))
    assert _counts(store) == (0, 0, 0, 0)
    monkeypatch.undo()
    assert ingest_traversal(store, REGION, "log-a", evidences[0], IngestMeta(T0)).status == "ingested"


def test_batch_of_logs_sharing_cells_adds_up_exactly(store, evidences, tmp_path):
    a, b = evidences
    res = ingest_traversals(store, REGION, [("log-a", a, IngestMeta(T0)), ("log-b", b, IngestMeta(T0 + timedelta(1)))])
    assert [r.status for r in res] == ["ingested", "ingested"]
    batch = _cells(store)
    # the same two logs ingested one by one give the same sums
    other = MapStore.open(tmp_path / "other.duckdb")
    other.add_region(tmerc_region(REGION, 24.94, 60.17))
    ingest_traversal(other, REGION, "log-a", a, IngestMeta(T0))
    ingest_traversal(other, REGION, "log-b", b, IngestMeta(T0 + timedelta(1)))
    single = _cells(other)
    other.close()
    assert [r[:3] for r in batch] == [r[:3] for r in single]
    np.testing.assert_allclose(np.array([r[3:] for r in batch]), np.array([r[3:] for r in single]), atol=1e-9)
    shared = sum(1 for r in batch if r[2] == 2)
    assert shared > 0.5 * len(batch)  # most cells were seen by both
    last = store.con.execute("SELECT max(last_seen), min(last_seen) FROM cell_evidence").fetchall()[0]
    assert last[0] == T0 + timedelta(1) and last[1] == T0


def test_duplicate_cells_in_one_delta_are_not_collapsed(store, evidences):
    ev = evidences[0]
    dup = dataclasses.replace(
        ev, tile_id=np.concatenate([ev.tile_id, ev.tile_id[:1]]), cell=np.concatenate([ev.cell, ev.cell[:1]]),
        mean_rel=np.concatenate([ev.mean_rel, [0.5]]).astype(np.float32),
        mean_err=np.concatenate([ev.mean_err, [0.25]]).astype(np.float32),
        mean_empty=np.concatenate([ev.mean_empty, [0.25]]).astype(np.float32),
        class_means=np.concatenate([ev.class_means, [[0.75], [0.0], [0.0]]], axis=1).astype(np.float32),
        observations=[])
    ingest_traversal(store, REGION, "log-dup", dup, IngestMeta(T0))
    row = store.con.execute("SELECT traversals, sum_rel, sum_err, class_traversals, sum_div FROM cell_evidence "
                            "WHERE tile_id = ? AND cell = ?", [int(ev.tile_id[0]), int(ev.cell[0])]).fetchall()[0]
    assert row[0] == 2 and row[3] == 2
    assert row[1] == pytest.approx(float(ev.mean_rel[0]) + 0.5, abs=1e-6)
    assert row[2] == pytest.approx(float(ev.mean_err[0]) + 0.25, abs=1e-6)
    assert row[4] == pytest.approx(float(ev.class_means[0, 0]) + 0.75, abs=1e-6)
    assert _counts(store)[1] == ev.cells


def test_bad_batches_write_nothing(store, evidences):
    with pytest.raises(ValueError, match="more than once"):
        ingest_traversals(store, REGION, [("x", evidences[0], IngestMeta(T0)), ("x", evidences[1], IngestMeta(T0))])
    with pytest.raises(Exception, match="unknown region"):
        ingest_traversal(store, "nowhere", "y", evidences[0], IngestMeta(T0))
    assert _counts(store) == (0, 0, 0, 0)
