"""A region with no HD map: the nightly flow maps it from the drives (changedet.patches.bootstrap).

The mechanism does not depend on the network, so these tests run it with the oracle frame source (true
vectors + noise): one night of drives over an SD-only region must leave a first map version made of adds
that scores well against the true world, and a second night must not churn it."""

from __future__ import annotations

import dataclasses

import pytest
import shapely

from changedet import night
from changedet.bench import metrics
from changedet.bench.bootstrap import score_poses, sd_layer
from changedet.frames.network import OracleFrameSource
from changedet.frames.snapshot import PriorSnapshot
from changedet.frames.sources import model_for_run
from changedet.patches.bootstrap import BootstrapConfig, bootstrap_tiles, bootstrap_vet
from changedet.patches.lifecycle import list_patches
from changedet.patches.vet import VetConfig
from changedet.synth.drives import DriveConfig
from changedet.synth.procedural import procedural_world
from changedet.synth.simulate import SimulateConfig, make_scenario, write_night
from mapstore.crs import tmerc_region
from mapstore.importers import ImportResult
from mapstore.store import MapStore
from mapstore.tiles import tile_bounds

REGION = "boot"


def _night(db, logs) -> dict[str, night.RegionUpdate]:
    source, config = OracleFrameSource(seed=0), night.NightConfig(auto_apply=True)
    with MapStore.open(db) as store:
        disc = night.discover_logs(store, logs)
        priors = {r: PriorSnapshot.from_store(store, r) for r in sorted({p.region for p in disc.pending})}
        results = [night.run_log(priors[p.region], p, source, config.evidence, config.infer) for p in disc.pending]
        outcomes = night.merge_results(store, results)
        todo = night.regions_to_update(store, outcomes, config.auto_apply)
        return {r: night.update_region(store, r, config, new_logs=new) for r, new in todo.items()}


@pytest.fixture(scope="module")
def booted(tmp_path_factory):
    """An SD-only region, the true world, and the store after night 1 and after night 2 (copies)."""
    import shutil

    tmp = tmp_path_factory.mktemp("boot")
    w = procedural_world()
    truth = ImportResult(tmerc_region(REGION, 24.94, 60.17), w.elements, w.lanes, source="procedural")
    db, logs = tmp / "boot.duckdb", tmp / "logs"
    with MapStore.open(db) as store:
        version = store.import_result(ImportResult(truth.region, [], [], sd_layer(truth), source="sd only"))
        assert store.is_bootstrap(REGION)
    cfg = SimulateConfig(n_changes=0, n_drives=8, nights=2, seed=3, drive=DriveConfig(duration_s=12.0))
    scenario = make_scenario(list(w.elements), list(w.lanes), truth.region, version, cfg)
    write_night(scenario, logs, 1)
    first = _night(db, logs)[REGION]
    after1 = tmp / "after1.duckdb"
    shutil.copy(db, after1)
    write_night(scenario, logs, 2)
    second = _night(db, logs)[REGION]
    return {"truth": w.elements, "scenario": scenario, "after1": after1, "after2": db, "first": first,
            "second": second}


def test_an_sd_only_import_is_a_bootstrap_region_and_an_hd_import_is_not(tmp_path):
    w = procedural_world()
    reg = tmerc_region("r", 24.94, 60.17)
    with MapStore.open(tmp_path / "s.duckdb") as store:
        roads = sd_layer(ImportResult(reg, w.elements, w.lanes))
        store.import_result(ImportResult(reg, [], [], roads, source="sd"))
        assert store.is_bootstrap("r") and not store.is_bootstrap("no such region")
        store.import_result(ImportResult(dataclasses.replace(reg, name="hd"), w.elements, w.lanes, roads))
        assert not store.is_bootstrap("hd")  # an imported HD map: change detection, not bootstrap
        store.import_result(ImportResult(dataclasses.replace(reg, name="hd_only"), w.elements, w.lanes))
        assert not store.is_bootstrap("hd_only")
    assert model_for_run("model", None, bootstrap=True) == "pgmapnet"
    assert model_for_run("model", "my.pt", bootstrap=True) == "my.pt"  # --model given: as given
    assert model_for_run("model", None, bootstrap=False) is None
    assert model_for_run("oracle", None, bootstrap=True) is None


def test_first_night_writes_the_regions_first_map(booted):
    first = booted["first"]
    assert first.version_before == 1 and first.version_after > 1 and first.applied
    with MapStore.open(booted["after1"], read_only=True) as store:
        assert store.is_bootstrap(REGION)  # the map is the pipeline's own: still a bootstrap region
        report = night.region_report(store, first, [])
        assert report["bootstrap"] and report["versions_created"]
        md = night.report_markdown({"run": {}, "logs": dict.fromkeys(
            ("found", "already_known", "new", "ingested", "skipped", "quarantined", "failed", "frames", "real_frames"), 0),
            "log_outcomes": [], "regions": {REGION: report}, "timings_s": {}})
        assert "drawn from the drives" in md
        patches = [p for p in list_patches(store, REGION) if p.status == "applied"]
        assert patches and all(op.kind == "add" for p in patches for op in p.ops)
        assert all(op.evidence["support"] >= VetConfig().min_support for p in patches for op in p.ops)
        states = {s["tile_id"]: s["state"] for s in night.tile_states(store, REGION)}
        assert all(states.get(t) == "patched" for p in patches for t in p.tiles)
        # the applied patches consumed their tiles' evidence: those tiles wait for new drives
        assert not set(bootstrap_tiles(store, REGION)) & {t for p in patches for t in p.tiles}
        current = store.elements(REGION)
    # where the first map was made (the patched tiles), it matches the world: oracle vectors, fused
    area = shapely.union_all([shapely.box(*(float(v) for v in tile_bounds(t))) for p in patches for t in p.tiles])
    inside = [p for p in score_poses(booted["scenario"], 5) if area.contains(shapely.Point(p[0], p[1]))]
    q = metrics.change_area_quality([], current, booted["truth"], [area], [inside])["updated"]
    assert inside and q["mAP"] > 0.25, q["mAP"]
    assert all(q["AP"][c]["precision"] > 0.6 for c in ("divider", "boundary")), q["AP"]


def test_the_second_night_refines_without_churning(booted):
    with MapStore.open(booted["after1"], read_only=True) as store:
        n1 = len(store.elements(REGION))
    with MapStore.open(booted["after2"], read_only=True) as store:
        cur = store.elements(REGION)
        applied2 = [p for p in list_patches(store, REGION) if p.status == "applied"
                    and p.provenance["base_version"] >= booted["first"].version_after]
    poses = score_poses(booted["scenario"], 5)
    assert len(cur) >= n1 * 0.8  # the map grows or stays; it is not rebuilt
    replaced = sum(op.kind == "replace" for p in applied2 for op in p.ops)
    assert replaced <= max(2, n1 // 4)  # a correct first map is not redrawn every night
    with MapStore.open(booted["after1"], read_only=True) as store:
        q1 = metrics.window_ap(store.elements(REGION), booted["truth"], poses)
    q2 = metrics.window_ap(cur, booted["truth"], poses)
    assert q2["mAP"] >= q1["mAP"] - 0.02  # more drives: at least as good a map


def test_bootstrap_vetting_keeps_the_op_rules_and_drops_the_edit_rules():
    base = VetConfig()
    boot = bootstrap_vet(base)
    assert boot.min_support == base.min_support and boot.min_length_m == base.min_length_m
    assert not boot.check_continuity and boot.max_ops > 1000 and boot.max_spread_m == BootstrapConfig().max_spread_m
    with pytest.raises(ValueError, match="min_logs"):
        BootstrapConfig(min_logs=0)


def test_an_osm_import_alone_is_a_region_to_map_and_an_hd_import_ends_it(tmp_path, capsys):
    from tests.cli_run import run_cli
    from tests.test_import_osm import OSM_XML

    osm = tmp_path / "tiny.osm"
    osm.write_text(OSM_XML)
    db = tmp_path / "s.duckdb"
    code, out, err = run_cli(["import", "osm", osm, "--db", db, "--region", "town"], capsys)
    assert code == 0, err
    with MapStore.open(db) as store:
        assert store.is_bootstrap("town") and len(store.sd_roads("town")) == 3
        w = procedural_world()  # an HD map imported into the region: change detection from now on
        store.import_result(ImportResult(store.get_region("town"), w.elements, w.lanes, source="hd"))
        assert not store.is_bootstrap("town")


def test_bench_bootstrap_names_a_missing_map(tmp_path, capsys):
    from tests.cli_run import run_cli

    code, _, err = run_cli(["bench", "bootstrap", "--map", tmp_path / "nope.json", "--nights", "1"], capsys)
    assert code != 0 and "nope.json" in err and "no such map" in err
    code, _, err = run_cli(["bench", "bootstrap", "--map", "procedural", "--nights", "0"], capsys)
    assert code != 0 and "nights" in err
    code, _, err = run_cli(["demo", "--bootstrap", "--frames", "oracle"], capsys)
    assert code != 0 and "--frames model" in err
