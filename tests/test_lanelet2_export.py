"""Lanelet2 export (mapstore.lanelet2_export, `changedet export --format lanelet2`): read back with lanelet2 itself.

Round trip of ../shared/data/lanelet2/mapping_example.osm (import, export, `lanelet2.io.load`): every lanelet loads,
the routing graph has the original's lanelets and edges, bounds agree within 1 cm, ids are kept; a patched map keeps
the ids of what did not change; after three applied patches it loads and routes with no new error and the changelog
counts their ops; AV2, OpenDRIVE and transverse Mercator regions load and build a routing graph; a region without
lanes is refused in one line."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import shapely
import shapely.affinity
from cli_run import run_cli
from shapely.geometry import LineString

lanelet2 = pytest.importorskip("lanelet2", reason="the lanelet2 package is not installed")

from changedet.patches.lifecycle import apply_patch, save_patch
from changedet.patches.model import Patch
from mapstore.changelog import change_counts, changelog_rows
from mapstore.crs import tmerc_region, utm_region_at
from mapstore.elements import DIVIDER, PED_CROSSING, Lane, MapElement, SDRoad
from mapstore.importers import ImportResult
from mapstore.importers.lanelet2 import read_lanelet2
from mapstore.lanelet2_export import export_lanelet2, region_projector
from mapstore.lanelet2_validation import validate_map
from mapstore.store import MapStore
from mapstore.versioning import Op, apply_ops

BOUND_TOL_M = 0.01  # the target: bounds within 1 cm
REGION = "karlsruhe"


def routing(lmap) -> tuple[int, Counter, list[str]]:
    """(passable lanelets, lanelet-to-lanelet edges by relation, checkValidity()) of the German vehicle graph."""
    rules = lanelet2.traffic_rules.create(lanelet2.traffic_rules.Locations.Germany,
                                          lanelet2.traffic_rules.Participants.Vehicle)
    g = lanelet2.routing.RoutingGraph(lmap, rules)
    sub = g.passableLaneletSubmap()
    edges: Counter = Counter()
    for ll in sub.laneletLayer:
        edges["successor"] += len(g.following(ll, False))
        edges["left"] += g.left(ll) is not None
        edges["right"] += g.right(ll) is not None
        edges["adjacent_left"] += g.adjacentLeft(ll) is not None
        edges["adjacent_right"] += g.adjacentRight(ll) is not None
        edges["conflicting"] += sum(type(x).__name__ == "ConstLanelet" for x in g.conflicting(ll))
    return len(sub.laneletLayer), edges, list(g.checkValidity())


def tag(prim, key: str) -> str | None:
    return prim.attributes[key] if key in prim.attributes else None  # noqa: SIM401 (AttributeMap has no get)


def xy(ls) -> np.ndarray:
    return np.array([(p.x, p.y) for p in ls])  # (N, 2)


def load(path: Path, proj):
    lmap, errors = lanelet2.io.loadRobust(str(path), proj)
    assert errors == [], errors[:3]
    return lmap


@pytest.fixture(scope="module")
def karlsruhe(lanelet2_osm: Path, tmp_path_factory):
    """A store with mapping_example.osm imported as region karlsruhe, the original loaded with the same projector."""
    db = tmp_path_factory.mktemp("l2x") / "m.duckdb"
    with MapStore.open(db) as store:
        store.import_result(read_lanelet2(lanelet2_osm, REGION))
        proj, _ = region_projector(store.get_region(REGION))
    return db, lanelet2.io.load(str(lanelet2_osm), proj), proj


def test_round_trip_mapping_example(karlsruhe, tmp_path, capsys):
    db, original, proj = karlsruhe
    out = tmp_path / "karlsruhe.osm"
    code, stdout, err = run_cli(["export", "--format", "lanelet2", "--db", db, "--region", REGION, out], capsys)
    assert code == 0, err
    assert "wrote 345 lanelets and 8 crosswalks" in stdout
    back = load(out, proj)

    # Every lanelet the store holds loads: the 345 vehicle lanelets and 8 crosswalks, under their own ids.
    kept = {ll.id for ll in original.laneletLayer if ll.attributes["subtype"] in ("road", "highway", "crosswalk")}
    assert {ll.id for ll in back.laneletLayer} == kept
    # The routing graph: the same lanelets and edges, and valid.
    n0, e0, _ = routing(original)
    n1, e1, bad = routing(back)
    assert (n1, e1) == (n0, e0), (n0, e0, n1, e1)
    assert bad == []
    # Bounds within 1 cm, same way ids, same line types.
    for ll in back.laneletLayer:
        ref = original.laneletLayer[ll.id]
        for mine, theirs in ((ll.leftBound, ref.leftBound), (ll.rightBound, ref.rightBound)):
            assert mine.id == theirs.id
            assert xy(mine).shape == xy(theirs).shape
            assert np.abs(xy(mine) - xy(theirs)).max() < BOUND_TOL_M
            assert [tag(mine, k) for k in ("type", "subtype")] == [tag(theirs, k) for k in ("type", "subtype")]


def test_patched_map_keeps_unchanged_ids(karlsruhe, tmp_path):
    """Retire one bound divider, move another, add a new line along the retired one: the retired way is gone (its
    lanelets get the new line under a new id), the moved one keeps its id, everything else keeps its id."""
    db, original, proj = karlsruhe
    work = tmp_path / "patched.duckdb"
    work.write_bytes(Path(db).read_bytes())
    with MapStore.open(work) as store:
        lanes = store.lanes(REGION)
        live = {e.id: e for e in store.elements(REGION)}
        bound_ways = [f"{ln.id.rsplit(':ll', 1)[0]}:w{ln.attrs['bounds'][s]['way']}" for ln in lanes
                      for s in ("left", "right")]
        dividers = sorted({w for w in bound_ways if w in live and live[w].cls == DIVIDER})
        gone = live[dividers[0]]
        moved = next(live[w] for w in dividers[1:] if len(live[w].geom.coords) >= 3)
        new_geom = LineString(np.asarray(gone.geom.coords) + [0.05, 0.0])
        ops = [Op("retire", gone.id, gone.cls, old_geom=gone.geom, base_hash=store.element_hash(gone)),
               Op("replace", moved.id, moved.cls, geom=LineString(np.asarray(moved.geom.coords) + [0.0, 0.2]),
                  old_geom=moved.geom, base_hash=store.element_hash(moved)),
               Op("add", "patch:new-divider", DIVIDER, geom=new_geom, attrs={"dashed": True, "solid": False})]
        v = apply_ops(store, REGION, ops, note="test patch")
        rep = export_lanelet2(store, REGION, tmp_path / "patched.osm", version=v)
    back = load(tmp_path / "patched.osm", proj)
    n, edges, bad = routing(back)
    n0, edges0, _ = routing(original)
    assert n == n0 and bad == [] and edges["successor"] == edges0["successor"]  # the joints hold
    ls_ids = {ls.id for ls in back.lineStringLayer}
    assert int(gone.attrs["way"]) not in ls_ids  # retired: gone
    assert int(moved.attrs["way"]) in ls_ids  # replaced: the same element, new geometry
    now, before = xy(back.lineStringLayer[int(moved.attrs["way"])]), xy(original.lineStringLayer[int(moved.attrs["way"])])
    assert np.abs(now[1:-1, 1] - before[1:-1, 1] - 0.2).max() < BOUND_TOL_M  # moved 0.2 m
    assert np.abs(now[[0, -1]] - before[[0, -1]]).max() < BOUND_TOL_M  # its ends stay on the lanelets' joints
    assert rep.new_ids == 1  # the added line, which now bounds the retired divider's lanelets
    replaced = [ls for ls in back.lineStringLayer if "replaces" in ls.attributes]
    assert len(replaced) == 1 and replaced[0].attributes["subtype"] == "dashed"
    assert rep.kept_ids == len(ls_ids) + len(back.laneletLayer) - 1  # every lanelet and line but the new one


@pytest.mark.parametrize("fmt,source,region,options", [
    ("av2", "av2/7fab2350-7eaf-3b7e-a39d-6937a4c1bede", "av2_pit", []),
    ("opendrive", "opendrive/bautzen.xodr.gz", "bautzen", []),
    # the Grosser Stern roundabout: successors in a ring; the file has one link to a junction it lacks
    ("opendrive", "opendrive/berlin-siegessaeule.xodr.gz", "siegessaeule", ["--lenient"]),
])
def test_av2_and_opendrive_regions_load_and_route(data_dir, tmp_path, capsys, fmt, source, region, options):
    path = data_dir / source
    if not path.exists():
        pytest.skip(f"{path} not found")
    db, out = tmp_path / "m.duckdb", tmp_path / f"{region}.osm"
    code, _, err = run_cli(["import", fmt, path, "--db", db, "--region", region, *options], capsys)
    assert code == 0, err
    code, _, err = run_cli(["export", "--format", "lanelet2", "--db", db, "--region", region, out], capsys)
    assert code == 0, err
    with MapStore.open(db, read_only=True) as store:
        proj, _ = region_projector(store.get_region(region))
        n_lanes = len(store.lanes(region))
    n, edges, bad = routing(load(out, proj))
    assert n == n_lanes and bad == []
    assert edges["successor"] > 0.5 * n  # successors share their end points


def test_region_without_lanes_is_refused(tmp_path, capsys):
    """An OSM-only region (SD roads, no lanes) cannot become lanelets: one line saying what is missing."""
    db = tmp_path / "m.duckdb"
    region = utm_region_at("osm_only", 14.4, 51.18)
    with MapStore.open(db) as store:
        store.import_result(ImportResult(region=region, elements=[], source="osm:test",
                                         sd_roads=[SDRoad(id="r1", geom=LineString([(0, 0), (50, 0)]), lanes=2)]))
    out = tmp_path / "x.osm"
    code, _, err = run_cli(["export", "--format", "lanelet2", "--db", db, "--region", "osm_only", out], capsys)
    assert code == 1 and not out.exists()
    line = err.strip()
    assert "\n" not in line and "no lanes" in line and "1 SD roads" in line and str(out) in line, line


def test_a_real_osm_region_is_refused_with_what_is_missing(data_dir, tmp_path, capsys):
    """The issue's target: an OSM import (roads, no lanes) exported to Lanelet2 names what it lacks and what to do."""
    path = data_dir / "osm" / "bautzen.osm"
    if not path.exists():
        pytest.skip(f"{path} not found")
    db, out = tmp_path / "m.duckdb", tmp_path / "bautzen.osm"
    assert run_cli(["import", "osm", path, "--db", db, "--region", "bautzen_osm"], capsys)[0] == 0
    code, _, err = run_cli(["export", "--format", "lanelet2", "--db", db, "--region", "bautzen_osm", out], capsys)
    with MapStore.open(db, read_only=True) as store:
        n_roads, n_lanes = len(store.sd_roads("bautzen_osm")), len(store.lanes("bautzen_osm"))
    assert n_roads > 0 and n_lanes == 0
    line = err.strip()
    assert code == 1 and not out.exists() and "\n" not in line, err
    assert "has no lanes" in line and f"{n_roads} SD roads" in line and "import a lane-level map" in line, line


def test_lanelet2_export_usage_errors(karlsruhe, tmp_path, capsys):
    db = karlsruhe[0]
    code, _, err = run_cli(["export", "--format", "lanelet2", "--db", db, "--region", REGION, tmp_path / "x.json"],
                           capsys)
    assert code == 2 and ".osm" in err
    code, _, err = run_cli(["export", "--format", "lanelet2", "--db", db, "--region", REGION, "--bbox", "0,0,1,1",
                            tmp_path / "x.osm"], capsys)
    assert code == 2 and "--bbox" in err
    code, _, err = run_cli(["export", "--format", "shapefile", "--db", db, "--region", REGION, tmp_path / "x.osm"],
                           capsys)
    assert code == 2 and "--format" in err


def test_a_tmerc_region_exports_in_its_own_frame(tmp_path):
    """No data needed: a transverse Mercator region (as the procedural worlds use) with two lanes in a row and a
    dashed divider along them: a local Cartesian projector at the region's origin, the lanes' places to 1 cm, the
    successor kept, the divider's type on the left bounds."""
    region = tmerc_region("tm", 24.94, 60.17)
    lanes = [Lane("a", LineString([(0, 0), (40, 0)]), 3.5, ["b"]), Lane("b", LineString([(40, 0), (80, 5)]), 3.5)]
    div = MapElement("d", DIVIDER, LineString([(0, 1.75), (40, 1.75), (80, 6.75)]), {"dashed": True, "solid": False})
    db = tmp_path / "m.duckdb"
    with MapStore.open(db) as store:
        store.import_result(ImportResult(region=region, elements=[div], lanes=lanes, source="test"))
        rep = export_lanelet2(store, "tm", tmp_path / "tm.osm")
    assert rep.projector.startswith("LocalCartesian") and rep.lanelets == 2
    proj, _ = region_projector(region)
    back = load(tmp_path / "tm.osm", proj)
    n, edges, bad = routing(back)
    assert n == 2 and edges["successor"] == 1 and bad == []
    for ln in lanes:
        ll = back.laneletLayer[rep.lanelet_of[ln.id]]
        centre = (xy(ll.leftBound) + xy(ll.rightBound)) / 2.0
        assert shapely.hausdorff_distance(LineString(centre), ln.centerline) < BOUND_TOL_M
        assert tag(ll.leftBound, "subtype") == "dashed" and tag(ll.rightBound, "type") == "virtual"


def test_three_applied_patches_export_validate_and_changelog(karlsruhe, tmp_path):
    """Three applied patches (retire a divider, add a crossing on a road, move a bound divider): the map at the last
    version loads and routes with no error the original lacks; the changelog from version 1 counts the ops; the new
    crossing has the same Lanelet2 id in every export."""
    db, original, proj = karlsruhe
    work = tmp_path / "three.duckdb"
    work.write_bytes(Path(db).read_bytes())
    ev = {"support": 4, "confidence": 0.9}
    with MapStore.open(work) as store:
        live = {e.id: e for e in store.elements(REGION)}
        lanes = store.lanes(REGION)
        bound = {f"{ln.id.rsplit(':ll', 1)[0]}:w{ln.attrs['bounds'][s]['way']}" for ln in lanes for s in ("left", "right")}
        loose = next(e for e in live.values() if e.cls == DIVIDER and e.id not in bound)
        moved = next(live[w] for w in sorted(bound) if w in live and live[w].cls == DIVIDER)
        mid = lanes[0].centerline.interpolate(0.5, normalized=True)
        crossing = shapely.box(mid.x - 1.5, mid.y - 1.5, mid.x + 1.5, mid.y + 1.5)
        ops = [[Op("retire", loose.id, DIVIDER, old_geom=loose.geom, base_hash=store.element_hash(loose), evidence=ev)],
               [Op("add", "patch:xw1", PED_CROSSING, geom=crossing, attrs={}, evidence=ev)],
               [Op("replace", moved.id, DIVIDER, geom=shapely.affinity.translate(moved.geom, 0.1, 0.1),
                   old_geom=moved.geom, base_hash=store.element_hash(moved), evidence=ev)]]
        for k, o in enumerate(ops):
            p = Patch(f"P{k + 1}", REGION, [], o, {"base_version": store.current_version(REGION), "logs": ["a", "b"],
                                                   "support": 4}, 0.9, status="approved")
            save_patch(store, p)
            apply_patch(store, p.patch_id)
        assert store.current_version(REGION) == 4
        reg = store.get_region(REGION)
        before = {i.key for i in validate_map(reg, 1, store.elements(REGION, 1), lanes)}
        after = validate_map(reg, 4, store.elements(REGION, 4), lanes)
        assert [i.message for i in after if i.key not in before] == []
        assert change_counts(changelog_rows(store, REGION, 1, 4)) == {"added": 1, "retired": 1, "modified": 1}
        export_lanelet2(store, REGION, tmp_path / "v3.osm", version=3)
        export_lanelet2(store, REGION, tmp_path / "v4.osm", version=4)
    maps = {v: load(tmp_path / f"v{v}.osm", proj) for v in (3, 4)}
    assert routing(maps[4])[2] == []
    new = {v: {ll.id for ll in m.laneletLayer} - {ll.id for ll in original.laneletLayer} for v, m in maps.items()}
    assert len(new[4]) == 1 and new[3] == new[4]  # the added crossing: one new lanelet, the same id in both exports
    assert int(loose.attrs["way"]) not in {ls.id for ls in maps[4].lineStringLayer}
