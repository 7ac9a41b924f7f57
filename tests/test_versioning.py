"""Versioned apply, conflicts and re-basing, rollback exactness, revert; the patch life cycle on top."""

from __future__ import annotations

import patch_scenarios as S
import pytest
import shapely
from shapely.geometry import LineString

from changedet.patches.build import Patch, build_patches
from changedet.patches.lifecycle import (
    PatchError,
    apply_patch,
    approve_patch,
    load_patch,
    reject_patch,
    reset_set,
    rollback_patch,
    save_patch,
)
from changedet.patches.vet import vet_candidates
from mapstore import tiles
from mapstore.geojson_io import export_features
from mapstore.store import MapStore, StoreError
from mapstore.versioning import Op, PatchConflict, apply_ops, live_snapshot, revert, rollback


@pytest.fixture()
def store(tmp_path):
    s = S.make_store(tmp_path / "map.db")
    yield s
    s.close()


def h(store: MapStore, eid: str) -> str:
    (el,) = [e for e in store.elements(S.REGION) if e.id == eid]
    return store.element_hash(el)


def three_ops(store: MapStore) -> list[Op]:
    moved = shapely.affinity.translate(S.D1, 0, 0.8)
    return [Op("add", "n1", 0, geom=S.NEW_DIVIDER, attrs={"source": "test"}),
            Op("retire", "c1", 1, old_geom=S.C1, base_hash=h(store, "c1")),
            Op("replace", "d1", 0, geom=moved, old_geom=S.D1, base_hash=h(store, "d1"))]


def rows(store: MapStore) -> int:
    return store.con.execute("SELECT count(*) FROM elements").fetchone()[0]


def features_without_history(store: MapStore, version: int) -> list:
    fc = export_features(store, S.REGION, version=version)
    out = []
    for f in fc["features"]:
        props = {k: v for k, v in f["properties"].items() if k not in ("version_added", "version_retired")}
        out.append((f["id"], repr(f["geometry"]), repr(sorted(props.items()))))
    return sorted(out)


def test_apply_ops_makes_one_patch_version(store):
    v = apply_ops(store, S.REGION, three_ops(store), note="test patch")
    assert v == 2 and store.versions(S.REGION)[-1]["kind"] == "patch"
    live = {e.id: e for e in store.elements(S.REGION)}
    assert set(live) == {"b1", "b2", "d1", "n1"}
    assert live["d1"].geom.equals(shapely.affinity.translate(S.D1, 0, 0.8))
    assert live["d1"].attrs == {"mark_type": "DASHED_WHITE"}  # a replace keeps the attributes
    assert {e.id for e in store.elements(S.REGION, version=1)} == {"b1", "b2", "d1", "c1"}  # history kept
    assert rows(store) == 4 + 2  # n1 and the new d1 row; nothing deleted


def test_conflicting_ops_write_nothing(store):
    before = (live_snapshot(store, S.REGION), rows(store), store.current_version(S.REGION))
    bad = [Op("retire", "zz", 1, old_geom=S.C1), Op("add", "b1", 2, geom=S.B1, attrs={})]
    with pytest.raises(PatchConflict) as e:
        apply_ops(store, S.REGION, three_ops(store) + bad)
    assert any("zz" in r and "not live" in r for r in e.value.reasons)
    assert any("add b1" in r and "already live" in r for r in e.value.reasons)
    assert (live_snapshot(store, S.REGION), rows(store), store.current_version(S.REGION)) == before


def test_rollback_restores_the_previous_live_set_exactly(store):
    snap1, export1 = live_snapshot(store, S.REGION, 1), features_without_history(store, 1)
    v2 = apply_ops(store, S.REGION, three_ops(store))
    snap2 = live_snapshot(store, S.REGION, v2)
    assert snap2 != snap1
    n_rows = rows(store)
    v3 = rollback(store, S.REGION)
    assert v3 == 3 and store.versions(S.REGION)[-1]["kind"] == "rollback"
    assert live_snapshot(store, S.REGION, v3) == snap1  # ids, classes, attrs, WKB bytes
    assert features_without_history(store, v3) == export1  # the GeoJSON export too
    assert live_snapshot(store, S.REGION, v2) == snap2 and live_snapshot(store, S.REGION, 1) == snap1
    assert rows(store) == n_rows + 2  # c1 and the old d1 re-inserted as copies; nothing deleted


def test_rollback_to_an_older_version_and_bad_targets(store):
    apply_ops(store, S.REGION, [Op("retire", "c1", 1, base_hash=h(store, "c1"))])
    apply_ops(store, S.REGION, [Op("retire", "b2", 2, base_hash=h(store, "b2"))])
    v = rollback(store, S.REGION, to_version=1)
    assert live_snapshot(store, S.REGION, v) == live_snapshot(store, S.REGION, 1)
    with pytest.raises(StoreError, match="earlier version"):
        rollback(store, S.REGION, to_version=v)


def test_revert_undoes_one_version_and_keeps_later_ones(store):
    va = apply_ops(store, S.REGION, [Op("retire", "c1", 1, base_hash=h(store, "c1"))])
    vb = apply_ops(store, S.REGION, [Op("add", "n1", 0, geom=S.NEW_DIVIDER, attrs={})])
    v = revert(store, S.REGION, va)
    assert {e.id for e in store.elements(S.REGION, v)} == {"b1", "b2", "d1", "c1", "n1"}
    assert vb < v
    # reverting a version whose element a later version changed again is refused
    vc = apply_ops(store, S.REGION, [Op("replace", "b1", 2, geom=shapely.affinity.translate(S.B1, 0, 1),
                                        base_hash=h(store, "b1"))])
    apply_ops(store, S.REGION, [Op("retire", "b1", 2, base_hash=h(store, "b1"))])
    with pytest.raises(PatchConflict, match="changed again"):
        revert(store, S.REGION, vc)


def test_an_element_changed_since_the_ops_were_built_is_a_conflict(store):
    stale = Op("retire", "d1", 0, base_hash=h(store, "d1"))
    apply_ops(store, S.REGION, [Op("replace", "d1", 0, geom=shapely.affinity.translate(S.D1, 0, 1),
                                   base_hash=h(store, "d1"))])
    with pytest.raises(PatchConflict, match="changed at version 2"):
        apply_ops(store, S.REGION, [stale], base_version=1)


def test_two_patches_touching_the_same_element(store):
    S.crosswalk_deleted(store)
    (first,) = build_patches(store, S.REGION)
    vet_candidates(store, S.REGION)
    # a second patch built on the same base version that moves the same crosswalk
    second = Patch("Psecond", S.REGION, [S.TILE],
                   [Op("replace", "c1", 1, geom=shapely.affinity.translate(S.C1, 1, 0), old_geom=S.C1,
                       base_hash=h(store, "c1"), evidence={"support": 3})],
                   {"base_version": 1, "logs": [], "evidence": {}}, 0.8, status="approved")
    # and a third on the same base touching another element: it can be re-based
    third = Patch("Pthird", S.REGION, [S.TILE],
                  [Op("replace", "b2", 2, geom=shapely.affinity.translate(S.B2, 0, 0.7), old_geom=S.B2,
                      base_hash=h(store, "b2"), evidence={"support": 3})],
                  {"base_version": 1, "logs": [], "evidence": {}}, 0.8, status="approved")
    with store.transaction():
        save_patch(store, second)
        save_patch(store, third)
    v = apply_patch(store, first.patch_id)
    assert v == 2 and "c1" not in {e.id for e in store.elements(S.REGION)}
    assert store.con.execute("SELECT state FROM tile_state WHERE tile_id = ?", [S.TILE]).fetchone()[0] == "patched"
    with pytest.raises(PatchConflict, match="c1"):
        apply_patch(store, "Psecond")
    refused = load_patch(store, "Psecond")
    assert refused.status == "rejected" and any("conflict: replace c1" in r for r in refused.reasons)
    assert store.current_version(S.REGION) == 2
    v3 = apply_patch(store, "Pthird")
    assert v3 == 3 and any("re-based from version 1 onto 2" in r for r in load_patch(store, "Pthird").reasons)
    assert "re-based" in store.versions(S.REGION)[-1]["note"]


def test_patch_life_cycle_guards_and_rollback(store):
    S.crosswalk_deleted(store)
    (p,) = build_patches(store, S.REGION)
    with pytest.raises(PatchError, match="not been vetted"):
        apply_patch(store, p.patch_id)
    with pytest.raises(PatchError, match="unknown patch"):
        apply_patch(store, "Pnope")
    snap = live_snapshot(store, S.REGION)
    approve_patch(store, p.patch_id)
    v = apply_patch(store, p.patch_id)
    assert load_patch(store, p.patch_id).applied_version == v
    with pytest.raises(PatchError, match="already applied"):
        apply_patch(store, p.patch_id)
    rb = rollback_patch(store, p.patch_id)
    assert live_snapshot(store, S.REGION, rb) == snap and load_patch(store, p.patch_id).status == "rolled_back"
    other = Patch("Pother", S.REGION, [S.TILE], [Op("add", "x", 0, geom=LineString([(0, 12), (9, 12)]), attrs={})],
                  {"base_version": rb, "evidence": {}}, 0.5)
    with store.transaction():
        save_patch(store, other)
    reject_patch(store, "Pother", "not convinced")
    with pytest.raises(PatchError, match="rejected.*not convinced"):
        apply_patch(store, "Pother")


def test_a_patch_resets_every_tile_its_ops_move_not_only_its_group(store):
    # d1 (y = 17, x -50..150) re-striped 1 m over x 30..70: its group is tile (0, 0), but the moved stretch runs
    # 20 m into tile (1, 0); west of x 30 the new line is the old one within 5 cm (a re-estimate, not a move)
    new = LineString([(-50, 17.05), (25, 17.0), (30, 18), (70, 18), (75, 17.0), (150, 16.95)])
    east, west = int(tiles.tile_id(1, 0)), int(tiles.tile_id(-1, 0))
    S.add_votes(store, east, ["a", "b"], 40.0, S.NOW)  # judged against the prior before the patch
    S.add_votes(store, west, ["a", "b"], 40.0, S.NOW)
    p = Patch("Pmove", S.REGION, [S.TILE], [Op("replace", "d1", 0, geom=new, old_geom=S.D1,
                                               base_hash=h(store, "d1"), evidence={"support": 3})],
              {"base_version": 1, "logs": [], "evidence": {}}, 0.8, status="approved")
    with store.transaction():
        save_patch(store, p)
    assert reset_set(p) == sorted([S.TILE, east])

    def traversal_rows(tile: int) -> int:
        return store.con.execute("SELECT count(*) FROM tile_traversals WHERE tile_id = ?", [tile]).fetchone()[0]

    def state(tile: int) -> str | None:
        r = store.con.execute("SELECT state FROM tile_state WHERE tile_id = ?", [tile]).fetchone()
        return r and r[0]

    apply_patch(store, "Pmove")
    assert (state(S.TILE), state(east), traversal_rows(east)) == ("patched", "patched", 0)
    assert (state(west), traversal_rows(west)) == (None, 2)  # untouched: its evidence still judges its prior
    rollback_patch(store, "Pmove")  # the old line is back in both tiles: both reset again
    assert (state(east), traversal_rows(east), traversal_rows(west)) == ("patched", 0, 2)
