"""Mapping a region that has no HD map: nights of drives, and the region map's mAP against the truth.

`run_bootstrap(night_runner, truth, region, cfg)`:

1. the store gets the region's SD road layer only (what `changedet import osm` gives: OSM ways
   for an OSM world; for a map with only a lane graph, an SD map derived from it with a GPS-like offset,
   `changedet.synth.sdmap.derive_sd_roads`, as an OSM layer of that town would be), so
   `MapStore.is_bootstrap` holds;
2. the true world is the HD map itself (no change), and the fleet drives `drives_per_night` random
   routes a night in it (`changedet.synth.simulate`);
3. per night the nightly flow runs with auto-apply and writes the region's map as patches
   (changedet.patches.bootstrap) from the vectors of `model`: PGMapNet's by default (the flow picks them for
   a bootstrap region, changedet.frames.sources.model_for_run), or the dense network's ("dense[:PATH]",
   `changedet bench bootstrap --vectors dense[:PATH]`: the sensor alone, changedet.frames.dense_source);
   its checkpoints are loaded before anything is written, so a missing one fails in one line;
4. after each night the region's current map is scored against the true world on fixed windows: every
   `score_every`-th pose of all the nights' drives (the same windows every night, so the rows compare),
   with `changedet.bench.metrics.window_ap` (chamfer AP at 0.5 / 1.0 / 1.5 m, the evaluator's matching;
   a map has no scores, so AP = precision x recall). A window of a street no drive has reached yet
   scores what the map has there: nothing.

`changedet demo --bootstrap` runs it on the demo's Helsinki square (a town held out of the nightly
training recipe); `changedet bench bootstrap --map ...` on any map `changedet bench changes` reads.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from rich.table import Table

from changedet.bench import metrics
from changedet.paths import remove_outputs
from changedet.synth.drives import DriveConfig
from changedet.synth.simulate import SimulateConfig, make_scenario, write_night, write_truth
from changedet.synth.sdmap import map_sd_roads
from mapstore.elements import CLASS_NAMES
from mapstore.importers import ImportResult
from mapstore.store import MapStore

NightRunner = Callable[..., dict]


@dataclass(frozen=True)
class BootstrapRunConfig:
    """One bootstrap run (ours unless said)."""

    nights: int = 3
    drives_per_night: int = 8  # the target: 8 drives a night
    duration_s: float = 30.0  # 60 frames at 2 Hz per drive: ~250 m of street
    seed: int = 0
    score_every: int = 5  # every 5th pose of the drives is a scoring window (2.5 s apart: ~20 m)
    sd_seed: int = 0  # seed of the GPS-like offset of an SD layer derived from a lane graph

    def __post_init__(self) -> None:
        for name in ("nights", "drives_per_night", "score_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"BootstrapRunConfig.{name} must be >= 1, got {getattr(self, name)}")


def sd_layer(truth: ImportResult, seed: int = 0) -> list:
    """The truth's SD roads (an OSM world's ways), else derived from its lane graph with a GPS-like offset."""
    if truth.sd_roads:
        return list(truth.sd_roads)
    return map_sd_roads(truth.region.name, truth.lanes, seed)


def bootstrap_source(model: str | Path | None):
    """The frame source a bootstrap run's nights use for `model` (None: PGMapNet's, as the flow picks it), its
    checkpoints loaded (FrameSourceError in one line when one is missing; the flow finds them cached)."""
    from changedet.frames.sources import make_source, model_for_run

    source = make_source("model", model_for_run("model", model, bootstrap=True))
    source.check()
    return source


def score_poses(scenario, every: int) -> list[tuple[float, float, float]]:
    """Every `every`-th true pose of all planned drives (all nights), (x, y, yaw)."""
    out = []
    for p in scenario.plan:
        poses = p.drive.true_poses
        out += [tuple(map(float, poses.pose(i)[:3])) for i in range(0, len(p.drive), every)]
    return out


def _row(night: int, logs: int, elements: list, q: dict[str, Any], seconds: float) -> dict[str, Any]:
    return {"night": night, "logs": logs, "elements": len(elements),
            "by_class": {n: sum(e.cls == i for e in elements) for i, n in enumerate(CLASS_NAMES)},
            "mAP": round(100 * q["mAP"], 1), "AP": {n: round(100 * v["mean"], 1) for n, v in q["AP"].items()},
            "precision": {n: round(100 * v["precision"], 1) for n, v in q["AP"].items()},
            "recall": {n: round(100 * v["recall"], 1) for n, v in q["AP"].items()}, "seconds": round(seconds, 1)}


def run_bootstrap(night_runner: NightRunner, truth: ImportResult, out: str | Path, cfg: BootstrapRunConfig = BootstrapRunConfig(),
                  model: str | Path | None = None, console: Console | None = None) -> dict[str, Any]:
    """Map `truth`'s region from its SD layer and nights of drives (module doc) into `out` (replaced).

    model: the runs' --model (None: PGMapNet's vectors, as the flow picks them; "dense[:PATH]": the dense
    network's). Returns {"region", "sd_roads", "windows", "vectors" (the network whose vectors mapped it, from the
    runs' reports), "nights": [row per night: logs, elements, mAP, AP / precision / recall per class, seconds],
    "patches": {status: count}, "versions", "seconds"}. FrameSourceError before anything is written when a
    checkpoint is missing."""
    from changedet.patches.lifecycle import list_patches

    con = console or Console()
    t_all = time.perf_counter()
    source = bootstrap_source(model)  # a missing checkpoint fails before any log is simulated
    out = Path(out)
    remove_outputs(out, ["bootstrap.duckdb", "bootstrap.duckdb.wal", "logs", "logs.gt", "runs"])
    out.mkdir(parents=True, exist_ok=True)
    db, logs = out / "bootstrap.duckdb", out / "logs"
    region = truth.region.name
    roads = sd_layer(truth, cfg.sd_seed)
    with MapStore.open(db) as store:
        version = store.import_result(ImportResult(truth.region, [], [], roads, source=f"{truth.source} (SD layer only)"))
    con.print(f"[bold]region {region}[/]: {len(roads)} SD roads, no HD element (a region to map); the true world "
              f"has {len(truth.elements)} elements")
    scfg = SimulateConfig(n_changes=0, n_drives=cfg.nights * cfg.drives_per_night, nights=cfg.nights, seed=cfg.seed,
                          drive=DriveConfig(duration_s=cfg.duration_s))
    scenario = make_scenario(list(truth.elements), list(truth.lanes), truth.region, version, scfg)
    write_truth(scenario, logs)
    poses = score_poses(scenario, cfg.score_every)
    rows: list[dict[str, Any]] = []
    n_logs = 0
    vectors = source.vectors
    for k in range(1, cfg.nights + 1):
        t = time.perf_counter()
        with con.status(f"night {k}/{cfg.nights}: simulating {len(scenario.night_plan(k))} drives ..."):
            n_logs += len(write_night(scenario, logs, k))
        with con.status(f"night {k}/{cfg.nights}: the nightly flow ..."):
            report = night_runner(db=db, logs=logs, frames="model", model=model, auto_apply=True,
                                  out=out / "runs" / f"night-{k}")
        vectors = report["run"]["vectors"]
        with MapStore.open(db, read_only=True) as store:
            current = store.elements(region)
        q = metrics.window_ap(current, scenario.true_elements, poses)
        rows.append(_row(k, n_logs, current, q, time.perf_counter() - t))
        r = rows[-1]
        con.print(f"night {k} ({vectors} vectors): {n_logs} logs so far; the map has {r['elements']} elements "
                  f"({', '.join(f'{v} {n}' for n, v in r['by_class'].items())}); mAP against the truth "
                  f"{r['mAP']:.1f} ({', '.join(f'{n} {v:.1f}' for n, v in r['AP'].items())}) ({r['seconds']:.0f} s)")
    with MapStore.open(db, read_only=True) as store:
        patches = list_patches(store, region)
        versions = len(store.versions(region))
    table = Table(title=f"{region}: the region's map against the truth ({len(poses)} windows)")
    for c in ["night", "logs", "elements", "mAP"] + [f"AP {n}" for n in CLASS_NAMES]:
        table.add_column(c)
    for r in rows:
        table.add_row(str(r["night"]), str(r["logs"]), str(r["elements"]), f"{r['mAP']:.1f}",
                      *[f"{r['AP'][n]:.1f}" for n in CLASS_NAMES])
    con.print(table)
    return {"region": region, "source": truth.source, "sd_roads": len(roads), "windows": len(poses),
            "vectors": vectors, "nights": rows,
            "patches": {s: sum(p.status == s for p in patches) for s in sorted({p.status for p in patches})},
            "versions": versions, "seconds": round(time.perf_counter() - t_all, 1), "config": cfg.__dict__}


__all__ = ["BootstrapRunConfig", "bootstrap_source", "run_bootstrap", "score_poses", "sd_layer"]
