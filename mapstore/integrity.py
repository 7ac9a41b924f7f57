"""Is a store file whole? What `changedet store check` and `changedet init` (before it writes) ask.

`check_store(path)` opens the file READ-ONLY (it never writes, not even a migration) and looks at:

  * the file: present, a DuckDB database at all;
  * the schema: its version (schema_migrations), not newer than this code; every base table and column that the
    migrations up to that version create is there (compared with a scratch in-memory store migrated as far);
  * every row of every table read in full (DuckDB checks each block it reads: a truncated or damaged file
    fails here, naming the table);
  * elements: each WKB parses to a non-empty geometry and the bbox columns are its bounds;
  * references: elements, map versions and patches name regions and map versions that exist
    (sql/queries/store_check_references.sql).

Problems are one-line strings; an older schema is a note (a writable open migrates it), not a problem.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import duckdb
import numpy as np
import shapely

import sql as sql_files
from mapstore.lock import holder as lock_holder
from mapstore.store import LOCK_POLL_S, StoreLockedError, _is_lock_error

BBOX_TOL_M = 1e-6  # bbox columns are computed from the same geometry in float64: anything above rounding is damage
ELEMENT_BATCH_ROWS = 50_000  # elements read per batch while checking geometries (bounded memory)
EXAMPLES_SHOWN = 3  # ids named per problem in a message


StoreCheckError = StoreLockedError  # the check cannot run: another process holds the file (a writer)


@dataclass
class StoreCheck:
    """What `check_store` found."""

    path: str
    schema_version: int | None = None
    code_schema_version: int = 0
    tables: dict[str, int] = field(default_factory=dict)  # rows per table read in full
    elements_checked: int = 0
    problems: list[str] = field(default_factory=list)  # each one line; empty: the store is whole
    notes: list[str] = field(default_factory=list)  # not damage (an older schema)

    @property
    def ok(self) -> bool:
        return not self.problems

    def to_dict(self) -> dict:
        return asdict(self) | {"ok": self.ok}


def one_line(text: object) -> str:
    """An error message on one line (DuckDB's messages span several)."""
    return " ".join(str(text).split())


def _connect(path: Path, wait_s: float) -> duckdb.DuckDBPyConnection:
    """A read-only connection; while a writer holds the file, retried for `wait_s` seconds, then StoreLockedError
    naming the holder (the words of `MapStore.open`)."""
    t0 = time.monotonic()
    while True:
        try:
            return duckdb.connect(str(path), read_only=True)
        except duckdb.IOException as e:
            if not _is_lock_error(e):
                raise
            if time.monotonic() - t0 >= max(0.0, wait_s):
                who = lock_holder(path, str(e))
                raise StoreLockedError(
                    f"store {path} is locked by another process: {who.describe()}"
                    + ("" if who.reader else " - a flow is writing") + "; try again when it has finished"
                    + (f" (waited {wait_s:.1f} s)" if wait_s > 0 else " or pass --wait SECONDS"), who) from e
            time.sleep(LOCK_POLL_S)


def _schema_version(con) -> int | None:
    has = con.execute("SELECT count(*) FROM duckdb_tables() WHERE database_name = current_database() "
                      "AND table_name = 'schema_migrations'").fetchall()[0][0]
    if not has:
        return None
    return int(con.execute("SELECT coalesce(max(version), 0) FROM schema_migrations").fetchall()[0][0])


def expected_columns(version: int) -> dict[str, list[tuple[str, str]]]:
    """Base tables -> (column, type) that the migrations up to `version` create (a scratch in-memory store)."""
    con = duckdb.connect()
    try:
        for m in sql_files.migrations():
            if m.version <= version:
                con.execute(m.sql)
        return _columns(con)
    finally:
        con.close()


def _columns(con) -> dict[str, list[tuple[str, str]]]:
    out: dict[str, list[tuple[str, str]]] = {}
    for t, c, typ in con.execute(sql_files.query("store_check_columns")).fetchall():
        out.setdefault(t, []).append((c, typ))
    return out


def _check_schema(con, rep: StoreCheck) -> dict[str, list[tuple[str, str]]]:
    have = _columns(con)
    for table, cols in expected_columns(rep.schema_version or 0).items():
        if table not in have:
            rep.problems.append(f"table {table} is missing")
            continue
        present = dict(have[table])
        missing = [c for c, _ in cols if c not in present]
        if missing:
            rep.problems.append(f"table {table} lacks column(s) {', '.join(missing)}")
        wrong = [f"{c} is {present[c]}, expected {t}" for c, t in cols if c in present and present[c] != t]
        if wrong:
            rep.problems.append(f"table {table}: {'; '.join(wrong)}")
    return have


def _quote(ident: str) -> str:
    return '"' + ident.replace('"', '""') + '"'


def _scan_tables(con, tables: list[str], rep: StoreCheck) -> set[str]:
    """Read every table in full; returns the tables that could be read."""
    readable = set()
    for t in sorted(tables):
        try:
            rep.tables[t] = int(con.execute(sql_files.query("store_check_scan").format(table=_quote(t))).fetchall()[0][0])
            readable.add(t)
        except duckdb.Error as e:
            rep.problems.append(f"table {t} cannot be read ({one_line(e)})")
    return readable


def _examples(ids: list[str]) -> str:
    return ", ".join(ids[:EXAMPLES_SHOWN]) + (", ..." if len(ids) > EXAMPLES_SHOWN else "")


def _check_elements(con, rep: StoreCheck) -> None:
    bad_wkb: list[str] = []
    bad_box: list[str] = []
    reader = con.sql(sql_files.query("store_check_elements")).to_arrow_reader(ELEMENT_BATCH_ROWS)
    for batch in reader:
        cols = batch.to_pydict()
        ids = [f"{r} {e} v{v}" for r, e, v in zip(cols["region"], cols["element_id"], cols["version_added"])]
        wkb = np.array(cols["wkb"], dtype=object)
        geoms = shapely.from_wkb(wkb, on_invalid="ignore")
        broken = np.array([g is None or shapely.is_empty(g) for g in geoms], dtype=bool)
        bad_wkb += [i for i, b in zip(ids, broken) if b]
        box = np.array([cols[k] for k in ("xmin", "ymin", "xmax", "ymax")], dtype=float).T.reshape(-1, 4)
        ok = ~broken
        if ok.any():
            bounds = shapely.bounds(geoms[ok].astype(object)).reshape(-1, 4)
            off = ~np.all(np.abs(bounds - box[ok]) <= BBOX_TOL_M, axis=1)  # NaN bbox columns count as off
            bad_box += [i for i, b in zip(np.array(ids, dtype=object)[ok], off) if b]
        rep.elements_checked += len(ids)
    if bad_wkb:
        rep.problems.append(f"{len(bad_wkb)} element(s) with unreadable or empty WKB geometry: {_examples(bad_wkb)}")
    if bad_box:
        rep.problems.append(f"{len(bad_box)} element(s) whose bbox columns are not their geometry's bounds: "
                            f"{_examples(bad_box)}")


def _check_references(con, rep: StoreCheck) -> None:
    for problem, n, example in con.execute(sql_files.query("store_check_references")).fetchall():
        if n:
            rep.problems.append(f"{n} {problem} (e.g. {example})")


def check_store(path: str | Path, wait_s: float = 0.0) -> StoreCheck:
    """Check the store file at `path` read-only (see the module docstring). StoreLockedError when another process
    writes it for longer than `wait_s` seconds."""
    path = Path(path)
    rep = StoreCheck(str(path), code_schema_version=sql_files.latest_version())
    if not path.is_file():
        rep.problems.append(f"no store at {path}")
        return rep
    try:
        con = _connect(path, wait_s)
    except duckdb.Error as e:
        rep.problems.append(f"cannot be opened as a DuckDB store ({one_line(e)})")
        return rep
    try:
        rep.schema_version = _schema_version(con)
        if rep.schema_version is None:
            if _columns(con):
                rep.problems.append("not a changedet store (tables, but no schema_migrations table)")
            else:
                rep.schema_version = 0
                rep.notes.append("an empty DuckDB database: `changedet init` creates the tables")
            return rep
        if rep.schema_version > rep.code_schema_version:
            rep.problems.append(f"schema version {rep.schema_version} is newer than this code's "
                                f"({rep.code_schema_version}); use a newer changedet")
            return rep
        if rep.schema_version < rep.code_schema_version:
            rep.notes.append(f"schema version {rep.schema_version} is older than this code's "
                             f"({rep.code_schema_version}): a writable open (`changedet init`) migrates it")
        have = _check_schema(con, rep)
        readable = _scan_tables(con, list(have), rep)
        if rep.ok and {"elements", "regions", "map_versions", "patches"} <= readable:
            _check_elements(con, rep)
            _check_references(con, rep)
    except duckdb.Error as e:
        rep.problems.append(f"cannot be read ({one_line(e)})")
    finally:
        con.close()
    return rep


__all__ = ["BBOX_TOL_M", "StoreCheck", "StoreCheckError", "check_store", "expected_columns", "one_line"]
