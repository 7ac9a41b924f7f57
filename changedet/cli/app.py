"""The `changedet` command line: one command for everything a map engineer does.

Each sub-command is a thin wrapper over plain functions of the packages; errors are one line
on stderr with exit code 1 (failures) or 2 (usage). The command names and options are stable
(DESIGN.md, "Command line"); add options freely.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path
from typing import Optional

import typer

os.environ.setdefault("DO_NOT_TRACK", "1")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")

app = typer.Typer(help="HD-map change detection and prior-map updates.", no_args_is_help=True,
                  add_completion=False, pretty_exceptions_enable=False)


class CLIError(Exception):
    """A failure to report in one line with exit code 1."""


def fail(msg: str) -> None:
    raise CLIError(msg)


def echo_json(obj) -> None:
    typer.echo(json.dumps(obj, indent=2, sort_keys=False, default=str))


# ---- commands are registered below this line (keep each small; logic lives in the packages) ----


# ---- map store: init / import / export (issue 2) ----

IMPORT_FORMATS = ("av2", "lanelet2", "geojson", "osm", "opendrive")
NEW_REGION_FRAMES = ("utm", "tmerc")  # --crs choices for a GeoJSON import into a new region


def _floats4(text: Optional[str], opt: str) -> Optional[tuple[float, float, float, float]]:
    if text is None:
        return None
    try:
        vals = tuple(float(v) for v in text.split(","))
    except ValueError:
        vals = ()
    if len(vals) != 4:
        fail(f"{opt} needs four comma-separated numbers XMIN,YMIN,XMAX,YMAX, got {text!r}")
    return vals  # type: ignore[return-value]


def _read_source(fmt: str, path: str, region: str, store, crs: Optional[str]):
    """Run the importer for `fmt` (imported lazily, so one missing importer breaks only its format)."""
    if fmt == "av2":
        from mapstore.importers.av2 import read_av2

        return read_av2(path, region)
    if fmt == "lanelet2":
        from mapstore.importers.lanelet2 import read_lanelet2

        return read_lanelet2(path, region)
    if fmt == "osm":
        from mapstore.importers.osm import read_osm_sd

        return read_osm_sd(path, region)
    if fmt == "opendrive":
        from mapstore.importers.opendrive import read_opendrive

        return read_opendrive(path, region)
    from mapstore.crs import tmerc_region, utm_region_at
    from mapstore.geojson_io import geojson_centroid, read_geojson

    if any(r.name == region for r in store.regions()):
        reg = store.get_region(region)
    elif crs is None:
        fail(f"region {region!r} does not exist in {store.path}; GeoJSON carries no metric frame, so import into "
             f"an existing region or pass --crs utm|tmerc to create one at the data's centroid")
    else:
        lon, lat = geojson_centroid(path)
        reg = utm_region_at(region, lon, lat) if crs == "utm" else tmerc_region(region, lon, lat)
    return read_geojson(path, reg)


@app.command("init")
def init_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store file (created if missing)."),
             as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Create (or migrate) a store: the prior map, its versions and the change-detection tables."""
    from mapstore.store import MapStore, StoreError

    try:
        with MapStore.open(db) as store:
            info = {"db": str(db), "schema_version": store.schema_version(),
                    "regions": [r.name for r in store.regions()]}
    except StoreError as e:
        fail(str(e))
    if as_json:
        echo_json(info)
    else:
        typer.echo(f"store {db}: schema version {info['schema_version']}, {len(info['regions'])} region(s)")


@app.command("import")
def import_cmd(fmt: str = typer.Argument(..., metavar="FORMAT",
                                         help="Source format: av2, lanelet2, geojson, osm or opendrive."),
               path: str = typer.Argument(..., help="AV2 log folder or map JSON, Lanelet2 .osm, GeoJSON file, "
                                                    "an OSM extract (.pbf/.osm or osm:helsinki), "
                                                    "or an OpenDRIVE .xodr / .xodr.gz."),
               db: Path = typer.Option(..., "--db", help="DuckDB store file (created if missing)."),
               region: str = typer.Option(..., "--region", help="Region to import into."),
               crs: Optional[str] = typer.Option(None, "--crs", help="GeoJSON into a NEW region: its frame, "
                                                 "utm or tmerc, with the origin at the data's centroid."),
               as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Import a map into a region as a new map version (identical content: no new version).

    If the region already exists with another frame than the importer's, the data is reprojected into it."""
    import dataclasses

    from mapstore.crs import CRSError
    from mapstore.elements import CLASS_NAMES
    from mapstore.importers import ImportFormatError, reproject
    from mapstore.store import MapStore, StoreError

    if fmt not in IMPORT_FORMATS:
        fail(f"unknown import format {fmt!r}; expected one of {', '.join(IMPORT_FORMATS)}")
    if crs is not None and crs not in NEW_REGION_FRAMES:
        fail(f"--crs must be one of {', '.join(NEW_REGION_FRAMES)}, got {crs!r}")
    from rich.console import Console

    console = Console(stderr=True, quiet=as_json)
    try:
        with MapStore.open(db) as store:
            before = store.current_version(region)
            with console.status(f"reading {fmt} {path} ..."):
                result = _read_source(fmt, path, region, store, crs)
            existing = {r.name: r for r in store.regions()}.get(region)
            reprojected = existing is not None and existing != dataclasses.replace(result.region, name=region)
            if reprojected:
                result = reproject(result, existing)
            with console.status(f"writing {len(result.elements)} elements to {db} ..."):
                version = store.import_result(result, region=region)
            counts = {name: 0 for name in CLASS_NAMES}
            for el in result.elements:
                counts[CLASS_NAMES[el.cls]] += 1
            totals = store.class_counts(region)
    except ModuleNotFoundError as e:
        fail(f"the {fmt} importer is not available ({e})")
    except (ImportFormatError, StoreError, CRSError, FileNotFoundError) as e:
        fail(str(e))
    info = {"region": region, "format": fmt, "source": result.source, "version": version,
            "new_version": version != before, "reprojected": reprojected, "imported": counts,
            "lanes": len(result.lanes), "sd_roads": len(result.sd_roads), "store": totals}
    if as_json:
        echo_json(info)
        return
    what = ", ".join(f"{n} {c}" for c, n in counts.items())
    extra = "".join(f", {n} {k}" for k, n in (("lanes", len(result.lanes)), ("SD roads", len(result.sd_roads))) if n)
    state = f"version {version}" if version != before else f"unchanged at version {version} (identical content)"
    typer.echo(f"{region}: imported {what}{extra} from {result.source or path}; {state}")


@app.command("export")
def export_cmd(out: Path = typer.Argument(..., help="Output GeoJSON file."),
               db: Path = typer.Option(..., "--db", help="DuckDB store file."),
               region: str = typer.Option(..., "--region", help="Region to export."),
               version: Optional[int] = typer.Option(None, "--version", help="Map version (default: current)."),
               bbox: Optional[str] = typer.Option(None, "--bbox", help="XMIN,YMIN,XMAX,YMAX in region metres."),
               wgs84_bbox: Optional[str] = typer.Option(None, "--wgs84-bbox", help="LON_MIN,LAT_MIN,LON_MAX,LAT_MAX."),
               tiles: Optional[str] = typer.Option(None, "--tiles", help="Comma-separated tile ids."),
               wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
               as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Export a region's map (RFC 7946 GeoJSON, WGS84) at a version, optionally for a bbox or tiles."""
    from mapstore.geojson_io import export_geojson
    from mapstore.store import MapStore, StoreError

    box = _floats4(bbox, "--bbox")
    wbox = _floats4(wgs84_bbox, "--wgs84-bbox")
    try:
        tile_ids = None if tiles is None else [int(t) for t in tiles.split(",") if t.strip()]
    except ValueError:
        fail(f"--tiles needs comma-separated integer tile ids, got {tiles!r}")
    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            n = export_geojson(store, region, out, version=version, bbox=box, tiles=tile_ids, wgs84_bbox=wbox)
            v = store.current_version(region) if version is None else version
    except (StoreError, ValueError) as e:
        fail(str(e))
    if as_json:
        echo_json({"region": region, "version": v, "features": n, "out": str(out)})
    else:
        typer.echo(f"wrote {n} features of {region} version {v} to {out}")


@app.command("eval")
def eval_cmd(pred: Path = typer.Argument(..., help="Predictions JSON (vectors with a 'score')."),
             gt: Path = typer.Argument(..., help="Ground-truth JSON."),
             as_json: bool = typer.Option(False, "--json", help="Print {\"AP\": ..., \"mAP\": ...}.")) -> None:
    """Chamfer AP of predicted map vectors (MapTR nuScenes protocol: 0.5 / 1.0 / 1.5 m)."""
    from changedet.evaljson import EvalJSONError, align, read_samples
    from models.evaluator import EvalConfig, evaluate

    cfg = EvalConfig()
    try:
        preds, gts, _ = align(read_samples(pred, True, cfg), read_samples(gt, False, cfg))
    except EvalJSONError as e:
        fail(str(e))
    result = evaluate(preds, gts, cfg)
    if as_json:
        echo_json(result)
        return
    keys = [k for k in next(iter(result["AP"].values())) if k != "mean"]
    width = max(len(c) for c in result["AP"]) + 2
    typer.echo(f"{len(gts)} samples, {sum(map(len, gts))} ground-truth and {sum(map(len, preds))} predicted vectors")
    typer.echo("class".ljust(width) + "".join(f"AP@{k}".rjust(9) for k in keys) + "AP".rjust(9))
    for cls, row in result["AP"].items():
        typer.echo(cls.ljust(width) + "".join(f"{row[k]:9.4f}" for k in keys) + f"{row['mean']:9.4f}")
    typer.echo("mAP".ljust(width) + " " * 9 * len(keys) + f"{result['mAP']:9.4f}")


# ---- scenario engine: sample pictures (issue 3) ----


@app.command("scenario-pictures")
def scenario_pictures_cmd(
    out: Path = typer.Option(Path("docs/scenarios"), "--out", help="Folder for the PNGs (one per change type)."),
    types: Optional[str] = typer.Option(None, "--types", help="Comma-separated change types (default: all)."),
    av2: Optional[Path] = typer.Option(None, "--av2", help="Use this AV2 log folder's map as the world "
                                                          "(default: the procedural junction)."),
    seed: int = typer.Option(0, "--seed", help="Random seed."),
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
) -> None:
    """Render prior vs truth vs sensor frame, one picture per change type."""
    from changedet.synth import mix as M
    from changedet.synth.pictures import PictureConfig, save_scenario_pictures
    from changedet.synth.world import World

    chosen = tuple(t.strip() for t in types.split(",") if t.strip()) if types else M.CHANGE_TYPES
    unknown = sorted(set(chosen) - set(M.CHANGE_TYPES))
    if unknown:
        fail(f"unknown change types {', '.join(unknown)}; known: {', '.join(M.CHANGE_TYPES)}")
    world = None
    if av2 is not None:
        from mapstore.importers.av2 import read_av2

        world = World.from_import(read_av2(av2))
    paths = save_scenario_pictures(out, world, PictureConfig(change_types=chosen, seed=seed))
    if as_json:
        echo_json({"out": str(out), "pictures": [str(p) for p in paths]})
    else:
        for p in paths:
            typer.echo(str(p))
        skipped = len(chosen) - len(paths)
        typer.echo(f"wrote {len(paths)} picture(s) to {out}" + (f" ({skipped} type(s) had no place in this world)" if skipped else ""))


# ---- tiles, read-only SQL, patches (issue 6: patches / vetting / versions / views) ----


def _table_text(columns: list[str], rows: list[tuple], max_rows: int) -> str:
    """Rows as an aligned text table (floats with 4 significant decimals)."""
    def cell(v) -> str:
        if v is None:
            return ""
        if isinstance(v, float):
            return f"{v:.6g}"
        return str(v)

    shown = [[cell(v) for v in r] for r in rows[:max_rows]]
    widths = [max([len(c)] + [len(r[i]) for r in shown]) for i, c in enumerate(columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(columns, widths)), "  ".join("-" * w for w in widths)]
    lines += ["  ".join(v.ljust(w) for v, w in zip(r, widths)) for r in shown]
    lines.append(f"({len(rows)} row{'s' if len(rows) != 1 else ''}"
                 + (f", first {max_rows} shown)" if len(rows) > max_rows else ")"))
    return "\n".join(lines)


@app.command("tiles")
def tiles_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store file."),
              region: Optional[str] = typer.Option(None, "--region", help="Only this region."),
              state: Optional[str] = typer.Option(None, "--state", help="unchanged, suspect, changed or patched."),
              wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
              max_rows: int = typer.Option(200, "--max-rows", help="Rows shown in the table (all with --json)."),
              as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Tiles with a decision state: posterior, support, last seen, bounds (region metres and WGS84)."""
    from changedet.patches import wgs84_bounds
    from changedet.sqlshell import lock_down
    from mapstore.store import MapStore, StoreError

    states = ("unchanged", "suspect", "changed", "patched")
    if state is not None and state not in states:
        fail(f"--state must be one of {', '.join(states)}, got {state!r}")
    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            if region is not None:
                store.get_region(region)
            lock_down(store.con)
            where = [c for c, v in (("region = ?", region), ("state = ?", state)) if v is not None]
            cur = store.con.execute("SELECT region, tile_id, tx, ty, state, posterior, support, last_seen, xmin, ymin, "
                                    "xmax, ymax, lon_min, lat_min, lon_max, lat_max FROM tile_overview"
                                    + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY region, tile_id",
                                    [v for v in (region, state) if v is not None])
            cols = [d[0] for d in cur.description]
            recs = [dict(zip(cols, r)) for r in cur.fetchall()]
            regions = {r.name: r for r in store.regions()}
    except StoreError as e:
        fail(str(e))
    for name in {r["region"] for r in recs if r["lon_min"] is None}:  # not yet filled by a writer: compute here
        todo = [r for r in recs if r["region"] == name and r["lon_min"] is None]
        if name in regions:
            for r, b in zip(todo, wgs84_bounds(regions[name], [r["tile_id"] for r in todo])):
                r["lon_min"], r["lat_min"], r["lon_max"], r["lat_max"] = (float(v) for v in b)
    if as_json:
        echo_json(recs)
        return
    show = ["region", "tile_id", "tx", "ty", "state", "posterior", "support", "last_seen", "xmin", "ymin",
            "lon_min", "lat_min", "lon_max", "lat_max"]
    typer.echo(_table_text(show, [tuple(r[c] for c in show) for r in recs], max_rows))


@app.command("sql")
def sql_cmd(query: Optional[str] = typer.Argument(None, help="One SELECT statement (views: "
                                                            "tile_overview, changed_tiles, tile_evidence_summary, "
                                                            "pending_patches, element_history)."),
            db: Path = typer.Option(..., "--db", help="DuckDB store file (opened read-only)."),
            named: Optional[str] = typer.Option(None, "--named", help="Run a named query of sql/queries instead "
                                                "(e.g. tiles_changed_since, patches_awaiting_review)."),
            param: list[str] = typer.Option([], "--param", help="Value for the next ? / $n placeholder "
                                            "(repeatable; numbers are passed as numbers)."),
            wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
            max_rows: int = typer.Option(200, "--max-rows", help="Rows shown in the table (all with --json)."),
            as_json: bool = typer.Option(False, "--json", help="Rows as a JSON list of objects.")) -> None:
    """Run a read-only SELECT on the store (writes, ATTACH, COPY, INSTALL/LOAD and file access are refused)."""
    import sql as sql_files
    from changedet.sqlshell import QueryRefused, run_query
    from mapstore.store import StoreError

    if (query is None) == (named is None):
        fail("give either a SELECT query or --named NAME "
             f"(named queries: {', '.join(n for n in sql_files.query_names() if not n.startswith('evidence_'))})")
    if named is not None:
        try:
            query = sql_files.query(named)
        except (FileNotFoundError, ValueError) as e:
            fail(str(e))

    def num(v: str):
        for t in (int, float):
            try:
                return t(v)
            except ValueError:
                pass
        return v

    try:
        res = run_query(db, query, [num(p) for p in param], wait_s=wait_s)
    except (QueryRefused, StoreError) as e:
        fail(str(e))
    if as_json:
        echo_json(res.records())
    else:
        typer.echo(_table_text(res.columns, res.rows, max_rows))


patches_app = typer.Typer(help="Candidate map patches: list, show, approve, reject, apply, roll back.",
                          no_args_is_help=True)
app.add_typer(patches_app, name="patches")


def _patch_store(db: Path, read_only: bool, wait_s: Optional[float]):
    from mapstore.store import MapStore, StoreError

    try:
        return MapStore.open(db, read_only=read_only, wait_s=wait_s)
    except StoreError as e:
        fail(str(e))


def _patch_step(db: Path, patch_id: str, step: str, wait_s: float, as_json: bool, text: str = "") -> None:
    """approve / reject / apply / rollback one patch and report it."""
    from changedet import patch_lifecycle as L
    from mapstore.store import StoreError

    with _patch_store(db, False, wait_s) as store:
        try:
            if step == "approve":
                p, v = L.approve_patch(store, patch_id, text or "approved by hand"), None
            elif step == "reject":
                p, v = L.reject_patch(store, patch_id, text or "rejected by hand"), None
            elif step == "apply":
                v = L.apply_patch(store, patch_id)
                p = L.load_patch(store, patch_id)
            else:
                v = L.rollback_patch(store, patch_id)
                p = L.load_patch(store, patch_id)
        except StoreError as e:  # PatchError, PatchConflict, StoreError
            fail(str(e))
    info = L.patch_summary(p) | ({"version": v} if v is not None else {})
    if as_json:
        echo_json(info)
    else:
        typer.echo(f"patch {p.patch_id}: {p.status}" + (f" (region {p.region} version {v})" if v is not None else ""))


_DB = typer.Option(..., "--db", help="DuckDB store file.")
_WAIT = typer.Option(None, "--wait", help="Seconds to wait while another process holds the store "
                     "(default: reads wait 10 s; a change fails at once while a flow is writing).")
_JSON = typer.Option(False, "--json", help="Machine-readable output.")
_PID = typer.Argument(..., help="Patch id (see `changedet patches list`).")


@patches_app.command("list")
def patches_list_cmd(db: Path = _DB, region: Optional[str] = typer.Option(None, "--region", help="Only this region."),
                     status: Optional[str] = typer.Option(None, "--status", help="Only this status."),
                     wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """List patches with status, confidence and op counts."""
    from changedet import patch_lifecycle as L
    from mapstore.store import StoreError

    with _patch_store(db, True, wait_s) as store:
        try:
            ps = L.list_patches(store, region, status)
        except StoreError as e:
            fail(str(e))
    rows = [L.patch_summary(p) for p in ps]
    if as_json:
        echo_json(rows)
        return
    cols = ["patch_id", "region", "status", "confidence", "add", "retire", "replace", "tiles", "logs"]
    typer.echo(_table_text(cols, [(r["patch_id"], r["region"], r["status"], r["confidence"], r["ops"]["add"],
                                   r["ops"]["retire"], r["ops"]["replace"], len(r["tiles"]), r["logs"])
                                  for r in rows], 10_000))


@patches_app.command("show")
def patches_show_cmd(patch_id: str = _PID, db: Path = _DB, wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """One patch: its operations (old and new geometry), provenance and vetting reasons."""
    import shapely

    from changedet import patch_lifecycle as L
    from mapstore.store import StoreError

    with _patch_store(db, True, wait_s) as store:
        try:
            p = L.load_patch(store, patch_id)
        except StoreError as e:
            fail(str(e))
    ops = []
    for op in p.ops:
        d = {k: v for k, v in op.to_json().items() if k not in ("wkb", "old_wkb")}
        d["wkt"] = None if op.geom is None else shapely.to_wkt(op.geom, rounding_precision=2)
        d["old_wkt"] = None if op.old_geom is None else shapely.to_wkt(op.old_geom, rounding_precision=2)
        ops.append(d)
    info = L.patch_summary(p) | {"operations": ops, "provenance": p.provenance}
    if as_json:
        echo_json(info)
        return
    typer.echo(f"patch {p.patch_id} ({p.region}): {p.status}, confidence {p.confidence:.3f}, base version "
               f"{p.base_version}, {len(p.tiles)} tile(s), {len(p.provenance.get('logs', []))} log(s)")
    for d in ops:
        ev = d["evidence"]
        facts = ", ".join(f"{k} {v:.3g}" if isinstance(v, float) else f"{k} {v}" for k, v in ev.items() if k != "logs")
        typer.echo(f"  {d['op']:8s} {d['element_id']} ({d['class']}): {facts}")
        if d["old_wkt"]:
            typer.echo(f"           old {d['old_wkt'][:160]}")
        if d["wkt"]:
            typer.echo(f"           new {d['wkt'][:160]}")
    for r in p.reasons:
        typer.echo(f"  reason: {r}")


@patches_app.command("build")
def patches_build_cmd(db: Path = _DB, region: str = typer.Option(..., "--region", help="Region to patch."),
                      no_vet: bool = typer.Option(False, "--no-vet", help="Leave new patches as candidates."),
                      wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Build candidate patches from the region's changed tiles and vet them."""
    from changedet import patch_lifecycle as L
    from changedet.patches import build_patches
    from changedet.vet import vet_patch
    from mapstore.store import StoreError

    with _patch_store(db, False, wait_s) as store:
        try:
            ps = build_patches(store, region)
            if not no_vet:
                ps = [vet_patch(store, p) for p in ps]
        except StoreError as e:
            fail(str(e))
    rows = [L.patch_summary(p) for p in ps]
    if as_json:
        echo_json(rows)
    else:
        for r in rows:
            typer.echo(f"patch {r['patch_id']}: {r['status']}, ops {r['ops']}, confidence {r['confidence']}")
        typer.echo(f"{len(rows)} new patch(es) for {region}")


@patches_app.command("approve")
def patches_approve_cmd(patch_id: str = _PID, db: Path = _DB,
                        note: str = typer.Option("", "--note", help="Why (kept in the patch's reasons)."),
                        wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Approve a patch that is a candidate or needs review."""
    _patch_step(db, patch_id, "approve", wait_s, as_json, note)


@patches_app.command("reject")
def patches_reject_cmd(patch_id: str = _PID, db: Path = _DB,
                       reason: str = typer.Option("", "--reason", help="Why (kept in the patch's reasons)."),
                       wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Reject a pending patch."""
    _patch_step(db, patch_id, "reject", wait_s, as_json, reason)


@patches_app.command("apply")
def patches_apply_cmd(patch_id: str = _PID, db: Path = _DB, wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Apply an approved patch as a new map version (refused on a conflict with an earlier patch)."""
    _patch_step(db, patch_id, "apply", wait_s, as_json)


@patches_app.command("rollback")
def patches_rollback_cmd(patch_id: str = _PID, db: Path = _DB, wait_s: float = _WAIT, as_json: bool = _JSON) -> None:
    """Undo an applied patch with a new version that restores the map from before it exactly."""
    _patch_step(db, patch_id, "rollback", wait_s, as_json)


# ---- training and the model benchmark (issue 5) ----

TRAIN_MODELS = ("priormaskmap", "hrmapnet", "noprior", "pgmapnet")


@app.command("train")
def train_cmd(
    config: str = typer.Option("tiny", "--config", help="Model config: tiny | paper."),
    model: str = typer.Option("priormaskmap", "--model", help="priormaskmap | hrmapnet | noprior | pgmapnet, or an "
                              "ablation: priormaskmap-{novec,noscp,nocrm}, pgmapnet-{nosd,nomem,nossm} (combinable)."),
    out: Path = typer.Option(..., "--out", help="Checkpoint to write (weights + config; JSON, loss CSV/PNG beside)."),
    no_vector_prior: bool = typer.Option(False, "--no-vector-prior", help="PriorMaskMap ablation: no DPQG vector prior."),
    no_scp: bool = typer.Option(False, "--no-scp", help="PriorMaskMap ablation: no spatial confidence propagation."),
    no_crm: bool = typer.Option(False, "--no-crm", help="PriorMaskMap ablation: no confidence refinement module."),
    range_name: str = typer.Option("60x30", "--range", help="Perception range: 60x30 | 100x50 (PGMapNet only)."),
    steps: Optional[int] = typer.Option(None, "--steps", help="Step budget and schedule horizon."),
    minutes: Optional[float] = typer.Option(None, "--minutes", help="Wall-clock budget (horizon estimated)."),
    train_frames: int = typer.Option(6000, "--train-frames", help="Cached training frames (OSM + procedural worlds)."),
    no_validate: bool = typer.Option(False, "--no-validate", help="Skip the real-map validation at the end."),
    finish_only: bool = typer.Option(False, "--finish", help="Only validate an existing --out and write its JSON."),
    init: Optional[Path] = typer.Option(None, "--init", help="Fine-tune: start from this checkpoint of the same "
                                        "model (fresh optimizer and schedule over --steps)."),
    no_segments: bool = typer.Option(False, "--no-segments", help="Train on worlds not cut into HD-map pieces "
                                     "(the first stage of the shipped checkpoints' recipe, docs/results.md)."),
    stage: str = typer.Option("full", "--stage", help="full: the whole network; pace: the BEV encoder and PACE "
                              "alone at a larger batch (then fine-tune the whole network from it with --init)."),
    threads: int = typer.Option(1, "--threads", help="Torch threads (the 2 cores of a shared machine: 1)."),
    device: str = typer.Option("cpu", "--device", help="cpu, or cuda when a GPU is lent (bfloat16 mixed precision)."),
    recipe: str = typer.Option("paper", "--recipe", help="paper: Syn-D-Maps bias on every prior, strict Eq. 2 labels; "
                               "nightly: mostly correct priors with local changes, more towns, tolerant PACE labels."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Train a model on the geography-split train set (resumes an interrupted run of the same --out)."""
    from changedet.model_zoo import parse_model, with_ablations
    import dataclasses

    from changedet.training import RECIPES, STAGES, RunConfig, finish, run_training

    try:
        model = with_ablations(model, no_vector_prior, no_scp, no_crm)
        parse_model(model, config, range_name)  # unknown names, ranges, configs fail here, before any work
    except ValueError as e:
        fail(str(e))
    if steps is None and minutes is None and not finish_only:
        fail("give --steps N or --minutes M (or both)")
    if init is not None and not init.is_file():
        fail(f"{init}: no such checkpoint to start from (--init)")
    if stage not in STAGES:
        fail(f"--stage must be one of {', '.join(STAGES)}, got {stage!r}")
    if recipe not in RECIPES:
        fail(f"--recipe must be one of {', '.join(RECIPES)}, got {recipe!r}")
    try:
        run = RunConfig(train_frames=train_frames, threads=threads)
        rec = RECIPES[recipe]
        data_cfg = dataclasses.replace(rec.data, train_segments=None) if no_segments else rec.data
        labels = (rec.pace_tolerance_cells, rec.pace_ignore_cells, rec.pace_err_weight)
        meta = finish(out, run) if finish_only else run_training(config, model, out, steps, minutes, run,
                                                                 data_cfg=data_cfg, do_validate=not no_validate,
                                                                 range_name=range_name, init=init, stage=stage,
                                                                 pace_labels=labels, device=device)
    except ValueError as e:
        fail(str(e))
    if as_json:
        echo_json(meta)
    else:
        v = meta.get("validation", {})
        typer.echo(f"{out}: {meta['steps']} steps in {meta['training_time_s']:.0f} s; "
                   f"validation mAP {v.get('mAP', 'n/a')} ({v.get('frames', 0)} real-map frames, mixed bias)")


bench_app = typer.Typer(help="Benchmarks: model quality on a map, change detection.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


@bench_app.command("model")
def bench_model_cmd(
    map_path: str = typer.Option(..., "--map", help="AV2 log folder / map JSON, Lanelet2 .osm, GeoJSON, osm:helsinki|osm:kotka."),
    model: Optional[str] = typer.Option(None, "--model", help="priormaskmap | hrmapnet | noprior | pgmapnet | an ablation "
                                        "(e.g. pgmapnet-nosd) | copy-prior. Default: what --checkpoint holds, else priormaskmap."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Default: the shipped models/weights/<model>_tiny.pt "
                                              "(the checkpoint records which model it holds)."),
    frames: int = typer.Option(50, "--frames"),
    bias: str = typer.Option("mixed", "--bias", help="mixed|addition|reduction|widening|narrowing|rotation|none|clean."),
    seed: int = typer.Option(0, "--seed"),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Per-class AP and mAP of a model on fresh seeded frames of a map with biased priors."""
    import torch

    from changedet.benchmark import bench_model

    torch.set_num_threads(1)
    try:
        res = bench_model(map_path, model, checkpoint, frames, bias, seed)
    except (ValueError, FileNotFoundError) as e:
        fail(str(e))
    if as_json:
        echo_json(res)
    else:
        for name, v in res["AP"].items():
            aps = "  ".join(f"AP@{k} {a:.3f}" for k, a in v.items() if k != "mean")
            typer.echo(f"{name:13s} {aps}  mean {v['mean']:.3f}")
        typer.echo(f"mAP {res['mAP']:.4f}  ({res['frames']} frames, bias {bias}, model {res['model']})")


@bench_app.command("changes")
def bench_changes_cmd(
    map_paths: list[str] = typer.Option(..., "--map", help="Map to import (repeat --map to import several into "
                                        "one region): AV2 log folder / map JSON, Lanelet2 .osm, GeoJSON, "
                                        "osm:helsinki|osm:kotka, procedural[:k]."),
    changes: int = typer.Option(..., "--changes", help="World changes to apply (TbV mix)."),
    traversals: int = typer.Option(3, "--traversals", help="Nights; each drives every change site once."),
    seed: int = typer.Option(0, "--seed"),
    frames: str = typer.Option("oracle", "--frames", help="Frame source: oracle or model."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Model checkpoint (default: the shipped one)."),
    vectors: str = typer.Option("priormaskmap", "--vectors", help="With --frames model, the network whose vectors "
                                "build patches: priormaskmap or pgmapnet[:PATH] (PACE stays PriorMaskMap's)."),
    random_drives: int = typer.Option(2, "--random-drives", help="Random routes per night (false-alarm control)."),
    mix: Optional[str] = typer.Option(None, "--mix", help="Change types and weights, TYPE=WEIGHT,... (e.g. lane_addition=1,delete_crosswalk=2); default: the TbV mix."),
    keep: Optional[Path] = typer.Option(None, "--keep", help="Keep the store, logs and truth in this folder."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """End to end in a temporary store: import, world changes, drives, nightly runs, apply; metrics vs the truth."""
    import torch

    from changedet.bench_changes import ChangeBenchConfig, run_change_benchmark
    from changedet.infer import FrameSourceError
    from changedet.synth.mix import parse_mix

    torch.set_num_threads(1)
    if random_drives < 0:
        fail(f"--random-drives must be >= 0, got {random_drives}")
    try:
        bench_cfg = ChangeBenchConfig(random_drives_per_night=random_drives,
                                      mix=parse_mix(mix) if mix is not None else None)
        res = run_change_benchmark(map_paths if len(map_paths) > 1 else map_paths[0], changes, traversals, seed,
                                   frames, bench_cfg,
                                   checkpoint=checkpoint, workdir=keep, vectors=vectors)
    except (ValueError, FileNotFoundError, FrameSourceError) as e:
        fail(str(e))
    if as_json:
        echo_json(res)
        return
    t, fu, q = res["tiles"], res["false_updates"], res["change_area_quality"]
    g = res["patch_geometry_error"]
    typer.echo(f"tiles: precision {t['precision']:.3f} recall {t['recall']:.3f} F1 {t['f1']:.3f} "
               f"(tp {t['tp']}, fp {t['fp']}, fn {t['fn']}); events {res['events']['detected']}/{res['events']['events']}")
    typer.echo(f"false updates {fu['share']:.2%} of {fu['unchanged_tiles']} unchanged tiles; patches "
               f"{res['patches']['by_status']}")
    if q.get("windows"):
        typer.echo(f"changed-area mAP copy-prior {q['copy_prior_mAP_present']:.3f} -> updated "
                   f"{q['updated_mAP_present']:.3f} ({q['gain_points_present']:+.1f} points, {q['windows']} windows)")
    if g["n"]:
        typer.echo(f"patch geometry error ({res['vectors']} vectors): median {g['median_m']:.3f} m, "
                   f"p90 {g['p90_m']:.3f} m ({g['n']} ops)")
    for name, r in res["targets"].items():
        verdict = "n/a" if r["met"] is None else ("met" if r["met"] else "NOT met")
        typer.echo(f"  target {name}: {r['value']} {r['target']} -> {verdict}")


@bench_app.command("pictures")
def bench_pictures_cmd(
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="PriorMaskMap checkpoint "
                                              "(default: the shipped models/weights/priormaskmap_tiny.pt)."),
    out: Path = typer.Option(Path("docs/validation"), "--out", help="Folder for the PNGs and index.json."),
    frames: int = typer.Option(4, "--frames", help="Pictures to draw, spread over the real validation maps."),
    bias: str = typer.Option("mixed", "--bias", help="Prior bias set (as bench model --bias)."),
    seed: int = typer.Option(1000, "--seed", help="Val split seed (1000 = the frames training validated on)."),
    val_frames: int = typer.Option(160, "--val-frames", help="Val split size to choose the frames from."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Validation-frame pictures: sensor, biased prior, PACE erroneous map, prediction vs truth."""
    import torch

    from changedet.benchmark import DEFAULT_CHECKPOINT
    from changedet.val_pictures import ValPictureConfig, save_val_pictures

    torch.set_num_threads(1)
    ckpt = checkpoint or DEFAULT_CHECKPOINT
    try:
        index = save_val_pictures(ckpt, out, ValPictureConfig(frames=frames, val_frames=val_frames, val_seed=seed,
                                                              bias=bias))
    except (ValueError, FileNotFoundError) as e:
        fail(str(e))
    if as_json:
        echo_json({"out": str(out), "pictures": index})
    else:
        for p in index:
            typer.echo(f"{out / p['png']}: {p['world']} frame {p['frame']}, {p['predictions_drawn']} predictions drawn")


# ---- review pictures (issue 7) ----


@app.command("review")
def review_cmd(patch_ids: Optional[list[str]] = typer.Argument(None, metavar="[PATCH_ID]...",
                                                                help="Patches to draw (default: all)."),
               db: Path = typer.Option(..., "--db", help="DuckDB store file (opened read-only)."),
               out: Path = typer.Option(..., "--out", help="Folder for the pictures and index.html."),
               region: Optional[str] = typer.Option(None, "--region", help="Only patches of this region."),
               wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
               as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Draw one review picture per patch (prior | erroneous evidence | drives | patched map) and an HTML index."""
    from changedet.review import ReviewError, picture_name, render_review, select_patches
    from mapstore.store import MapStore, StoreError

    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            ids = [p.patch_id for p in select_patches(store, region, patch_ids)]
            index = render_review(store, region, ids, out)
    except (StoreError, ReviewError) as e:
        fail(str(e))
    info = {"index": str(index), "patches": ids, "pictures": [str(out / picture_name(i)) for i in ids]}
    if as_json:
        echo_json(info)
    else:
        typer.echo(f"review of {len(ids)} patch(es): {index}")


# ---- simulate, the nightly flow, its schedule, the demo (issues 3 and 7) ----


def _quiet_prefect(verbose: bool) -> None:
    """Prefect's own INFO logs (every task run's state) only with --verbose; set before flows are imported."""
    if not verbose:
        os.environ.setdefault("PREFECT_LOGGING_LEVEL", "WARNING")


@app.command("simulate")
def simulate_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store with the region's prior (read only)."),
                 region: str = typer.Option(..., "--region", help="Region whose stored prior is the old map."),
                 changes: int = typer.Option(..., "--changes", help="World changes to apply (TbV mix)."),
                 drives: int = typer.Option(..., "--drives", help="Drive logs over all nights together."),
                 out: Path = typer.Option(..., "--out", help="Logs folder; ground truth goes beside it (<out>.gt)."),
                 seed: int = typer.Option(0, "--seed", help="Seed of the whole scenario."),
                 mix: Optional[str] = typer.Option(None, "--mix", help="Change types and weights, TYPE=WEIGHT,... (e.g. lane_addition=1,delete_crosswalk=2); default: the TbV mix."),
                 nights: int = typer.Option(1, "--nights", help="Fleet days (one nightly run each)."),
                 night: Optional[list[int]] = typer.Option(None, "--night", help="Write only this night (repeatable); "
                                                           "the scenario is the same, so nights can be written later."),
                 duration: float = typer.Option(30.0, "--duration", help="Seconds per drive (2 frames a second)."),
                 wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
                 as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Apply N real-world changes to the stored map (the true world), write drive logs in it, and the truth beside them."""
    from rich.progress import Progress

    from changedet.synth.changes import ChangeNotApplicable
    from changedet.synth.drives import DriveConfig
    from changedet.synth.mix import parse_mix
    from changedet.synth.simulate import SimulateConfig, simulate
    from mapstore.store import MapStore, StoreError

    if duration <= 0:
        fail(f"--duration must be > 0 seconds, got {duration}")
    try:
        cfg = SimulateConfig(n_changes=changes, n_drives=drives, nights=nights, seed=seed,
                             mix=parse_mix(mix) if mix is not None else None, drive=DriveConfig(duration_s=duration))
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store, \
                Progress(disable=as_json, transient=True) as bar:
            n_logs = drives if not night else None
            task = bar.add_task("simulating drives", total=n_logs)
            res = simulate(store, region, out, cfg, nights=night, progress=lambda _: bar.advance(task))
    except (StoreError, ChangeNotApplicable, ValueError) as e:
        fail(str(e))
    info = res.summary()
    if as_json:
        echo_json(info)
        return
    kinds = ", ".join(c["change_type"] for c in info["changes"]) or "none"
    typer.echo(f"{region}: {len(info['changes'])} changes ({kinds}); wrote {info['logs']} logs "
               f"({info['frames']} frames) to {out}; ground truth in {info['ground_truth']}")


logs_app = typer.Typer(help="Drive logs: bring real sensor logs into the pipeline's log format.", no_args_is_help=True)
app.add_typer(logs_app, name="logs")
LOG_IMPORT_FORMATS = ("av2",)


@logs_app.command("import")
def logs_import_cmd(fmt: str = typer.Argument(..., metavar="FORMAT", help="Sensor log format: av2 (Argoverse 2, TbV)."),
                    log_dir: Path = typer.Argument(..., help="AV2 log folder: city_SE3_egovehicle.feather, "
                                                            "sensors/lidar/*.feather (map/ and calibration/ if present)."),
                    db: Path = typer.Option(..., "--db", help="Store whose region the frames are for (read only)."),
                    region: str = typer.Option(..., "--region", help="Region of the store (its frame and map extent)."),
                    out: Path = typer.Option(..., "--out", help="Logs folder to write <log id>/ into (changedet run --logs)."),
                    rate_hz: float = typer.Option(2.0, "--rate-hz", help="Frame rate: sweeps closer in time than "
                                                  "1/rate to the last kept one are skipped (pipeline: 2 Hz)."),
                    city: Optional[str] = typer.Option(None, "--city", help="AV2 city of the poses when the log has "
                                                       "no map archive (PIT, ATX, DTW, MIA, PAO, WDC)."),
                    wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
                    as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Convert a real sensor log (poses + lidar sweeps) into a drive log the nightly flow ingests."""
    from rich.progress import Progress

    from changedet.av2_logs import AV2LogConfig, AV2LogError, convert_av2_log, region_extent
    from mapstore.store import MapStore, StoreError

    if fmt not in LOG_IMPORT_FORMATS:
        fail(f"unknown log format {fmt!r}; expected one of {', '.join(LOG_IMPORT_FORMATS)}")
    if rate_hz <= 0:
        fail(f"--rate-hz must be > 0, got {rate_hz}")
    if not db.is_file():
        fail(f"no store at {db} (create it with `changedet init --db {db}` and import the region's map)")
    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            reg = store.get_region(region)
            extent = region_extent(store, region)
        with Progress(disable=as_json, transient=True) as bar:
            task = bar.add_task(f"reading sweeps of {log_dir.name}", total=None)
            res = convert_av2_log(log_dir, reg, extent, out, AV2LogConfig(rate_hz=rate_hz), city,
                                  progress=lambda k, n: bar.update(task, completed=k, total=n))
    except (StoreError, AV2LogError, ValueError) as e:
        fail(str(e))
    info = res.summary()
    if as_json:
        echo_json(info)
        return
    typer.echo(f"{info['log_id']}: {info['frames']} frames from {info['sweeps']} lidar sweeps "
               f"({info['skipped_by_rate']} skipped at {rate_hz:g} Hz), city {info['city']} -> region {region}; "
               f"ground raster {'yes' if info['ground_raster'] else 'no (fitted plane)'}; wrote {info['path']}")


@app.command("run")
def run_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store (the flow is its single writer)."),
            logs: Path = typer.Option(..., "--logs", help="Folder of drive logs; new ones are processed."),
            runner: str = typer.Option("thread", "--runner", help="Task runner: thread, dask or ray."),
            workers: Optional[int] = typer.Option(None, "--workers", help="Parallel workers (threads / processes)."),
            address: Optional[str] = typer.Option(None, "--address", help="Existing Dask scheduler / Ray cluster."),
            auto_apply: bool = typer.Option(False, "--auto-apply", help="Apply approved patches as map versions."),
            model: Optional[str] = typer.Option(None, "--model", help="PriorMaskMap checkpoint (default: the shipped "
                                                "models/weights/priormaskmap_tiny.pt), or pgmapnet[:PATH]: PGMapNet "
                                                "(default models/weights/pgmapnet_tiny.pt) gives the vectors that "
                                                "build patches, PACE decisions still from PriorMaskMap."),
            frames: str = typer.Option("model", "--frames", help="Frame source: model or oracle (simulated logs)."),
            out: Optional[Path] = typer.Option(None, "--out", help="Report and GeoJSON folder (default data/runs/<time>)."),
            seed: int = typer.Option(0, "--seed", help="Seed of the oracle's noise."),
            wait_s: Optional[float] = typer.Option(None, "--wait", help="Seconds to wait while another process "
                                                   "holds the store (default: fail at once naming the writer)."),
            verbose: bool = typer.Option(False, "--verbose", help="Show Prefect's own logs."),
            as_json: bool = typer.Option(False, "--json", help="Print the run report as JSON.")) -> None:
    """Run the nightly flow once by hand: process new logs, decide, patch, vet (and apply), report."""
    _quiet_prefect(verbose)
    from changedet.infer import FRAME_SOURCES, FrameSourceError
    from flows.nightly import run_nightly
    from flows.runners import RunnerError
    from mapstore.store import StoreError

    if frames not in FRAME_SOURCES:
        fail(f"--frames must be one of {', '.join(FRAME_SOURCES)}, got {frames!r}")
    if not db.is_file():
        fail(f"no store at {db} (create it with `changedet init --db {db}` and import a map)")
    try:
        report = run_nightly(db, logs, runner=runner, workers=workers, address=address, auto_apply=auto_apply,
                             frames=frames, model=model, out=out, seed=seed, wait_s=wait_s)
    except (FrameSourceError, RunnerError, StoreError, ValueError) as e:
        fail(str(e))
    if as_json:
        echo_json(report)
    else:
        _print_run(report)
    if report["logs"]["failed"]:
        fail(f"{report['logs']['failed']} log(s) failed (they are retried on the next run); see "
             f"{report['run']['report_files'][1]}")


def _print_run(report: dict) -> None:
    lg = report["logs"]
    typer.echo(f"logs: {lg['new']} new of {lg['found']} - ingested {lg['ingested']}, skipped {lg['skipped']}, "
               f"quarantined {lg['quarantined']}, failed {lg['failed']} ({lg['frames']} frames, "
               f"{lg['real_frames']} from real sensor data)")
    for o in report["log_outcomes"]:
        if o["status"] in ("quarantined", "failed"):
            typer.echo(f"  {o['status']} {o['log_id']}: {o['reason']}")
    for name, reg in report["regions"].items():
        states = ", ".join(f"{k} {v}" for k, v in sorted(reg["tile_states"].items())) or "none"
        typer.echo(f"{name}: map version {reg['version_before']} -> {reg['version_after']}; tiles: {states}")
        for t in reg["changed_tiles"]:
            typer.echo(f"  changed tile {t['tile_id']}: posterior {t['posterior']}, support {t['support']}")
        for p in reg["patches"]:
            ops = p["ops"]
            typer.echo(f"  patch {p['patch_id']} {p['status']}: +{ops['add']} -{ops['retire']} ~{ops['replace']}, "
                       f"support {p['support']}; " + "; ".join(p["reasons"])[:200])
        for e in reg["exports"]:
            typer.echo(f"  GeoJSON ({e['kind']} tiles, {e['features']} features): {e['path']}")
    typer.echo(f"report: {report['run']['report_files'][1]} ({report['timings_s']['total']:.1f} s)")


@app.command("serve")
def serve_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store."),
              logs: Path = typer.Option(..., "--logs", help="Folder of drive logs."),
              cron: str = typer.Option(..., "--cron", help='Cron schedule, e.g. "0 2 * * *" (02:00 every night).'),
              timezone: Optional[str] = typer.Option(None, "--timezone", help="IANA time zone of the schedule, "
                                                     "e.g. Europe/Berlin (default UTC)."),
              runner: str = typer.Option("thread", "--runner", help="Task runner: thread, dask or ray."),
              workers: Optional[int] = typer.Option(None, "--workers"),
              address: Optional[str] = typer.Option(None, "--address", help="Existing Dask scheduler / Ray cluster."),
              auto_apply: bool = typer.Option(False, "--auto-apply"),
              frames: str = typer.Option("model", "--frames", help="model or oracle."),
              model: Optional[Path] = typer.Option(None, "--model", help="Checkpoint (default: the shipped one)."),
              out: Optional[Path] = typer.Option(None, "--out", help="Report folder of every run (default data/runs/<time>)."),
              name: str = typer.Option("nightly", "--name", help="Deployment name (nightly/<name>)."),
              verbose: bool = typer.Option(False, "--verbose", help="Show Prefect's own logs.")) -> None:
    """Register the nightly deployment with its cron schedule on a standing Prefect server and serve it."""
    import warnings

    _quiet_prefect(verbose)
    from changedet.infer import FRAME_SOURCES
    from flows.runners import RunnerError, make_task_runner
    from flows.serve import NO_SERVER_WARNING, NoServerWarning, api_url, build_deployment, serve

    if frames not in FRAME_SOURCES:
        fail(f"--frames must be one of {', '.join(FRAME_SOURCES)}, got {frames!r}")
    try:
        make_task_runner(runner, workers, address)
        build_deployment(db, logs, cron, timezone, runner, workers, address, auto_apply, frames, model, out, name)
    except (RunnerError, ValueError) as e:
        fail(str(e))
    url = api_url()
    if url is None:
        typer.echo(f"warning: {NO_SERVER_WARNING}", err=True)
    else:
        typer.echo(f"serving deployment nightly/{name} on {url}: cron {cron!r} ({timezone or 'UTC'}); Ctrl-C stops",
                   err=True)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NoServerWarning)
        serve(db, logs, cron, timezone, runner, workers, address, auto_apply, frames, model, out, name)


@app.command("demo")
def demo_cmd(out: Optional[Path] = typer.Option(None, "--out", help="Demo folder (default data/demo; replaced)."),
             frames: Optional[str] = typer.Option(None, "--frames", help="model or oracle (default: model when "
                                                  "the shipped checkpoint exists)."),
             model: Optional[Path] = typer.Option(None, "--model", help="Checkpoint (default: the shipped one)."),
             verbose: bool = typer.Option(False, "--verbose", help="Show Prefect's own logs."),
             as_json: bool = typer.Option(False, "--json", help="Print the demo's results as JSON at the end.")) -> None:
    """The built-in demo: Helsinki from OpenStreetMap, real-world changes, several nights of drives, the nightly flow."""
    _quiet_prefect(verbose)
    from changedet.demo import run_demo
    from changedet.infer import FRAME_SOURCES, FrameSourceError
    from flows.nightly import run_nightly

    if frames is not None and frames not in FRAME_SOURCES:
        fail(f"--frames must be one of {', '.join(FRAME_SOURCES)}, got {frames!r}")
    try:
        res = run_demo(run_nightly, out=out, frames=frames, to_stderr=as_json, model=model)
    except FrameSourceError as e:
        fail(str(e))
    if as_json:
        echo_json(res.to_dict())


# ---- store maintenance: content checksum (issue 9: reliability) ----

store_app = typer.Typer(help="Store maintenance: content checksum.", no_args_is_help=True)
app.add_typer(store_app, name="store")


@store_app.command("checksum")
def store_checksum_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store file (opened read-only)."),
                       wait_s: Optional[float] = typer.Option(None, "--wait", help="Seconds to wait while a flow "
                                                              "holds the store (default 10)."),
                       as_json: bool = typer.Option(False, "--json", help="Digest and per-table rows/digests.")
                       ) -> None:
    """Content checksum over every table (order-independent; ingested_at/created_at/updated_at/applied_at left out)."""
    from mapstore.checksum import store_checksum
    from mapstore.store import MapStore, StoreError

    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            cs = store_checksum(store.con)
    except StoreError as e:
        fail(str(e))
    if as_json:
        echo_json({"db": str(db), **cs.to_dict()})
    else:
        typer.echo(cs.digest)


def main() -> None:
    try:
        app(standalone_mode=False)
    except CLIError as e:
        typer.echo(f"error: {e}", err=True)
        sys.exit(1)
    except typer.Exit as e:
        sys.exit(e.exit_code)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(1)
    except Exception as e:  # click usage errors and known failures
        try:  # typer >= 0.20 vendors its own click; older typer uses the click package
            from typer import _click as click
        except ImportError:
            import click

        if isinstance(e, click.exceptions.UsageError):
            e.show()
            sys.exit(2)
        if isinstance(e, click.exceptions.ClickException):
            e.show()
            sys.exit(e.exit_code)
        if isinstance(e, (ValueError, OSError, RuntimeError)) and not os.environ.get("CHANGEDET_DEBUG"):
            typer.echo(f"error: {type(e).__name__}: {e}", err=True)
            sys.exit(1)
        raise


if __name__ == "__main__":
    main()
