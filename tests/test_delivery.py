"""Map deliveries over local patches (issue 29, item 1): no-op re-imports, content matching across file names,
rebasing applied patches onto a new base, conflicts and their resolution, re-decided tiles, old stores."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import duckdb
import patch_scenarios as S
import pytest
import shapely
from shapely.geometry import LineString, Polygon

import sql as sql_files
from changedet.patches.lifecycle import PatchError, apply_patch, load_patch, rollback_patch, save_patch
from changedet.patches.model import Patch
from changedet.patches.rebase import import_delivery, list_conflicts, resolve_conflict
from mapstore import tiles
from mapstore.crs import av2_city_region
from mapstore.delivery import rename_source
from mapstore.elements import Lane, MapElement
from mapstore.importers import ImportResult
from mapstore.store import MapStore, StoreError
from mapstore.versioning import Op

REGION = S.REGION
FRAME = av2_city_region("PIT", REGION)
N_DIVIDERS = 10  # d0..d9 at y = 8 k, x 0..190: one tile row each pair
DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def divider(k: int, dy: float = 0.0) -> LineString:
    return LineString([(0, 8 * k + 2 + dy), (95, 8 * k + 2 + dy), (190, 8 * k + 2 + dy)])


def vendor_map(prefix: str = "v", changed: dict[int, float] | None = None) -> ImportResult:
    """The vendor's map: ten dividers, two boundaries, a crossing and a lane graph of three lanes."""
    changed = changed or {}
    els = [MapElement(f"{prefix}:d{k}", 0, divider(k, changed.get(k, 0.0)), {"mark_type": "DASHED_WHITE"})
           for k in range(N_DIVIDERS)]
    els += [MapElement(f"{prefix}:b0", 2, LineString([(0, -1), (190, -1)]), {"kind": "curb"}),
            MapElement(f"{prefix}:b1", 2, LineString([(0, 80), (190, 80)]), {"kind": "curb"}),
            MapElement(f"{prefix}:c0", 1, Polygon([(120, 0), (124, 0), (124, 20), (120, 20)]), {})]
    lanes = [Lane(f"{prefix}:l{k}", LineString([(60 * k, 4), (60 * k + 60, 4)]), 3.5,
                  [f"{prefix}:l{k + 1}"] if k < 2 else []) for k in range(3)]
    return ImportResult(FRAME, els, lanes, source=prefix)  # ids start with their source, as importers name them


def live(store: MapStore) -> dict[str, MapElement]:
    return {el.id: el for el in store.elements(REGION)}


def h(store: MapStore, eid: str) -> str:
    return store.element_hash(live(store)[eid])


def patch(pid: str, ops: list[Op], tile: int) -> Patch:
    return Patch(pid, REGION, [tile], ops, {"base_version": 1, "logs": [], "evidence": {}}, 0.9, status="approved")


def tile_at(x: float, y: float) -> int:
    tx, ty = tiles.tile_of(x, y)
    return int(tiles.tile_id(tx, ty))


P1_GEOM = divider(1, 0.8)  # P1 re-draws v:d1 0.8 m north
NEW_DIVIDER = LineString([(130, 60), (180, 60)])


def three_patches(store: MapStore) -> None:
    """P1 replaces v:d1, P2 retires the crossing v:c0, P3 adds a divider; all applied."""
    ps = [patch("P1", [Op("replace", "v:d1", 0, geom=P1_GEOM, old_geom=divider(1), base_hash=h(store, "v:d1"))],
                tile_at(10, 10)),
          patch("P2", [Op("retire", "v:c0", 1, old_geom=live(store)["v:c0"].geom, base_hash=h(store, "v:c0"))],
                tile_at(122, 10)),
          patch("P3", [Op("add", "P3:n0", 0, geom=NEW_DIVIDER, attrs={"source": "drives"})], tile_at(150, 60))]
    with store.transaction():
        for p in ps:
            save_patch(store, p)
    for p in ps:
        apply_patch(store, p.patch_id)


@pytest.fixture()
def store(tmp_path):
    s = MapStore.open(tmp_path / "map.db")
    assert not import_delivery(s, vendor_map()).is_noop
    yield s
    s.close()


def no_duplicates(store: MapStore) -> None:
    """Each id live once, and no two live elements share class and geometry."""
    n = store.con.execute("SELECT count(*), count(DISTINCT element_id) FROM elements WHERE region = ? AND "
                          "version_retired IS NULL", [REGION]).fetchone()
    assert n[0] == n[1]
    keys = Counter((el.cls, shapely.to_wkb(shapely.normalize(el.geom))) for el in live(store).values())
    assert max(keys.values()) == 1


def test_reimporting_identical_content_after_patches_is_a_noop(store):
    three_patches(store)
    v, snap = store.current_version(REGION), live(store)
    rep = import_delivery(store, vendor_map())
    assert rep.is_noop and rep.version == v and rep.unchanged == N_DIVIDERS + 3
    assert store.current_version(REGION) == v and live(store).keys() == snap.keys()
    assert shapely.equals(live(store)["v:d1"].geom, P1_GEOM)  # the patch is not undone
    assert {load_patch(store, p).status for p in ("P1", "P2", "P3")} == {"applied"}
    assert store.import_result(vendor_map()) == v  # the store's own import: a no-op too
    rollback_patch(store, "P3")  # rollback still works


def test_the_same_content_under_another_file_name_adds_nothing(store):
    three_patches(store)
    v = store.current_version(REGION)
    rep = import_delivery(store, vendor_map(prefix="renamed"))  # ids named after the file: renamed back
    assert rep.is_noop and rep.renamed_from == "v" and rep.unchanged == N_DIVIDERS + 3
    other = vendor_map(prefix="renamed")
    other.source = "elsewhere"  # ids that do not follow the source: matched by content
    rep = import_delivery(store, other)
    assert rep.is_noop and rep.renamed_from is None and rep.copies == N_DIVIDERS + 3 and rep.lane_renames == 3
    assert store.current_version(REGION) == v
    assert len(store.lanes(REGION)) == 3 and not any(i.startswith("renamed") for i in live(store))
    no_duplicates(store)


def test_a_refresh_under_another_file_name_changes_the_stored_elements(store):
    three_patches(store)
    rep = import_delivery(store, vendor_map(prefix="v-2025", changed={1: 0.3, 5: 0.5}))
    assert rep.changed["divider"] == 2 and sum(rep.added.values()) == 0 and rep.lanes == 0
    assert list(rep.conflicts) == ["P1"] and sorted(rep.rebased) == ["P2", "P3"]
    assert not any(i.startswith("v-2025") for i in live(store)) and len(store.lanes(REGION)) == 3
    assert shapely.equals(live(store)["v:d5"].geom, divider(5, 0.5))
    no_duplicates(store)


def test_a_changed_base_under_local_edits_is_refused_by_the_plain_import(store):
    three_patches(store)
    with pytest.raises(StoreError, match="locally edited.*rebases"):
        store.import_result(vendor_map(changed={5: 1.0}))


def vendor_refresh(store: MapStore):
    """import v1; apply 3 patches; a delivery changes one patched element and 5 others."""
    three_patches(store)
    S.add_votes(store, tile_at(10, 10), ["a", "b"], 40.0, S.NOW)  # d1's tile, judged against the patched prior
    far = tile_at(-25, 10)  # west of the map: the delivery leaves it alone
    S.add_votes(store, far, ["a"], 40.0, S.NOW)
    store.con.execute("INSERT INTO tile_state (region, tile_id, state, posterior, support, last_seen, updated_at) "
                      "VALUES (?, ?, 'changed', 0.9, 2, ?, ?)", [REGION, far, S.NOW, S.NOW]).fetchall()
    before = store.current_version(REGION)
    delivery = vendor_map(changed={1: 0.3, 4: 0.5, 5: 0.5, 6: 0.5, 7: 0.5, 8: 0.5})
    rep = import_delivery(store, delivery)
    assert sorted(rep.rebased) == ["P2", "P3"] and list(rep.conflicts) == ["P1"]
    assert rep.changed["divider"] == 6 and sum(rep.added.values()) == 0
    assert rep.base_version == before + 1 and rep.version == before + 3
    now = live(store)
    # 0 lost: every delivered element live (but the crossing P2 retires), and P3's divider
    assert set(now) == {el.id for el in delivery.elements} - {"v:c0"} | {"P3:n0"}
    assert shapely.equals(now["v:d1"].geom, divider(1, 0.3))  # the delivery's d1 until the conflict is resolved
    assert shapely.equals(now["v:d5"].geom, divider(5, 0.5))
    no_duplicates(store)
    assert [c["patch_id"] for c in list_conflicts(store, REGION)] == ["P1"]
    assert list_conflicts(store, REGION)[0]["elements"] == ["v:d1"]
    p2 = load_patch(store, "P2")
    assert p2.status == "applied" and p2.applied_version in rep.rebased.values()
    # re-decided: d1's tile lost its evidence, the untouched tile kept its state
    states = dict(store.con.execute("SELECT tile_id, state FROM tile_state WHERE region = ?", [REGION]).fetchall())
    assert states[tile_at(10, 10)] == "patched" and states[far] == "changed"
    assert store.con.execute("SELECT count(*) FROM tile_traversals WHERE tile_id = ?",
                             [tile_at(10, 10)]).fetchone()[0] == 0
    # the same delivery again: a no-op, the conflict stays one conflict
    assert import_delivery(store, delivery).is_noop and len(list_conflicts(store)) == 1
    return rep


def test_vendor_refresh_scenario(store):
    rep = vendor_refresh(store)
    print(f"vendor refresh: {len(rep.rebased)} rebased, {len(rep.conflicts)} conflict, {len(rep.reset_tiles)} tiles "
          f"re-decided")


def test_resolving_the_conflict_keeping_ours(store):
    vendor_refresh(store)
    v = store.current_version(REGION)
    p = resolve_conflict(store, "P1", "ours")
    assert p.status == "applied" and p.applied_version == v + 1
    now = live(store)
    assert shapely.equals(now["v:d1"].geom, P1_GEOM) and shapely.equals(now["v:d5"].geom, divider(5, 0.5))
    assert "P3:n0" in now and "v:c0" not in now and not list_conflicts(store)
    no_duplicates(store)
    rollback_patch(store, "P1")  # ours is an ordinary applied patch again: back to the delivery's d1
    assert shapely.equals(live(store)["v:d1"].geom, divider(1, 0.3))


def test_resolving_the_conflict_keeping_theirs(store):
    vendor_refresh(store)
    v = store.current_version(REGION)
    p = resolve_conflict(store, "P1", "theirs")
    assert p.status == "superseded" and store.current_version(REGION) == v
    assert shapely.equals(live(store)["v:d1"].geom, divider(1, 0.3)) and not list_conflicts(store)
    with pytest.raises(PatchError, match="not in conflict"):
        resolve_conflict(store, "P1", "ours")
    with pytest.raises(PatchError, match="--keep"):
        resolve_conflict(store, "P2", "mine")


def test_a_delivery_that_maps_a_patched_change_too_is_a_conflict(store):
    three_patches(store)
    d = vendor_map()
    d.elements.append(MapElement("v:d99", 0, LineString([(130, 60.2), (180, 60.2)]), {}))  # P3's divider
    rep = import_delivery(store, d)
    assert list(rep.conflicts) == ["P3"] and "v:d99" in live(store) and "P3:n0" not in live(store)
    resolve_conflict(store, "P3", "ours")  # ours replaces the vendor's copy: one divider there
    assert "P3:n0" in live(store) and "v:d99" not in live(store)
    no_duplicates(store)


def test_stores_from_before_the_conflict_statuses_migrate(tmp_path):
    db = tmp_path / "old.db"
    con = duckdb.connect(str(db))
    for m in sql_files.migrations():
        if m.version < 7:
            con.execute(m.sql)
            con.execute("INSERT INTO schema_migrations (version) VALUES (?)", [m.version])
    con.execute("INSERT INTO patches (patch_id, region, status, tiles, ops, provenance, confidence, reasons) VALUES "
                "('Pold', 'pit', 'applied', '[]', '[]', '{}', 0.5, '[]')")
    con.close()
    with MapStore.open(db) as s:
        assert s.schema_version() == sql_files.latest_version() and load_patch(s, "Pold").status == "applied"
        p = load_patch(s, "Pold")
        p.status = "conflict"
        save_patch(s, p)
        assert s.con.execute("SELECT count(*) FROM pending_patches").fetchone()[0] == 0


@pytest.mark.skipif(not (DATA / "opendrive" / "bautzen.xodr.gz").is_file(),
                    reason="../shared/data/opendrive/bautzen.xodr.gz is absent")
def test_cli_reimport_of_opendrive_after_a_patch(tmp_path):
    from typer.testing import CliRunner

    from changedet.cli.app import app

    run = CliRunner()
    db, src = tmp_path / "map.db", DATA / "opendrive" / "bautzen.xodr.gz"
    r = run.invoke(app, ["import", "opendrive", str(src), "--db", str(db), "--region", "bautzen"])
    assert r.exit_code == 0 and "imported" in r.output
    with MapStore.open(db) as s:
        el = next(e for e in s.elements("bautzen") if e.cls == 0)
        moved = shapely.affinity.translate(el.geom, 0, 1.2)
        save_patch(s, Patch("Pd", "bautzen", [], [Op("replace", el.id, 0, geom=moved, old_geom=el.geom,
                                                     base_hash=s.element_hash(el))], {}, 0.9, status="approved"))
        apply_patch(s, "Pd")
        n_lanes, n_live = len(s.lanes("bautzen")), len(s.elements("bautzen"))
    other = tmp_path / "bautzen-copy.xodr.gz"
    shutil.copy(src, other)
    for path in (src, other):
        r = run.invoke(app, ["import", "opendrive", str(path), "--db", str(db), "--region", "bautzen"])
        assert r.exit_code == 0 and r.output.startswith("unchanged:") and "imported" not in r.output, r.output
    with MapStore.open(db) as s:
        assert len(s.lanes("bautzen")) == n_lanes and len(s.elements("bautzen")) == n_live
        assert load_patch(s, "Pd").status == "applied"
        assert shapely.equals(next(e for e in s.elements("bautzen") if e.id == el.id).geom, moved)


def test_cli_conflicts_and_resolve(tmp_path, capsys):
    from cli_run import run_cli

    db = tmp_path / "map.db"
    with MapStore.open(db) as s:
        import_delivery(s, vendor_map())
        vendor_refresh(s)
    code, out, err = run_cli(["patches", "conflicts", "--db", db, "--region", REGION], capsys)
    assert code == 0 and "P1" in out and "v:d1" in out and "1 conflict(s)" in out, err
    code, out, err = run_cli(["patches", "conflicts", "--db", db, "--json"], capsys)
    assert code == 0 and [r["patch_id"] for r in json.loads(out)] == ["P1"]
    code, out, err = run_cli(["patches", "resolve", "P1", "--db", db, "--keep", "mine"], capsys)
    assert code == 2 and err.count("\n") == 1 and "--keep" in err  # a usage error
    code, out, err = run_cli(["patches", "resolve", "P2", "--db", db, "--keep", "ours"], capsys)
    assert code != 0 and "not in conflict" in err
    code, out, err = run_cli(["patches", "resolve", "P1", "--db", db, "--keep", "ours"], capsys)
    assert code == 0 and out.startswith("patch P1: applied"), err
    code, out, err = run_cli(["patches", "conflicts", "--db", db, "--json"], capsys)
    assert code == 0 and json.loads(out) == []


@pytest.mark.skipif(not (DATA / "opendrive" / "bautzen.xodr.gz").is_file(),
                    reason="../shared/data/opendrive/bautzen.xodr.gz is absent")
@pytest.mark.parametrize("keep, renamed", [("ours", False), ("theirs", True)])
def test_vendor_refresh_on_opendrive(tmp_path, keep, renamed):
    """The vendor refresh scenario on a real map (docs/results.md, "Map deliveries"): bautzen.xodr.gz, 3 patches,
    a delivery that moves one patched divider and 5 others by 0.3 m (`renamed`: as bautzen-2025.xodr.gz)."""
    from mapstore.importers.opendrive import read_opendrive

    res = read_opendrive(DATA / "opendrive" / "bautzen.xodr.gz", "bautzen")
    divs = sorted((el for el in res.elements if el.cls == 0 and el.geom.length > 20), key=lambda e: e.id)
    a, b, c = divs[0], divs[len(divs) // 3], divs[2 * len(divs) // 3]
    p3 = shapely.affinity.translate(c.geom, 0, 1.7)
    others = [el for el in divs if el.id not in (a.id, b.id, c.id)
              and shapely.hausdorff_distance(el.geom, p3) > 2.0][:5]
    with MapStore.open(tmp_path / "map.db") as s:
        import_delivery(s, res)
        n_lanes = len(s.lanes("bautzen"))
        ps = [Patch("P1", "bautzen", [], [Op("replace", a.id, 0, geom=shapely.affinity.translate(a.geom, 0, 0.8),
                                             old_geom=a.geom, base_hash=s.element_hash(a))], {}, 0.9, "approved"),
              Patch("P2", "bautzen", [], [Op("retire", b.id, 0, old_geom=b.geom, base_hash=s.element_hash(b))], {},
                    0.9, "approved"),
              Patch("P3", "bautzen", [], [Op("add", "P3:n0", 0, geom=p3, attrs={})], {}, 0.9, "approved")]
        for p in ps:
            save_patch(s, p)
            apply_patch(s, p.patch_id)
        moved = {el.id for el in [a] + others}
        delivery = replace_elements(res, {i: shapely.affinity.translate for i in moved})
        if renamed:  # the importer names ids after the file: opendrive:bautzen-2025:...
            delivery = rename_source(delivery, "opendrive:bautzen-2025")
            delivery.source = "opendrive:bautzen-2025"
        rep = import_delivery(s, delivery)
        now = live_of(s, "bautzen")
        lost = {el.id for el in res.elements} - {b.id} - set(now)
        n_dup = len(now) - len({(el.cls, shapely.to_wkb(shapely.normalize(el.geom))) for el in now.values()})
        print(f"bautzen vendor refresh: {len(rep.rebased)} rebased, {len(rep.conflicts)} conflict, {len(lost)} lost, "
              f"{n_dup} duplicated, {sum(rep.changed.values())} changed, {len(rep.reset_tiles)} tiles re-decided")
        assert sorted(rep.rebased) == ["P2", "P3"] and list(rep.conflicts) == ["P1"]
        assert not lost and n_dup == 0 and "P3:n0" in now and b.id not in now
        assert sum(rep.changed.values()) == 6 and len(s.lanes("bautzen")) == n_lanes
        resolve_conflict(s, "P1", keep)
        want = shapely.affinity.translate(a.geom, 0, 0.8 if keep == "ours" else 0.3)
        assert shapely.equals_exact(live_of(s, "bautzen")[a.id].geom, want, 1e-6)
        assert not list_conflicts(s)


def replace_elements(res: ImportResult, move: dict) -> ImportResult:
    """The import with the named elements moved 0.3 m north (a vendor's re-survey)."""
    els = [el.with_geom(move[el.id](el.geom, 0, 0.3)) if el.id in move else el for el in res.elements]
    return ImportResult(res.region, els, res.lanes, res.sd_roads, source=res.source)


def live_of(store: MapStore, region: str) -> dict[str, MapElement]:
    return {el.id: el for el in store.elements(region)}
