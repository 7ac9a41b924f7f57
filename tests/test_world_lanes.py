"""World changes keep the world's lanes consistent with its elements, and are only placed where the
fleet can drive over them (issue 16: a drive must not follow the centreline of a removed lane, an added
lane must be driven, and `simulate` must not fail for lack of a lane near a change)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import shapely

from changedet.synth import mix as M
from changedet.synth.changes import ChangeNotApplicable, apply_world_changes
from changedet.synth.dataset import load_world, procedural_worlds
from changedet.synth.drives import LaneGraph
from changedet.synth.lane_edits import lanes_after
from changedet.synth.simulate import SimulateConfig, make_scenario
from mapstore.crs import utm_region
from mapstore.elements import BOUNDARY, DIVIDER

REGION = utm_region("lanes-test", 32)


@pytest.fixture(scope="module")
def world():
    return procedural_worlds()[2]  # three lanes out, two in, 3.6 m


def _one(world, change_type, seed):
    els, recs = apply_world_changes(world, 1, np.random.default_rng(seed), M.ChangeMix({change_type: 1.0}),
                                    lanes=world.lanes)
    return els, recs[0], lanes_after(world.lanes, [recs[0].lane_edit])


def _crossings_with_kerbs(lanes, els, area):
    """Lanes whose centreline crosses a kerb inside the changed area: a drive there leaves the road."""
    kerbs = shapely.union_all([e.geom for e in els if e.cls == BOUNDARY])
    return [ln.id for ln in lanes if ln.centerline.intersection(area).intersects(kerbs)]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_removed_lane_is_not_driven_through_the_new_kerb(world, seed):
    els, rec, lanes = _one(world, M.LANE_REDUCTION, seed)
    assert rec.params["outer_cls"] == BOUNDARY
    assert _crossings_with_kerbs(world.lanes, els, rec.area), "the old lanes do cross the moved kerb"
    assert _crossings_with_kerbs(lanes, els, rec.area) == []


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_an_added_lane_is_in_the_graph_between_the_new_divider_and_the_kerb(world, seed):
    els, rec, lanes = _one(world, M.LANE_ADDITION, seed)
    new = [ln for ln in lanes if ln.attrs.get("synth") == M.LANE_ADDITION]
    assert new and len(lanes) == len(world.lanes) + len(new)
    graph = LaneGraph(lanes)
    assert all(graph.pred[ln.id] or graph.succ[ln.id] for ln in new)  # reachable: linked into the graph
    by_id = {e.id: e for e in els}
    divider = shapely.union_all([by_id[i].geom for i in rec.added if by_id[i].cls == DIVIDER])
    kerb = shapely.union_all([e.geom for e in els if e.cls == BOUNDARY and e.id in rec.moved])
    w = rec.params["lane_width_m"]
    inside = [shapely.Point(p) for ln in new for p in ln.centerline.coords if divider.distance(shapely.Point(p)) < w]
    mid = [p for p in inside if kerb.distance(p) < w and abs(divider.distance(p) - kerb.distance(p)) < 0.3]
    assert mid, "the new lane's centre runs midway between the new divider and the moved kerb"


@pytest.mark.parametrize("change_type", [M.LANE_WIDENING, M.LANE_NARROWING, M.LANE_GEOMETRY_CHANGE])
def test_lane_centres_move_with_the_lines_around_them(world, change_type):
    els, rec, lanes = _one(world, change_type, 0)
    moved = [(a, b) for a, b in zip(world.lanes, lanes) if a.centerline is not b.centerline]
    assert moved
    lines = shapely.union_all([e.geom for e in els if e.cls in (DIVIDER, BOUNDARY)])
    for _, ln in moved:  # every moved centre stays well inside its lane: at least 1 m from any line
        part = ln.centerline.intersection(rec.area)
        if not part.is_empty:
            assert part.distance(lines) > 1.0, (change_type, ln.id)
    if change_type == M.LANE_GEOMETRY_CHANGE:  # the two lanes beside the divider move by half its shift
        disp = max(a.centerline.hausdorff_distance(b.centerline) for a, b in moved)
        assert disp == pytest.approx(abs(rec.params["shift_m"]) / 2, abs=0.1)


def test_repaint_changes_leave_the_lanes_alone(world):
    for t in (M.DELETE_DIVIDER, M.DASHED_SOLID, M.INSERT_CROSSWALK):
        _, rec, lanes = _one(world, t, 0)
        assert rec.lane_edit is None and lanes == world.lanes


def test_drives_follow_the_true_lanes(world):
    sc = make_scenario(world.elements, world.lanes, REGION, 1,
                       SimulateConfig(n_changes=1, n_drives=8, seed=3, changed_share=1.0,
                                      mix=M.ChangeMix({M.LANE_ADDITION: 1.0})))
    added = {ln.id for ln in sc.true_lanes if ln.attrs.get("synth") == M.LANE_ADDITION}
    assert added and not added & {ln.id for ln in world.lanes}
    assert any(added & set(p.drive.route) for p in sc.plan), "some drive takes the added lane"


def test_too_many_changes_says_how_many_fit(world):
    with pytest.raises(ChangeNotApplicable, match=r"only \d+ of 200 world changes fit .* --changes \d+ or fewer"):
        apply_world_changes(world, 200, np.random.default_rng(0), lanes=world.lanes)


@pytest.mark.slow
def test_scenarios_succeed_over_a_sweep_of_seeds_on_the_lanelet2_map(lanelet2_osm):
    """The map with 176 elements off the lane graph (kerbs of sidewalks and squares): every seed works
    (seeds 2, 3 and 6 failed with "no lane passes near it" before changes were placed only where a lane runs)."""
    w = load_world(lanelet2_osm)
    for seed in range(12):
        sc = make_scenario(w.elements, w.lanes, REGION, 1, SimulateConfig(n_changes=4, n_drives=4, seed=seed))
        assert len(sc.records) == 4 and len(sc.plan) == 4


@pytest.mark.slow
def test_scenarios_succeed_over_a_sweep_of_seeds_on_an_av2_map(av2_dir):
    """An AV2 map has few stretches long enough for a re-striping: seed 9 placed no change at all before
    every type of the mix was tried (crossings to delete or insert are there)."""
    w = load_world(av2_dir / "7fab2350-7eaf-3b7e-a39d-6937a4c1bede")
    for seed in range(6, 12):
        sc = make_scenario(w.elements, w.lanes, REGION, 1, SimulateConfig(n_changes=4, n_drives=4, seed=seed))
        assert len(sc.records) == 4


def test_a_mix_from_the_command_line():
    mix = M.parse_mix("lane_addition=1, delete_crosswalk=3")
    assert mix.probabilities() == {M.LANE_ADDITION: 0.25, M.DELETE_CROSSWALK: 0.75}
    for bad, msg in (("lane_addition=x", "not TYPE=WEIGHT"), ("teleport=1", "unknown change types"), ("", "no change")):
        with pytest.raises(ValueError, match=msg):
            M.parse_mix(bad)


def test_simulate_takes_a_mix(world, tmp_path, capsys):
    from cli_run import run_cli

    from mapstore.importers import ImportResult
    from mapstore.store import MapStore

    db = tmp_path / "m.duckdb"
    with MapStore.open(db) as st:
        st.import_result(ImportResult(REGION, world.elements, world.lanes, source="procedural"), region=REGION.name)
    code, out, err = run_cli(["simulate", "--db", db, "--region", REGION.name, "--changes", "1", "--drives", "2",
                              "--mix", "lane_reduction=1", "--out", tmp_path / "logs", "--json"], capsys)
    assert code == 0, err
    assert [c["change_type"] for c in json.loads(out)["changes"]] == [M.LANE_REDUCTION]
    code, _, err = run_cli(["simulate", "--db", db, "--region", REGION.name, "--changes", "1", "--drives", "2",
                            "--mix", "teleport=1", "--out", tmp_path / "l2"], capsys)
    assert code == 1 and "unknown change types" in err
