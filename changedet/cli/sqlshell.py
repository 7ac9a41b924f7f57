"""Read-only SQL over a store (`changedet sql`): SELECT only, no file system, the project's views.

Layers of protection, any one of which stops a write:
  1. the store is opened READ-ONLY (DuckDB refuses INSERT / UPDATE / CREATE TABLE on it);
  2. every statement must parse as a SELECT (DuckDB's own parser: `extract_statements`), so
     ATTACH, COPY ... TO, INSTALL, LOAD, SET, PRAGMA, EXPORT are refused before they run;
  3. `enable_external_access = false`, then `lock_configuration = true`: no table function can
     read or write files (read_csv, COPY, ATTACH) and no query can turn that back on.
The views of `sql/views` are created as TEMP views first (allowed on a read-only connection), so
the queries see the views of the code that runs them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import duckdb

import sql as sql_files
from mapstore.store import DEFAULT_WAIT_S, MapStore

ALLOWED = (duckdb.StatementType.SELECT,)


class QueryRefused(ValueError):
    """A statement `changedet sql` will not run."""


@dataclass
class QueryResult:
    columns: list[str]
    rows: list[tuple]

    def records(self) -> list[dict[str, Any]]:
        return [dict(zip(self.columns, r)) for r in self.rows]


def check_query(query: str) -> None:
    """Raise QueryRefused unless `query` is exactly one SELECT statement."""
    try:
        stmts = duckdb.extract_statements(query)
    except duckdb.Error as e:
        raise QueryRefused(f"cannot parse the query: {str(e).splitlines()[0]}") from e
    if not stmts:
        raise QueryRefused("empty query")
    if len(stmts) > 1:
        raise QueryRefused(f"one statement at a time (got {len(stmts)})")
    kind = stmts[0].type
    if kind not in ALLOWED:
        raise QueryRefused(f"only SELECT queries are allowed on a read-only store, got {kind.name}")


def lock_down(con: duckdb.DuckDBPyConnection) -> None:
    """Create the project's views as TEMP views, then cut off the file system and lock the settings."""
    sql_files.install_views(con, temp=True)
    con.execute("SET enable_external_access = false")
    con.execute("SET lock_configuration = true")


def run_query(db: str | Path, query: str, params: list[Any] | None = None,
              wait_s: float = DEFAULT_WAIT_S) -> QueryResult:
    """Run one SELECT on the store at `db`, read-only; `params` fill `?` / `$1` placeholders."""
    check_query(query)
    with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
        lock_down(store.con)
        try:
            cur = store.con.execute(query, params or [])
        except duckdb.Error as e:
            raise QueryRefused(f"query failed: {str(e).splitlines()[0]}") from e
        cols = [d[0] for d in cur.description]
        return QueryResult(cols, cur.fetchall())
