"""Bad inputs the other suites do not cover (tests/test_logs.py, test_geojson.py, test_import_*.py and
test_cli_patches.py cover the rest): each gives a clear error naming the file / log / frame, exit code 1
through the CLI, and leaves the store's content checksum (`mapstore.checksum`) unchanged.

  logs       a log for a region the store does not have; poses far outside the region; log ids with
             '..' or path separators (folder names and the ingest API); region names that would
             escape an export folder
  maps       a self-intersecting crosswalk (GeoJSON import, the store, a patch op); an enormous
             GeoJSON file is streamed with bounded memory
  commands   `changedet sql` cannot reach files through table functions or replacement scans;
             ids and filters are parameters (quotes in them find nothing); unknown patch ids and
             applying a rejected patch change nothing
"""

from __future__ import annotations

import json
import tracemalloc
from datetime import UTC, datetime
from pathlib import Path

import crash_worker
import numpy as np
import patch_scenarios as S
import pytest
import shapely
from cli_run import run
from shapely.geometry import Polygon

from changedet import night
from changedet.evidence.ingest import IngestMeta, ingest_traversal
from changedet.evidence.traversal import TraversalEvidence
from changedet.frames.logs import LogError, LogMeta, Poses, write_log
from changedet.frames.network import OracleFrameSource
from changedet.frames.snapshot import PriorSnapshot
from changedet.synth.procedural import procedural_world
from mapstore.checksum import store_checksum
from mapstore.crs import tmerc_region
from mapstore.elements import MapElement
from mapstore.geojson_io import read_geojson
from mapstore.importers import ImportFormatError, ImportResult
from mapstore.store import MapStore, StoreError
from mapstore.versioning import Op, apply_ops

REGION = "proc"
F = 3  # frames per hand-made log
BOWTIE = [(0, 0), (4, 4), (4, 0), (0, 4), (0, 0)]  # a ring that crosses itself (region metres)
BIG_GEOJSON_MB = 40  # the "enormous" file; with json.loads its parse alone would need several times this
STREAM_PEAK_MB = 16  # what the streamed import may hold at its peak (one 1 Mi-char chunk + one feature + output)


def one_line_error(code: int, err: str, *texts: str) -> None:
    assert code == 1, err
    assert err.startswith("error: ") and err.count("\n") == 1, err
    for t in texts:
        assert t in err, err


def checksum(db: Path) -> str:
    with MapStore.open(db, read_only=True) as store:
        return store_checksum(store.con).digest


@pytest.fixture(scope="module")
def proc_db(tmp_path_factory) -> Path:
    """A store holding the procedural junction as region `proc` (closed; tests copy or reopen it)."""
    db = tmp_path_factory.mktemp("bad") / "proc.db"
    w = procedural_world()
    with MapStore.open(db) as store:
        store.import_result(ImportResult(tmerc_region(REGION, 24.94, 60.17), w.elements, w.lanes, source="proc"))
    return db


def _log(root: Path, folder: str, region: str = REGION, x0: float = 10.0, meta_id: str | None = None) -> Path:
    """A small log folder (F zero frames, poses along +x from x0) written around write_log's checks."""
    t = 1_700_000_000_000_000_000 + np.arange(F, dtype=np.int64) * 500_000_000
    poses = Poses(t, x0 + np.arange(F) * 5.0, np.full(F, -5.0), np.zeros(F))
    d = write_log(root / "tmp-log", LogMeta(log_id="tmp-log", region=region), poses,
                  np.zeros((F, 3, 200, 100), np.float32))
    meta = json.loads((d / "meta.json").read_text())
    meta["log_id"] = folder if meta_id is None else meta_id
    (d / "meta.json").write_text(json.dumps(meta))
    return d.rename(root / folder)


def _evidence_tables(db: Path) -> dict:
    with MapStore.open(db, read_only=True) as store:
        cs = store_checksum(store.con)
    return {t: cs.tables[t].digest for t in ("cell_evidence", "tile_traversals", "observations", "tile_state")}


# ---------------------------------------------------------------- logs


def test_log_for_an_unknown_region_waits_and_writes_nothing(tmp_path, proc_db):
    db = tmp_path / "m.db"
    db.write_bytes(proc_db.read_bytes())
    _log(tmp_path / "logs", "drive-atlantis", region="atlantis")
    before = checksum(db)
    with MapStore.open(db) as store:
        disc = night.discover_logs(store, tmp_path / "logs")
    assert not disc.pending and not disc.quarantine
    ((log_id, region, reason),) = disc.failed
    assert log_id == "drive-atlantis" and region == "atlantis"
    assert "log drive-atlantis" in reason and "region 'atlantis' is not in the store" in reason
    crash_worker.run_night(db, tmp_path / "logs")  # the night leaves it for a later run: not registered
    assert checksum(db) == before


def test_poses_far_outside_the_region_quarantine_the_log(tmp_path, proc_db):
    db = tmp_path / "m.db"
    db.write_bytes(proc_db.read_bytes())
    _log(tmp_path / "logs", "drive-far", x0=2.0e6)  # 2000 km east of the junction
    before = _evidence_tables(db)
    with MapStore.open(db, read_only=True) as store:
        prior = PriorSnapshot.from_store(store, REGION)
        (p,) = night.discover_logs(store, tmp_path / "logs").pending
    r = night.run_log(prior, p, OracleFrameSource())
    assert r.status == "quarantined" and r.evidence is None
    assert "log drive-far" in r.reason and "frame 0" in r.reason and "outside the region bounds" in r.reason
    crash_worker.run_night(db, tmp_path / "logs")
    assert _evidence_tables(db) == before  # no evidence; the registry keeps the verdict
    with MapStore.open(db, read_only=True) as store:
        (row,) = store.con.execute("SELECT log_id, status, reason FROM logs").fetchall()
    assert row[:2] == ("drive-far", "quarantined") and "frame 0" in row[2]


@pytest.mark.parametrize("folder", ["a..b", "x.."])  # "..x" is a hidden folder: never a log
def test_log_ids_with_dot_dot_are_quarantined_not_followed(tmp_path, proc_db, folder):
    db = tmp_path / "m.db"
    db.write_bytes(proc_db.read_bytes())
    _log(tmp_path / "logs", folder)
    before = _evidence_tables(db)
    crash_worker.run_night(db, tmp_path / "logs")
    assert _evidence_tables(db) == before
    with MapStore.open(db, read_only=True) as store:
        (row,) = store.con.execute("SELECT log_id, status, reason FROM logs").fetchall()
    assert row[:2] == (folder, "quarantined") and "'..'" in row[2] and folder in row[2]


@pytest.mark.parametrize("log_id", ["../escape", "a/b", "a\\b", "..", ""])
def test_ingest_refuses_unsafe_log_ids(tmp_path, proc_db, log_id):
    db = tmp_path / "m.db"
    db.write_bytes(proc_db.read_bytes())
    before = checksum(db)
    ev = TraversalEvidence.__new__(TraversalEvidence)  # never looked at: the id is checked first
    with MapStore.open(db) as store, pytest.raises(LogError, match="log"):
        ingest_traversal(store, REGION, log_id, ev, IngestMeta(datetime(2024, 1, 1, tzinfo=UTC)))
    assert checksum(db) == before


@pytest.mark.parametrize("name", ["../../evil", "a/b", "..", "x y", ""])
def test_region_names_that_would_escape_a_folder_are_refused(monkeypatch, capsys, tmp_path, name):
    db = tmp_path / "m.db"
    MapStore.open(db).close()
    before = checksum(db)
    with MapStore.open(db) as store, pytest.raises(StoreError, match="region name"):
        store.add_region(tmerc_region(name, 24.9, 60.1))
    gj = tmp_path / "one.geojson"
    gj.write_text(json.dumps({"type": "FeatureCollection", "features": [{
        "type": "Feature", "properties": {"class": "divider"},
        "geometry": {"type": "LineString", "coordinates": [[24.9, 60.1], [24.9001, 60.1001]]}}]}))
    code, _, err = run(monkeypatch, capsys, "import", "geojson", gj, "--db", db, "--region", name, "--crs", "tmerc")
    one_line_error(code, err, "region name")
    assert checksum(db) == before


# ---------------------------------------------------------------- maps


def _fc(*features: dict) -> str:
    return json.dumps({"type": "FeatureCollection", "features": list(features)})


def test_self_intersecting_crosswalk_is_refused_everywhere(monkeypatch, capsys, tmp_path, proc_db):
    db = tmp_path / "m.db"
    db.write_bytes(proc_db.read_bytes())
    before = checksum(db)
    region = tmerc_region(REGION, 24.94, 60.17)
    lon, lat = region.to_wgs84(np.array([p[0] for p in BOWTIE]), np.array([p[1] for p in BOWTIE]))
    gj = tmp_path / "bowtie.geojson"
    gj.write_text(_fc({"type": "Feature", "properties": {"class": "ped_crossing", "element_id": "zz"},
                       "geometry": {"type": "Polygon", "coordinates": [[[float(a), float(b)] for a, b in
                                                                         zip(lon, lat)]]}}))
    with pytest.raises(ImportFormatError, match=r"feature 0 \(element zz\).*invalid polygon"):
        read_geojson(gj, region)
    code, _, err = run(monkeypatch, capsys, "import", "geojson", gj, "--db", db, "--region", REGION)
    one_line_error(code, err, str(gj), "feature 0", "invalid polygon")
    with MapStore.open(db) as store:
        with pytest.raises((StoreError, ValueError), match="invalid polygon"):
            store.import_result(ImportResult(region, [MapElement("zz", 1, Polygon(BOWTIE))], source="bad"))
        with pytest.raises(ValueError, match="invalid polygon"):
            apply_ops(store, REGION, [Op("add", "zz", 1, Polygon(BOWTIE))], note="bad patch")
        assert store.current_version(REGION) == 1
    assert checksum(db) == before


def test_enormous_geojson_is_streamed_with_bounded_memory(tmp_path):
    """A FeatureCollection of BIG_GEOJSON_MB whose bulk is a foreign member per feature (ignored by the
    importer): the elements read are tiny, so the peak is what the reader itself holds."""
    region = tmerc_region("big", 24.94, 60.17)
    pad = "x" * 20_000  # 20 kB of foreign member per feature
    n = BIG_GEOJSON_MB * 1_000_000 // len(pad)
    path = tmp_path / "big.geojson"
    with path.open("w") as f:
        f.write('{"type": "FeatureCollection", "features": [\n')
        for i in range(n):
            lon = 24.94 + 1e-4 * (i % 100)
            feat = {"type": "Feature", "debug_dump": pad, "properties": {"class": "divider", "element_id": f"d{i}"},
                    "geometry": {"type": "LineString", "coordinates": [[lon, 60.17], [lon, 60.1701]]}}
            f.write(("," if i else "") + json.dumps(feat) + "\n")
        f.write("]}\n")
    size_mb = path.stat().st_size / 1e6
    assert size_mb >= BIG_GEOJSON_MB * 0.99
    tracemalloc.start()
    try:
        res = read_geojson(path, region)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert len(res.elements) == n and res.elements[-1].id == f"d{n - 1}"
    assert peak / 1e6 < STREAM_PEAK_MB, f"peak {peak / 1e6:.1f} MB while reading a {size_mb:.0f} MB file"
    truncated = tmp_path / "cut.geojson"
    truncated.write_bytes(path.read_bytes()[: int(path.stat().st_size * 0.7)])
    with pytest.raises(ImportFormatError, match=r"not valid JSON \(truncated\?\) at line \d+ column \d+"):
        read_geojson(truncated, region)


# ---------------------------------------------------------------- commands


@pytest.fixture()
def patch_db(tmp_path) -> Path:
    from changedet.patches.build import build_patches

    store = S.make_store(tmp_path / "map.db")
    S.crosswalk_deleted(store)
    build_patches(store, S.REGION)
    store.close()
    return tmp_path / "map.db"


@pytest.mark.parametrize("query", [
    "SELECT * FROM read_parquet('{f}')",
    "SELECT * FROM read_json_auto('{f}')",
    "SELECT * FROM read_text('{f}')",
    "SELECT * FROM read_blob('{f}')",
    "SELECT * FROM glob('{d}/*')",
    "SELECT * FROM sniff_csv('{f}')",
    "SELECT * FROM '{f}'",  # a replacement scan of a file path
    "SELECT * FROM parquet_metadata('{f}')",
])
def test_sql_table_functions_cannot_reach_files(monkeypatch, capsys, patch_db, tmp_path, query):
    secret = tmp_path / "secret.csv"
    secret.write_text("a,b\n1,2\n")
    before = checksum(patch_db)
    code, out, err = run(monkeypatch, capsys, "sql", "--db", patch_db, query.format(f=secret, d=tmp_path))
    one_line_error(code, err)
    assert "secret" not in out and "1,2" not in err
    assert checksum(patch_db) == before


@pytest.mark.parametrize("query", [
    "EXPORT DATABASE '{d}/dump'",
    "COPY (SELECT 1) TO '{d}/out.parquet' (FORMAT parquet)",
    "CALL pragma_version()",
    "PRAGMA enable_profiling",
    "CHECKPOINT",
    "CREATE TEMP TABLE t AS SELECT 1",
    "SELECT set_config('enable_external_access', 'true')",
])
def test_sql_refuses_statements_that_write_or_configure(monkeypatch, capsys, patch_db, tmp_path, query):
    before = checksum(patch_db)
    code, _, err = run(monkeypatch, capsys, "sql", "--db", patch_db, query.format(d=tmp_path))
    one_line_error(code, err)
    assert not (tmp_path / "dump").exists() and not (tmp_path / "out.parquet").exists()
    assert checksum(patch_db) == before


def test_ids_and_filters_are_parameters(monkeypatch, capsys, patch_db):
    before = checksum(patch_db)
    for step in ("show", "approve", "reject", "apply", "rollback"):
        code, _, err = run(monkeypatch, capsys, "patches", step, "x' OR '1'='1", "--db", patch_db)
        one_line_error(code, err, "unknown patch \"x' OR '1'='1\"")
    code, _, err = run(monkeypatch, capsys, "tiles", "--db", patch_db, "--region", "pit' OR '1'='1")
    one_line_error(code, err, "unknown region")
    code, out, _ = run(monkeypatch, capsys, "sql", "--db", patch_db, "SELECT count(*) AS n FROM patches "
                       "WHERE patch_id = ?", "--param", "x' OR '1'='1", "--json")
    assert code == 0 and json.loads(out) == [{"n": 0}]
    assert checksum(patch_db) == before


def test_unknown_and_rejected_patches_change_nothing(monkeypatch, capsys, patch_db):
    before = checksum(patch_db)
    for step in ("show", "approve", "reject", "apply", "rollback"):
        code, _, err = run(monkeypatch, capsys, "patches", step, "Pdoesnotexist", "--db", patch_db)
        one_line_error(code, err, "unknown patch 'Pdoesnotexist'")
    assert checksum(patch_db) == before
    code, out, _ = run(monkeypatch, capsys, "patches", "list", "--db", patch_db, "--json")
    pid = json.loads(out)[0]["patch_id"]
    assert run(monkeypatch, capsys, "patches", "reject", pid, "--db", patch_db, "--reason", "wrong")[0] == 0
    rejected = checksum(patch_db)
    for step in ("apply", "rollback", "approve"):
        code, _, err = run(monkeypatch, capsys, "patches", step, pid, "--db", patch_db)
        one_line_error(code, err, pid)
        assert checksum(patch_db) == rejected, step
    with MapStore.open(patch_db, read_only=True) as store:
        assert store.current_version(S.REGION) == 1
        assert shapely.is_valid(shapely.from_wkb(store.con.execute(
            "SELECT wkb FROM elements WHERE element_id = 'c1'").fetchone()[0]))
