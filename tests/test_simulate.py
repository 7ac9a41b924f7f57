"""`changedet simulate`: the true world, the drive plan, logs and ground truth beside them."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest
import shapely
from flow_world import REGION, SIM

from changedet import cli
from changedet.frames.logs import list_logs, read_ground_truth, read_log
from changedet.synth.simulate import (
    SimulateConfig,
    make_scenario,
    read_true_elements,
    read_truth,
    truth_dir,
    write_night,
)
from mapstore.store import MapStore
from mapstore.window import WindowIndex

GROUND_BAND_M = 0.3  # |height above ground| below this: a ground return


def _main(monkeypatch, capsys, *args) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["changedet", *map(str, args)])
    with pytest.raises(SystemExit) as e:
        cli.main()
        raise SystemExit(0)
    out = capsys.readouterr()
    return int(e.value.code or 0), out.out, out.err


def test_logs_and_truth_beside_them(flow_world):
    logs = list_logs(flow_world.logs)
    assert len(logs) == SIM.n_drives
    gt_root = truth_dir(flow_world.logs)
    assert gt_root.parent == flow_world.logs.parent and gt_root != flow_world.logs
    for d in flow_world.logs.iterdir():  # nothing of the truth inside what the pipeline reads
        assert {p.name for p in d.iterdir()} <= {"meta.json", "frames.parquet", "sensor.npy", "observed.npy"}
    info = read_truth(flow_world.logs)
    assert [c.change_type for c in info["changes"]] == ["delete_crosswalk", "lane_geometry_change"]
    assert sorted(info["logs"]["1"]) == [p.name for p in logs]
    world = json.loads((gt_root / "true_world.geojson").read_text())
    assert world["type"] == "FeatureCollection" and len(world["features"]) == len(read_true_elements(flow_world.logs))
    lon, lat = world["features"][0]["geometry"]["coordinates"][0]
    assert abs(lon - 24.94) < 0.1 and abs(lat - 60.17) < 0.1  # WGS84 near the region's origin
    for p in logs:
        log = read_log(p)
        gt = read_ground_truth(p)
        assert len(gt.vectors) == len(log) == log.meta.frame_count > 0
        assert log.meta.region == REGION and log.sensor.shape[1:] == (3, 200, 100)


def test_true_world_differs_from_prior_exactly_by_the_changes(flow_world):
    info = read_truth(flow_world.logs)
    truth = {e.id: e for e in read_true_elements(flow_world.logs)}
    with MapStore.open(flow_world.prior_db, read_only=True) as st:
        prior = {e.id: e for e in st.elements(REGION)}
    changed = set()
    for c in info["changes"]:
        changed |= set(c.added) | set(c.removed) | set(c.moved)
    assert changed
    for eid in set(prior) | set(truth):
        same = eid in prior and eid in truth and shapely.equals_exact(prior[eid].geom, truth[eid].geom, 1e-9)
        assert same == (eid not in changed), eid
    deleted = next(c for c in info["changes"] if c.change_type == "delete_crosswalk")
    assert deleted.removed and all(r not in truth for r in deleted.removed)


def test_every_change_site_is_traversed_several_times(flow_world):
    info = read_truth(flow_world.logs)
    targets = info["targets"]
    for k, c in enumerate(info["changes"]):
        over = [lid for lid, t in targets.items() if t == k]
        assert len(over) >= 3
        for lid in over:  # the drive's true poses pass within the sensor window of the change
            gt = read_ground_truth(flow_world.logs / lid)
            xy = gt.true_poses.xy()
            assert shapely.distance(c.area, shapely.points(xy)).min() < 15.0
    assert any(t is None for t in targets.values())  # and one random route


def test_sensor_frames_show_the_true_world_not_the_prior(flow_world):
    """Bright intensity cells concentrate on the TRUE dividers; the deleted crosswalk is not painted."""
    info = read_truth(flow_world.logs)
    deleted = next(c for c in info["changes"] if c.change_type == "delete_crosswalk")
    with MapStore.open(flow_world.prior_db, read_only=True) as st:
        gone = [e for e in st.elements(REGION) if e.id in deleted.removed]
    over = [lid for lid, t in info["targets"].items() if t == info["changes"].index(deleted)]
    gone_index, true_index = WindowIndex(gone), WindowIndex(read_true_elements(flow_world.logs))
    from models.bev import rasterize

    on_gone, on_true, n_gone, n_true = 0.0, 0.0, 0, 0
    for lid in over:
        log, gt = read_log(flow_world.logs / lid), read_ground_truth(flow_world.logs / lid)
        for i in range(len(log)):
            pose = gt.true_poses.pose(i)
            f, obs = log.frame(i), log.observed_mask(i)
            obs = obs & (np.abs(f[1]) < GROUND_BAND_M)  # ground returns: not the cars and walls around the road
            true_any = rasterize([(c, p) for c, p, _ in gt.vectors[i]], thickness=3).any(0)
            g = rasterize([(v.cls, v.pts) for v in gone_index.query(*pose)], fill_crossings=True).any(0)
            g &= obs & ~true_any  # where the zebra was, away from any true line
            t = rasterize([(c, p) for c, p, _ in gt.vectors[i] if c == 0]).any(0) & obs
            on_gone, n_gone = on_gone + f[0][g].sum(), n_gone + g.sum()
            on_true, n_true = on_true + f[0][t].sum(), n_true + t.sum()
    assert n_gone > 100 and n_true > 100
    assert on_true / n_true > 2.5 * on_gone / n_gone  # paint on true dividers, bare asphalt where the zebra was
    assert len(true_index) > 0


def test_seeded_and_nights_written_separately_are_identical(flow_world, tmp_path):
    with MapStore.open(flow_world.prior_db, read_only=True) as st:
        prior, lanes, region = st.elements(REGION), st.lanes(REGION), st.get_region(REGION)
    cfg = SimulateConfig(n_changes=1, n_drives=4, nights=2, seed=11, drive=SIM.drive)
    a, b = make_scenario(prior, lanes, region, 1, cfg), make_scenario(prior, lanes, region, 1, cfg)
    assert [r.to_dict() for r in a.records] == [r.to_dict() for r in b.records]
    assert [p.log_id for p in a.plan] == [p.log_id for p in b.plan]
    a.plan, b.plan = a.plan[:3], b.plan[:3]  # keep it small: 2 logs of night 1, 1 of night 2
    write_night(a, tmp_path / "one", 1)
    write_night(a, tmp_path / "one", 2)
    write_night(b, tmp_path / "two", 2)  # night 2 alone
    one = read_log(tmp_path / "one" / b.night_plan(2)[0].log_id)
    two = read_log(tmp_path / "two" / b.night_plan(2)[0].log_id)
    assert np.array_equal(np.asarray(one.sensor), np.asarray(two.sensor))
    assert np.array_equal(one.poses.xy(), two.poses.xy())
    d1, d2 = (int(read_log(tmp_path / "one" / p.log_id).poses.timestamp_ns[0] // 86_400_000_000_000)
              for p in (a.night_plan(1)[0], a.night_plan(2)[0]))
    assert d2 == d1 + 1  # night 2 is the next fleet day


def test_config_is_validated():
    with pytest.raises(ValueError, match="nights"):
        SimulateConfig(nights=0)
    with pytest.raises(ValueError, match="changed_share"):
        SimulateConfig(changed_share=1.5)


def test_cli_simulate_and_its_errors(flow_world, tmp_path, monkeypatch, capsys):
    db = flow_world.prior_db
    code, out, _ = _main(monkeypatch, capsys, "simulate", "--db", db, "--region", REGION, "--changes", 1,
                         "--drives", 1, "--duration", 4, "--seed", 2, "--out", tmp_path / "logs", "--json")
    assert code == 0, out
    info = json.loads(out)
    assert info["logs"] == 1 and len(info["changes"]) == 1
    assert len(list_logs(tmp_path / "logs")) == 1 and (tmp_path / "logs.gt" / "scenario.json").is_file()
    code, _, err = _main(monkeypatch, capsys, "simulate", "--db", db, "--region", "nowhere", "--changes", 1,
                         "--drives", 1, "--out", tmp_path / "x")
    assert code == 1 and "unknown region" in err and "\n" == err[-1] and err.count("\n") == 1
    code, _, err = _main(monkeypatch, capsys, "simulate", "--db", tmp_path / "missing.duckdb", "--region", REGION,
                         "--changes", 1, "--drives", 1, "--out", tmp_path / "x")
    assert code == 1 and "no store" in err
    code, _, err = _main(monkeypatch, capsys, "simulate", "--db", db, "--region", REGION, "--changes", 1,
                         "--drives", 2, "--nights", 1, "--night", 3, "--out", tmp_path / "y")
    assert code == 1 and "night 3" in err and not (tmp_path / "y").exists()
    code, _, _ = _main(monkeypatch, capsys, "simulate", "--db", db)
    assert code == 2  # usage error
