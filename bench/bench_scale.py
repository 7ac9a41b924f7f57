"""Benchmark: the tile store at fleet scale, with synthetic evidence (issue 9, "Scale").

    nice -n 19 .venv/bin/python -m bench.bench_scale [--rows 100000000] [--tiles 1000000] [--logs 100]
                                                     [--road-share 0.2] [--memory-limit 8GB] [--dir /tmp]
                                                     [--dask] [--json OUT.json]

A region of `--tiles` 50 m tiles (a square, 1,000,000 tiles = 50 km x 50 km), `--road-share` of them
on roads, holds `--rows` cell-evidence rows spread over the road tiles, and `--traversals` per-(tile,
log) summaries per road tile, a small share of them voting "changed". Stages, each timed by wall clock
and by this process's CPU time (DuckDB's threads included; on the shared 2-core machine the wall clock
mostly measures the other jobs):

  bulk      the synthetic rows are generated and inserted by DuckDB itself (not the ingest path;
            only to reach the table size quickly), `bulk_chunk_rows` rows per transaction
  ingest    `--ingest-logs` synthetic logs of `--cells-per-log` cells each through the REAL ingest
            path (`changedet.evidence.ingest.ingest_traversal`: one transaction per log with its registry row,
            GROUP BY + MERGE into cell_evidence), first into an empty store, then into the full one:
            rows/s at both table sizes
  decide    `changedet.decide.decide_tiles` over all the region's per-(tile, log) rows (it rewrites
            `changed_tile_state` in its transaction; `sync` times that rewrite alone once more)
  wgs84     `changedet.patches.build.refresh_tile_wgs84` (lon/lat bounds of every decided tile, pyproj)
  query     the changed-tiles queries, as `changedet tiles --state changed` and `changedet sql --named
            tiles_changed_since` run them (read-only connection, views as TEMP views): median and p95
            of `--repeat` runs; target < 50 ms. `--road-share 1` decides every tile of the region
  export    a synthetic street grid covering `--export-km2` (streets every 100 m, two curbs and a
            divider per street and block, a crosswalk per arm at each junction) imported, then
            `mapstore.geojson_io.export_geojson` of that bbox
  night     peak memory of a night of `--logs` logs merged one at a time (evidence generated per log,
            sized like a 60-frame log), in a fresh child process, against 10 logs, and against holding
            all the evidence before merging (what a flow that collects every result first would do)
  dask      with --dask: `flows.nightly.run_nightly` on `--dask-logs` simulated logs (oracle frames),
            `--runner dask` with 1 worker and with 2 workers (prefect-dask; a temporary Prefect server)

Everything printed is measured at the size given; `extrapolated` entries scale the measured rates
linearly to 100 M rows and are labelled so. `peak_rss_mb` is this process's peak resident set (DuckDB
included; the night stage's children are measured apart).
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
import tracemalloc
from dataclasses import asdict, dataclass
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np

from changedet.decide import decide_tiles, sync_changed_tiles
from changedet.evidence.ingest import IngestMeta, ingest_traversal
from changedet.evidence.traversal import TraversalEvidence
from mapstore import tiles
from mapstore.crs import tmerc_region
from mapstore.store import MapStore

REGION = "fleet"
FLEET_ROWS = 100_000_000  # the fleet scale: ~100 M cell-evidence rows in one region
T0 = datetime(2024, 5, 1, 2, 0, 0)  # synthetic observation times count from here


@dataclass(frozen=True)
class ScaleConfig:
    rows: int = FLEET_ROWS  # cell-evidence rows (issue 9: ~100 M)
    tiles: int = 1_000_000  # tiles in the region (issue 9: 1,000,000 = 50 km x 50 km)
    road_share: float = 0.2  # share of tiles with road on them (a city: streets cover ~20% of 50 m tiles)
    traversals: int = 3  # per-(tile, log) rows per road tile (the decision's minimum is 3 traversals)
    changed_share: float = 0.001  # road tiles whose traversals all vote "changed" (~0.1% of tiles per night)
    ingest_logs: int = 20  # logs through the real ingest path, at each table size
    cells_per_log: int = 25_000  # one 60-frame log (30 s at 2 Hz, ~250 m x 30 m seen): ~25k cells (measured on
    #                              the procedural scenario: 8k cells per 20-frame log)
    tiles_per_log: int = 12  # tiles one such log touches
    logs: int = 100  # logs in the night whose peak memory is measured
    export_km2: float = 10.0  # area of the GeoJSON export (issue 9)
    street_spacing_m: float = 100.0  # synthetic street grid of the export stage (a European block)
    repeat: int = 20  # runs of each query for median / p95
    bulk_chunk_rows: int = 10_000_000  # cell rows per bulk transaction: bounds DuckDB's transaction-local
    #                                    storage and index delta (one 100 M-row INSERT holds them all at once)
    memory_limit: str | None = None  # DuckDB memory_limit for the big store (None: DuckDB's 80% of RAM);
    #                                  on a shared machine pass e.g. 8GB so the run cannot starve the others
    seed: int = 0
    dask: bool = False
    dask_logs: int = 8


def _clock() -> tuple[float, float]:
    return time.perf_counter(), time.process_time()


def _since(t: tuple[float, float]) -> dict[str, float]:
    w, c = _clock()
    return {"wall_s": round(w - t[0], 3), "cpu_s": round(c - t[1], 3)}


def _grid_side(n_tiles: int) -> int:
    return round(float(np.sqrt(n_tiles)))


# ---------------------------------------------------------------- bulk synthetic evidence


def bulk_load(store: MapStore, cfg: ScaleConfig) -> dict:
    """Synthetic cell evidence and per-(tile, log) rows, generated inside DuckDB."""
    side = _grid_side(cfg.tiles)
    n_road = max(1, int(cfg.tiles * cfg.road_share))
    per_tile = min(tiles.CELLS_IN_TILE, max(1, cfg.rows // n_road))
    stride = max(1, tiles.CELLS_IN_TILE // per_tile)
    n_rows = n_road * per_tile
    # road tiles: every (1 / road_share)-th tile of the side x side square, row-major from (-side/2, -side/2)
    step = max(1, cfg.tiles // n_road)
    # tile id (mapstore.tiles packing: tx * 2^32 + ty + 2^31) of the k-th road tile, k given as SQL text
    tile_of = lambda k: (f"((CAST(({k}) * {step} // {side} AS BIGINT) - {side // 2}) * 4294967296 "
                         f"+ (({k}) * {step} % {side} - {side // 2}) + 2147483648)")
    t = _clock()
    chunks = []
    for start in range(0, n_rows, cfg.bulk_chunk_rows):
        stop = min(n_rows, start + cfg.bulk_chunk_rows)
        tc = _clock()
        with store.transaction():
            store.con.execute(f"""
                INSERT INTO cell_evidence (region, tile_id, cell, traversals, sum_rel, sum_err, sum_empty, last_seen)
                SELECT '{REGION}', {tile_of(f"i // {per_tile}")} AS tile_id,
                       CAST((i % {per_tile}) * {stride} AS INTEGER) AS cell, {cfg.traversals},
                       (hash(i) % 1000) / 1000.0 * {cfg.traversals}, (hash(i + 1) % 100) / 1000.0,
                       (hash(i + 2) % 1000) / 1000.0, TIMESTAMP '{T0}' + to_seconds(i % 86400)
                FROM range({start}, {stop}) AS g(i)""")
        chunks.append({"rows": stop - start, **_since(tc)})
        print(f"bulk: {stop:,} of {n_rows:,} cell rows, chunk {chunks[-1]['wall_s']} s", file=sys.stderr, flush=True)
    cells = _since(t)
    n_changed = max(1, int(n_road * cfg.changed_share))
    changed_every = max(1, n_road // n_changed)
    t = _clock()
    store.con.execute(f"""
        INSERT INTO tile_traversals (region, tile_id, log_id, cells_observed, prior_occupied, err_mass, rel_mass, observed_at)
        SELECT '{REGION}', {tile_of("r")} AS tile_id, 'bulk-' || CAST(k AS VARCHAR), 4000, 600,
               CASE WHEN r % {changed_every} = 0 THEN 120.0 ELSE 2.0 END, 500.0,
               TIMESTAMP '{T0}' - to_days(CAST(k AS INTEGER))
        FROM range({n_road}) AS a(r), range({cfg.traversals}) AS b(k)""")
    trav = _since(t)
    return {"cell_rows": n_rows, "cells_per_road_tile": per_tile, "road_tiles": n_road,
            "tile_traversal_rows": n_road * cfg.traversals, "tiles_voting_changed": (n_road + changed_every - 1)
            // changed_every, "cells": cells | {"rows_per_s": round(n_rows / max(cells["wall_s"], 1e-9)),
                                                "chunks": chunks},
            "tile_traversals": trav}


# ---------------------------------------------------------------- the real ingest path


def synthetic_evidence(rng: np.random.Generator, cfg: ScaleConfig, frames: int = 60) -> TraversalEvidence:
    """One log's evidence: `cells_per_log` cells in `tiles_per_log` consecutive road tiles."""
    side = _grid_side(cfg.tiles)
    tx0 = int(rng.integers(-side // 2, side // 2 - cfg.tiles_per_log))
    ty = int(rng.integers(-side // 2, side // 2))
    tids = tiles.tile_id(np.arange(tx0, tx0 + cfg.tiles_per_log), np.full(cfg.tiles_per_log, ty))  # (T,)
    per = cfg.cells_per_log // cfg.tiles_per_log
    cell = np.concatenate([np.sort(rng.choice(tiles.CELLS_IN_TILE, per, replace=False)) for _ in tids])
    tile_id = np.repeat(tids, per)
    n = len(cell)
    p = rng.dirichlet(np.ones(3), n).astype(np.float32)  # (N, 3) rel / err / empty means
    return TraversalEvidence(
        frames=frames, tile_id=tile_id.astype(np.int64), cell=cell.astype(np.int32), mean_rel=p[:, 0],
        mean_err=p[:, 1], mean_empty=p[:, 2], prior_occupied=rng.random(n) < 0.2,
        samples=np.ones(n, np.int32), tile_ids=tids.astype(np.int64),
        tile_cells_observed=np.full(len(tids), per, np.int32), tile_prior_occupied=np.full(len(tids), per // 5,
                                                                                            np.int32),
        tile_err_mass=np.full(len(tids), 3.0), tile_rel_mass=np.full(len(tids), 300.0))


def ingest_logs(store: MapStore, cfg: ScaleConfig, tag: str, seed: int) -> dict:
    rng = np.random.default_rng([cfg.seed, seed])
    evs = [synthetic_evidence(rng, cfg) for _ in range(cfg.ingest_logs)]
    rows = sum(e.cells for e in evs)
    t = _clock()
    for k, ev in enumerate(evs):
        ingest_traversal(store, REGION, f"{tag}-{k:04d}", ev, IngestMeta(T0 + timedelta(minutes=k)))
    d = _since(t)
    return {"logs": cfg.ingest_logs, "rows": rows, **d, "rows_per_s": round(rows / max(d["wall_s"], 1e-9)),
            "rows_per_cpu_s": round(rows / max(d["cpu_s"], 1e-9))}


# ---------------------------------------------------------------- queries


# The changed-tiles query as the views ran it before sql/migrations/003_changed_tile_state.sql (a scan of
# tile_state filtered on state, hash-joined to all of tile_wgs84), timed beside the new one for comparison.
OLD_CHANGED_TILES = """
WITH t AS (SELECT s.*, ((s.tile_id % 4294967296) + 4294967296) % 4294967296 AS low_word FROM tile_state s),
k AS (SELECT t.*, (t.tile_id - t.low_word) // 4294967296 AS tx, t.low_word - 2147483648 AS ty FROM t)
SELECT k.region, k.tile_id, k.tx, k.ty, k.state, k.posterior, k.support, k.last_seen,
       CAST(k.tx AS DOUBLE) * 50 AS xmin, CAST(k.ty AS DOUBLE) * 50 AS ymin,
       CAST(k.tx + 1 AS DOUBLE) * 50 AS xmax, CAST(k.ty + 1 AS DOUBLE) * 50 AS ymax,
       g.lon_min, g.lat_min, g.lon_max, g.lat_max
FROM k LEFT JOIN tile_wgs84 g ON g.region = k.region AND g.tile_id = k.tile_id
WHERE k.region = ? AND k.state = ? ORDER BY k.region, k.tile_id"""


def query_latency(db: Path, cfg: ScaleConfig, bbox: tuple[float, float, float, float]) -> dict:
    import sql as sql_files
    from changedet.cli.sqlshell import lock_down

    out = {}
    with MapStore.open(db, read_only=True) as store:
        lock_down(store.con)
        queries = {
            "tiles --state changed": (("SELECT region, tile_id, tx, ty, state, posterior, support, last_seen, "
                                       "xmin, ymin, xmax, ymax, lon_min, lat_min, lon_max, lat_max FROM "
                                       "tile_overview WHERE region = ? AND state = ? ORDER BY region, tile_id"),
                                      [REGION, "changed"]),
            "changed_tiles view": ("SELECT * FROM changed_tiles WHERE region = ?", [REGION]),
            "tiles_changed_since (bbox)": (sql_files.query("tiles_changed_since"), [36500, *bbox]),
            "before 003: tile_state JOIN tile_wgs84": (OLD_CHANGED_TILES, [REGION, "changed"]),
        }
        for name, (q, params) in queries.items():
            times, cpu, n = [], [], 0
            for _ in range(cfg.repeat):
                t, c = _clock()
                n = len(store.con.execute(q, params).fetchall())
                w1, c1 = _clock()
                times.append((w1 - t) * 1000)
                cpu.append((c1 - c) * 1000)  # this process's CPU (DuckDB's threads too): less the other jobs'
            times.sort()
            out[name] = {"rows": n, "median_ms": round(statistics.median(times), 2),
                         "p95_ms": round(times[int(0.95 * (len(times) - 1))], 2),
                         "cpu_median_ms": round(statistics.median(cpu), 2)}
        out["plan"] = "\n".join(r[1] for r in store.con.execute(
            "EXPLAIN SELECT * FROM tile_overview WHERE region = ? AND state = 'changed'", [REGION]).fetchall())
    return out


# ---------------------------------------------------------------- export


def street_grid(cfg: ScaleConfig, x0: float, y0: float):
    """MapElements of a street grid covering export_km2 from (x0, y0): per block and street, two curbs and a
    divider; a crosswalk on each arm of each junction."""
    from shapely.geometry import LineString, box

    from mapstore.elements import MapElement

    side_m = float(np.sqrt(cfg.export_km2) * 1000.0)
    n = int(side_m // cfg.street_spacing_m)
    s = cfg.street_spacing_m
    els = []
    for i in range(n + 1):
        for j in range(n):
            for axis in (0, 1):
                a, b = (x0 + i * s, y0 + j * s) if axis == 0 else (x0 + j * s, y0 + i * s)
                for off, cls, name in ((-5.25, 2, "cl"), (0.0, 0, "dv"), (5.25, 2, "cr")):
                    if axis == 0:
                        g = LineString([(a + off, b + 8), (a + off, b + s - 8)])
                    else:
                        g = LineString([(a + 8, b + off), (a + s - 8, b + off)])
                    els.append(MapElement(f"{name}-{axis}-{i}-{j}", cls, g, {"kind": name}))
            cx, cy = x0 + i * s, y0 + j * s
            els.append(MapElement(f"xw-{i}-{j}", 1, box(cx - 5, cy + 5.5, cx + 5, cy + 9.5), {}))
    return els, (x0, y0, x0 + side_m, y0 + side_m)


def export_stage(store: MapStore, cfg: ScaleConfig, out: Path) -> dict:
    from mapstore.geojson_io import export_geojson
    from mapstore.importers import ImportResult

    els, bbox = street_grid(cfg, 1000.0, 1000.0)
    t = _clock()
    store.import_result(ImportResult(store.get_region(REGION), els, source="synthetic street grid"))
    imp = _since(t)
    t = _clock()
    n = export_geojson(store, REGION, out, bbox=bbox)
    exp = _since(t)
    return {"area_km2": cfg.export_km2, "elements": len(els), "import": imp, "features": n,
            "bytes": out.stat().st_size, **exp}


# ---------------------------------------------------------------- night memory (child processes)


def _vm_hwm_mb() -> float:
    """Peak resident set of this process (Linux VmHWM; unlike ru_maxrss it starts afresh at exec)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return float(line.split()[1]) / 1024
    return float("nan")


def _night_child(db: str, cfg: ScaleConfig, n_logs: int, hold_all: bool, q) -> None:
    rss0 = _vm_hwm_mb()  # after the imports (torch, duckdb, ...)
    tracemalloc.start()
    rng = np.random.default_rng([cfg.seed, 7, n_logs])
    t = time.perf_counter()
    with MapStore.open(db) as store:
        if hold_all:
            evs = [synthetic_evidence(rng, cfg) for _ in range(n_logs)]
            for k, ev in enumerate(evs):
                ingest_traversal(store, REGION, f"night-{k:04d}", ev, IngestMeta(T0))
        else:
            for k in range(n_logs):
                ingest_traversal(store, REGION, f"night-{k:04d}", synthetic_evidence(rng, cfg), IngestMeta(T0))
    _, peak = tracemalloc.get_traced_memory()
    q.put({"logs": n_logs, "hold_all": hold_all, "wall_s": round(time.perf_counter() - t, 2),
           "python_peak_mb": round(peak / 1e6, 1),
           "rss_after_imports_mb": round(rss0, 1),
           "peak_rss_mb": round(_vm_hwm_mb(), 1)})


def night_memory(cfg: ScaleConfig, folder: Path) -> list[dict]:
    ctx = multiprocessing.get_context("spawn")  # a fresh interpreter: its max RSS is its own
    out = []
    for n, hold in ((10, False), (cfg.logs, False), (cfg.logs, True)):
        db = folder / f"night-{n}-{int(hold)}.db"
        with MapStore.open(db) as store:
            store.add_region(tmerc_region(REGION, 24.94, 60.17))
        q = ctx.Queue()
        p = ctx.Process(target=_night_child, args=(str(db), cfg, n, hold, q))
        p.start()
        out.append(q.get())
        p.join()
        db.unlink()
    return out


# ---------------------------------------------------------------- dask


def dask_stage(cfg: ScaleConfig, folder: Path) -> dict:
    try:
        import prefect_dask  # noqa: F401
    except ImportError as e:
        return {"skipped": f"prefect-dask is not installed ({e})"}
    from changedet.synth.procedural import procedural_world
    from changedet.synth.simulate import SimulateConfig, simulate
    from flows.nightly import run_nightly
    from mapstore.importers import ImportResult

    w = procedural_world()
    base = folder / "dask-base.db"
    with MapStore.open(base) as store:
        store.import_result(ImportResult(tmerc_region("proc", 24.94, 60.17), w.elements, w.lanes, source="proc"))
        simulate(store, "proc", folder / "dask-logs", SimulateConfig(n_changes=2, n_drives=cfg.dask_logs, seed=1))
    out = {"logs": cfg.dask_logs}
    for workers in (1, 2):
        db = folder / f"dask-{workers}.db"
        db.write_bytes(base.read_bytes())
        t = _clock()
        rep = run_nightly(db, folder / "dask-logs", runner="dask", workers=workers, frames="oracle",
                          out=folder / f"dask-run-{workers}")
        out[f"workers_{workers}"] = _since(t) | {"process_s": rep["timings_s"].get("process"),
                                                 "ingested": rep["logs"]["ingested"]}
    return out


# ---------------------------------------------------------------- main


def _stage(name: str, numbers: dict) -> None:
    """Progress on stderr as each stage ends (a long run can be followed, and stopped with its partial figures)."""
    print(f"[{datetime.now():%H:%M:%S}] {name}: {json.dumps(numbers, default=str)}", file=sys.stderr, flush=True)


def run(cfg: ScaleConfig, folder: Path) -> dict:
    res: dict = {"config": asdict(cfg), "cpus": os.cpu_count(),
                 "load_avg_at_start": [round(x, 1) for x in os.getloadavg()]}
    db = folder / "scale.db"
    with MapStore.open(folder / "empty.db") as store:
        store.add_region(tmerc_region(REGION, 24.94, 60.17))
        res["ingest_empty"] = ingest_logs(store, cfg, "empty", 1)
    _stage("ingest into an empty store", res["ingest_empty"])
    with MapStore.open(db) as store:
        if cfg.memory_limit is not None:
            store.con.execute(f"SET memory_limit = '{cfg.memory_limit}'")
            store.con.execute(f"SET temp_directory = '{folder / 'duckdb_tmp'}'")
        store.add_region(tmerc_region(REGION, 24.94, 60.17))
        res["bulk"] = bulk_load(store, cfg)
        _stage("bulk", res["bulk"]["cells"] | {"chunks": len(res["bulk"]["cells"]["chunks"])})
        res["ingest_full"] = ingest_logs(store, cfg, "full", 2)
        _stage("ingest into the full store", res["ingest_full"])
        res["table_rows"] = {t: store.con.execute(f"SELECT count(*) FROM {t}").fetchone()[0]
                             for t in ("cell_evidence", "tile_traversals")}
        t = _clock()
        decided = decide_tiles(store, REGION)
        res["decide"] = _since(t) | {"tiles": len(decided),
                                     "changed": sum(d.state == "changed" for d in decided)}
        _stage("decide", res["decide"])
        t = _clock()
        n = sync_changed_tiles(store, REGION)
        res["sync"] = _since(t) | {"changed_tile_rows": n}
        from changedet.patches.build import refresh_tile_wgs84

        t = _clock()
        with store.transaction():
            n = refresh_tile_wgs84(store, REGION)
        res["wgs84"] = _since(t) | {"tiles": n}
        res["export"] = export_stage(store, cfg, folder / "export.geojson")
        _stage("export", res["export"])
    res["db_bytes"] = db.stat().st_size
    side = _grid_side(cfg.tiles) * tiles.TILE_SIZE / 2
    res["query"] = query_latency(db, cfg, (-side, -side, 0.0, 0.0))
    _stage("query", {k: v for k, v in res["query"].items() if k != "plan"} | {"db_bytes": res["db_bytes"]})
    res["peak_rss_mb"] = round(_vm_hwm_mb(), 1)
    res["night_memory"] = night_memory(cfg, folder)
    _stage("night memory", {"runs": res["night_memory"]})
    res["dask"] = dask_stage(cfg, folder) if cfg.dask else {"skipped": "run with --dask"}
    scale = FLEET_ROWS / max(res["bulk"]["cell_rows"], 1)
    res["extrapolated_to_100M_rows"] = {
        "note": "linear scaling of the measured numbers, NOT measured",
        "db_gb": round(res["db_bytes"] * scale / 1e9, 1),
        "ingest_rows_per_s_measured_at_full_size": res["ingest_full"]["rows_per_s"],
        "hours_to_ingest_100M_rows_via_ingest_path": round(FLEET_ROWS / max(res["ingest_full"]["rows_per_s"], 1)
                                                           / 3600, 2),
    }
    return res


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    d = ScaleConfig()
    ap.add_argument("--rows", type=int, default=d.rows)
    ap.add_argument("--tiles", type=int, default=d.tiles)
    ap.add_argument("--logs", type=int, default=d.logs)
    ap.add_argument("--ingest-logs", type=int, default=d.ingest_logs)
    ap.add_argument("--repeat", type=int, default=d.repeat)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--road-share", type=float, default=d.road_share,
                    help="share of the tiles with evidence (1 = every tile of the region decided)")
    ap.add_argument("--memory-limit", default=d.memory_limit, help="DuckDB memory_limit of the big store, e.g. 8GB")
    ap.add_argument("--dask", action="store_true")
    ap.add_argument("--dask-logs", type=int, default=d.dask_logs)
    ap.add_argument("--dir", type=Path, default=None, help="work folder (default: a temporary one)")
    ap.add_argument("--json", type=Path, default=None, help="write the results here too")
    a = ap.parse_args(argv)
    if not 0.0 < a.road_share <= 1.0:
        ap.error(f"--road-share must be in (0, 1], got {a.road_share}")
    cfg = ScaleConfig(rows=a.rows, tiles=a.tiles, logs=a.logs, ingest_logs=a.ingest_logs, repeat=a.repeat,
                      seed=a.seed, dask=a.dask, dask_logs=a.dask_logs, road_share=a.road_share,
                      memory_limit=a.memory_limit)
    with tempfile.TemporaryDirectory(dir=a.dir) as tmp:
        res = run(cfg, Path(tmp))
    text = json.dumps(res, indent=2, default=str)
    print(text)
    if a.json is not None:
        a.json.write_text(text)


if __name__ == "__main__":
    sys.exit(main())
