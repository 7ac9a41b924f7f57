"""The nightly Prefect flow: new drive logs in, vetted map patches and a run report out.

    nightly(db, logs, ...)
      discover    new log folders (not in the registry)                  changedet.night.discover_logs
      process     one task per log, in parallel on the chosen runner,    changedet.night.run_log
                  retried on transient errors; a log bad for good comes   (-> changedet.evidence.process.process_log)
                  back as a quarantine verdict and blocks nobody
      merge       the flow is the single writer: each log's evidence     changedet.night.stream_merge
                  with its registry row in one transaction, log-id order,
                  streamed: a log is merged (and dropped) as soon as it
                  and every earlier log have finished, and logs start at
                  most `window` ahead of that front (bounded memory)
      update      decisions, patches, vetting, auto-apply                 changedet.night.update_region
      export      updated / changed tiles as GeoJSON                      changedet.night.export_tiles
      report      Prefect markdown + table artifacts, report.json/.md    changedet.night.build_report

The per-log tasks run in a sub-flow whose task runner is chosen at run time (`runner`, `workers`,
`address`: `flows.runners`), so a deployment can take the runner as a parameter too. Every step is
a plain function in `changedet.night`; this module only orchestrates. `run_nightly` is the entry
point of `changedet run` and the demo.

The flow is the store's one writer. When another process holds the store, `changedet run` fails at
once with the holder's description (`mapstore.lock`: "a writer `changedet run --db ...` (pid 123,
since ...)"); with `--wait S` (`wait_s`) it retries for up to S seconds first, then fails with the
same message. Readers blocking the flow are short: they are waited for `mapstore.store.DEFAULT_WAIT_S`
unless `wait_s` says otherwise. `run_nightly` checks the lock before the Prefect server starts, so
the message comes in a moment, not after the server's start-up.
"""

from __future__ import annotations

from flows.env import apply_offline_defaults

apply_offline_defaults()

import sys
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE

from changedet import night
from changedet.frames.network import FrameSourceError, ModelFrameSource
from changedet.frames.snapshot import PriorSnapshot
from changedet.frames.sources import make_source, model_for_run
from changedet.paths import project_data_dir
from flows.runners import make_task_runner
from flows.server_guard import guard_temporary_server
from mapstore.store import MapStore

TASK_RETRIES = 2  # transient failures (I/O hiccups, a worker lost) are retried twice ...
TASK_RETRY_DELAY_S = 2.0  # ... 2 s apart
# Logs started but not yet merged, at most (changedet.night.stream_merge): the writer's memory is this many
# logs' results and work, whatever the night's size (docs/scaling.md: ~0.75 MB of evidence per log).
MERGE_WINDOW = 8  # when the runner's workers are not given (Prefect's thread pool would start every log at once)
MERGE_WINDOW_PER_WORKER = 2  # with `workers`: one log running and one ready per worker, so none idles on a merge
PERMANENT_ERRORS = (FrameSourceError, ValueError)  # retrying cannot help (LogError never reaches here)


def _transient(task_, task_run, state) -> bool:
    """Retry condition: retry unless the failure is a permanent one."""
    exc = state.result(raise_on_failure=False)
    return not isinstance(exc, PERMANENT_ERRORS)


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@task(name="process-log", task_run_name="process-{log.log_id}", retries=TASK_RETRIES,
      retry_delay_seconds=TASK_RETRY_DELAY_S, retry_condition_fn=_transient, cache_policy=NO_CACHE,
      persist_result=False)
def process_log_task(prior: PriorSnapshot, log: night.PendingLog, source, config: night.NightConfig
                     ) -> night.LogResult:
    return night.run_log(prior, log, source, config.evidence, config.infer)


class FlowLocal:
    """A sub-flow parameter that stays in the flow's process (the open store the sub-flow merges into).

    Prefect ships a flow's parameters inside the context of every task it sends to Dask or Ray
    workers; an open DuckDB connection cannot travel (and the workers never need it), so a pickled
    FlowLocal carries nothing."""

    def __init__(self, value):
        self.value = value

    def __reduce__(self):
        return (FlowLocal, (None,))

    def __repr__(self) -> str:  # what Prefect records as the parameter's value
        return f"FlowLocal({type(self.value).__name__})"


def merge_window(workers: int | None, window: int | None = None) -> int:
    """The merge window: `window` when given, else MERGE_WINDOW_PER_WORKER x workers, else MERGE_WINDOW."""
    if window is not None:
        return int(window)
    return MERGE_WINDOW if workers is None else max(1, MERGE_WINDOW_PER_WORKER * int(workers))


def _failure_reason(state) -> str:
    exc = state.result(raise_on_failure=False)
    return f"{type(exc).__name__}: {exc}" if isinstance(exc, BaseException) else str(state.message)


@flow(name="process-logs", persist_result=False, validate_parameters=False)
def process_logs(writer: FlowLocal, priors: dict[str, PriorSnapshot], pending: list[night.PendingLog], source,
                 config: night.NightConfig, window: int = MERGE_WINDOW) -> night.StreamedNight:
    """Sub-flow: one task per log on this flow's task runner, merged into the open store `writer.value` in
    log-id order as the logs finish (ordered streaming, `changedet.night.stream_merge`); failures after
    retries are outcomes."""
    n = len(pending)
    regions = {p.log_id: p.region for p in pending}

    def start(p: night.PendingLog) -> night.LogWork:
        fut = process_log_task.submit(priors[p.region], p, source, config)

        def wait() -> night.LogResult | night.LogOutcome:
            fut.wait()
            if fut.state.is_completed():
                return fut.result()
            return night.LogOutcome(p.log_id, p.region, "failed", _failure_reason(fut.state))

        return wait

    def done(k: int, o: night.LogOutcome) -> None:
        if o.status == "failed":
            _progress(f"  [{k}/{n}] {o.log_id}: FAILED - {o.reason}")
        else:
            _progress(f"  [{k}/{n}] {o.log_id} ({regions[o.log_id]}): {o.status} ({o.frames} frames, "
                      f"{o.seconds:.1f} s)" + (f" - {o.reason}" if o.reason else ""))

    return night.stream_merge(writer.value, pending, start, window, done)


def _publish(report: dict[str, Any]) -> None:
    """Prefect artifacts of the report (markdown, changed tiles, patches)."""
    create_markdown_artifact(markdown=night.report_markdown(report), key="nightly-report",
                             description="Nightly change detection: counts, changed tiles, patches, timings")
    tiles = [{"region": name, **t} for name, reg in report["regions"].items() for t in reg["changed_tiles"]]
    create_table_artifact(table=tiles or [{"region": "", "tile_id": None, "state": "none changed"}],
                          key="nightly-changed-tiles", description="Tiles in state 'changed' after this run")
    patches = [{"region": name, "patch_id": p["patch_id"], "status": p["status"], "confidence": p["confidence"],
                **{f"ops_{k}": v for k, v in p["ops"].items()}, "support": p["support"]}
               for name, reg in report["regions"].items() for p in reg["patches"]]
    create_table_artifact(table=patches or [{"patch_id": "", "status": "no patches"}], key="nightly-patches",
                          description="Patches built, vetted or applied in this run")


def default_out() -> Path:
    return project_data_dir() / "runs" / datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")


@flow(name="nightly", persist_result=False)
def nightly(db: str, logs: str, runner: str = "thread", workers: int | None = None, address: str | None = None,
            auto_apply: bool = False, frames: str = "model", model: str | None = None, out: str | None = None,
            seed: int = 0, wait_s: float | None = None, window: int | None = None, backend: str = "torch") -> dict:
    """One nightly run over the logs folder; returns the run report (also written to `out`).

    wait_s: how long to wait for another process holding the store (None: fail at once when it is a
    writer; see the module docstring). window: logs in flight ahead of the merge (`merge_window`)."""
    logger = get_run_logger()
    t_start = time.perf_counter()
    started = datetime.now(UTC)
    out_dir = Path(out) if out else default_out()
    timings: dict[str, float] = {}
    with MapStore.open(db, wait_s=wait_s) as store:
        t = time.perf_counter()
        disc = night.discover_logs(store, logs)
        regions = sorted({p.region for p in disc.pending})
        # a region with no HD map yet is mapped from PGMapNet's vectors unless --model says otherwise
        source = make_source(frames, model_for_run(frames, model, any(store.is_bootstrap(r) for r in regions)), seed,
                             backend)
        config = night.NightConfig.for_source(source.name, auto_apply=auto_apply)  # decisions fit the source's noise
        if isinstance(source, ModelFrameSource):
            source.check()  # a missing checkpoint fails the run before any log is touched
        night.register_discovery(store, disc)  # changed quarantined logs released, unreadable ones registered
        priors = {r: PriorSnapshot.from_store(store, r, context=source.needs_context) for r in regions}
        timings["discover"] = time.perf_counter() - t
        _progress(f"nightly: {disc.found} log folders, {len(disc.pending)} new, {disc.known} already known"
                  + (f" ({len(disc.retried)} quarantined with changed files, retried)" if disc.retried else ""))
        logger.info("%d log folders, %d new, %d already known", disc.found, len(disc.pending), disc.known)

        # process and merge overlap (ordered streaming): "process" is the stage's wall time, "merge" the
        # writer's share of it
        t = time.perf_counter()
        streamed = night.StreamedNight([], 0.0, 0)
        if disc.pending:
            streamed = process_logs.with_options(task_runner=make_task_runner(runner, workers, address))(
                FlowLocal(store), priors, disc.pending, source, config, merge_window(workers, window))
        timings["process"] = time.perf_counter() - t
        timings["merge"] = streamed.merge_s

        outcomes = list(streamed.outcomes)
        outcomes += [night.LogOutcome(q[0], q[1], "quarantined", q[2]) for q in disc.quarantine]
        outcomes += [night.LogOutcome(f[0], f[1], "failed", f[2]) for f in disc.failed]
        outcomes.sort(key=lambda o: o.log_id)

        t = time.perf_counter()
        todo = night.regions_to_update(store, outcomes, auto_apply)  # incl. regions a crashed night left undecided
        updates = {r: night.update_region(store, r, config, new_logs=new) for r, new in todo.items()}
        timings["decide_patch_vet_apply"] = time.perf_counter() - t

        t = time.perf_counter()
        reg_reports = {}
        for r, upd in updates.items():
            if not (upd.decided or upd.applied or upd.vetted or upd.conflicts):
                continue
            updated = sorted({tile for pid in upd.applied for tile in _patch_tiles(store, pid)})
            changed = [s["tile_id"] for s in night.tile_states(store, r) if s["state"] == "changed"]
            exports = night.export_tiles(store, r, out_dir, updated, changed)
            reg_reports[r] = night.region_report(store, upd, exports)
        timings["export"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t_start
    run = {"started_at": started.isoformat(timespec="seconds"), "db": str(db), "logs": str(logs), "runner": runner,
           "workers": workers, "frames": frames, "vectors": source.vectors,
           "backend": backend if isinstance(source, ModelFrameSource) else None, "auto_apply": auto_apply,
           "out": str(out_dir)}
    report = night.build_report(run, disc, outcomes, reg_reports, timings)
    json_path, md_path = night.write_report(report, out_dir)
    report["run"]["report_files"] = [str(json_path), str(md_path)]
    _publish(report)
    lg = report["logs"]
    logger.info("ingested %d, quarantined %d, failed %d; report %s", lg["ingested"], lg["quarantined"],
                lg["failed"], md_path)
    return report


def _patch_tiles(store, patch_id: str) -> list[int]:
    """The tiles whose prior an applied patch changed: its group's and those its ops move (`reset_set`)."""
    from changedet.patches.lifecycle import load_patch, reset_set

    return reset_set(load_patch(store, patch_id))


def run_nightly(db: str | Path, logs: str | Path, runner: str = "thread", workers: int | None = None,
                address: str | None = None, auto_apply: bool = False, frames: str = "model",
                model: str | Path | None = None, out: str | Path | None = None, seed: int = 0,
                wait_s: float | None = None, window: int | None = None, backend: str = "torch") -> dict:
    """Run the nightly flow once (a temporary Prefect server starts when none is configured).

    backend: the network's inference path (`InferConfig.backend`: torch, the reference; onnx; onnx-int8).

    StoreLockedError (naming the holder) when another process holds the store: at once for a writer,
    or after `wait_s` seconds of retrying; raised before Prefect starts."""
    make_task_runner(runner, workers, address)  # an unknown runner / missing extra fails before Prefect starts
    if merge_window(workers, window) < 1:
        raise ValueError(f"merge window must be at least 1 log, got {window}")
    source = make_source(frames, model, seed, backend)
    if isinstance(source, ModelFrameSource):
        source.check()
    # The lock, before Prefect's start-up: a second writer hears who writes in a moment. The flow opens the
    # store again (the same wait), so a writer that slips in between is reported the same way.
    MapStore.open(db, wait_s=wait_s).close()
    guard_temporary_server()  # a temporary server dies with this process, even after kill -9
    return nightly(db=str(db), logs=str(logs), runner=runner, workers=workers, address=address,
                   auto_apply=auto_apply, frames=frames, model=None if model is None else str(model),
                   out=None if out is None else str(out), seed=seed, wait_s=wait_s, window=window, backend=backend)


__all__ = ["MERGE_WINDOW", "MERGE_WINDOW_PER_WORKER", "FlowLocal", "merge_window", "nightly", "process_log_task",
           "process_logs", "run_nightly"]
