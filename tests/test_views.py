"""The SQL views and named queries of sql/ on a small store."""

from __future__ import annotations

import json
from datetime import datetime, timedelta

import duckdb
import numpy as np
import patch_scenarios as S
import pytest

import sql as sql_files
from changedet.patches.build import Patch, build_patches
from changedet.patches.lifecycle import apply_patch, save_patch
from changedet.patches.vet import vet_candidates
from mapstore import tiles
from mapstore.crs import av2_city_region


@pytest.fixture()
def store(tmp_path):
    s = S.make_store(tmp_path / "map.db")
    yield s
    s.close()


def records(store, query: str, params=None) -> list[dict]:
    cur = store.con.execute(query, params or [])
    cols = [d[0] for d in cur.description]
    return [dict(zip(cols, r)) for r in cur.fetchall()]


def test_views_are_listed_in_dependency_order_and_install_on_a_read_only_connection(store, tmp_path):
    names = [v.name for v in sql_files.views()]
    assert names[:2] == ["tile_overview", "changed_tiles"]
    assert {"tile_evidence_summary", "pending_patches", "element_history"} <= set(names)
    path = store.path
    store.close()
    con = duckdb.connect(str(path), read_only=True)
    try:
        sql_files.install_views(con, temp=True)
        assert con.execute("SELECT count(*) FROM element_history").fetchall() == [(4,)]
    finally:
        con.close()


def test_tile_overview_bounds_match_the_tile_grid_including_negative_tiles(store):
    ids = [int(tiles.tile_id(tx, ty)) for tx, ty in ((0, 0), (-3, -7), (12, -1), (-1, 5))]
    for t in ids:
        S.set_tile(store, tile=t, state="suspect")
    sql_files.install_views(store.con)
    got = {r["tile_id"]: r for r in records(store, "SELECT * FROM tile_overview")}
    for t in ids:
        xmin, ymin, xmax, ymax = (float(v) for v in tiles.tile_bounds(np.int64(t)))
        tx, ty = (int(v) for v in tiles.tile_xy(np.int64(t)))
        r = got[t]
        assert (r["tx"], r["ty"], r["xmin"], r["ymin"], r["xmax"], r["ymax"]) == (tx, ty, xmin, ymin, xmax, ymax)
        assert r["lon_min"] is None  # not filled until a writer refreshes tile_wgs84


def test_views_after_a_patch_was_applied(store):
    S.crosswalk_deleted(store)
    S.set_tile(store, when=datetime.now() - timedelta(hours=1))
    (p,) = build_patches(store, S.REGION)
    sql_files.install_views(store.con)
    pending = records(store, "SELECT * FROM pending_patches")
    assert [(r["patch_id"], r["status"], r["n_ops"], r["n_retire"], r["n_add"], r["n_logs"]) for r in pending] \
        == [(p.patch_id, "candidate", 1, 1, 0, 3)]
    summary = records(store, "SELECT * FROM tile_evidence_summary WHERE tile_id = ?", [S.TILE])[0]
    assert summary["traversals"] == 3 and summary["observations"] > 0 and summary["cells_with_evidence"] > 0
    assert summary["state"] == "changed" and 0 < summary["err_share"] < 1

    vet_candidates(store, S.REGION)
    v = apply_patch(store, p.patch_id)
    assert records(store, "SELECT * FROM pending_patches") == []
    (tile,) = records(store, "SELECT * FROM changed_tiles")
    assert tile["tile_id"] == S.TILE and tile["state"] == "patched"
    assert (tile["xmin"], tile["ymin"], tile["xmax"], tile["ymax"]) == (0.0, 0.0, 50.0, 50.0)
    lon, lat = av2_city_region("PIT", S.REGION).to_wgs84(np.array([25.0]), np.array([25.0]))
    assert tile["lon_min"] < lon[0] < tile["lon_max"] and tile["lat_min"] < lat[0] < tile["lat_max"]
    hist = records(store, "SELECT * FROM element_history WHERE element_id = 'c1'")
    assert [(h["class"], h["added_by"], h["retired_by"], h["retired_by_patch"], h["live"]) for h in hist] \
        == [("ped_crossing", "import", "patch", p.patch_id, False)]
    assert hist[0]["version_retired"] == v


def test_named_queries(store):
    S.crosswalk_deleted(store)
    S.set_tile(store, when=datetime.now() - timedelta(days=2))
    old = int(tiles.tile_id(3, 0))
    S.set_tile(store, tile=old, when=datetime.now() - timedelta(days=30))
    build_patches(store, S.REGION)  # fills tile_wgs84, installs the views
    q = sql_files.query("tiles_changed_since")
    assert [r["tile_id"] for r in records(store, q, [7, -10.0, -10.0, 500.0, 60.0])] == [S.TILE]
    assert [r["tile_id"] for r in records(store, q, [60, -10.0, -10.0, 500.0, 60.0])] == [S.TILE, old]
    assert records(store, q, [7, 100.0, 100.0, 200.0, 200.0]) == []
    (t,) = records(store, "SELECT * FROM changed_tiles WHERE tile_id = ?", [S.TILE])
    qw = sql_files.query("tiles_changed_since_wgs84")
    hit = records(store, qw, [7, t["lon_min"] + 1e-6, t["lat_min"] + 1e-6, t["lon_min"] + 2e-6, t["lat_min"] + 2e-6])
    assert [r["tile_id"] for r in hit] == [S.TILE]

    for pid, conf, status in (("Plow", 0.3, "needs_review"), ("Phigh", 0.8, "needs_review"),
                              ("Pdone", 0.99, "rejected")):
        with store.transaction():
            save_patch(store, Patch(pid, S.REGION, [S.TILE], [], {"logs": ["a"]}, conf, status=status))
    got = records(store, sql_files.query("patches_awaiting_review"))
    order = [r["patch_id"] for r in got]
    assert order.index("Phigh") < order.index("Plow") and "Pdone" not in order
    assert all(json.loads(r["reasons"]) == [] for r in got if r["patch_id"].startswith("Ph"))
