"""Vetting rules: support, geometry, length, reliable cells, paint at a move's new place, spread, continuity,
size limits."""

from __future__ import annotations

import patch_scenarios as S
import pytest
import shapely
from shapely.geometry import LineString, Polygon

from changedet.patches.build import Patch, build_patches, diff_group
from changedet.patches.lifecycle import load_patch
from changedet.patches.vet import VetConfig, op_reasons, vet, vet_candidates
from mapstore.versioning import Op


@pytest.fixture()
def store(tmp_path):
    s = S.make_store(tmp_path / "map.db")
    yield s
    s.close()


def add_op(geom, support=3, spread=0.05, eid="n1", cls=0) -> Op:
    return Op("add", eid, cls, geom=geom, attrs={}, evidence={"support": support, "spread_m": spread})


def retire_op(eid="c1", geom=S.C1, traversals=3, rel=0.05, cls=1) -> Op:
    return Op("retire", eid, cls, old_geom=geom, evidence={"traversals": traversals, "rel_share": rel})


def patch_of(*ops: Op) -> Patch:
    return Patch("Ptest", S.REGION, [S.TILE], list(ops), {"base_version": 1, "evidence": {}}, 0.9)


def test_crosswalk_deletion_is_approved_and_written(store):
    S.crosswalk_deleted(store)
    (p,) = build_patches(store, S.REGION)
    (v,) = vet_candidates(store, S.REGION)
    assert v.status == "approved" and v.reasons == ["all rules passed"]
    assert load_patch(store, p.patch_id).status == "approved"


def test_lane_seen_by_one_traversal_is_rejected_for_support(store):
    S.lane_added(store, n_logs=1)
    (p,) = build_patches(store, S.REGION)
    assert [op.kind for op in p.ops] == ["add"]
    (v,) = vet_candidates(store, S.REGION)
    assert v.status == "rejected"
    assert any("support 1 traversal(s) < 3" in r for r in v.reasons)
    stored = load_patch(store, p.patch_id)
    assert stored.status == "rejected" and stored.provenance["dropped_ops"][0]["op"] == "add"
    # the rule is configurable
    assert vet(store, p, VetConfig(min_support=1)).status == "approved"


def test_failing_ops_are_dropped_and_the_rest_kept(store):
    good = add_op(LineString([(3, 10.5), (25, 13.5), (47, 10.5)]))
    short = add_op(LineString([(30, 12), (31, 12)]), eid="n2")
    res = vet(store, patch_of(good, short))
    assert res.status == "approved" and [op.element_id for op in res.kept] == ["n1"]
    assert any("length 1.00 m < 2.0 m" in r for r in res.reasons)


def test_geometry_rules(store):
    cfg = VetConfig()
    assert any("crosses itself" in r for r in op_reasons(add_op(LineString([(0, 0), (10, 10), (10, 0), (0, 10)])), cfg))
    bow = Polygon([(0, 0), (4, 4), (4, 0), (0, 4)])
    assert any("invalid geometry" in r for r in op_reasons(add_op(bow, cls=1), cfg))
    tiny = Polygon([(0, 0), (1, 0), (1, 1), (0, 1)])
    assert any("area 1.00 m^2" in r for r in op_reasons(add_op(tiny, cls=1), cfg))
    assert op_reasons(add_op(LineString([(0, 0), (10, 0)])), cfg) == []


def test_never_retire_mostly_reliable_cells_and_need_observations(store):
    res = vet(store, patch_of(retire_op(rel=0.8)))
    assert res.status == "rejected" and any("mostly reliable" in r for r in res.reasons)
    res = vet(store, patch_of(retire_op(traversals=1)))
    assert res.status == "rejected" and any("observed by 1 traversals < 3" in r for r in res.reasons)


def test_spread_needs_review(store):
    res = vet(store, patch_of(add_op(LineString([(3, 10.5), (25, 13.5), (47, 10.5)]), spread=0.9)))
    assert res.status == "needs_review" and any("disagree by 0.90 m" in r for r in res.reasons)


def test_continuity_needs_review_when_an_end_meets_nothing(store):
    res = vet(store, patch_of(add_op(LineString([(5, 13.5), (45, 13.5)]))))  # floats between the lines
    assert res.status == "needs_review"
    assert sum("meets nothing" in r for r in res.reasons) == 2
    # two new lines that meet each other and the prior are connected
    a = add_op(LineString([(3, 10.5), (25, 13.5)]), eid="n1")
    b = add_op(LineString([(25, 13.5), (47, 10.5)]), eid="n2")
    assert vet(store, patch_of(a, b)).status == "approved"


def test_retiring_most_of_a_tile_needs_manual_approval(store):
    ops = [retire_op("c1", S.C1, cls=1), retire_op("d1", S.D1, cls=0), retire_op("b1", S.B1, cls=2)]
    res = vet(store, patch_of(*ops))
    assert res.status == "needs_review" and any("retires 3 of its 4 elements" in r for r in res.reasons)
    assert vet(store, patch_of(*ops), VetConfig(max_retire_share=0.8)).status == "approved"
    assert vet(store, patch_of(*ops), VetConfig(max_ops=2)).status == "needs_review"


def test_a_move_is_kept_where_its_new_place_reads_as_new_paint(store):
    S.divider_moved(store, new_paint_err=0.4)
    build_patches(store, S.REGION)
    (v,) = vet_candidates(store, S.REGION)
    assert v.status == "approved" and [op.kind for op in v.ops] == ["replace"]


def test_a_network_line_sitting_off_an_unchanged_line_moves_nothing(store):
    # the drives draw d1 0.6 m off where it is; the tile is flagged for another reason; PACE sees no paint at
    # the drawn place (its cells read empty) and its old cells stay mostly reliable
    off = shapely.offset_curve(S.D1, 0.6)
    S.d1_drawn(store, off, off, paint_err=0.03, d1_rel=0.8, d1_err=0.1, seed=40)
    (p,) = build_patches(store, S.REGION)
    assert [(op.kind, op.element_id) for op in p.ops] == [("replace", "d1")]  # the builder proposes the move
    (v,) = vet_candidates(store, S.REGION)
    assert v.status == "rejected"
    assert any("d1: its new place reads erroneous 0.03 < 0.15" in r for r in v.reasons)
    # a move whose new place nobody saw well is not confirmed either
    S.write_cells(store, off.intersection(shapely.box(0, 0, 50, 50)), 2, rel=0.02, err=0.9)
    ops, _ = diff_group(store, S.REGION, [S.TILE])
    assert any("cell(s) of its new place seen well < 4" in r for r in vet(store, patch_of(*ops)).reasons)


def test_a_crossing_the_drives_draw_needs_paint_at_its_place(store):
    new = Polygon([(32, 10.5), (36, 10.5), (36, 23.5), (32, 23.5)])  # a second crossing, 8 m past c1
    for i in range(3):
        S.add_traversal(store, f"log{i}", S.road_world() + [(1, new)], seed=50 + i)
    box = shapely.box(0, 0, 50, 50)
    for g in (S.B1, S.B2, S.D1, S.C1):
        S.write_cells(store, g.intersection(box), 3, rel=0.9, err=0.05)
    S.set_tile(store)
    (p,) = build_patches(store, S.REGION)
    (add,) = [op for op in p.ops if op.kind == "add"]
    assert add.cls == 1 and add.evidence["new_place"]["observed_cells"] == 0  # nobody's cells saw paint there
    assert any("nothing there confirms it" in r for r in vet(store, p).reasons)
    S.write_cells(store, new, 3, rel=0.02, err=0.45)  # PACE reads its bars as paint the prior lacks
    ops, _ = diff_group(store, S.REGION, [S.TILE])
    assert vet(store, patch_of(*ops)).status == "approved"


def test_a_move_without_new_place_evidence_is_not_judged_by_it(store):
    # a replace made by hand (or stored before the rule) carries no `new_place`: the rule has nothing to judge
    op = Op("replace", "d1", 0, geom=S.shifted_d1(), attrs=None, old_geom=S.D1,
            evidence={"support": 3, "spread_m": 0.05, "kind": "moved"})
    assert op_reasons(op, VetConfig()) == []
