"""Patch building: tile groups, fusion of many traversals, add / retire / replace against the prior."""

from __future__ import annotations

import json

import numpy as np
import patch_scenarios as S
import pytest
import shapely
import shapely.affinity
from shapely.geometry import LineString

from changedet.patches.build import PatchConfig, build_patches, diff_group, tile_groups
from changedet.patches.fuse import FuseConfig, ObservedVector, fuse
from mapstore import tiles
from mapstore.crs import av2_city_region
from mapstore.elements import MapElement
from mapstore.importers import ImportResult
from mapstore.store import MapStore


@pytest.fixture()
def store(tmp_path):
    s = S.make_store(tmp_path / "map.db")
    yield s
    s.close()


def tid(x, y):
    return int(tiles.tile_id(x, y))


def test_tile_groups_use_8_connectivity_and_negative_tiles():
    groups = tile_groups([tid(0, 0), tid(1, 1), tid(2, 2), tid(5, 5), tid(-1, -1), tid(-3, 0), tid(-3, 1)])
    as_xy = [sorted(zip(*[a.tolist() for a in tiles.tile_xy(np.array(g))])) for g in groups]
    assert sorted(as_xy) == sorted([[(-3, 0), (-3, 1)], [(-1, -1), (0, 0), (1, 1), (2, 2)], [(5, 5)]])
    assert tile_groups([]) == []


def test_fusion_is_robust_to_an_outlier_and_counts_distinct_logs():
    truth = LineString([(0, 0), (40, 0)])
    rng = np.random.default_rng(0)
    obs = [ObservedVector(f"o{i}", f"log{i}", 0, S.noisy(truth, rng, 0.03)) for i in range(4)]
    obs.append(ObservedVector("o9", "log3", 0, shapely.affinity.translate(truth, 0, 0.3)))  # same log twice
    obs.append(ObservedVector("bad", "log4", 0, shapely.affinity.translate(truth, 0, 0.8)))  # one bad traversal
    fused = fuse(obs, FuseConfig())
    assert len(fused) == 1
    f = fused[0]
    assert f.support == 5 and f.logs == ["log0", "log1", "log2", "log3", "log4"]
    assert shapely.hausdorff_distance(f.geom, truth) < 0.1  # the median ignores the 0.8 m outlier
    assert fuse(list(reversed(obs)))[0].geom.equals_exact(f.geom, 1e-9)  # order does not matter


def test_fusion_keeps_separate_lanes_and_trims_what_one_log_saw():
    a, b = LineString([(0, 0), (40, 0)]), LineString([(0, 3.5), (40, 3.5)])
    obs = [ObservedVector(f"a{i}", f"log{i}", 0, a) for i in range(3)]
    obs += [ObservedVector(f"b{i}", f"log{i}", 0, b) for i in range(3)]
    obs.append(ObservedVector("long", "log0", 0, LineString([(-20, 0), (40, 0)])))  # log0 saw 20 m more
    fused = sorted(fuse(obs), key=lambda f: f.geom.centroid.y)
    assert len(fused) == 2 and all(f.support == 3 for f in fused)
    assert fused[0].geom.bounds[0] > -1.5  # the part only one log of three saw is trimmed


def test_crosswalk_deleted_gives_one_retire_written_as_candidate(store):
    S.crosswalk_deleted(store)
    patches = build_patches(store, S.REGION)
    assert len(patches) == 1
    p = patches[0]
    assert [(op.kind, op.element_id) for op in p.ops] == [("retire", "c1")]
    ev = p.ops[0].evidence
    assert ev["traversals"] == 3 and ev["err_share"] > 0.9 and ev["observed_share"] == 1.0
    assert p.provenance["logs"] == ["log0", "log1", "log2"] and p.provenance["base_version"] == 1
    assert 0 < p.confidence <= 1
    row = store.con.execute("SELECT status, tiles, ops FROM patches WHERE patch_id = ?", [p.patch_id]).fetchone()
    assert row[0] == "candidate" and json.loads(row[1]) == [S.TILE] and json.loads(row[2])[0]["op"] == "retire"
    assert build_patches(store, S.REGION) == []  # the same evidence again: no duplicate patch
    assert store.con.execute("SELECT count(*) FROM patches").fetchone()[0] == 1


def test_lane_added_gives_one_add_with_the_fused_geometry(store):
    S.lane_added(store)
    (p,) = build_patches(store, S.REGION)
    assert [op.kind for op in p.ops] == ["add"]
    op = p.ops[0]
    assert op.cls == 0 and op.element_id.startswith(p.patch_id)
    assert op.evidence["support"] == 3 and op.evidence["spread_m"] < 0.1
    assert shapely.hausdorff_distance(op.geom, S.NEW_DIVIDER) < 0.2
    assert op.attrs == {"source": "changedet", "patch_id": p.patch_id}


def test_moved_divider_is_replaced_and_stitched_to_the_unchanged_prior(store):
    S.divider_moved(store)
    (p,) = build_patches(store, S.REGION)
    assert [(op.kind, op.element_id) for op in p.ops] == [("replace", "d1")]
    op = p.ops[0]
    assert op.old_geom.equals(S.D1) and op.evidence["displacement_m"] > 0.5
    truth = S.shifted_d1().intersection(shapely.box(0, 0, 50, 50))
    inside = op.geom.intersection(shapely.box(1, 0, 49, 50))
    assert max(shapely.distance(shapely.points(shapely.get_coordinates(inside)), truth)) < 0.2
    # outside the changed tile the prior line is kept as it was, up to both of its far ends
    coords = np.asarray(op.geom.coords)
    assert tuple(coords[0]) == (-50.0, 17.0) and tuple(coords[-1]) == (150.0, 17.0)
    assert op.geom.intersection(shapely.box(55, 0, 150, 50)).equals(LineString([(55, 17), (150, 17)]))


def test_a_move_records_what_the_cells_say_at_its_new_place(store):
    S.divider_moved(store, new_paint_err=0.4)
    (op,) = build_patches(store, S.REGION)[0].ops
    place = op.evidence["new_place"]
    # the 1 m shift over 20 m (plus tapers) leaves ~40 cells the old line does not pass through
    assert place["observed_cells"] >= 20 and place["err_mean"] == pytest.approx(0.4, abs=0.01)


def test_a_line_the_drives_moved_part_of_the_way_is_put_on_the_new_paint(store):
    """The fused line moved 0.7 m where the paint moved 1.5 m (the network's lines follow new paint only part of
    the way); PACE's cells read the new paint erroneous. The replace lands on the paint; without the
    refinement it stays between."""
    truth = S.shifted_d1(1.5)
    S.d1_drawn(store, S.shifted_d1(0.7), truth, paint_err=0.4, d1_rel=0.4, d1_err=0.5, seed=60)

    def error(cfg):  # (metres from the true line on the full-effect stretch, the op)
        (op,) = diff_group(store, S.REGION, [S.TILE], cfg)[0]
        pts = shapely.get_coordinates(op.geom.intersection(shapely.box(17, 0, 33, 50)))
        return float(np.max(shapely.distance(shapely.points(pts), truth))), op
    off, _ = error(PatchConfig(refine=None))
    on, op = error(PatchConfig())
    assert off > 0.6 and on < 0.3
    assert op.evidence["refined"]["refined_share"] > 0.3 and op.evidence["displacement_m"] > 1.2


def test_a_refinement_that_would_fold_the_line_keeps_the_fused_one():
    """A sharp corner with paint 1.2 m inside it: sliding each point along its normal onto that paint folds the
    line over itself at the corner (it would fail vetting), so the fused line is kept. Paint outside the corner
    is taken."""
    from changedet.patches.refine import PaintCells, RefineConfig, refine_to_paint

    corner = LineString([(5, 10), (25, 30), (45, 10)])
    far_away = LineString([(0, 48), (1, 48)])  # the old line, out of the way

    def refined(offset_m):
        tid, cell = tiles.cell_of(*shapely.get_coordinates(shapely.offset_curve(corner, offset_m).segmentize(0.25)).T)
        grid = np.full(tiles.CELLS_IN_TILE, np.nan)
        grid[cell[tid == S.TILE]] = 0.5
        return refine_to_paint(corner, far_away, shapely.GeometryCollection(), shapely.box(0, 0, 50, 50),
                               PaintCells({S.TILE: grid}), RefineConfig())
    line, info = refined(-1.2)  # inside the corner
    assert line.equals(corner) and info["refined_share"] == 0.0
    line, info = refined(1.2)  # outside
    assert line.is_simple and info["refined_share"] == 1.0 and info["refined_median_m"] == pytest.approx(1.0)


def test_a_fused_piece_that_hooks_back_is_spliced_into_a_simple_line():
    """Fused pieces end with hooks (a few points going back along the line) and jitter of a few cm; spliced as
    they are, the replace would cross itself and vetting would drop it (3 true re-stripings on Kotka, Lanelet2).
    The spliced line goes forward only and stays within 0.2 m of the piece."""
    from changedet.patches.build import _splice

    prior = LineString([(0, 0), (100, 0)])
    x = np.linspace(20, 40, 41)
    hooked = LineString(list(zip(x, np.full_like(x, 1.0))) + [(39.0, 1.1), (38.6, 1.0), (40.6, 0.9), (41, 0.8)])
    assert not LineString(list(hooked.coords) + [(41, 0), (100, 0)]).is_simple  # the hook, naively spliced
    line = _splice(prior, [hooked])
    assert line.is_simple and line.coords[0] == (0.0, 0.0) and line.coords[-1] == (100.0, 0.0)
    mid = shapely.get_coordinates(line.intersection(shapely.box(21, -5, 39, 5)))
    assert np.allclose(mid[:, 1], 1.0, atol=0.2)
    zig = LineString([(20, 1.0), (30, 1.0), (30.05, 1.2), (29.98, 1.05), (30.1, 0.95), (40, 1.0)])  # cm jitter
    assert not zig.is_simple and _splice(prior, [zig]).is_simple


def test_unchanged_road_gets_nothing(store):
    for i in range(3):
        S.add_traversal(store, f"log{i}", S.road_world(), seed=30 + i)
    assert build_patches(store, S.REGION) == []  # no tile is changed
    S.set_tile(store)  # a false alarm: the tile is 'changed' but the traversals agree with the prior
    ops, _ = diff_group(store, S.REGION, [S.TILE])
    assert ops == []
    assert build_patches(store, S.REGION) == []
    assert store.con.execute("SELECT count(*) FROM patches").fetchone()[0] == 0


def test_no_retire_without_evidence_on_the_elements_cells(store):
    for i in range(3):  # the crosswalk is not observed, but nobody looked at its cells either
        S.add_traversal(store, f"log{i}", S.road_world(with_crosswalk=False), seed=i)
    S.set_tile(store)
    ops, _ = diff_group(store, S.REGION, [S.TILE])
    assert ops == []
    S.write_cells(store, S.C1, 2, rel=0.05, err=0.9)  # two traversals only: below retire_min_traversals
    assert diff_group(store, S.REGION, [S.TILE])[0] == []
    assert [o.kind for o in diff_group(store, S.REGION, [S.TILE], PatchConfig(retire_min_traversals=2))[0]] \
        == ["retire"]


def test_crosswalk_that_drives_looked_at_and_did_not_see_is_retired_by_vectors(store):
    """PACE is unsure about the crossing's cells (erroneous share 0.5 < 0.6), but three drives saw its place well
    and none had a vector there: retired, found by the vectors. Two such drives against two that saw it: kept."""
    for i in range(4):
        S.add_traversal(store, f"log{i}", S.road_world(with_crosswalk=False), seed=i)
    S.write_cells(store, S.C1, 4, rel=0.3, err=0.3)
    S.set_tile(store)
    perimeter = S.C1.exterior.length
    S.write_element_views(store, "c1", {"log0": perimeter, "log1": 0.0, "log2": perimeter, "log3": 0.0}, perimeter)
    assert diff_group(store, S.REGION, [S.TILE])[0] == []  # 2 unseen of 4 looking
    store.con.execute("DELETE FROM element_traversals").fetchall()
    S.write_element_views(store, "c1", {f"log{i}": 0.9 * perimeter for i in range(3)}, perimeter)
    S.write_element_views(store, "c1", {"log3": 0.0}, 0.3 * perimeter)  # glimpsed it: did not look, no say
    (op,), _ = diff_group(store, S.REGION, [S.TILE])
    assert (op.kind, op.element_id) == ("retire", "c1")
    assert op.evidence["found_by"] == "vectors" and op.evidence["vectors"] == {"looked": 3, "unseen": 3,
                                                                                "unseen_share": 1.0}


def test_newer_patch_supersedes_a_pending_one_of_the_same_tiles(store):
    S.crosswalk_deleted(store)
    (old,) = build_patches(store, S.REGION)
    S.add_traversal(store, "log9", [(0, S.NEW_DIVIDER)], seed=99)  # more evidence: a different patch
    (new,) = build_patches(store, S.REGION)
    assert new.patch_id != old.patch_id
    status, reasons = store.con.execute("SELECT status, reasons FROM patches WHERE patch_id = ?",
                                        [old.patch_id]).fetchone()
    assert status == "rejected" and new.patch_id in reasons


def test_restriped_stretch_of_a_long_way_is_replaced(tmp_path):
    """An OSM way is hundreds of metres long; a re-striping moves 40 m of it. The move is measured inside the
    changed tiles, so the long way gets its replace (measured over the whole way, 1 m over 40 m of 600 m would
    be no move at all)."""
    long_d1 = LineString([(-300, 17), (300, 17)])
    x = np.linspace(-300, 300, 1201)
    ramp = np.clip(np.minimum((x - 5) / 10, (45 - x) / 10), 0, 1)
    moved = LineString(np.column_stack([x, 17 + ramp]))  # 1 m to the left between x = 15 and 35
    store = MapStore.open(tmp_path / "long.db")
    els = [MapElement("b1", 2, LineString([(-300, 10), (300, 10)]), {}),
           MapElement("b2", 2, LineString([(-300, 24), (300, 24)]), {}), MapElement("d1", 0, long_d1, {})]
    store.import_result(ImportResult(region=av2_city_region("PIT", S.REGION), elements=els, source="scenario"))
    try:
        for i in range(3):
            S.add_traversal(store, f"log{i}", [(2, els[0].geom), (2, els[1].geom), (0, moved)], seed=40 + i)
        S.write_cells(store, long_d1.intersection(shapely.box(0, 0, 50, 50)), 3, rel=0.4, err=0.5)
        S.set_tile(store, support=3)
        (p,) = build_patches(store, S.REGION)
        assert [(op.kind, op.element_id) for op in p.ops] == [("replace", "d1")]
        assert p.ops[0].evidence["displacement_m"] > 0.8  # the stretch moved 1 m
    finally:
        store.close()


@pytest.mark.parametrize("err, shift, retired", [(0.9, 0.0, True), (0.9, 0.7, True), (0.9, 2.5, True),
                                                 (0.2, 0.0, False)])
def test_crossing_the_drives_still_draw_is_retired_when_its_cells_saw_no_paint(store, err, shift, retired):
    """The network's anchored query copies a deleted crossing from the prior, so every drive still draws it (in
    place, drifted by more than the replace tolerance, or drifted 2.5 m off, overlapping it by IoU 0.23, onto
    cells that show no paint); its own cells read erroneous. The cells decide: a retire (flagged for the
    reviewer), never a replace, but nothing where they read reliable."""
    copy = shapely.affinity.translate(S.C1, xoff=shift)
    for i in range(3):
        S.add_traversal(store, f"log{i}", [(2, S.B1), (2, S.B2), (0, S.D1), (1, copy)], seed=50 + i)
    for g in (S.B1, S.B2, S.D1):
        S.write_cells(store, g.intersection(shapely.box(0, 0, 50, 50)), 3, rel=0.9, err=0.05)
    S.write_cells(store, S.C1, 3, rel=0.95 - err, err=err)
    S.set_tile(store, support=3)
    ops, _ = diff_group(store, S.REGION, [S.TILE])
    if retired:
        assert [(op.kind, op.element_id) for op in ops] == [("retire", "c1")]
        assert ops[0].evidence["found_by"] == "cells" and ops[0].evidence["drawn_by_drives"] is True
    else:
        assert ops == []
    ops_off, _ = diff_group(store, S.REGION, [S.TILE], PatchConfig(retire_copied_crossings=False))
    assert all(op.kind != "retire" for op in ops_off)  # the rule off: a crossing the drives drew is kept


def test_a_crossing_moved_onto_new_paint_is_moved_not_retired(store):
    """The same drift of 2.5 m, but the drives' crossing lies on new paint (its own cells read erroneous: a
    true line the prior lacks) while the old place reads erroneous too: a move, so a replace, no retire."""
    moved = shapely.affinity.translate(S.C1, xoff=2.5)
    for i in range(3):
        S.add_traversal(store, f"log{i}", [(2, S.B1), (2, S.B2), (0, S.D1), (1, moved)], seed=50 + i)
    for g in (S.B1, S.B2, S.D1):
        S.write_cells(store, g.intersection(shapely.box(0, 0, 50, 50)), 3, rel=0.9, err=0.05)
    S.write_cells(store, S.C1, 3, rel=0.05, err=0.9)
    S.write_cells(store, moved.difference(S.C1.buffer(0.5)), 3, rel=0.3, err=0.6)
    S.set_tile(store, support=3)
    ops, _ = diff_group(store, S.REGION, [S.TILE])
    assert [(op.kind, op.element_id) for op in ops] == [("replace", "c1")]
    assert ops[0].evidence["new_place"]["observed_cells"] >= 4


def test_a_line_every_drive_still_draws_is_not_retired_on_its_cells_alone(store):
    """d1's cells read 62 % erroneous, but the three drives that looked at it all drew it (their vectors found
    it): no retire (d1 runs past the tile, so a retire is a trim). When the drives drew nothing there, the cells
    and the vectors agree and it is trimmed."""
    S.crosswalk_deleted(store)  # a deleted crossing flags the tile; c1 is retired either way
    S.write_cells(store, S.D1.intersection(shapely.box(0, 0, 50, 50)), 3, rel=0.36, err=0.59)
    S.write_element_views(store, "d1", {"log0": 0.0, "log1": 0.0, "log2": 0.0}, seen_m=50.0)

    def removed(cfg):  # elements retired or trimmed; no fused line matches at match_tol_m 0 (as on AV2, where
        #                fusion left the line unmatched), so every prior line is a retire candidate
        ops, _ = diff_group(store, S.REGION, [S.TILE], cfg)
        return sorted(o.element_id for o in ops
                      if o.kind == "retire" or (o.kind == "replace" and o.evidence.get("kind") == "trimmed"))
    assert removed(PatchConfig(match_tol_m=0.0)) == ["c1"]
    assert removed(PatchConfig(match_tol_m=0.0, retire_line_min_unseen_share=None)) == ["c1", "d1"]
    store.con.execute("UPDATE element_traversals SET missing_m = 50.0 WHERE element_id = 'd1'")
    assert removed(PatchConfig(match_tol_m=0.0)) == ["c1", "d1"]
    # d1 runs through the tile (x -50..150 over a tile 0..50): trimmed, both sides outside the group stay
    ops, _ = diff_group(store, S.REGION, [S.TILE], PatchConfig(match_tol_m=0.0))
    d1 = [o for o in ops if o.element_id == "d1" or o.evidence.get("split_from") == "d1"]
    assert sorted((o.kind, round(o.geom.length)) for o in d1) == [("add", 50), ("replace", 100)]
    assert [o.attrs for o in d1 if o.kind == "add"] == [{"mark_type": "DASHED_WHITE"}]
    assert all(o.geom.intersection(shapely.box(0.5, 0, 49.5, 50)).is_empty for o in d1)


def test_a_stub_with_two_erroneous_cells_is_not_retired(tmp_path):
    """A 1 m piece of divider (two own cells) that reads erroneous beside a deleted crosswalk: the crosswalk is
    retired, the stub is not (its two cells are no evidence: `retire_min_cells`)."""
    stub = LineString([(40.2, 15.2), (41.0, 15.2)])  # two 0.5 m cells, > exclusive_margin_m from other lines
    with MapStore.open(tmp_path / "stub.db") as store:
        store.import_result(ImportResult(region=av2_city_region("PIT", S.REGION), source="scenario",
                                         elements=S.prior_elements() + [MapElement("stub", 0, stub, {})]))
        S.crosswalk_deleted(store)
        S.write_cells(store, stub, 3, rel=0.35, err=0.6)
        ops, _ = diff_group(store, S.REGION, [S.TILE])
        assert [(o.kind, o.element_id) for o in ops] == [("retire", "c1")]
        ops, _ = diff_group(store, S.REGION, [S.TILE], PatchConfig(retire_min_cells=2))
        assert sorted((o.kind, o.element_id) for o in ops) == [("retire", "c1"), ("retire", "stub")]


def test_a_refinement_leaves_a_long_line_on_its_course_outside_the_patch():
    """A 200 m prior divider of two vertices, re-striped 1.5 m over the whole tile of the patch: the refined line
    lands on the new paint inside the tile and outside it stays where it was. Before, the line ran from the last
    refined point at the tile's edge straight to the far vertex 100 m on, 1.35 m off the old course in the next
    tile: a patch moved a tile nobody called changed (a false update of the change benchmark)."""
    from changedet.patches.refine import PaintCells, RefineConfig, refine_to_paint

    area = shapely.box(0, 0, 50, 50)
    tid, cell = tiles.cell_of(*shapely.get_coordinates(LineString([(0, 18.5), (50, 18.5)]).segmentize(0.25)).T)
    grid = np.full(tiles.CELLS_IN_TILE, 0.02)  # seen, no paint ...
    grid[cell[tid == S.TILE]] = 0.5  # ... but on the new line
    line, info = refine_to_paint(S.D1, S.D1, shapely.GeometryCollection(), area, PaintCells({S.TILE: grid}),
                                 RefineConfig())
    assert info["refined_median_m"] == pytest.approx(1.5)
    outside = shapely.get_coordinates(line.difference(area).segmentize(0.25))
    assert len(outside) and max(shapely.distance(shapely.points(outside), S.D1)) < 0.01
    mid = shapely.get_coordinates(line.intersection(shapely.box(10, 0, 40, 50)).segmentize(0.5))
    assert max(abs(mid[:, 1] - 18.5)) < 0.25  # and inside the patch it took the new paint


def test_a_refinement_across_a_zig_zag_of_the_spliced_line_drops_the_fold_and_keeps_the_move():
    """The fused piece of a re-striped divider (paint moved 1.5 m over x 5..45) ends at x 22, where the splice
    zig-zags back onto the prior's line for the rest of the group. Sliding the tail onto the paint turns the
    normals at the zig-zag and folds the line in a small loop; the points left behind are dropped and the tail
    still lands on the paint (before, the whole refinement was given up and the tail stayed 1.5 m off)."""
    from changedet.patches.refine import PaintCells, RefineConfig, refine_to_paint

    truth = LineString([(-50, 17), (0, 17), (5, 18.5), (45, 18.5), (50, 17), (150, 17)])
    zig_zag = [(22, 18.5), (22.3, 17.2), (22.8, 17.6), (23.2, 17.0)]
    spliced = LineString([(-50, 17), (0, 17), (5, 18.5), *zig_zag, (50, 17), (150, 17)])
    tid, cell = tiles.cell_of(*shapely.get_coordinates(truth.intersection(shapely.box(6, 0, 44, 50)).segmentize(0.25)).T)
    grid = np.full(tiles.CELLS_IN_TILE, 0.02)  # seen, no paint ...
    grid[cell[tid == S.TILE]] = 0.5  # ... but the new line's
    line, info = refine_to_paint(spliced, S.D1, shapely.GeometryCollection(), shapely.box(0, 0, 50, 50),
                                 PaintCells({S.TILE: grid}), RefineConfig())
    tail = shapely.get_coordinates(line.intersection(shapely.box(27, 0, 40, 50)).segmentize(0.5))
    assert line.is_simple and info["refined_median_m"] == pytest.approx(1.5)
    assert max(shapely.distance(shapely.points(tail), truth)) < 0.25
