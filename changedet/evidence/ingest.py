"""Ingestion of per-traversal evidence into the tile store (DuckDB), one transaction per batch.

A drive log's evidence (`changedet.evidence.traversal.TraversalEvidence`) is written together with its
row in the log registry (`logs`), so a crash leaves all of a log's evidence or none, and a
rerun skips logs already registered (DESIGN.md, "Storage"). Deltas are registered with DuckDB
as Arrow tables (zero-copy from numpy) and merged with set-based SQL from `sql/queries/`:

* `cell_evidence`: grouped to unique (tile_id, cell) keys in numpy (`_cells_table`), GROUP BY'd
  again in SQL, then MERGE (an upsert, like INSERT ... ON CONFLICT) adding traversals (+1 per
  log) and the per-traversal means to the sums, the PACE means and the "what is there" class means
  (`TraversalEvidence.class_means`; class_traversals +1 per log that has them);
* `tile_traversals`: one row per (tile, log);
* `observations`: the traversal's local-map vectors as WKB plus bounding box;
* `element_traversals`: per (tile, prior element, log) the vector evidence and the PACE masses on the element's
  own cells (`changedet.evidence.vectors`).

`ingest_traversals` writes several logs in ONE transaction (the flow, as single writer, merges
what its workers return); `ingest_traversal` is the one-log case.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime

import numpy as np
import pyarrow as pa
import shapely

import sql as sql_files
from changedet.evidence.traversal import TraversalEvidence
from changedet.frames.logs import check_log_id
from mapstore.tiles import CELLS_IN_TILE

CLASS_MEAN_COLUMNS = ("mean_div", "mean_xw", "mean_bnd")  # delta columns of the class means, MapTR order
#                                                          (summed into cell_evidence.sum_div / sum_xw / sum_bnd)


@dataclass(frozen=True)
class IngestMeta:
    """What the registry and the decay need to know about a log besides its evidence."""

    observed_at: datetime  # when the drive happened (UTC; naive datetimes are taken as UTC)
    checksum: str | None = None  # content hash of the log files, when the reader computed one


@dataclass(frozen=True)
class IngestResult:
    log_id: str
    status: str  # 'ingested' | 'skipped'
    cells: int = 0
    tiles: int = 0
    observations: int = 0
    reason: str = ""


def _utc_naive(t: datetime) -> datetime:
    """DuckDB TIMESTAMP (without zone) in UTC."""
    return t.astimezone(UTC).replace(tzinfo=None) if t.tzinfo is not None else t


def _cells_table(batch: list[tuple[str, TraversalEvidence, IngestMeta]]) -> pa.Table:
    """The batch's cell rows grouped to unique (tile_id, cell) keys, sorted by them.

    Grouping here (a bincount over a dense key: rank of the tile among the batch's tiles x 10,000
    + cell) hands DuckDB ~2.4x fewer rows when several logs saw the same cells; the SQL still
    GROUPs BY the key (DESIGN.md, "Upserts"), which is then a no-op. Sums are float64 of the
    float32 means, added in log order; `traversals` counts the rows of a key (one per log for
    well-formed evidence) and `last_seen` is the latest observed_at among them.
    """
    ev = [e for _, e, _ in batch]
    tid = np.concatenate([e.tile_id for e in ev]).astype(np.int64)  # (R,)
    cell = np.concatenate([e.cell for e in ev]).astype(np.int64)
    if len(tid) == 0:
        return pa.table({"tile_id": pa.array([], pa.int64()), "cell": pa.array([], pa.int32()),
                         "traversals": pa.array([], pa.int32()), "mean_rel": pa.array([], pa.float64()),
                         "mean_err": pa.array([], pa.float64()), "mean_empty": pa.array([], pa.float64()),
                         "last_seen": pa.array([], pa.timestamp("us")),
                         "class_traversals": pa.array([], pa.int32()),
                         **{name: pa.array([], pa.float64()) for name in CLASS_MEAN_COLUMNS}})
    if np.any(cell < 0) or np.any(cell >= CELLS_IN_TILE):
        raise ValueError(f"cell evidence has a cell index outside [0, {CELLS_IN_TILE})")
    heads = tid[np.flatnonzero(np.diff(tid, prepend=tid[0] - 1))]  # first row of each run (rows come sorted)
    uniq = np.unique(heads)  # (T,) the batch's tiles, sorted
    key = np.searchsorted(uniq, tid) * CELLS_IN_TILE + cell  # (R,) dense, ordered like (tile_id, cell)
    size = len(uniq) * CELLS_IN_TILE
    count = np.bincount(key, minlength=size)
    nz = np.flatnonzero(count)  # (K,) sorted unique keys

    def total(name: str) -> np.ndarray:
        return np.bincount(key, weights=np.concatenate([getattr(e, name) for e in ev]), minlength=size)[nz]

    classes = _class_sums(ev, key, size, nz)  # class_traversals and the three class sums

    seen = np.zeros(size, dtype=np.int64)  # microseconds since the epoch; the latest log wins
    off = 0
    times = [np.datetime64(_utc_naive(m.observed_at), "us").astype(np.int64) for _, _, m in batch]
    spans = []
    for e, t in zip(ev, times):
        spans.append((t, off, off + e.cells))
        off += e.cells
    for t, a, b in sorted(spans):  # ascending time: a later log overwrites an earlier one's stamp
        seen[key[a:b]] = t
    return pa.table({
        "tile_id": uniq[nz // CELLS_IN_TILE],
        "cell": (nz % CELLS_IN_TILE).astype(np.int32),
        "traversals": count[nz].astype(np.int32),
        "mean_rel": total("mean_rel"),
        "mean_err": total("mean_err"),
        "mean_empty": total("mean_empty"),
        "last_seen": pa.array(seen[nz].astype("datetime64[us]"), type=pa.timestamp("us")),
        **classes,
    })


def _class_sums(ev: list[TraversalEvidence], key: np.ndarray, size: int, nz: np.ndarray) -> dict[str, np.ndarray]:
    """Per unique key nz (K,): class_traversals (K,) int32, the rows of logs with class means, and the sums of
    their mean P(divider / ped_crossing / boundary) (K,) float64 (zeros for a batch without class means).

    key: (R,) dense key of every row of the batch (logs in batch order); size: the key space."""
    has = [e.class_means is not None for e in ev]
    if not any(has):
        zeros = np.zeros(len(nz))
        return {"class_traversals": np.zeros(len(nz), np.int32), **{n: zeros for n in CLASS_MEAN_COLUMNS}}
    rows = np.concatenate([np.full(e.cells, h) for e, h in zip(ev, has)])  # (R,) bool: the row has class means
    means = np.concatenate([e.class_means if h else np.zeros((len(CLASS_MEAN_COLUMNS), e.cells), np.float32)
                            for e, h in zip(ev, has)], axis=1)  # (3, R)
    out = {"class_traversals": np.bincount(key, weights=rows, minlength=size)[nz].astype(np.int32)}
    for k, name in enumerate(CLASS_MEAN_COLUMNS):
        out[name] = np.bincount(key, weights=means[k], minlength=size)[nz]
    return out


def _tiles_table(batch: list[tuple[str, TraversalEvidence, IngestMeta]]) -> pa.Table:
    ev = [e for _, e, _ in batch]
    n = [len(e.tile_ids) for e in ev]
    seen = np.concatenate([np.full(k, np.datetime64(_utc_naive(m.observed_at), "us"))
                           for k, (_, _, m) in zip(n, batch)])
    return pa.table({
        "tile_id": np.concatenate([e.tile_ids for e in ev]).astype(np.int64),
        "log_id": pa.array([lid for k, (lid, _, _) in zip(n, batch) for _ in range(k)], type=pa.string()),
        "cells_observed": np.concatenate([e.tile_cells_observed for e in ev]).astype(np.int32),
        "prior_occupied": np.concatenate([e.tile_prior_occupied for e in ev]).astype(np.int32),
        "err_mass": np.concatenate([e.tile_err_mass for e in ev]).astype(np.float64),
        "rel_mass": np.concatenate([e.tile_rel_mass for e in ev]).astype(np.float64),
        "observed_at": pa.array(seen, type=pa.timestamp("us")),
        "vec_prior_m": np.concatenate([e.vec("prior") for e in ev]),
        "vec_missing_m": np.concatenate([e.vec("missing") for e in ev]),
        "vec_new_m": np.concatenate([e.vec("new") for e in ev]),
    })


def _observations_table(batch: list[tuple[str, TraversalEvidence, IngestMeta]]) -> pa.Table:
    ids, logs, cls, geoms, score, tid = [], [], [], [], [], []
    for lid, e, _ in batch:
        for i, o in enumerate(e.observations):
            ids.append(f"{lid}/{i}")
            logs.append(lid)
            cls.append(int(o.cls))
            geoms.append(o.geom)
            score.append(float(o.score))
            tid.append(int(o.tile_id))
    g = np.array(geoms, dtype=object)
    bounds = shapely.bounds(g).reshape(-1, 4) if len(g) else np.zeros((0, 4))
    return pa.table({
        "obs_id": pa.array(ids, type=pa.string()),
        "log_id": pa.array(logs, type=pa.string()),
        "cls": pa.array(cls, type=pa.int8()),
        "wkb": pa.array(list(shapely.to_wkb(g)) if len(g) else [], type=pa.binary()),
        "xmin": bounds[:, 0], "ymin": bounds[:, 1], "xmax": bounds[:, 2], "ymax": bounds[:, 3],
        "score": pa.array(score, type=pa.float64()),
        "tile_id": pa.array(tid, type=pa.int64()),
    })


def _run_with(store, name: str, table: pa.Table, query: str, region: str) -> None:
    """Register `table` as relation `name`, run one SQL file against it, unregister."""
    store.con.register(name, table)
    try:
        store.con.execute(sql_files.read_sql(f"queries/{query}"), {"region": region}).fetchall()
    finally:
        store.con.unregister(name)


def _insert_cells(store, region, batch) -> None:
    _run_with(store, "delta_cells", _cells_table(batch), "evidence_merge_cells.sql", region)


def _insert_tiles(store, region, batch) -> None:
    _run_with(store, "delta_tiles", _tiles_table(batch), "evidence_insert_tiles.sql", region)


def _insert_observations(store, region, batch) -> None:
    if any(e.observations for _, e, _ in batch):
        _run_with(store, "delta_observations", _observations_table(batch), "evidence_insert_observations.sql",
                  region)


def _elements_table(batch: list[tuple[str, TraversalEvidence, IngestMeta]]) -> pa.Table | None:
    """The batch's per (tile, prior element) vector evidence; None when no log of it has any."""
    els = [(lid, e.elements) for lid, e, _ in batch if e.elements is not None and len(e.elements.tile_id)]
    if not els:
        return None
    return pa.table({
        "tile_id": pa.array(np.concatenate([x.tile_id for _, x in els]).astype(np.int64), type=pa.int64()),
        "element_id": pa.array([str(i) for _, x in els for i in x.element_id], type=pa.string()),
        "log_id": pa.array([lid for lid, x in els for _ in range(len(x.tile_id))], type=pa.string()),
        "seen_m": np.concatenate([x.seen_m for _, x in els]).astype(np.float64),
        "missing_m": np.concatenate([x.missing_m for _, x in els]).astype(np.float64),
        "cls": pa.array(np.concatenate([x.cls for _, x in els]).astype(np.int8), type=pa.int8()),
        "err_m": np.concatenate([x.err_m for _, x in els]).astype(np.float64),
        "rel_m": np.concatenate([x.rel_m for _, x in els]).astype(np.float64),
    })


def _insert_elements(store, region, batch) -> None:
    table = _elements_table(batch)
    if table is not None:
        _run_with(store, "delta_elements", table, "evidence_insert_element_traversals.sql", region)


def _register_logs(store, region, batch) -> None:
    logs = pa.table({"log_id": pa.array([lid for lid, _, _ in batch], type=pa.string()),
                     "frames": pa.array([int(e.frames) for _, e, _ in batch], type=pa.int32()),
                     "checksum": pa.array([m.checksum for _, _, m in batch], type=pa.string())})
    _run_with(store, "delta_logs", logs, "evidence_register_logs.sql", region)


def ingest_traversals(store, region: str, items: Sequence[tuple[str, TraversalEvidence, IngestMeta]]
                      ) -> list[IngestResult]:
    """Write the evidence of several logs in one transaction; logs already in the registry are skipped.

    items: (log_id, evidence, meta) per log. Raises ValueError for a log id given twice and
    StoreError (from the store) for an unknown region; on any error nothing is written.
    """
    ids = [lid for lid, _, _ in items]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise ValueError(f"log ids given more than once in one ingest batch: {', '.join(dup)}")
    for lid, e, m in items:
        check_log_id(lid)  # LogError (a ValueError) for path separators, '..', empty ids
        if not isinstance(e, TraversalEvidence):
            raise ValueError(f"log {lid}: evidence must be a TraversalEvidence, got {type(e).__name__}")
        if e.class_means is not None and np.shape(e.class_means) != (len(CLASS_MEAN_COLUMNS), e.cells):
            raise ValueError(f"log {lid}: class_means must be ({len(CLASS_MEAN_COLUMNS)}, {e.cells}) (one column per "
                             f"cell row), got {np.shape(e.class_means)}")
        if not isinstance(m.observed_at, datetime):
            raise ValueError(f"log {lid}: meta.observed_at must be a datetime, got {m.observed_at!r}")
    store.get_region(region)
    results: dict[str, IngestResult] = {}
    with store.transaction():
        known = dict(store.con.execute(sql_files.read_sql("queries/evidence_known_logs.sql"),
                                       {"ids": ids}).fetchall()) if ids else {}
        for lid in known:
            results[lid] = IngestResult(lid, "skipped", reason=f"already in the log registry ({known[lid]})")
        batch = [(lid, e, m) for lid, e, m in items if lid not in known]
        if batch:
            _register_logs(store, region, batch)
            _insert_cells(store, region, batch)
            _insert_tiles(store, region, batch)
            _insert_observations(store, region, batch)
            _insert_elements(store, region, batch)
        for lid, e, _ in batch:
            results[lid] = IngestResult(lid, "ingested", cells=e.cells, tiles=len(e.tile_ids),
                                        observations=len(e.observations))
    return [results[lid] for lid in ids]


def ingest_traversal(store, region: str, log_id: str, evidence: TraversalEvidence, meta: IngestMeta
                     ) -> IngestResult:
    """Write one log's evidence with its registry row in one transaction (skipped if already ingested)."""
    return ingest_traversals(store, region, [(log_id, evidence, meta)])[0]
