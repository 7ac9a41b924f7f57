"""A damaged store (issue 29): a truncated or corrupt DuckDB file gives one line, no traceback, in every command;
`changedet init` refuses a file it cannot read in full and never writes to it; `changedet store check` verifies a
store (it opens, schema version, tables, every row readable, element WKB / bbox, references to regions and map
versions) and exits 1 naming what is wrong (mapstore.integrity)."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import duckdb
import pytest
from cli_run import run
from test_bad_inputs import REGION, checksum, one_line_error, patch_db, proc_db  # noqa: F401 (fixtures)

import sql as sql_files
from mapstore.integrity import check_store
from mapstore.store import MapStore

CORRUPT_BYTES = 64  # bytes flipped inside a used block of the file
OLD_SCHEMA = 5  # the schema before migration 006 (the log fingerprint)


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _truncated(src: Path, dst: Path) -> Path:
    data = src.read_bytes()
    dst.write_bytes(data[: len(data) // 2])  # a copy cut off half way
    return dst


@pytest.fixture()
def cut_db(tmp_path, proc_db) -> Path:  # noqa: F811
    with MapStore.open(proc_db) as store:  # the current schema, so no command stops at "migrate first"
        assert store.schema_version() == sql_files.latest_version()
    return _truncated(proc_db, tmp_path / "cut.db")


COMMANDS = [
    ("init",),
    ("store", "check"),
    ("store", "checksum"),
    ("tiles",),
    ("sql", "SELECT * FROM regions"),
    ("export", "--region", REGION, "{out}"),
    ("run", "--logs", "{logs}", "--frames", "oracle"),
    ("patches", "list"),  # these two read only tables the cut left whole: they may work, or fail in one line
    ("logs", "list"),
]
MAY_WORK = {("patches", "list"), ("logs", "list")}


@pytest.mark.parametrize("args", COMMANDS, ids=[" ".join(a[:2]) for a in COMMANDS])
def test_a_truncated_store_gives_one_line_in_every_command(monkeypatch, capsys, tmp_path, cut_db, args):
    (tmp_path / "logs").mkdir()
    before = _digest(cut_db)
    argv = [a.format(out=tmp_path / "out.geojson", logs=tmp_path / "logs") for a in args]
    code, _, err = run(monkeypatch, capsys, *argv, "--db", cut_db)
    if not (args in MAY_WORK and code == 0):
        one_line_error(code, err, str(cut_db))
    assert "Traceback" not in err
    assert _digest(cut_db) == before and not (tmp_path / "out.geojson").exists()
    assert not Path(f"{cut_db}.wal").exists()


def test_init_refuses_a_corrupt_file_and_never_writes_to_it(monkeypatch, capsys, tmp_path, proc_db):  # noqa: F811
    data = bytearray(proc_db.read_bytes())
    bad = tmp_path / "flipped.db"
    for off in (12_288, 274_432):  # block headers of the file (its first metadata block, a data block)
        data[off:off + CORRUPT_BYTES] = bytes(b ^ 0xFF for b in data[off:off + CORRUPT_BYTES])
        bad.write_bytes(bytes(data))
        before = _digest(bad)
        code, _, err = run(monkeypatch, capsys, "init", "--db", bad)
        one_line_error(code, err, str(bad), "damaged, left untouched", "store check")
        assert _digest(bad) == before
    garbage = tmp_path / "notes.db"
    garbage.write_text("not a database\n" * 100)
    code, _, err = run(monkeypatch, capsys, "init", "--db", garbage)
    one_line_error(code, err, str(garbage), "not a valid DuckDB database")
    assert garbage.read_text() == "not a database\n" * 100


def test_store_check_passes_a_whole_store(monkeypatch, capsys, patch_db):  # noqa: F811
    before = checksum(patch_db)
    code, out, err = run(monkeypatch, capsys, "store", "check", "--db", patch_db)
    assert code == 0, err
    assert f"store {patch_db}: ok - schema version {sql_files.latest_version()}" in out
    code, out, _ = run(monkeypatch, capsys, "store", "check", "--db", patch_db, "--json")
    rep = json.loads(out)
    assert code == 0 and rep["ok"] and rep["problems"] == [] and rep["elements_checked"] > 0
    assert rep["tables"]["patches"] >= 1
    assert checksum(patch_db) == before


def test_store_check_names_what_is_wrong(monkeypatch, capsys, tmp_path, patch_db):  # noqa: F811
    bad = tmp_path / "bad.db"
    shutil.copy(patch_db, bad)
    con = duckdb.connect(str(bad))
    con.execute("UPDATE elements SET xmin = xmin + 5 WHERE element_id = 'c1'")
    con.execute("UPDATE elements SET wkb = '\\x01\\x02'::BLOB WHERE element_id = "
                "(SELECT max(element_id) FROM elements)")
    con.execute("UPDATE patches SET status = 'applied', applied_version = 99")
    con.close()
    before = _digest(bad)
    code, out, err = run(monkeypatch, capsys, "store", "check", "--db", bad)
    one_line_error(code, err, str(bad), "(and 2 more)")
    problems = [ln for ln in out.splitlines() if ln.startswith("problem: ")]
    assert len(problems) == 3, out
    assert any("unreadable or empty WKB" in p for p in problems)
    assert any("bbox columns are not their geometry's bounds" in p and " c1 " in p for p in problems)
    assert any("patches applied at a map version that does not exist" in p and "v99" in p for p in problems)
    assert _digest(bad) == before  # the check is read-only


def test_store_check_finds_a_missing_table_and_column(monkeypatch, capsys, tmp_path, proc_db):  # noqa: F811
    bad = tmp_path / "old.db"
    shutil.copy(proc_db, bad)
    con = duckdb.connect(str(bad))
    con.execute("DROP TABLE tile_wgs84")
    con.execute("ALTER TABLE logs DROP COLUMN checksum")
    con.close()
    rep = check_store(bad)
    assert not rep.ok
    assert "table tile_wgs84 is missing" in rep.problems and "table logs lacks column(s) checksum" in rep.problems


def test_store_check_of_files_that_are_no_store(monkeypatch, capsys, tmp_path, cut_db):
    code, out, err = run(monkeypatch, capsys, "store", "check", "--db", cut_db)
    one_line_error(code, err, str(cut_db), "cannot be read")
    assert "problem: table" in out
    missing = tmp_path / "nope.db"
    code, _, err = run(monkeypatch, capsys, "store", "check", "--db", missing)
    one_line_error(code, err, f"no store at {missing}")
    assert not missing.exists()
    other = tmp_path / "other.duckdb"
    con = duckdb.connect(str(other))
    con.execute("CREATE TABLE t (a INTEGER)")
    con.close()
    code, _, err = run(monkeypatch, capsys, "store", "check", "--db", other)
    one_line_error(code, err, "not a changedet store")


def test_an_older_schema_is_a_note_not_a_problem(monkeypatch, capsys, tmp_path):
    old = tmp_path / "old.db"
    con = duckdb.connect(str(old))  # a store as schema version 5 made it (before the log fingerprint)
    for m in sql_files.migrations():
        if m.version <= OLD_SCHEMA:
            con.execute(m.sql)
            con.execute("INSERT INTO schema_migrations (version) VALUES (?)", [m.version])
    con.close()
    rep = check_store(old)
    assert rep.ok and rep.schema_version == OLD_SCHEMA, rep
    assert any("older than this code" in n for n in rep.notes), rep
    code, out, _ = run(monkeypatch, capsys, "init", "--db", old)
    assert code == 0 and f"schema version {sql_files.latest_version()}" in out
    assert check_store(old).ok
    con = duckdb.connect(str(old), read_only=True)  # migration 006 added the log fingerprint
    assert "fingerprint" in [r[0] for r in con.execute("DESCRIBE logs").fetchall()]
    con.close()
