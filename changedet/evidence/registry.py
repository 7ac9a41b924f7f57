"""The drive-log registry (`logs` table): what each log's state is, and the way back out of quarantine.

    log_fingerprint  sha256 over a log folder's files (relative path, size, mtime): taken when a log is
                     discovered and stored with a quarantine verdict, so a later run sees that the files changed
                     (a folder that was still being copied, a truncated file replaced) and retries the log
    list_logs        every registered log with its state and reason (`changedet logs list`)
    release_logs     drop quarantined logs' rows so the next run processes them again (`changedet logs retry`);
                     ingested logs are never released (their evidence is in the store)

A quarantined row written before schema migration 006 has no fingerprint: it is retried only by hand.
"""

from __future__ import annotations

import hashlib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import sql as sql_files

QUARANTINED = "quarantined"  # logs.status of a log that is bad for good (sql/migrations/001_initial.sql)


class RegistryError(ValueError):
    """A registry request that cannot be met (an unknown log, a log that is not quarantined)."""


@dataclass(frozen=True)
class LogRecord:
    """One row of the registry."""

    log_id: str
    region: str
    status: str  # "ingested" | "quarantined"
    reason: str
    frames: int | None
    registered_at: str
    fingerprint: str | None

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def log_fingerprint(log_dir: str | Path) -> str:
    """sha256 over every file below `log_dir` (relative path, size, mtime in ns; sorted): cheap (stat only) and
    changed by any rewrite of a file. "" for a folder that is gone."""
    root = Path(log_dir)
    if not root.is_dir():
        return ""
    h = hashlib.sha256()
    for f in sorted(p for p in root.rglob("*") if p.is_file()):
        st = f.stat()
        h.update(f"{f.relative_to(root).as_posix()}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
    return h.hexdigest()


def list_logs(store, status: str | None = None) -> list[LogRecord]:
    """Registered logs in log-id order (only those in `status` when given)."""
    rows = store.con.execute(sql_files.query("logs_list"), {"status": status}).fetchall()
    return [LogRecord(lid, region, st, reason or "", None if fr is None else int(fr), str(at), fp)
            for lid, region, st, reason, fr, at, fp in rows]


def release_logs(store, log_ids: list[str]) -> list[str]:
    """Delete the registry rows of these quarantined logs (one transaction); returns the ids released."""
    if not log_ids:
        return []
    with store.transaction():
        rows = store.con.execute(sql_files.query("logs_release"), {"ids": sorted(set(log_ids))}).fetchall()
    return sorted(r[0] for r in rows)


def retry_logs(store, log_ids: list[str] | None) -> list[str]:
    """Release the named quarantined logs, or every quarantined log for `log_ids=None`.

    RegistryError, before anything is written, when a named log is not registered or not quarantined."""
    if log_ids is None:
        return release_logs(store, [r.log_id for r in list_logs(store, QUARANTINED)])
    known = {r.log_id: r for r in list_logs(store)}
    for lid in log_ids:
        rec = known.get(lid)
        if rec is None:
            raise RegistryError(f"log {lid!r} is not in the registry of {store.path} "
                                f"(`changedet logs list --db {store.path}` lists it)")
        if rec.status != QUARANTINED:
            raise RegistryError(f"log {lid!r} in {store.path} is {rec.status}, not quarantined: nothing to retry")
    return release_logs(store, log_ids)


__all__ = ["QUARANTINED", "LogRecord", "RegistryError", "list_logs", "log_fingerprint", "release_logs",
           "retry_logs"]
