"""`changedet init / import / export / changelog / tiles / sql / store`: the map store and its tiles."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Optional

import typer

from changedet.cli.app import _floats4, _table_text, app, echo_json, fail, usage, warn

# ---- map store: init / import / export (issue 2) ----

IMPORT_FORMATS = ("av2", "lanelet2", "geojson", "osm", "opendrive")
NEW_REGION_FRAMES = ("utm", "tmerc")  # --crs choices for a GeoJSON import into a new region
EXPORT_FORMATS = ("geojson", "lanelet2")



def _osm_hd_world(path: str, region: str, extent_m: Optional[float]):
    """The drivable HD world generated from an OSM extract's roads (changedet.synth.osm_world, as `changedet demo`
    builds it): lanes, dividers, crossings and boundaries, with the SD roads, as one ImportResult."""
    from changedet.synth.osm_world import OSMWorldConfig, build_osm_world
    from mapstore.importers import ImportResult

    reg, world = build_osm_world(path, region, OSMWorldConfig(extent_m=extent_m))
    name = path.removeprefix("osm:") if path.startswith("osm:") else Path(path).name
    where = "" if extent_m is None else f"@{extent_m:g}m"
    return ImportResult(reg, world.elements, world.lanes, world.sd_roads, source=f"osm-world:{name}{where}")


def _read_source(fmt: str, path: str, region: str, store, crs: Optional[str], lenient: bool = False,
                 hd_world: bool = False, extent_m: Optional[float] = None):
    """The importer's result for `path` in format `fmt` (mapstore.sources, the reader every command uses); a GeoJSON
    file goes into the stored region, or with --crs into a new frame at its centroid; an OSM extract with
    `hd_world` becomes the HD world generated from its roads."""
    from mapstore.sources import read_source

    if hd_world:
        return _osm_hd_world(path, region, extent_m)
    if fmt != "geojson":
        return read_source(path, region, fmt, lenient=lenient)
    from mapstore.crs import tmerc_region, utm_region_at
    from mapstore.geojson_io import geojson_centroid

    if any(r.name == region for r in store.regions()):
        reg = store.get_region(region)
    elif crs is None:
        fail(f"region {region!r} does not exist in {store.path}; GeoJSON carries no metric frame, so import into "
             f"an existing region or pass --crs utm|tmerc to create one at the data's centroid")
    else:
        lon, lat = geojson_centroid(path)
        reg = utm_region_at(region, lon, lat) if crs == "utm" else tmerc_region(region, lon, lat)
    return read_source(path, region, fmt, geojson_region=reg)


@app.command("init")
def init_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store file (created if missing)."),
             as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Create (or migrate) a store: the prior map, its versions and the change-detection tables.

    An existing file is first read in full, read-only (`changedet store check`): a damaged one is refused and
    left untouched."""
    from mapstore.store import MapStore, StoreError

    _refuse_damaged(db)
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


def _refuse_damaged(db: Path) -> None:
    """Fail (one line) when an existing store file cannot be read in full; nothing is written to it."""
    from mapstore.integrity import StoreCheckError, check_store

    if not db.is_file() or db.stat().st_size == 0:
        return  # a new store
    try:
        rep = check_store(db)
    except StoreCheckError as e:
        fail(str(e))
    if not rep.ok:
        more = f" (and {len(rep.problems) - 1} more)" if len(rep.problems) > 1 else ""
        fail(f"store {db} is damaged, left untouched: {rep.problems[0]}{more}; `changedet store check --db {db}` "
             f"lists what is wrong")


@app.command("import")
def import_cmd(fmt: str = typer.Argument(..., metavar="FORMAT",
                                         help="Source format: av2, lanelet2, geojson, osm or opendrive."),
               path: str = typer.Argument(..., help="AV2 log folder or map JSON (av2), Lanelet2 .osm (lanelet2), "
                                                    "OpenDRIVE .xodr / .xodr.gz (opendrive), an OSM extract .osm / "
                                                    ".osm.gz / .pbf or osm:helsinki / osm:kotka (osm), or a "
                                                    "GeoJSON file (geojson)."),
               db: Path = typer.Option(..., "--db", help="DuckDB store file (created if missing)."),
               region: str = typer.Option(..., "--region", help="Region to import into."),
               crs: Optional[str] = typer.Option(None, "--crs", help="GeoJSON into a NEW region: its frame, "
                                                 "utm or tmerc, with the origin at the data's centroid."),
               hd_world: bool = typer.Option(False, "--hd-world", help="OSM: generate a drivable HD map from the "
                                             "extract's roads (lanes from the `lanes` tag, dividers, crossings, "
                                             "boundaries, as `changedet demo` does) instead of the road layer "
                                             "alone, so `changedet simulate` has lanes to drive on."),
               extent_m: Optional[float] = typer.Option(None, "--extent", help="With --hd-world: keep a square of "
                                                        "this many metres around the extract's centre (default: "
                                                        "the whole extract)."),
               lenient: bool = typer.Option(False, "--lenient", help="OpenDRIVE: import a network whose links "
                                            "point at roads, junctions or lanes it lacks, dropping those links "
                                            "(a warning counts them); without it such a file is refused."),
               as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Import a map into a region: a new delivery of its source becomes the region's base (a new version).

    Identical content is a no-op ("unchanged: ..."); content that repeats the region under other ids (the same file
    under another name, an overlapping AV2 archive) adds nothing. Applied patches are rebased onto the delivery: a
    patch whose elements it left alone is applied again, one whose elements it changed becomes a conflict
    (`changedet patches conflicts`, `changedet patches resolve PATCH_ID --keep ours|theirs`). Tiles whose map the
    delivery moved are decided again. If the region already exists with another frame than the importer's, the
    data is reprojected into it. An OSM extract gives the road layer (SD roads) only: a region with nothing else
    has no HD map yet, and `changedet run` maps it from the drives with PGMapNet (README, "A region with no HD map
    yet")."""
    import dataclasses

    from changedet.patches.rebase import import_delivery
    from mapstore.crs import CRSError
    from mapstore.importers import ImportFormatError, reproject
    from mapstore.store import MapStore, StoreError

    if fmt not in IMPORT_FORMATS:
        usage(f"unknown import format {fmt!r}; expected one of {', '.join(IMPORT_FORMATS)}")
    if crs is not None and crs not in NEW_REGION_FRAMES:
        usage(f"--crs must be one of {', '.join(NEW_REGION_FRAMES)}, got {crs!r}")
    if lenient and fmt != "opendrive":
        usage(f"--lenient applies to opendrive imports only, got format {fmt}")
    if hd_world and fmt != "osm":
        usage(f"--hd-world applies to osm imports only, got format {fmt}")
    if extent_m is not None and not hd_world:
        usage("--extent needs --hd-world")
    if extent_m is not None and not (math.isfinite(extent_m) and extent_m > 0):
        usage(f"--extent must be a positive number of metres, got {extent_m:g}")
    from rich.console import Console

    console = Console(stderr=True, quiet=as_json)
    try:
        with MapStore.open(db) as store:
            with console.status(f"reading {fmt} {path} ..."):
                result = _read_source(fmt, path, region, store, crs, lenient, hd_world, extent_m)
            existing = {r.name: r for r in store.regions()}.get(region)
            reprojected = existing is not None and existing != dataclasses.replace(result.region, name=region)
            if reprojected:
                result = reproject(result, existing)
            with console.status(f"writing {region} to {db} ..."):
                rep = import_delivery(store, result, region=region)
            totals = store.class_counts(region)
    except ModuleNotFoundError as e:
        fail(f"the {fmt} importer is not available ({e})")
    except (ImportFormatError, StoreError, CRSError, FileNotFoundError, ValueError) as e:
        fail(str(e))
    for w in result.warnings:
        warn(w)
    info = rep.to_json() | {"format": fmt, "reprojected": reprojected, "store": totals,
                            "warnings": list(result.warnings)}
    if as_json:
        echo_json(info)
        return
    typer.echo(_import_summary(rep, result.source or path))


def _import_summary(rep, source: str) -> str:
    """The one-line report of an import (changedet.patches.rebase.DeliveryReport)."""
    skipped = f"; skipped {rep.copies} elements already in the region under other ids" if rep.copies else ""
    if rep.renamed_from:
        source = f"{source} (the ids of {rep.renamed_from}: the same source under another file name)"
    if rep.is_noop:
        under = f", {rep.copies} of them under other ids" if rep.copies else ""
        return (f"unchanged: {rep.region} is unchanged at version {rep.version} (identical content: {source}, "
                f"{rep.unchanged + rep.copies} elements{under})")
    counts = [(c, rep.added.get(c, 0) + rep.changed.get(c, 0)) for c in rep.added]
    what = ", ".join(f"{n} {c}" for c, n in counts + [("lanes", rep.lanes), ("SD roads", rep.sd_roads)] if n)
    n_changed = sum(rep.changed.values())
    line = (f"{rep.region}: imported {what} from {source}"
            + (f" ({n_changed} changed)" if n_changed else "") + f"{skipped}; version {rep.base_version}")
    if rep.rebased:
        line += f"; rebased {len(rep.rebased)} patch(es) ({', '.join(f'{p} -> version {v}' for p, v in rep.rebased.items())})"
    if rep.conflicts:
        line += (f"; {len(rep.conflicts)} conflict(s) ({', '.join(rep.conflicts)}): see `changedet patches conflicts`")
    if rep.overwritten:
        line += f"; replaced {len(rep.overwritten)} local edit(s) that no patch made"
    if rep.reset_tiles:
        line += f"; {len(rep.reset_tiles)} tile(s) to decide again"
    return line


@app.command("export")
def export_cmd(out: Path = typer.Argument(..., help="Output file: GeoJSON, or .osm with --format lanelet2."),
               db: Path = typer.Option(..., "--db", help="DuckDB store file."),
               region: str = typer.Option(..., "--region", help="Region to export."),
               version: Optional[int] = typer.Option(None, "--version", help="Map version (default: current)."),
               fmt: str = typer.Option("geojson", "--format", help="geojson or lanelet2 (OSM XML through the "
                                       "lanelet2 package; the whole region)."),
               bbox: Optional[str] = typer.Option(None, "--bbox", help="XMIN,YMIN,XMAX,YMAX in region metres."),
               wgs84_bbox: Optional[str] = typer.Option(None, "--wgs84-bbox", help="LON_MIN,LAT_MIN,LON_MAX,LAT_MAX."),
               tiles: Optional[str] = typer.Option(None, "--tiles", help="Comma-separated tile ids."),
               wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
               as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Export a region's map (RFC 7946 GeoJSON, WGS84) at a version, optionally for a bbox or tiles; or, with
    --format lanelet2, the whole region as a Lanelet2 map (lanelets from its lanes, mapstore.lanelet2_export).

    The output folder must exist; an export that writes no feature warns on stderr."""
    from changedet.cli.app import check_bbox, check_out_folder, check_wgs84_bbox, warn
    from mapstore.extent import region_wgs84_extent, swapped_wgs84_bbox
    from mapstore.geojson_io import export_geojson
    from mapstore.store import MapStore, StoreError

    if fmt not in EXPORT_FORMATS:
        usage(f"--format must be one of {', '.join(EXPORT_FORMATS)}, got {fmt!r}")
    if fmt == "lanelet2":
        given = [f for f, v in (("--bbox", bbox), ("--wgs84-bbox", wgs84_bbox), ("--tiles", tiles)) if v is not None]
        if given:
            usage(f"{given[0]} is not supported with --format lanelet2 (a Lanelet2 map is written whole)")
        return _export_lanelet2(out, db, region, version, wait_s, as_json)
    box = check_bbox(_floats4(bbox, "--bbox"), "--bbox")
    wbox = check_wgs84_bbox(_floats4(wgs84_bbox, "--wgs84-bbox"), "--wgs84-bbox")
    try:
        tile_ids = None if tiles is None else [int(t) for t in tiles.split(",") if t.strip()]
    except ValueError:
        usage(f"--tiles needs comma-separated integer tile ids, got {tiles!r}")
    check_out_folder(out)
    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            current = store.current_version(store.get_region(region).name)
            if version is not None and not 1 <= version <= current:
                fail(f"region {region} of {db} has no map version {version} (versions 1..{current})")
            if wbox is not None and swapped_wgs84_bbox(wbox, region_wgs84_extent(store, region)):
                fail(f"--wgs84-bbox {wgs84_bbox} misses region {region}, which it covers read as LAT,LON: give "
                     f"LON_MIN,LAT_MIN,LON_MAX,LAT_MAX")
            n = export_geojson(store, region, out, version=version, bbox=box, tiles=tile_ids, wgs84_bbox=wbox)
            v = current if version is None else version
    except (StoreError, ValueError) as e:
        fail(str(e))
    if n == 0:
        warn(f"wrote 0 features of {region} version {v} to {out}: nothing of the map lies in the area asked for")
    if as_json:
        echo_json({"region": region, "version": v, "features": n, "out": str(out)})
    else:
        typer.echo(f"wrote {n} features of {region} version {v} to {out}")




def _export_lanelet2(out: Path, db: Path, region: str, version: Optional[int], wait_s: float, as_json: bool) -> None:
    """`export --format lanelet2`: the region at a version through mapstore.lanelet2_export."""
    import dataclasses

    from changedet.cli.app import check_out_folder
    from mapstore.store import MapStore, StoreError

    if out.suffix.lower() != ".osm":
        usage(f"a Lanelet2 export is an OSM XML file: name it *.osm, got {out}")
    check_out_folder(out)
    try:
        from mapstore.lanelet2_export import Lanelet2ExportError, export_lanelet2
    except ModuleNotFoundError as e:
        fail(f"--format lanelet2 needs the lanelet2 package ({e}): pip install lanelet2")
    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            current = store.current_version(store.get_region(region).name)
            if version is not None and not 1 <= version <= current:
                fail(f"region {region} of {db} has no map version {version} (versions 1..{current})")
            rep = export_lanelet2(store, region, out, version=version)
    except (StoreError, Lanelet2ExportError) as e:
        fail(f"{out}: {e}")
    if as_json:
        echo_json({k: v for k, v in dataclasses.asdict(rep).items() if k != "lanelet_of"})
    else:
        typer.echo(f"wrote {rep.lanelets} lanelets and {rep.crosswalks} crosswalks of {region} version {rep.version} "
                   f"to {out} ({rep.kept_ids} ids kept, {rep.new_ids} new; projector {rep.projector})")


@app.command("changelog")
def changelog_cmd(out: Path = typer.Argument(..., help="Output file: .geojson (RFC 7946) or .parquet (GeoParquet)."),
                  db: Path = typer.Option(..., "--db", help="DuckDB store file."),
                  region: str = typer.Option(..., "--region", help="Region."),
                  v_from: int = typer.Option(..., "--from", help="The version the changelog starts from."),
                  v_to: Optional[int] = typer.Option(None, "--to", help="The version it ends at (default: current)."),
                  wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
                  as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Added, retired and modified elements between two map versions, with stable ids and, where a patch made the
    change, the patch and its evidence (traversals, confidence); the view element_changes shows the same."""
    from changedet.cli.app import check_out_folder, warn
    from mapstore.changelog import GEOJSON_SUFFIXES, PARQUET_SUFFIXES, ChangelogError, write_changelog
    from mapstore.store import MapStore, StoreError

    if out.suffix.lower() not in GEOJSON_SUFFIXES + PARQUET_SUFFIXES:
        usage(f"a changelog is GeoJSON ({', '.join(GEOJSON_SUFFIXES)}) or GeoParquet ({', '.join(PARQUET_SUFFIXES)}): "
              f"got {out}")
    check_out_folder(out)
    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            to = store.current_version(store.get_region(region).name) if v_to is None else v_to
            rep = write_changelog(store, region, v_from, to, out)
    except (ChangelogError, StoreError) as e:
        fail(str(e))
    n = sum(rep["counts"].values())
    if n == 0:
        warn(f"wrote 0 changes of {region} from version {v_from} to {to} to {out}: the map is the same at both")
    if as_json:
        echo_json(rep)
    else:
        c = rep["counts"]
        typer.echo(f"wrote {n} changes of {region} from version {v_from} to {to} to {out}: {c['added']} added, "
                   f"{c['retired']} retired, {c['modified']} modified")


# ---- tiles, read-only SQL, patches (issue 6: patches / vetting / versions / views) ----


@app.command("tiles")
def tiles_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store file."),
              region: Optional[str] = typer.Option(None, "--region", help="Only this region."),
              state: Optional[str] = typer.Option(None, "--state", help="unchanged, suspect, changed or patched."),
              wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
              max_rows: int = typer.Option(200, "--max-rows", help="Rows shown in the table (all with --json)."),
              as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Tiles with a decision state: posterior, support, last seen, bounds (region metres and WGS84)."""
    from changedet.cli.sqlshell import lock_down
    from mapstore.store import MapStore, StoreError
    from mapstore.tiles import wgs84_bounds

    states = ("unchanged", "suspect", "changed", "patched")
    if state is not None and state not in states:
        usage(f"--state must be one of {', '.join(states)}, got {state!r}")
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
                                                            "pending_patches, element_history, element_changes, "
                                                            "element_evidence, cell_classes)."),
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
    from changedet.cli.sqlshell import QueryRefused, run_query
    from mapstore.store import StoreError

    if (query is None) == (named is None):
        usage("give either a SELECT query or --named NAME "
             f"(named queries: {', '.join(n for n in sql_files.query_names() if not n.startswith('evidence_'))})")
    if named is not None:
        known = [n for n in sql_files.query_names() if not n.startswith("evidence_")]
        if named not in sql_files.query_names():
            usage(f"unknown named query {named!r}; named queries: {', '.join(known)}")
        try:
            query = sql_files.query(named)
        except (FileNotFoundError, ValueError) as e:
            fail(str(e))
        _check_named_params(named, query, len(param))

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





NAMED_PARAMS_LINE = "-- Parameters:"  # how a named query's file names its $1..$n (sql/queries/*.sql)


def _check_named_params(name: str, query: str, given: int) -> None:
    """A usage error when a named query with positional placeholders ($1..$n) gets another number of --param."""
    import re

    wanted = max((int(n) for n in re.findall(r"\$(\d+)", query)), default=0)
    if wanted == 0 or wanted == given:
        return
    names = next((ln.removeprefix(NAMED_PARAMS_LINE).strip().rstrip(".") for ln in query.splitlines()
                  if ln.startswith(NAMED_PARAMS_LINE)), "")
    usage(f"named query {name} takes {wanted} --param value(s)" + (f" ({names})" if names else "")
          + f", got {given}")


# ---- store maintenance: content checksum (issue 9: reliability) ----

store_app = typer.Typer(help="Store maintenance: content checksum, integrity check.", no_args_is_help=True)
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


@store_app.command("check")
def store_check_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store file (opened read-only)."),
                    wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
                    as_json: bool = typer.Option(False, "--json", help="What was checked and found, as JSON.")) -> None:
    """Verify a store read-only: it opens, its schema version and tables, every row readable, element WKB and
    bboxes, references to regions and map versions. Exit 1 when something is wrong."""
    from mapstore.integrity import StoreCheckError, check_store

    try:
        rep = check_store(db, wait_s=wait_s)
    except StoreCheckError as e:
        fail(str(e))
    if as_json:
        echo_json(rep.to_dict())
    else:
        for p in rep.problems:
            typer.echo(f"problem: {p}")
        for n in rep.notes:
            typer.echo(f"note: {n}")
        if rep.ok:
            typer.echo(f"store {db}: ok - schema version {rep.schema_version}, {len(rep.tables)} tables, "
                       f"{sum(rep.tables.values())} rows read, {rep.elements_checked} element geometries checked")
    if not rep.ok:
        more = f" (and {len(rep.problems) - 1} more)" if len(rep.problems) > 1 else ""
        fail(f"store {db}: {rep.problems[0]}{more}")
