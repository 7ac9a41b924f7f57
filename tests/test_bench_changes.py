"""The end-to-end change benchmark (changedet.bench.changes) and the map-quality metrics it reports.

* metric units on hand-made geometry: modified tiles, detectable truth tiles, patch geometry error,
  change windows and the copy-prior AP;
* a small procedural scenario with the oracle frame source: a deleted crosswalk and a lane-geometry
  change found (tile F1 >= 0.98), the crosswalk retired, the changed areas' AP higher after the update
  than the copy-prior's, no false update;
* the real no-change control: the overlapping AV2 pair imported into one region, no world change,
  oracle drives along the imported lane graph -> zero patches;
* the CLI's error path.
"""

from __future__ import annotations

import json
import sys

import pytest
import torch
from shapely.geometry import LineString, Polygon

from changedet.bench import metrics as M
from changedet.bench.changes import ChangeBenchConfig, run_change_benchmark
from changedet.cli import main
from changedet.synth.mix import ChangeMix
from changedet.synth.simulate import TruthChange
from mapstore import tiles
from mapstore.elements import Lane, MapElement
from mapstore.versioning import Op

torch.set_num_threads(1)

T00 = int(tiles.tile_id(0, 0))
T10 = int(tiles.tile_id(1, 0))


class _Patch:  # what the metrics read of a changedet.patches.model.Patch
    def __init__(self, tile_ids, ops):
        self.tiles, self.ops = tile_ids, ops


# ---------------------------------------------------------------- metric units


def test_modified_tiles_count_only_where_the_map_moved():
    old = LineString([(5, 20), (95, 20)])  # through tiles (0, 0) and (1, 0)
    new = LineString([(5, 20), (30, 20), (40, 21.5), (48, 20), (95, 20)])  # a bulge inside tile (0, 0) only
    replace = Op("replace", "d1", 0, geom=new, old_geom=old)
    assert M.modified_tiles([_Patch([T00], [replace])]) == {T00}
    tiny = Op("replace", "d1", 0, geom=LineString([(5, 20), (95, 20.1)]), old_geom=old)  # < modified_tol_m
    assert M.modified_tiles([_Patch([T00], [tiny])]) == set()
    add = Op("add", "n1", 0, geom=LineString([(60, 5), (70, 5)]))
    assert M.modified_tiles([_Patch([T10], [add])]) == {T10}


def test_truth_ignores_tiles_where_the_change_moves_almost_nothing():
    prior = [MapElement("d1", 0, LineString([(5, 20), (95, 20)]))]
    # moved by 1 m in tile (0, 0); in tile (1, 0) only 1 m of line moves, by 0.4 m (a taper's end)
    moved = LineString([(5, 20), (20, 21), (45, 21), (49.5, 20.4), (50.5, 20.0), (95, 20)])
    true = [MapElement("d1", 0, moved)]
    area = moved.buffer(1.0).intersection(Polygon([(15, 0), (51.5, 0), (51.5, 40), (15, 40)]))
    rec = TruthChange("lane_geometry_change", area, [], [], ["d1"])
    truth_plain, _ = M.truth_tiles([rec])
    assert truth_plain == {T00, T10}  # the area alone reaches into (1, 0)
    truth, ignore = M.truth_tiles([rec], prior=prior, true_elements=true)
    assert truth == {T00} and T10 in ignore
    assert M.event_tiles([rec], prior=prior, true_elements=true) == [{T00}]
    # a crossing drawn on two kerbs that stay: only its two ends (2 x 4 m) disappear from the map
    kerbs = [MapElement("k1", 2, LineString([(0, 10), (40, 10)])), MapElement("k2", 2, LineString([(0, 14), (40, 14)]))]
    xw = MapElement("x1", 1, Polygon([(20, 10), (30, 10), (30, 14), (20, 14)]))
    gone = TruthChange("delete_crosswalk", xw.geom.buffer(1.0), [], ["x1"], [])
    assert M.truth_tiles([gone], prior=kerbs + [xw], true_elements=kerbs)[0] == {T00}  # 6 m visible: truth
    thin = MapElement("x2", 1, Polygon([(20, 10), (30, 10), (30, 10.4), (20, 10.4)]))  # ends 0.4 m: invisible
    gone2 = TruthChange("delete_crosswalk", thin.geom.buffer(1.0), [], ["x2"], [])
    truth, ignore = M.truth_tiles([gone2], prior=kerbs + [thin], true_elements=kerbs)
    assert truth == set() and T00 in ignore


def test_patch_geometry_error_and_retire_accuracy():
    true = [MapElement("d1", 0, LineString([(0, 20), (50, 20)])),
            MapElement("c2", 1, Polygon([(30, 10), (34, 10), (34, 25), (30, 25)]))]
    ops = [Op("replace", "d1", 0, geom=LineString([(0, 20.2), (50, 20.2)]), old_geom=LineString([(0, 19), (50, 19)])),
           Op("add", "x", 0, geom=LineString([(0, 40), (40, 40)])),  # nothing true near it: a wrong addition
           Op("retire", "c1", 1, old_geom=Polygon([(10, 10), (14, 10), (14, 25), (10, 25)])),  # truly gone
           Op("retire", "c2", 1, old_geom=true[1].geom)]  # still there: a wrong retire
    g = M.patch_geometry_error([_Patch([T00], ops)], true)
    assert g["n"] == 2 and g["unmatched"] == 1
    assert g["errors_m"][0] == pytest.approx(0.2, abs=0.01)
    assert g["errors_m"][1] == M.QualityConfig().geom_cap_m
    r = M.retire_accuracy([_Patch([T00], ops)], true)
    assert (r["n"], r["correct"]) == (2, 1)


def test_change_windows_and_copy_prior_ap():
    lanes = [Lane("l1", LineString([(0, 18), (200, 18)]))]
    divider = MapElement("d1", 0, LineString([(0, 20), (200, 20)]))
    cross = MapElement("c1", 1, Polygon([(98, 16), (102, 16), (102, 24), (98, 24)]))
    area = cross.geom.buffer(1.0)
    windows = M.change_windows([area], lanes)
    assert 1 <= len(windows[0]) <= M.QualityConfig().max_windows_per_change
    assert all(abs(y - 18) < 1e-6 and abs(yaw) < 1e-6 for _, y, yaw in windows[0])
    other = MapElement("c2", 1, Polygon([(80, 16), (84, 16), (84, 24), (80, 24)]))
    prior, truth = [divider, cross, other], [divider, other]  # crossing c1 was deleted, c2 stays
    q = M.map_quality(prior, truth, truth, windows[0])
    assert q["updated"]["mAP_present"] == pytest.approx(1.0)
    assert q["copy_prior"]["AP"]["divider"]["mean"] == pytest.approx(1.0)
    pc = q["copy_prior"]["AP"]["ped_crossing"]  # one true and one stale crossing per window: P 1/2, R 1
    assert (pc["precision"], pc["recall"], pc["mean"]) == pytest.approx((0.5, 1.0, 0.5))
    assert q["gain_points_present"] == pytest.approx(100 * (1.0 - (1.0 + 0.5) / 2))
    qa = M.change_area_quality(prior, truth, truth, [area], windows)
    assert qa["windows"] == len(windows[0]) and qa["updated"]["mAP_present"] == pytest.approx(1.0)


# ---------------------------------------------------------------- end to end


SMALL = ChangeBenchConfig(random_drives_per_night=1, duration_s=16.0,
                          mix=ChangeMix({"delete_crosswalk": 1.0, "lane_geometry_change": 1.0}))


def test_procedural_scenario_with_the_oracle():
    res = run_change_benchmark("procedural", n_changes=2, traversals=3, seed=3, frames="oracle", cfg=SMALL)
    json.dumps(res)  # JSON-able as the CLI prints it
    kinds = sorted(c["change_type"] for c in res["changes"])
    assert kinds == ["delete_crosswalk", "lane_geometry_change"]
    assert all(c["traversals_planned"] >= 3 for c in res["changes"])
    assert res["tiles"]["f1"] >= 0.98, res["tiles"]
    t = res["tiles"]  # the tile ids behind the counts, for re-scoring a kept store (bench_decision_calibration)
    assert len(t["truth_ids"]) == t["truth"] and len(t["observed_ids"]) >= t["detected"]
    assert not set(t["ignored_ids"]) & set(t["truth_ids"])
    assert res["events"]["recall"] == 1.0
    rt = res["retired_truly_removed"]
    assert rt["removed_in_truth"] == 1 and rt["retired"] == 1  # the deleted crosswalk is retired
    assert res["retire_accuracy"]["share_correct"] == 1.0
    q = res["change_area_quality"]
    assert q["copy_prior_mAP_present"] < q["updated_mAP_present"]
    assert res["false_updates"]["share"] == 0.0
    assert res["patch_geometry_error"]["median_m"] is None or res["patch_geometry_error"]["median_m"] <= 0.3
    assert res["targets"]["tile_f1"]["met"] is True


def test_overlapping_av2_pair_without_changes_gives_no_patch(av2_dir):
    pair = [next(av2_dir.glob(f"{p}*")) for p in ("7fab2350", "3bffdcff")]
    cfg = ChangeBenchConfig(random_drives_per_night=5, duration_s=20.0)
    res = run_change_benchmark([str(p) for p in pair], n_changes=0, traversals=3, seed=0, frames="oracle", cfg=cfg)
    assert res["changes"] == [] and res["logs"] == 15 and res["frames_total"] > 0
    assert res["prior_elements"] > 200  # both archives are in the one region
    assert res["patches"]["built"] == 0, res["patches"]
    assert res["tiles"]["fp"] == 0 and res["false_updates"]["modified_tiles"] == 0
    assert res["map_version"] == res["base_version"]


def _cli(monkeypatch, capsys, *args) -> tuple[int, str]:
    monkeypatch.setattr(sys, "argv", ["changedet", "bench", "changes", *args])
    code = 0
    try:
        main()
    except SystemExit as e:
        code = int(e.code or 0)
    return code, capsys.readouterr().err


@pytest.mark.parametrize("args, text", [
    (["--map", "procedural", "--changes", "1", "--traversals", "0"], "--traversals must be >= 1"),
    (["--map", "/nowhere/map.osm", "--changes", "1"], "no such map"),
    (["--map", "procedural", "--changes", "1", "--frames", "magic"], "unknown frame source"),
    (["--map", "procedural", "--changes", "1", "--random-drives", "-1"], "--random-drives must be >= 0"),
])
def test_cli_bench_changes_errors(monkeypatch, capsys, args, text):
    code, err = _cli(monkeypatch, capsys, *args)
    assert code == 1 and err.startswith("error: ") and err.count("\n") == 1 and text in err, err
