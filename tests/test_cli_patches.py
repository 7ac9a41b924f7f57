"""`changedet tiles`, `changedet sql` (read-only, refuses writes and file access), `changedet patches ...`."""

from __future__ import annotations

import json

import patch_scenarios as S
import pytest
from cli_run import run


@pytest.fixture()
def db(tmp_path):
    """A store with one deleted crosswalk turned into a candidate patch (closed: the CLI opens it)."""
    from changedet.patches.build import build_patches

    store = S.make_store(tmp_path / "map.db")
    S.crosswalk_deleted(store)
    build_patches(store, S.REGION)
    store.close()
    return tmp_path / "map.db"


def one_line_error(code: int, err: str, text: str) -> None:
    assert code == 1, err
    assert err.startswith("error: ") and err.count("\n") == 1 and text in err, err


def test_sql_reads_views_and_prints_json_or_a_table(monkeypatch, capsys, db):
    code, out, _ = run(monkeypatch, capsys, "sql", "--db", db, "SELECT element_id, class FROM element_history "
                       "ORDER BY element_id", "--json")
    assert code == 0 and [r["element_id"] for r in json.loads(out)] == ["b1", "b2", "c1", "d1"]
    code, out, _ = run(monkeypatch, capsys, "sql", "--db", db, "SELECT count(*) AS n FROM elements")
    assert code == 0 and out.splitlines()[0].strip() == "n" and "(1 row)" in out
    code, out, _ = run(monkeypatch, capsys, "sql", "--db", db, "--named", "tiles_changed_since",
                       "--param", 100000, "--param", -1, "--param", -1, "--param", 60, "--param", 60, "--json")
    assert code == 0 and [r["tile_id"] for r in json.loads(out)] == [S.TILE]


@pytest.mark.parametrize("query, why", [
    ("INSERT INTO patches (patch_id, region, status) VALUES ('x', 'pit', 'candidate')", "got INSERT"),
    ("DELETE FROM elements", "got DELETE"),
    ("COPY elements TO '{out}'", "got COPY"),
    ("COPY (SELECT * FROM elements) TO '{out}' (FORMAT csv)", "got COPY"),
    ("ATTACH '{out}' AS other", "got ATTACH"),
    ("INSTALL spatial", "got"),
    ("LOAD spatial", "got LOAD"),
    ("SET enable_external_access = true", "got SET"),
    ("SELECT 1; DROP TABLE elements", "one statement at a time"),
    ("SELECT * FROM read_csv('{out}')", "file system operations are disabled"),
])
def test_sql_refuses_writes_and_file_access(monkeypatch, capsys, db, tmp_path, query, why):
    out_file = tmp_path / "leak.csv"
    if "read_csv" in query:  # an existing file elsewhere: table functions cannot reach it
        out_file = tmp_path / "secret.csv"
        out_file.write_text("a,b\n1,2\n")
    code, _, err = run(monkeypatch, capsys, "sql", "--db", db, query.format(out=out_file))
    if "read_csv" in query:
        out_file.unlink()
    one_line_error(code, err, why)
    assert not out_file.exists()
    code, out, _ = run(monkeypatch, capsys, "sql", "--db", db, "SELECT count(*) AS n FROM patches", "--json")
    assert json.loads(out) == [{"n": 1}]  # nothing was written


def test_tiles_lists_states_with_wgs84_bounds(monkeypatch, capsys, db):
    code, out, _ = run(monkeypatch, capsys, "tiles", "--db", db, "--region", S.REGION, "--state", "changed", "--json")
    assert code == 0
    (t,) = json.loads(out)
    assert t["tile_id"] == S.TILE and t["state"] == "changed" and t["support"] == 3
    assert (t["xmin"], t["ymax"]) == (0.0, 50.0) and -81 < t["lon_min"] < t["lon_max"] < -79
    code, out, _ = run(monkeypatch, capsys, "tiles", "--db", db)
    assert code == 0 and "changed" in out and "(1 row)" in out
    code, _, err = run(monkeypatch, capsys, "tiles", "--db", db, "--state", "weird")
    assert code == 2 and err.startswith("error: --state must be one of") and err.count("\n") == 1, err  # usage
    code, _, err = run(monkeypatch, capsys, "tiles", "--db", db, "--region", "nowhere")
    one_line_error(code, err, "unknown region 'nowhere'")


def test_patches_list_show_approve_apply_rollback(monkeypatch, capsys, db):
    code, out, _ = run(monkeypatch, capsys, "patches", "list", "--db", db, "--json")
    (p,) = json.loads(out)
    pid = p["patch_id"]
    assert p["status"] == "candidate" and p["ops"] == {"add": 0, "retire": 1, "replace": 0}
    code, out, _ = run(monkeypatch, capsys, "patches", "show", pid, "--db", db)
    assert code == 0 and "retire" in out and "c1" in out and "POLYGON" in out
    code, _, err = run(monkeypatch, capsys, "patches", "apply", pid, "--db", db)
    one_line_error(code, err, "has not been vetted")
    assert run(monkeypatch, capsys, "patches", "approve", pid, "--db", db)[0] == 0
    code, out, _ = run(monkeypatch, capsys, "patches", "apply", pid, "--db", db, "--json")
    assert code == 0 and json.loads(out)["status"] == "applied" and json.loads(out)["version"] == 2
    code, out, _ = run(monkeypatch, capsys, "sql", "--db", db, "SELECT count(*) AS n FROM elements WHERE "
                       "element_id = 'c1' AND version_retired IS NULL", "--json")
    assert json.loads(out) == [{"n": 0}]
    code, out, _ = run(monkeypatch, capsys, "patches", "rollback", pid, "--db", db)
    assert code == 0 and "rolled_back" in out and "version 3" in out
    code, out, _ = run(monkeypatch, capsys, "sql", "--db", db, "SELECT count(*) AS n FROM elements WHERE "
                       "element_id = 'c1' AND version_retired IS NULL", "--json")
    assert json.loads(out) == [{"n": 1}]


def test_unknown_patch_and_rejected_patch_errors(monkeypatch, capsys, db):
    for step in ("show", "approve", "reject", "apply", "rollback"):
        code, _, err = run(monkeypatch, capsys, "patches", step, "Pnope", "--db", db)
        one_line_error(code, err, "unknown patch 'Pnope'")
    code, out, _ = run(monkeypatch, capsys, "patches", "list", "--db", db, "--json")
    pid = json.loads(out)[0]["patch_id"]
    assert run(monkeypatch, capsys, "patches", "reject", pid, "--db", db, "--reason", "looks wrong")[0] == 0
    code, _, err = run(monkeypatch, capsys, "patches", "apply", pid, "--db", db)
    one_line_error(code, err, "it was rejected (looks wrong)")
    code, _, err = run(monkeypatch, capsys, "patches", "list", "--db", db, "--status", "bogus")
    one_line_error(code, err, "unknown patch status")


def test_patches_build_vets_new_patches(monkeypatch, capsys, tmp_path):
    store = S.make_store(tmp_path / "b.db")
    S.lane_added(store)
    store.close()
    code, out, _ = run(monkeypatch, capsys, "patches", "build", "--db", tmp_path / "b.db", "--region", S.REGION,
                       "--json")
    assert code == 0
    (p,) = json.loads(out)
    assert p["status"] == "approved" and p["ops"]["add"] == 1
