"""changed_tile_state (sql/migrations/003) stays exactly in sync with tile_state (issue 9, "Scale").

Every write of tile_state (decisions, patch apply and rollback, evidence reset) must leave the small
table equal to what the old views computed from tile_state + tile_wgs84; a failed transaction leaves
both untouched; an old store (schema 2) is backfilled by the migration; and the changed-tiles queries
no longer touch the 1 M-row tables.
"""

from __future__ import annotations

import re
from datetime import timedelta

import duckdb
import numpy as np
import patch_scenarios as S
import pytest

import sql as sql_files
from changedet import decide
from changedet.patches.build import build_patches
from changedet.patches.lifecycle import apply_patch, rollback_patch
from changedet.patches.vet import vet_candidates
from mapstore import tiles
from mapstore.crs import av2_city_region
from mapstore.store import MapStore
from mapstore.tiles import wgs84_bounds

# What tile_overview computed before migration 003 (tile_state LEFT JOIN tile_wgs84): the reference.
REFERENCE = """
WITH t AS (SELECT s.*, ((s.tile_id % 4294967296) + 4294967296) % 4294967296 AS low_word FROM tile_state s),
k AS (SELECT t.*, (t.tile_id - t.low_word) // 4294967296 AS tx, t.low_word - 2147483648 AS ty FROM t)
SELECT k.region, k.tile_id, k.tx, k.ty, k.state, k.posterior, k.support, k.last_seen, k.updated_at,
       CAST(k.tx AS DOUBLE) * 50 AS xmin, CAST(k.ty AS DOUBLE) * 50 AS ymin,
       CAST(k.tx + 1 AS DOUBLE) * 50 AS xmax, CAST(k.ty + 1 AS DOUBLE) * 50 AS ymax,
       g.lon_min, g.lat_min, g.lon_max, g.lat_max
FROM k LEFT JOIN tile_wgs84 g ON g.region = k.region AND g.tile_id = k.tile_id
"""
OVERVIEW_COLUMNS = ["region", "tile_id", "tx", "ty", "state", "posterior", "support", "last_seen", "updated_at",
                    "xmin", "ymin", "xmax", "ymax", "lon_min", "lat_min", "lon_max", "lat_max"]
CHANGED_COLUMNS = ["region", "tile_id", "state", "posterior", "support", "last_seen", "updated_at",
                   "xmin", "ymin", "xmax", "ymax", "lon_min", "lat_min", "lon_max", "lat_max"]
FAR_TILE = int(tiles.tile_id(-7, -3))  # a second tile, in the negative quadrant (tile-id low word wraps)


@pytest.fixture()
def store(tmp_path):
    s = S.make_store(tmp_path / "map.db")
    yield s
    s.close()


def rows(store, query: str, params=None) -> list[tuple]:
    return sorted(store.con.execute(query, params or []).fetchall(), key=lambda r: tuple(r[:2]))


def assert_in_sync(store) -> list[tuple]:
    """changed_tile_state, changed_tiles and tile_overview equal the reference; returns the changed rows."""
    ref = rows(store, REFERENCE)
    cols = ", ".join(OVERVIEW_COLUMNS)
    assert rows(store, f"SELECT {cols} FROM tile_overview") == ref
    want = [r for r in ref if r[4] in decide.CHANGED_STATES]
    assert rows(store, f"SELECT {cols} FROM changed_tile_state") == want
    keep = [OVERVIEW_COLUMNS.index(c) for c in CHANGED_COLUMNS]
    assert rows(store, f"SELECT {', '.join(CHANGED_COLUMNS)} FROM changed_tiles") == \
        [tuple(r[i] for i in keep) for r in want]
    for state in decide.STATES:
        assert rows(store, f"SELECT {cols} FROM tile_overview WHERE state = ?", [state]) == \
            [r for r in ref if r[4] == state]
    return want


def test_decisions_fill_the_table_with_wgs84_bounds_and_drop_tiles_that_change_back(store):
    S.crosswalk_deleted(store)  # S.TILE: 3 votes; S.set_tile already made it changed and synced
    S.add_votes(store, FAR_TILE, ["far0", "far1", "far2"], 40.0, S.NOW)
    S.add_votes(store, int(tiles.tile_id(5, 5)), ["quiet0"], 0.5, S.NOW)
    decide.decide_tiles(store, S.REGION)
    sql_files.install_views(store.con)
    changed = assert_in_sync(store)
    assert {r[1] for r in changed} == {S.TILE, FAR_TILE} and {r[4] for r in changed} == {"changed"}
    region = av2_city_region("PIT", S.REGION)
    for r in changed:  # filled by the sync itself (no refresh_tile_wgs84 ran), as pyproj computes them
        np.testing.assert_allclose(r[13:17], wgs84_bounds(region, [r[1]])[0], rtol=0, atol=1e-12)
        assert (r[9], r[10], r[11], r[12]) == tuple(float(v) for v in tiles.tile_bounds(np.int64(r[1])))

    # newer traversals see FAR_TILE unchanged: it leaves the table in the same decision
    S.add_votes(store, FAR_TILE, [f"far-new{k}" for k in range(6)], 0.0, S.NOW + timedelta(days=1))
    decide.decide_tiles(store, S.REGION)
    assert [r[1] for r in assert_in_sync(store)] == [S.TILE]
    assert store.con.execute("SELECT state FROM tile_state WHERE tile_id = ?", [FAR_TILE]).fetchone()[0] != "changed"


def test_evidence_reset_marks_patched_and_new_evidence_makes_it_changed_again(store):
    S.add_votes(store, FAR_TILE, ["a", "b", "c"], 40.0, S.NOW)
    decide.decide_tiles(store, S.REGION)
    assert decide.reset_tiles(store, S.REGION, [FAR_TILE]) == 1
    (r,) = assert_in_sync(store)
    assert (r[1], r[4], r[5], r[6]) == (FAR_TILE, "patched", None, 0)
    S.add_votes(store, int(tiles.tile_id(1, 1)), ["q"], 0.5, S.NOW)
    decide.decide_tiles(store, S.REGION)  # FAR_TILE has no evidence left: stays patched
    assert [(r[1], r[4]) for r in assert_in_sync(store)] == [(FAR_TILE, "patched")]
    S.add_votes(store, FAR_TILE, ["d", "e", "f"], 40.0, S.NOW + timedelta(days=2))
    decide.decide_tiles(store, S.REGION)
    assert [(r[1], r[4]) for r in assert_in_sync(store)] == [(FAR_TILE, "changed")]


def test_patch_apply_and_rollback_keep_the_table_in_sync(store):
    S.crosswalk_deleted(store)
    decide.decide_tiles(store, S.REGION)
    (p,) = build_patches(store, S.REGION)
    vet_candidates(store, S.REGION)
    assert [(r[1], r[4]) for r in assert_in_sync(store)] == [(S.TILE, "changed")]
    apply_patch(store, p.patch_id)
    assert [(r[1], r[4], r[6]) for r in assert_in_sync(store)] == [(S.TILE, "patched", 0)]
    rollback_patch(store, p.patch_id)
    assert [(r[1], r[4]) for r in assert_in_sync(store)] == [(S.TILE, "patched")]


def test_a_failed_transaction_leaves_tile_state_and_the_table_untouched(store):
    S.add_votes(store, FAR_TILE, ["a", "b", "c"], 40.0, S.NOW)
    decide.decide_tiles(store, S.REGION)
    before = (rows(store, "SELECT * FROM tile_state"), rows(store, "SELECT * FROM changed_tile_state"))
    with pytest.raises(RuntimeError, match="boom"), store.transaction():
        decide.reset_tiles(store, S.REGION, [FAR_TILE])
        assert rows(store, "SELECT state FROM changed_tile_state") == [("patched",)]
        raise RuntimeError("boom")
    assert (rows(store, "SELECT * FROM tile_state"), rows(store, "SELECT * FROM changed_tile_state")) == before
    assert_in_sync(store)


def test_migration_backfills_an_old_store(tmp_path):
    path = tmp_path / "old.db"
    con = duckdb.connect(str(path))  # a store as schema 2 left it: tile_state + tile_wgs84, no new table
    for m in sql_files.migrations():
        if m.version <= 2:
            con.execute(m.sql)
            con.execute("INSERT INTO schema_migrations (version) VALUES (?)", [m.version])
    con.execute("INSERT INTO regions VALUES ('pit', 'av2_city', ?, ?, ?)",
                [av2_city_region("PIT", "pit").crs, av2_city_region("PIT", "pit").offset_x,
                 av2_city_region("PIT", "pit").offset_y])
    states = {S.TILE: "changed", FAR_TILE: "patched", int(tiles.tile_id(2, -1)): "suspect",
              int(tiles.tile_id(-1, 4)): "unchanged"}
    for k, (t, st) in enumerate(states.items()):
        con.execute("INSERT INTO tile_state VALUES ('pit', ?, ?, 0.5, ?, ?, ?)", [t, st, k, S.NOW, S.NOW])
    con.execute("INSERT INTO tile_wgs84 VALUES ('pit', ?, 1.0, 2.0, 3.0, 4.0)", [S.TILE])  # FAR_TILE: none yet
    con.close()

    with MapStore.open(path) as store:
        assert store.schema_version() == sql_files.latest_version() >= 3
        got = {r[1]: r for r in assert_in_sync(store)}
        assert {t: r[4] for t, r in got.items()} == {S.TILE: "changed", FAR_TILE: "patched"}
        assert got[S.TILE][13:17] == (1.0, 2.0, 3.0, 4.0) and got[FAR_TILE][13] is None
        decide.sync_changed_tiles(store, "pit")  # the next writer fills the missing bounds
        got = {r[1]: r for r in assert_in_sync(store)}
        assert got[FAR_TILE][13] is not None and got[S.TILE][13:17] == (1.0, 2.0, 3.0, 4.0)


def scanned_tables(store, query: str, params=None) -> set[str]:
    """Names of the tables a query's plan scans."""
    plan = "\n".join(r[1] for r in store.con.execute("EXPLAIN " + query, params or []).fetchall())
    return {m.split(".")[-1] for m in re.findall(r"Table: ([\w.\"]+)", plan)}


def test_changed_tiles_queries_read_only_the_small_table(store):
    S.crosswalk_deleted(store)
    S.set_tile(store, tile=FAR_TILE, state="suspect")
    sql_files.install_views(store.con)
    for q, params in (("SELECT * FROM tile_overview WHERE region = ? AND state = ? ORDER BY region, tile_id",
                       [S.REGION, "changed"]),  # as `changedet tiles --state changed` runs it
                      ("SELECT * FROM tile_overview WHERE state = 'patched'", []),
                      ("SELECT * FROM changed_tiles WHERE region = ?", [S.REGION]),
                      (sql_files.query("tiles_changed_since"), [7, -10.0, -10.0, 500.0, 60.0]),
                      (sql_files.query("tiles_changed_since_wgs84"), [7, -180.0, -90.0, 180.0, 90.0])):
        assert scanned_tables(store, q, params) <= {"changed_tile_state"}, q  # empty: pruned by statistics
    assert scanned_tables(store, "SELECT * FROM changed_tiles") == {"changed_tile_state"}
    assert scanned_tables(store, "SELECT * FROM tile_overview WHERE state = 'suspect'") == {"tile_state",
                                                                                         "tile_wgs84"}


def test_several_writers_in_one_transaction_as_a_night_runs_them(store):
    """night.update_region decides, applies patches (reset_tiles) and may decide again in one transaction:
    the table is rewritten several times with the same keys before the commit."""
    S.add_votes(store, FAR_TILE, ["a", "b", "c"], 40.0, S.NOW)
    with store.transaction():
        decide.decide_tiles(store, S.REGION)
        decide.reset_tiles(store, S.REGION, [FAR_TILE])
        S.add_votes(store, FAR_TILE, ["d", "e", "f"], 40.0, S.NOW + timedelta(days=1))
        decide.decide_tiles(store, S.REGION)
        decide.reset_tiles(store, S.REGION, [FAR_TILE])
    assert [(r[1], r[4]) for r in assert_in_sync(store)] == [(FAR_TILE, "patched")]
