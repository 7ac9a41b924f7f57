"""Changelog per map version (mapstore.changelog, `changedet changelog`, the view element_changes): after applying
patches, the changelog's counts equal the applied patches' ops, with the patch and its evidence on every row."""

from __future__ import annotations

import json

import geopandas as gpd
import patch_scenarios as S
import pytest
from cli_run import run_cli
from shapely.geometry import LineString

from changedet.patches.lifecycle import apply_patch, rollback_patch, save_patch
from changedet.patches.model import Patch
from mapstore.changelog import change_counts, changelog_rows
from mapstore.store import MapStore
from mapstore.versioning import Op

KIND_TO_CHANGE = {"add": "added", "retire": "retired", "replace": "modified"}
LOGS = ["log0", "log1", "log2", "log3"]


def _patch(store: MapStore, pid: str, ops: list[Op], n_logs: int, confidence: float) -> Patch:
    return Patch(pid, S.REGION, [S.TILE], ops, {"base_version": store.current_version(S.REGION),
                                                "logs": LOGS[:n_logs], "support": n_logs},
                 confidence, status="approved")


@pytest.fixture()
def patched(tmp_path):
    """The scenario road with three applied patches: P1 retires the crossing, P2 adds a divider and moves d1, P3
    moves b1. -> (db path, the patches)."""
    db = tmp_path / "map.db"
    store = S.make_store(db)
    live = {e.id: e for e in store.elements(S.REGION)}
    ev = {"support": 3, "confidence": 0.9}

    def op(kind, eid, geom=None):
        el = live.get(eid)
        return Op(kind, eid, el.cls if el else 0, geom=geom, attrs=None if el else {"mark_type": "SOLID_WHITE"},
                  old_geom=None if el is None else el.geom, base_hash=None if el is None else store.element_hash(el),
                  evidence=dict(ev))

    patches = [
        _patch(store, "P1", [op("retire", "c1")], 3, 0.8),
        _patch(store, "P2", [op("add", "P2:n0", S.NEW_DIVIDER), op("replace", "d1", S.shifted_d1())], 4, 0.7),
        _patch(store, "P3", [op("replace", "b1", LineString([(-50, 10.3), (150, 10.3)]))], 2, 0.6),
    ]
    for p in patches:
        save_patch(store, p)
        p.applied_version = apply_patch(store, p.patch_id)
    store.close()
    return db, patches


def test_changelog_counts_equal_the_applied_ops(patched, tmp_path, capsys):
    db, patches = patched
    want = {c: 0 for c in KIND_TO_CHANGE.values()}
    for p in patches:
        for o in p.ops:
            want[KIND_TO_CHANGE[o.kind]] += 1
    out = tmp_path / "changes.geojson"
    code, stdout, err = run_cli(["changelog", "--db", db, "--region", S.REGION, "--from", 1, "--to", 4, out], capsys)
    assert code == 0, err
    assert "4 changes" in stdout and "1 added, 1 retired, 2 modified" in stdout
    fc = json.loads(out.read_text())
    assert fc["changedet_changelog"]["counts"] == want
    by_id = {f["id"]: f["properties"] for f in fc["features"]}
    for p in patches:
        for o in p.ops:  # every op: its element under its own (stable) id, the patch and its evidence
            row = by_id[o.element_id]
            assert row["change"] == KIND_TO_CHANGE[o.kind] and row["patch_id"] == p.patch_id
            assert row["traversals"] == len(p.provenance["logs"]) and row["patch_confidence"] == pytest.approx(
                p.confidence)
            assert row["op_confidence"] == pytest.approx(0.9) and row["version"] == p.applied_version
    retired = by_id["c1"]
    assert fc["features"][list(by_id).index("c1")]["geometry"]["type"] == "Polygon" and retired["hash_after"] is None

    # GeoParquet holds the same rows.
    pq = tmp_path / "changes.parquet"
    assert run_cli(["changelog", "--db", db, "--region", S.REGION, "--from", 1, pq], capsys)[0] == 0
    gdf = gpd.read_parquet(pq)
    assert gdf.crs.to_epsg() == 4326 and sorted(gdf["element_id"]) == sorted(by_id)
    assert dict(gdf["change"].value_counts()) == {k: v for k, v in want.items() if v}


def test_the_view_shows_each_version_step(patched):
    db, patches = patched
    with MapStore.open(db, read_only=True) as store:
        for p in patches:
            step = changelog_rows(store, S.REGION, p.applied_version - 1, p.applied_version)
            view = store.con.execute("SELECT element_id, change, patch_id FROM element_changes WHERE region = ? AND "
                                     "version = ? ORDER BY element_id", [S.REGION, p.applied_version]).fetchall()
            assert [(r["element_id"], r["change"], r["patch_id"]) for r in step] == view
            assert sorted((o.element_id, KIND_TO_CHANGE[o.kind]) for o in p.ops) == [v[:2] for v in view]


def test_a_rolled_back_change_nets_out(patched):
    db, _ = patched
    with MapStore.open(db) as store:
        v = rollback_patch(store, "P3")
        rows = changelog_rows(store, S.REGION, 1, v)
        assert "b1" not in {r["element_id"] for r in rows}  # moved and moved back: the same at both ends
        assert change_counts(rows) == {"added": 1, "retired": 1, "modified": 1}
        (b1,) = changelog_rows(store, S.REGION, 4, v)  # the rollback itself restores b1
        assert b1["element_id"] == "b1" and b1["version_kind"] == "rollback" and b1["patch_id"] is None


def test_changelog_bad_input_is_one_line(patched, tmp_path, capsys):
    db, _ = patched
    code, _, err = run_cli(["changelog", "--db", db, "--region", S.REGION, "--from", 3, "--to", 2,
                            tmp_path / "c.geojson"], capsys)
    assert code == 1 and "--from < --to" in err and err.count("\n") == 1
    code, _, err = run_cli(["changelog", "--db", db, "--region", S.REGION, "--from", 1, tmp_path / "c.csv"], capsys)
    assert code == 2 and "GeoParquet" in err
