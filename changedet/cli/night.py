"""`changedet simulate / logs / run / serve / demo`: drive logs and the nightly flow."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from changedet.cli.app import _quiet_prefect, app, echo_json, fail, usage

# ---- simulate, the nightly flow, its schedule, the demo (issues 3 and 7) ----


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
                 start: Optional[str] = typer.Option(None, "--start", metavar="YYYY-MM-DD",
                                                     help="UTC day of night 1's drives (night k drives on the day "
                                                     "k-1 after); default: --nights days before today, so the last "
                                                     "night is yesterday. Give it to write --night K on a later "
                                                     "day with the same timestamps."),
                 wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
                 as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Apply N real-world changes to the stored map (the true world), write drive logs in it, and the truth beside them.

    The drives are dated in the recent past (the last night yesterday, UTC) unless --start says otherwise."""
    from rich.progress import Progress

    from changedet.synth.changes import ChangeNotApplicable
    from changedet.synth.drives import DriveConfig
    from changedet.synth.mix import parse_mix
    from changedet.synth.simulate import SimulateConfig, simulate
    from mapstore.store import MapStore, StoreError

    if duration <= 0:
        usage(f"--duration must be > 0 seconds, got {duration}")
    start_ns = _start_ns(start, nights)
    try:
        cfg = SimulateConfig(n_changes=changes, n_drives=drives, nights=nights, seed=seed,
                             mix=parse_mix(mix) if mix is not None else None,
                             drive=DriveConfig(duration_s=duration, start_time_ns=start_ns))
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


def _start_ns(start: Optional[str], nights: int) -> int:
    """Day 0 of the simulated fleet in ns: the --start day (UTC midnight), else `nights` days before today."""
    from datetime import UTC, datetime

    from changedet.synth.drives import NS_PER_S
    from changedet.synth.simulate import recent_start_ns

    if start is None:
        return recent_start_ns(max(nights, 1))
    try:
        day = datetime.strptime(start, "%Y-%m-%d").replace(tzinfo=UTC)
    except ValueError:
        usage(f"--start must be a day YYYY-MM-DD, got {start!r}")
    return int(day.timestamp()) * NS_PER_S


logs_app = typer.Typer(help="Drive logs: bring real sensor logs into the pipeline's log format; list the "
                       "registry and release quarantined logs.", no_args_is_help=True)
app.add_typer(logs_app, name="logs")
LOG_IMPORT_FORMATS = ("av2",)
LOG_STATES = ("ingested", "quarantined")  # logs.status (sql/migrations/001_initial.sql)


@logs_app.command("list")
def logs_list_cmd(db: Path = typer.Option(..., "--db", help="DuckDB store (opened read-only)."),
                  status: Optional[str] = typer.Option(None, "--status", help="Only logs in this state: "
                                                       "ingested or quarantined."),
                  wait_s: float = typer.Option(10.0, "--wait", help="Seconds to wait while a flow holds the store."),
                  as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Every registered drive log with its state (ingested or quarantined) and the quarantine reason."""
    from changedet.evidence.registry import list_logs
    from mapstore.store import MapStore, StoreError

    if status is not None and status not in LOG_STATES:
        usage(f"--status must be one of {', '.join(LOG_STATES)}, got {status!r}")
    try:
        with MapStore.open(db, read_only=True, wait_s=wait_s) as store:
            recs = list_logs(store, status)
    except StoreError as e:
        fail(str(e))
    if as_json:
        echo_json([r.to_dict() for r in recs])
        return
    for r in recs:
        typer.echo(f"{r.log_id}  {r.region or '-'}  {r.status}" + (f"  {r.reason}" if r.reason else ""))
    n_q = sum(r.status == "quarantined" for r in recs)
    typer.echo(f"({len(recs)} log(s), {n_q} quarantined" + (f"; `changedet logs retry --db {db} LOG_ID` or --all "
                                                            "releases them for the next run)" if n_q else ")"))


@logs_app.command("retry")
def logs_retry_cmd(log_ids: Optional[list[str]] = typer.Argument(None, metavar="[LOG_ID]...",
                                                                  help="Quarantined logs to release."),
                   db: Path = typer.Option(..., "--db", help="DuckDB store (writable)."),
                   all_: bool = typer.Option(False, "--all", help="Release every quarantined log."),
                   wait_s: Optional[float] = typer.Option(None, "--wait", help="Seconds to wait while another "
                                                          "process holds the store."),
                   as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """Release quarantined logs: the next `changedet run` processes them again (ingested logs stay as they are)."""
    from changedet.evidence.registry import RegistryError, retry_logs
    from mapstore.store import MapStore, StoreError

    if bool(log_ids) == all_:
        raise typer.BadParameter("give LOG_ID(s) or --all (not both)", param_hint="LOG_ID / --all")
    if not db.is_file():
        fail(f"no store at {db}")
    try:
        with MapStore.open(db, wait_s=wait_s) as store:
            released = retry_logs(store, None if all_ else list(log_ids or []))
    except (StoreError, RegistryError) as e:
        fail(str(e))
    if as_json:
        echo_json({"db": str(db), "released": released})
        return
    typer.echo(f"released {len(released)} quarantined log(s)" + (f": {', '.join(released)}" if released else "")
               + ("; the next `changedet run` processes them again" if released else ""))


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

    from changedet.frames.av2_logs import AV2LogConfig, AV2LogError, convert_av2_log, region_extent
    from mapstore.store import MapStore, StoreError

    if fmt not in LOG_IMPORT_FORMATS:
        fail(f"unknown log format {fmt!r}; expected one of {', '.join(LOG_IMPORT_FORMATS)}")
    if rate_hz <= 0:
        usage(f"--rate-hz must be > 0, got {rate_hz}")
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
                                                "(default models/weights/pgmapnet_tiny.pt), or dense[:PATH]: the dense "
                                                "network (default models/weights/dense_tiny.pt) gives the vectors that "
                                                "build patches, PACE decisions still from PriorMaskMap."),
            frames: str = typer.Option("model", "--frames", help="Frame source: model or oracle (simulated logs)."),
            backend: str = typer.Option("torch", "--backend", help="Network inference path (model frames): torch "
                                        "(the reference), onnx or onnx-int8 (ONNX Runtime, CPU; the export is "
                                        "built at first use and cached)."),
            out: Optional[Path] = typer.Option(None, "--out", help="Report and GeoJSON folder (default "
                                                "runs/<time> in $CHANGEDET_HOME, else $XDG_CACHE_HOME/changedet or "
                                                "~/.cache/changedet)."),
            seed: int = typer.Option(0, "--seed", help="Seed of the oracle's noise."),
            wait_s: Optional[float] = typer.Option(None, "--wait", help="Seconds to wait while another process "
                                                   "holds the store (default: fail at once naming the writer)."),
            verbose: bool = typer.Option(False, "--verbose", help="Show Prefect's own logs."),
            as_json: bool = typer.Option(False, "--json", help="Print the run report as JSON.")) -> None:
    """Run the nightly flow once by hand: process new logs, decide, patch, vet (and apply), report.

    Before Prefect starts, the store is read in full (read-only; a damaged one fails in one line) and its lock is
    checked (held by another writer: fail at once naming it, or wait --wait). Exit 1 when a log failed or when
    every new log was quarantined."""
    _quiet_prefect(verbose)
    if not db.is_file():
        fail(f"no store at {db} (create it with `changedet init --db {db}` and import a map)")
    _check_before_flow(db, wait_s)
    from changedet.frames.network import FRAME_SOURCES, INFER_BACKENDS, FrameSourceError
    from flows.nightly import run_nightly
    from flows.runners import RunnerError
    from mapstore.store import StoreError

    if frames not in FRAME_SOURCES:
        usage(f"--frames must be one of {', '.join(FRAME_SOURCES)}, got {frames!r}")
    if backend not in INFER_BACKENDS:
        usage(f"--backend must be one of {', '.join(INFER_BACKENDS)}, got {backend!r}")
    if backend != "torch" and frames != "model":
        usage(f"--backend {backend} needs --frames model (the oracle runs no network)")
    from changedet.frames.descriptions import SpecError, parse_spec

    try:
        parse_spec(model)  # "dense:" / "pgmapnet:" with no path
    except SpecError as e:
        usage(str(e))
    try:
        report = run_nightly(db, logs, runner=runner, workers=workers, address=address, auto_apply=auto_apply,
                             frames=frames, model=model, out=out, seed=seed, wait_s=wait_s, backend=backend)
    except (FrameSourceError, RunnerError, StoreError, ValueError) as e:
        fail(str(e))
    if as_json:
        echo_json(report)
    else:
        _print_run(report)
    if report["logs"]["failed"]:
        fail(f"{report['logs']['failed']} log(s) failed (they are retried on the next run); see "
             f"{report['run']['report_files'][1]}")
    lg = report["logs"]
    if lg["new"] and lg["quarantined"] == lg["new"]:
        fail(f"every new log ({lg['new']}) was quarantined, nothing ingested; `changedet logs list --db {db}` says "
             f"why (fix the files: a changed log is retried on the next run)")


def _check_before_flow(db: Path, wait_s: Optional[float]) -> None:
    """What can fail a run at once, checked before Prefect's start-up (tens of seconds) and before anything writes:
    the store's integrity (`mapstore.integrity.check_store`, read-only) and its lock (another writer: fail at once
    naming it; with `wait_s`, wait for it first)."""
    from mapstore.integrity import StoreCheckError, check_store

    try:
        rep = check_store(db, wait_s=wait_s or 0.0)
    except StoreCheckError as e:  # another writer holds the lock (named in the message)
        fail(str(e))
    if not rep.ok:
        more = f" (and {len(rep.problems) - 1} more)" if len(rep.problems) > 1 else ""
        fail(f"store {db} is damaged, the run writes nothing: {rep.problems[0]}{more}; `changedet store check "
             f"--db {db}` lists what is wrong")


def _print_run(report: dict) -> None:
    lg = report["logs"]
    typer.echo(f"logs: {lg['new']} new of {lg['found']} - ingested {lg['ingested']}, skipped {lg['skipped']}, "
               f"quarantined {lg['quarantined']}, failed {lg['failed']} ({lg['frames']} frames, "
               f"{lg['real_frames']} from real sensor data)"
               + (f"; {lg['retried']} quarantined log(s) retried (files changed)" if lg.get("retried") else ""))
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
                       f"support {p['support']}; " + "; ".join(p["reasons"]))  # whole reasons, never cut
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
              out: Optional[Path] = typer.Option(None, "--out", help="Report folder of every run (default "
                                              "runs/<time> in $CHANGEDET_HOME or the user cache directory)."),
              name: str = typer.Option("nightly", "--name", help="Deployment name (nightly/<name>)."),
              verbose: bool = typer.Option(False, "--verbose", help="Show Prefect's own logs.")) -> None:
    """Register the nightly deployment with its cron schedule on a standing Prefect server and serve it."""
    import warnings

    _quiet_prefect(verbose)
    from changedet.frames.network import FRAME_SOURCES
    from flows.runners import RunnerError, make_task_runner
    from flows.serve import NO_SERVER_WARNING, NoServerWarning, api_url, build_deployment, serve

    if frames not in FRAME_SOURCES:
        usage(f"--frames must be one of {', '.join(FRAME_SOURCES)}, got {frames!r}")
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
def demo_cmd(out: Optional[Path] = typer.Option(None, "--out", help="Demo folder (default demo/ in "
                                                          "$CHANGEDET_HOME or the user cache directory; replaced)."),
             frames: Optional[str] = typer.Option(None, "--frames", help="model or oracle (default: model when "
                                                  "the shipped checkpoint exists)."),
             model: Optional[Path] = typer.Option(None, "--model", help="Checkpoint (default: the shipped one)."),
             verbose: bool = typer.Option(False, "--verbose", help="Show Prefect's own logs."),
             bootstrap: bool = typer.Option(False, "--bootstrap", help="The other demo: Helsinki with no HD map, only "
                                            "its OSM road layer; three nights of drives map it (PGMapNet)."),
             vectors: Optional[str] = typer.Option(None, "--vectors", help="With --bootstrap, the network whose "
                                                   "vectors map the region: pgmapnet[:PATH] (default) or dense[:PATH]."),
             as_json: bool = typer.Option(False, "--json", help="Print the demo's results as JSON at the end.")) -> None:
    """The built-in demo: Helsinki from OpenStreetMap, real-world changes, several nights of drives, the nightly flow."""
    _quiet_prefect(verbose)
    from changedet.bench.demo import run_demo
    from changedet.frames.network import FRAME_SOURCES, FrameSourceError
    from flows.nightly import run_nightly

    if vectors is not None and not bootstrap:
        usage("--vectors picks the network that maps the region of --bootstrap: use it with --bootstrap")
    if bootstrap:
        from rich.console import Console

        from changedet.bench.demo import run_bootstrap_demo
        from changedet.frames.descriptions import SpecError
        from changedet.frames.sources import bootstrap_model

        if frames == "oracle":
            usage("--bootstrap maps the region from PGMapNet's vectors: it needs --frames model")
        if model is not None and vectors is not None:
            usage("--model PATH is --vectors pgmapnet:PATH: give one of them")
        spec = None if model is None else f"pgmapnet:{model}"
        if vectors is not None:
            try:
                spec = bootstrap_model(vectors)
            except SpecError as e:
                usage(str(e))
        try:
            res = run_bootstrap_demo(run_nightly, out=out, model=spec, console=Console(stderr=as_json))
        except FrameSourceError as e:
            fail(str(e))
        if as_json:
            echo_json(res)
        return
    if frames is not None and frames not in FRAME_SOURCES:
        usage(f"--frames must be one of {', '.join(FRAME_SOURCES)}, got {frames!r}")
    try:
        res = run_demo(run_nightly, out=out, frames=frames, to_stderr=as_json, model=model)
    except FrameSourceError as e:
        fail(str(e))
    if as_json:
        echo_json(res.to_dict())
