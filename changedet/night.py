"""One night of the pipeline as plain functions (the Prefect flow `flows.nightly` only orchestrates them).

    discover_logs   new log folders under the logs root, minus the registry (ingested or quarantined), plus the
                    quarantined logs whose files changed since they were judged (their fingerprint differs)
    register_discovery  the writer's first step: release the changed quarantined logs, register the unreadable ones
    run_log         one log -> its evidence (changedet.evidence.process.process_log), or a quarantine verdict for a
                    log that is bad for good (LogError); pure, runs in parallel workers
    merge_results   the single writer: each log's evidence with its registry row in one transaction
                    (changedet.evidence.ingest), in log-id order so every runner leaves the same store;
                    quarantined logs registered with their reason
    stream_merge    the same, streamed: logs are started at most `window` ahead of the merge front and
                    each is merged (and dropped) as soon as it and every earlier log have finished, so
                    the writer holds at most `window` logs' results whatever the size of the night
    regions_to_update  the regions with new (or, after a crash, undecided) evidence
    update_region   decisions (changedet.decide), candidate patches (changedet.patches.build), vetting
                    (changedet.patches.vet), and with auto-apply the approved patches applied as map versions;
                    a region with no imported HD map gets patches on every well-observed tile instead of the
                    changed ones (changedet.patches.bootstrap)
    export_tiles    the updated and the changed tiles of the current map as GeoJSON (RFC 7946)
    build_report    counts, changed tiles, patches, versions and timings as one JSON-able dict, and
                    `report_markdown` / `write_report` for the same report as files

A night with no new log for a region leaves its decisions and patches alone (running the same night
twice changes nothing); patches a person approved since are still applied when auto-apply is on.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from datetime import UTC, datetime
from itertools import pairwise
from pathlib import Path
from typing import Any

import sql as sql_files
from changedet.decide import DecisionConfig, decide_tiles, default_decision
from changedet.evidence.ingest import IngestMeta, ingest_traversal
from changedet.evidence.process import process_log
from changedet.evidence.registry import QUARANTINED, log_fingerprint, release_logs
from changedet.evidence.traversal import EvidenceConfig, TraversalEvidence
from changedet.frames.logs import META_FILE, REAL_SENSOR_KINDS, LogError, read_log
from changedet.frames.network import InferConfig
from changedet.frames.snapshot import PriorSnapshot
from changedet.patches.bootstrap import BootstrapConfig, bootstrap_tiles, bootstrap_vet
from changedet.patches.build import PatchConfig, build_patches, patch_config_for_source
from changedet.patches.lifecycle import apply_patch, list_patches, patch_summary
from changedet.patches.vet import VetConfig, vet_candidates
from changedet.patches.vet_rules import region_vet_config
from mapstore.geojson_io import export_geojson
from mapstore.versioning import PatchConflict

OUTCOMES = ("ingested", "skipped", "quarantined", "failed")


@dataclass(frozen=True)
class NightConfig:
    """Every stage's configuration for one nightly run (each default documented in its module)."""

    auto_apply: bool = False  # apply approved patches as new map versions (CLI --auto-apply)
    evidence: EvidenceConfig = field(default_factory=EvidenceConfig)
    infer: InferConfig = field(default_factory=InferConfig)
    decision: DecisionConfig = field(default_factory=DecisionConfig)
    patch: PatchConfig = field(default_factory=PatchConfig)
    vet: VetConfig = field(default_factory=VetConfig)
    bootstrap: BootstrapConfig = field(default_factory=BootstrapConfig)  # regions with no HD map yet

    @classmethod
    def for_source(cls, name: str, auto_apply: bool = False) -> NightConfig:
        """The defaults with the default decisions for the frame source `name` (`changedet.decide.default_decision`:
        network frames carry far more erroneous-probability noise on unchanged tiles than the oracle) and its patch
        defaults (`changedet.patches.build.patch_config_for_source`)."""
        return cls(auto_apply=auto_apply, decision=default_decision(name), patch=patch_config_for_source(name))


@dataclass(frozen=True)
class PendingLog:
    log_id: str
    path: str
    region: str
    observed_at: datetime  # the log's start time (UTC), what the decisions' decay counts from
    sensor_kind: str = ""  # meta.json's sensor_kind (real sensor data or simulated)
    fingerprint: str = ""  # its files when discovered (changedet.evidence.registry.log_fingerprint)


@dataclass
class Discovery:
    pending: list[PendingLog]
    quarantine: list[tuple[str, str, str]]  # (log id, region or "", reason): unreadable metadata
    failed: list[tuple[str, str, str]]  # (log id, region, reason): cannot be processed now (unknown region)
    known: int  # log folders already in the registry
    found: int  # log folders under the root
    retried: list[str] = field(default_factory=list)  # quarantined logs whose files changed: judged again now
    fingerprints: dict[str, str] = field(default_factory=dict)  # log id -> its files' fingerprint when discovered


@dataclass
class LogResult:
    """What a worker hands back for one log."""

    log_id: str
    region: str
    status: str  # "processed" | "quarantined"
    evidence: TraversalEvidence | None = None
    observed_at: datetime | None = None
    checksum: str | None = None
    frames: int = 0
    seconds: float = 0.0
    reason: str = ""
    sensor_kind: str = ""
    fingerprint: str = ""  # the log's files when discovered (kept with a quarantine verdict)


@dataclass
class LogOutcome:
    log_id: str
    region: str
    status: str  # one of OUTCOMES
    reason: str = ""
    frames: int = 0
    cells: int = 0
    tiles: int = 0
    observations: int = 0
    seconds: float = 0.0
    sensor_kind: str = ""  # the log's sensor kind: frames of REAL_SENSOR_KINDS count as real sensor data


@dataclass
class RegionUpdate:
    region: str
    version_before: int
    version_after: int
    decided: bool  # decisions and patches were recomputed (the region had new logs)
    built: list[str] = field(default_factory=list)  # patch ids built this run
    vetted: dict[str, str] = field(default_factory=dict)  # patch id -> outcome
    applied: dict[str, int] = field(default_factory=dict)  # patch id -> map version
    conflicts: dict[str, str] = field(default_factory=dict)  # patch id -> reason
    bootstrap: bool = False  # the region has no imported HD map: its map is drawn from the drives


# ---------------------------------------------------------------- discovery


def _start_time(meta: dict) -> datetime:
    t = datetime.fromisoformat(str(meta["start_time"]))
    return t if t.tzinfo is not None else t.replace(tzinfo=UTC)


def discover_logs(store, logs_root: str | Path) -> Discovery:
    """Log folders under `logs_root` that the registry does not know yet, and the quarantined ones whose files
    changed since they were quarantined (`Discovery.retried`; their fingerprint differs from the registry's).

    Every non-hidden sub-folder is a log. One whose meta.json cannot be read is quarantined (with
    `read_log`'s reason); one for a region the store does not have fails for now (it is not the
    log's fault, and it is retried on the next run). Writes nothing (`register_discovery` does).
    ValueError when the root is missing."""
    root = Path(logs_root)
    if not root.is_dir():
        raise ValueError(f"logs folder {root} does not exist")
    known = {r[0]: (r[1], r[4]) for r in store.con.execute(sql_files.query("logs_registry")).fetchall()}
    regions = {r.name for r in store.regions()}
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith("."))
    pending, quarantine, failed, retried, prints = [], [], [], [], {}
    n_known = 0
    for p in folders:
        status, old_fp = known.get(p.name, (None, None))
        if status is not None and (status != QUARANTINED or old_fp is None):
            n_known += 1  # ingested, or quarantined with no fingerprint to compare (retried by hand only)
            continue
        fp = log_fingerprint(p)  # stat only: new logs and fingerprinted quarantined ones
        if status is not None:
            if fp == old_fp:
                n_known += 1
                continue
            retried.append(p.name)  # its files changed since it was quarantined: judge it again
        prints[p.name] = fp
        try:
            meta = json.loads((p / META_FILE).read_text())
            region, start, kind = str(meta["region"]), _start_time(meta), str(meta.get("sensor_kind", ""))
            if meta.get("log_id") != p.name:
                raise ValueError("log id does not match its folder")
        except (OSError, ValueError, KeyError, TypeError):
            try:
                read_log(p)
                reason = f"log {p.name}: {META_FILE} is unusable"
            except LogError as e:
                reason = str(e)
            quarantine.append((p.name, "", reason))
            continue
        if region not in regions:
            failed.append((p.name, region, (f"log {p.name}: region {region!r} is not in the store "
                                           f"(import its map first); will be retried")))
            continue
        pending.append(PendingLog(p.name, str(p), region, start, kind, fp))
    return Discovery(pending, quarantine, failed, n_known, len(folders), retried, prints)


def register_discovery(store, disc: Discovery) -> None:
    """The writer's part of discovery: release the quarantined logs whose files changed (`Discovery.retried`:
    processed again now, so a crash before their merge leaves them new for the next run) and register the logs
    whose metadata cannot be read as quarantined, with their fingerprints."""
    release_logs(store, disc.retried)
    for log_id, region, reason in disc.quarantine:
        quarantine_log(store, log_id, region, reason, fingerprint=disc.fingerprints.get(log_id))


# ---------------------------------------------------------------- one log (worker side)


def log_digest(log_dir: str | Path) -> str:
    """sha256 over a log folder's files (name + bytes, sorted): the registry's checksum of the log."""
    h = hashlib.sha256()
    for f in sorted(Path(log_dir).iterdir()):
        if f.is_file():
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()


def run_log(prior: PriorSnapshot, log: PendingLog, source, evidence_config: EvidenceConfig = EvidenceConfig(),
            infer_config: InferConfig = InferConfig()) -> LogResult:
    """Evidence of one log, or a quarantine verdict when the log is bad for good. Writes nothing.

    Other errors (FrameSourceError, I/O trouble) propagate: the flow retries or reports them."""
    t0 = time.perf_counter()
    try:
        ev = process_log(prior, log.path, source, evidence_config, infer_config)
    except LogError as e:
        return LogResult(log.log_id, log.region, "quarantined", reason=str(e), seconds=time.perf_counter() - t0,
                         sensor_kind=log.sensor_kind, fingerprint=log.fingerprint)
    return LogResult(log.log_id, log.region, "processed", evidence=ev, observed_at=log.observed_at,
                     checksum=log_digest(log.path), frames=ev.frames, seconds=time.perf_counter() - t0,
                     sensor_kind=log.sensor_kind)


# ---------------------------------------------------------------- the single writer


def quarantine_log(store, log_id: str, region: str, reason: str, frames: int | None = None,
                   fingerprint: str | None = None) -> None:
    """Register a log as quarantined with its reason and its files' fingerprint when it was discovered (a log
    already registered keeps its row). A log without a fingerprint is retried only by hand (`changedet logs retry`)."""
    with store.transaction():
        store.con.execute(sql_files.query("logs_quarantine"),
                          {"log_id": log_id, "region": region, "reason": reason, "frames": frames,
                           "fingerprint": fingerprint or None})


def merge_result(store, r: LogResult) -> LogOutcome:
    """One log into the store: its evidence with its registry row in one transaction (changedet.evidence.ingest),
    or, for a quarantine verdict, its registry row with the reason."""
    if r.status == "quarantined":
        quarantine_log(store, r.log_id, r.region, r.reason, fingerprint=r.fingerprint)
        return LogOutcome(r.log_id, r.region, "quarantined", r.reason, seconds=r.seconds, sensor_kind=r.sensor_kind)
    res = ingest_traversal(store, r.region, r.log_id, r.evidence, IngestMeta(r.observed_at, r.checksum))
    return LogOutcome(r.log_id, r.region, res.status, res.reason, r.frames, res.cells, res.tiles,
                      res.observations, r.seconds, r.sensor_kind)


def merge_results(store, results: list[LogResult]) -> list[LogOutcome]:
    """Ingest processed logs (one transaction each, with the registry row) and register quarantined ones,
    in log-id order (every result held in memory first; the flow streams instead: `stream_merge`)."""
    return [merge_result(store, r) for r in sorted(results, key=lambda r: r.log_id)]


# Started log -> call it to wait for the log: its LogResult, or a LogOutcome (status "failed") when the
# work failed for good (retries spent); the flow builds these around its task futures.
LogWork = Callable[[], LogResult | LogOutcome]


@dataclass
class StreamedNight:
    """What `stream_merge` did."""

    outcomes: list[LogOutcome]  # log-id order: merged logs and failed ones
    merge_s: float  # the writer's time in merge_result (part of the stage's wall time)
    peak_unmerged: int  # most logs started but not yet merged at one time (<= window)


def stream_merge(store, pending: list[PendingLog], start: Callable[[PendingLog], LogWork], window: int,
                 on_done: Callable[[int, LogOutcome], None] | None = None) -> StreamedNight:
    """Ordered streaming merge of a night: the same store as processing every log and `merge_results`.

    Logs are started (`start`) in log-id order, at most `window` of them not yet merged at any time;
    the writer waits for the oldest started log, merges it (`merge_result`: one transaction), drops
    it and starts the next. A log that finishes early waits, in its runner's future, only for the
    logs before it, so memory is bounded by `window` logs' results (and work) instead of the night's;
    a merged result's evidence is released (`evidence = None`). A failed log is reported and merges nothing. `on_done(k, outcome)` is called for the k-th log
    (1-based) when it is settled. ValueError for window < 1 or a log id given twice."""
    if window < 1:
        raise ValueError(f"merge window must be at least 1 log, got {window}")
    order = sorted(pending, key=lambda p: p.log_id)
    dup = next((a.log_id for a, b in pairwise(order) if a.log_id == b.log_id), None)
    if dup is not None:
        raise ValueError(f"log {dup} is pending twice")
    todo = iter(order)
    started: deque[LogWork] = deque()
    out = StreamedNight([], 0.0, 0)

    def refill() -> None:
        while len(started) < window:
            p = next(todo, None)
            if p is None:
                break
            started.append(start(p))
        out.peak_unmerged = max(out.peak_unmerged, len(started))

    refill()
    while started:
        done = started.popleft()()  # the oldest log; later ones keep running meanwhile
        if isinstance(done, LogResult):
            t = time.perf_counter()
            outcome = merge_result(store, done)
            out.merge_s += time.perf_counter() - t
            # Release the evidence now: a runner's future / state can keep the LogResult itself alive in a
            # reference cycle until the garbage collector runs (measured: every merged log of a Prefect
            # night stayed in memory without this).
            done.evidence = None
        else:
            outcome = done
        del done
        out.outcomes.append(outcome)
        if on_done is not None:
            on_done(len(out.outcomes), outcome)
        refill()
    return out


def regions_to_update(store, outcomes: list[LogOutcome], auto_apply: bool = False) -> dict[str, bool]:
    """Regions this night must update -> whether they have new evidence to decide on.

    New evidence: logs ingested now, or logs an earlier night ingested but crashed before deciding
    (`logs_undecided`); with auto-apply every region (approved patches are applied), in name order."""
    fresh = {o.region for o in outcomes if o.status == "ingested"}
    fresh |= {r[0] for r in store.con.execute(sql_files.query("logs_undecided")).fetchall()}
    todo = fresh | ({r.name for r in store.regions()} if auto_apply else set())
    return {r: r in fresh for r in sorted(todo)}


def update_region(store, region: str, config: NightConfig = NightConfig(), new_logs: bool = True) -> RegionUpdate:
    """Decide, build and vet patches (when the region has new logs); apply approved ones with auto-apply.

    Decisions, patches and vetting commit in ONE transaction, so a crash leaves all or none of them
    and `regions_to_update` sees the region undecided on the next night."""
    boot = store.is_bootstrap(region)  # no HD map but the fleet's: every well-observed tile is patched
    upd = RegionUpdate(region, store.current_version(region), store.current_version(region), new_logs, bootstrap=boot)
    vet_cfg = region_vet_config(store, region, config.vet)  # the region's rule set, if it has one
    vet_cfg = bootstrap_vet(vet_cfg, config.bootstrap) if boot else vet_cfg
    with store.transaction():
        if new_logs:
            decide_tiles(store, region, config.decision)
            tiles = bootstrap_tiles(store, region, config.bootstrap) if boot else None
            # a first map comes from the drives' vectors: PACE has no prior there, so its erroneous cells are no
            # sign of paint the map lacks (changedet.patches.cell_crossings is for a prior that exists)
            patch_cfg = replace(config.patch, cell_crossings=None) if boot else config.patch
            upd.built = [p.patch_id for p in build_patches(store, region, patch_cfg, tile_ids=tiles)]
        upd.vetted = {p.patch_id: p.status for p in vet_candidates(store, region, vet_cfg)}
    if config.auto_apply:
        for p in list_patches(store, region, "approved"):
            try:
                upd.applied[p.patch_id] = apply_patch(store, p.patch_id)
            except PatchConflict as e:
                upd.conflicts[p.patch_id] = str(e)
    upd.version_after = store.current_version(region)
    return upd


# ---------------------------------------------------------------- exports and the report


def tile_states(store, region: str) -> list[dict[str, Any]]:
    rows = store.con.execute(sql_files.query("evidence_tile_states"), {"region": region}).fetchall()
    return [{"tile_id": int(t), "state": s, "posterior": None if p is None else round(float(p), 4),
             "support": int(k), "last_seen": None if ls is None else str(ls)} for t, s, p, k, ls in rows]


def export_tiles(store, region: str, out: Path, updated: list[int], changed: list[int]) -> list[dict[str, Any]]:
    """GeoJSON of the current map on the updated tiles (patched this run) and on the changed tiles."""
    v = store.current_version(region)
    files = []
    for kind, tiles in (("updated", updated), ("changed", changed)):
        if not tiles:
            continue
        path = Path(out) / f"{region}-v{v}-{kind}-tiles.geojson"
        n = export_geojson(store, region, path, tiles=sorted(tiles))
        files.append({"kind": kind, "path": str(path), "tiles": len(tiles), "features": n, "version": v})
    return files


def region_report(store, upd: RegionUpdate, exports: list[dict[str, Any]]) -> dict[str, Any]:
    states = tile_states(store, upd.region)
    counts: dict[str, int] = {}
    for s in states:
        counts[s["state"]] = counts.get(s["state"], 0) + 1
    touched = set(upd.built) | set(upd.vetted) | set(upd.applied) | set(upd.conflicts)
    patches = [patch_summary(p) for p in list_patches(store, upd.region) if p.patch_id in touched]
    versions = [{"version": int(v["version"]), "kind": v["kind"], "note": v["note"],
                 "created_at": str(v["created_at"])}
                for v in store.versions(upd.region) if v["version"] > upd.version_before]
    return {"version_before": upd.version_before, "version_after": upd.version_after, "decided": upd.decided,
            "bootstrap": upd.bootstrap, "tile_states": counts, "changed_tiles": [s for s in states if s["state"] == "changed"],
            "patched_tiles": [s["tile_id"] for s in states if s["state"] == "patched"],
            "patches": patches, "applied": upd.applied, "conflicts": upd.conflicts, "versions_created": versions,
            "exports": exports}


def build_report(run: dict[str, Any], discovery: Discovery, outcomes: list[LogOutcome],
                 regions: dict[str, dict[str, Any]], timings: dict[str, float]) -> dict[str, Any]:
    by = {k: 0 for k in OUTCOMES}
    for o in outcomes:
        by[o.status] += 1
    return {
        "run": run,
        "logs": {"found": discovery.found, "already_known": discovery.known, "new": len(outcomes), **by,
                 "retried": len(discovery.retried),
                 "frames": sum(o.frames for o in outcomes if o.status == "ingested"),
                 "real_frames": sum(o.frames for o in outcomes
                                    if o.status == "ingested" and o.sensor_kind in REAL_SENSOR_KINDS),
                 "cells": sum(o.cells for o in outcomes if o.status == "ingested")},
        "log_outcomes": [asdict(o) | {"seconds": round(o.seconds, 3)} for o in outcomes],
        "regions": regions,
        "timings_s": {k: round(v, 3) for k, v in timings.items()},
    }


def _md_cell(text: str) -> str:
    """Text for one Markdown table cell: whole (never cut), pipes escaped, on one line."""
    return " ".join(str(text).split()).replace("|", "\\|")


def report_markdown(report: dict[str, Any]) -> str:
    """The run report as Markdown (the Prefect markdown artifact and report.md)."""
    r, lg = report["run"], report["logs"]
    lines = [f"# Nightly change detection: {r.get('started_at', '')}", "",
             (f"Store `{r.get('db')}`, logs `{r.get('logs')}`, frames from **{r.get('frames')}**, runner "
             f"**{r.get('runner')}**, auto-apply **{'on' if r.get('auto_apply') else 'off'}**."), "",
             "| logs found | already known | new | ingested | skipped | quarantined | failed | frames | real sensor frames |",
             "|---|---|---|---|---|---|---|---|---|",
             (f"| {lg['found']} | {lg['already_known']} | {lg['new']} | {lg['ingested']} | {lg['skipped']} | "
             f"{lg['quarantined']} | {lg['failed']} | {lg['frames']} | {lg['real_frames']} |"), ""]
    bad = [o for o in report["log_outcomes"] if o["status"] in ("quarantined", "failed")]
    if bad:
        lines += ["## Logs not ingested", ""] + [f"- `{o['log_id']}` **{o['status']}**: {o['reason']}" for o in bad]
        lines.append("")
    for name, reg in report["regions"].items():
        lines += [f"## Region {name}", "",
                  f"Map version {reg['version_before']} -> {reg['version_after']}; tile states: "
                  + (", ".join(f"{k} {v}" for k, v in sorted(reg["tile_states"].items())) or "none"), ""]
        if reg.get("bootstrap"):
            lines += ["No imported HD map: the region's map is drawn from the drives (bootstrap; every tile that "
                      "three or more drives observed is patched).", ""]
        if reg["changed_tiles"]:
            lines += ["| changed tile | posterior | support | last seen |", "|---|---|---|---|"]
            lines += [f"| {t['tile_id']} | {t['posterior']} | {t['support']} | {t['last_seen']} |"
                      for t in reg["changed_tiles"]]
            lines.append("")
        if reg["patches"]:
            lines += ["| patch | status | ops (add/retire/replace) | support | confidence | reasons |",
                      "|---|---|---|---|---|---|"]
            for p in reg["patches"]:
                ops = p["ops"]
                lines.append(f"| `{p['patch_id']}` | {p['status']} | {ops['add']}/{ops['retire']}/{ops['replace']} "
                             f"| {p['support']} | {p['confidence']} | {_md_cell('; '.join(p['reasons']))} |")
            lines.append("")
        for v in reg["versions_created"]:
            lines.append(f"- new map version {v['version']} ({v['kind']}): {v['note']}")
        for e in reg["exports"]:
            lines.append(f"- GeoJSON of the {e['kind']} tiles ({e['features']} features): `{e['path']}`")
        lines.append("")
    lines += ["## Timings (s)", "", " | ".join(f"{k} {v}" for k, v in report["timings_s"].items()), ""]
    return "\n".join(lines)


def write_report(report: dict[str, Any], out: str | Path) -> tuple[Path, Path]:
    """report.json and report.md in `out` (created)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    j, m = out / "report.json", out / "report.md"
    j.write_text(json.dumps(report, indent=2, default=str))
    m.write_text(report_markdown(report))
    return j, m


__all__ = [
    "OUTCOMES",
    "Discovery",
    "LogOutcome",
    "LogResult",
    "LogWork",
    "NightConfig",
    "PendingLog",
    "RegionUpdate",
    "StreamedNight",
    "build_report",
    "discover_logs",
    "export_tiles",
    "log_digest",
    "merge_result",
    "merge_results",
    "quarantine_log",
    "region_report",
    "regions_to_update",
    "register_discovery",
    "report_markdown",
    "run_log",
    "stream_merge",
    "tile_states",
    "update_region",
    "write_report",
]
