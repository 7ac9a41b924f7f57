"""Simulation of a fleet in a changed world: the drive logs the nightly pipeline must learn from.

`make_scenario(store, region, cfg)` reads the stored prior of a region (its live elements and lane
graph), applies `n_changes` localised real-world changes (`changedet.synth.changes`, TbV mix by
default) to make the TRUE world, and plans the drives: over every "night" (one fleet day, each
processed by one nightly run) most drives pass over the changed streets (round robin over the
change sites, so each is traversed several times across nights, on different routes) and the
rest drive random routes, which mostly see unchanged streets. `write_night(scenario, out, k)`
renders the sensor frames of night k from the TRUE world at the TRUE poses, writes each drive as
a log folder under `out/` (`changedet.frames.logs.write_log`, reported poses with the configured
localisation noise) and its ground truth beside it (`write_ground_truth`, `<out>.gt/<log_id>/`);
`write_truth(scenario, out)` writes the scenario's ground truth into the same `<out>.gt/` tree:
`scenario.json` (change records, logs per night, the targets of each drive), `true_world.geojson`
(RFC 7946, WGS84), `true_elements.parquet` (region frame, WKB) and `changes.geojson` (the change
areas). Nothing the pipeline reads (`out/`) holds any of it.

Everything is seeded: the world changes from (seed, 0), the drive plan from (seed, 1), each log's
frames from (seed, 2, night, index), so writing one night alone gives the same bytes as writing all.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, date, datetime, timedelta
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import shapely
from shapely.geometry import GeometryCollection
from shapely.geometry.base import BaseGeometry

from changedet.frames.logs import GT_SUFFIX, GroundTruth, LogMeta, Poses, write_ground_truth, write_log
from changedet.synth.changes import ChangeRecord, apply_world_changes
from changedet.synth.drives import NS_PER_DAY, NS_PER_S, Drive, DriveConfig, LaneGraph, plan_traversals
from changedet.synth.lane_edits import lanes_after
from changedet.synth.mix import ChangeMix
from changedet.sensor.synthetic import SensorConfig, dashed_flags, observed_mask, render_frame
from mapstore.crs import Region
from mapstore.elements import CLASS_NAMES, Lane, MapElement
from mapstore.window import WindowIndex

SCENARIO_FILE, WORLD_GEOJSON, WORLD_PARQUET, CHANGES_GEOJSON = (
    "scenario.json", "true_world.geojson", "true_elements.parquet", "changes.geojson")
GEOJSON_DECIMALS = 7  # ~1 cm in WGS84 degrees (RFC 7946 recommends no more precision than needed)


@dataclass(frozen=True)
class SimulateConfig:
    """A scenario: how many changes, drives and nights, and how the drives and sensor behave."""

    n_changes: int = 4  # world changes applied to the prior (CLI --changes)
    n_drives: int = 12  # drive logs over all nights together (CLI --drives)
    nights: int = 1  # fleet days; each one is one nightly run's worth of logs (CLI --nights)
    seed: int = 0  # everything derives from it (CLI --seed)
    changed_share: float = 0.75  # share of each night's drives planned over the change sites; the rest
    #                              drive random routes (mostly unchanged streets: the false-alarm control)
    min_separation_m: float = 30.0  # change areas at least this far apart (apply_world_changes default)
    mix: ChangeMix | None = None  # change types and sizes; None: the TbV default mix (changedet.synth.mix)
    drive: DriveConfig = field(default_factory=lambda: DriveConfig(duration_s=30.0))  # 30 s at 2 Hz = 60
    #                                              frames: ~250 m of urban street, past a change and beyond
    sensor: SensorConfig = field(default_factory=SensorConfig)
    fleet_size: int = 4  # vehicles the logs are spread over (meta "vehicle"; cosmetic)

    def __post_init__(self) -> None:
        for name in ("n_changes", "n_drives", "nights", "fleet_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < (0 if name == "n_changes" else 1):
                raise ValueError(f"SimulateConfig.{name} must be an integer >= {0 if name == 'n_changes' else 1}, "
                                 f"got {v!r}")
        if not 0.0 <= self.changed_share <= 1.0:
            raise ValueError(f"SimulateConfig.changed_share must be in [0, 1], got {self.changed_share}")


@dataclass
class PlannedDrive:
    """One drive of the plan: its log id, night and (truth only) the change it was sent over."""

    log_id: str
    night: int  # 1-based
    index: int  # position within the night
    drive: Drive
    target: int | None  # index of the change record it passes over, None for a random route


@dataclass
class Scenario:
    region: Region
    base_version: int  # the prior's map version the changes were applied to
    prior: list[MapElement]
    true_elements: list[MapElement]
    records: list[ChangeRecord]
    plan: list[PlannedDrive]
    config: SimulateConfig
    true_lanes: list[Lane] = field(default_factory=list)  # the lane graph of the true world (drives follow it)

    @property
    def scenario_id(self) -> str:
        return f"{self.region.name}-s{self.config.seed}"

    def night_plan(self, night: int) -> list[PlannedDrive]:
        if not 1 <= night <= self.config.nights:
            raise ValueError(f"scenario {self.scenario_id}: night {night} is not in 1..{self.config.nights}")
        return [p for p in self.plan if p.night == night]


def recent_start_ns(nights: int, today: date | None = None) -> int:
    """Day 0 of a fleet whose last night's drives were yesterday: UTC midnight `nights` days before `today`
    (default: today, UTC), in ns. So what a simulated fleet saw is "recent" (`changed_tiles ... last_seen >= now() -
    INTERVAL 7 DAY` finds it), and two runs on one day write the same timestamps."""
    day = today if today is not None else datetime.now(UTC).date()
    start = datetime.combine(day - timedelta(days=nights), datetime.min.time(), tzinfo=UTC)
    return int(start.timestamp()) * NS_PER_S


def truth_dir(out: str | Path) -> Path:
    """The ground-truth tree beside a logs folder: `<out>.gt` (changedet.frames.logs.ground_truth_dir's root)."""
    out = Path(out).resolve()
    return out.parent / (out.name + GT_SUFFIX)


# ---------------------------------------------------------------- the scenario


def _drives_per_night(n: int, nights: int) -> list[int]:
    base, extra = divmod(n, nights)
    return [base + (1 if k < extra else 0) for k in range(nights)]


def _on_day(d: Drive, day: int) -> Drive:
    """The same drive moved to fleet day `day` (same time of day)."""
    shift = (day - d.day) * NS_PER_DAY
    move = lambda p: Poses(p.timestamp_ns + shift, p.x, p.y, p.yaw)
    return Drive(drive_id=d.drive_id, true_poses=move(d.true_poses), poses=move(d.poses), lane_ids=d.lane_ids,
                 route=d.route, day=day)


def make_scenario(prior: list[MapElement], lanes: list[Lane], region: Region, base_version: int,
                  cfg: SimulateConfig = SimulateConfig()) -> Scenario:
    """The true world (prior + changes) and the drive plan; see the module docstring."""
    if not lanes:
        raise ValueError(f"region {region.name}: no lane graph to drive on (an OSM import stores roads only); "
                         f"import a source with lanes (av2, lanelet2, opendrive) or a drivable world generated "
                         f"from OSM: `changedet import osm SRC --hd-world --region {region.name}`")
    if not prior:
        raise ValueError(f"region {region.name}: the prior map is empty")
    true_elements, records = apply_world_changes(prior, cfg.n_changes, np.random.default_rng([cfg.seed, 0]),
                                                 cfg.mix, cfg.min_separation_m, lanes=lanes)
    true_lanes = lanes_after(list(lanes), [r.lane_edit for r in records])  # an added lane is driven too
    rng = np.random.default_rng([cfg.seed, 1])
    graph = LaneGraph(true_lanes, cfg.drive)
    per_night = _drives_per_night(cfg.n_drives, cfg.nights)
    n_cover = [round(cfg.changed_share * n) if records else 0 for n in per_night]
    # one round robin over the change sites across all nights, so every site gets its share
    areas = [r.area for r in records]
    covered = plan_traversals(graph, rng, sum(n_cover), cover=GeometryCollection(areas), id_prefix="cov") \
        if sum(n_cover) else []
    plan: list[PlannedDrive] = []
    k_cov = 0
    sid = f"{region.name}-s{cfg.seed}"
    for night, (n, nc) in enumerate(zip(per_night, n_cover), start=1):
        rand = plan_traversals(graph, rng, n - nc, id_prefix="rnd") if n - nc else []
        drives = [(covered[k_cov + j], (k_cov + j) % len(records)) for j in range(nc)] + [(d, None) for d in rand]
        k_cov += nc
        for i, (d, target) in enumerate(drives):
            log_id = f"{sid}-n{night:02d}-{i:03d}"
            plan.append(PlannedDrive(log_id, night, i, _on_day(d, night - 1), target))
    return Scenario(region, base_version, list(prior), true_elements, records, plan, cfg, true_lanes)


def scenario_from_store(store, region: str, cfg: SimulateConfig = SimulateConfig()) -> Scenario:
    """`make_scenario` on the region's current prior in a (read-only is enough) MapStore."""
    reg = store.get_region(region)
    return make_scenario(store.elements(region), store.lanes(region), reg, store.current_version(region), cfg)


# ---------------------------------------------------------------- writing logs and truth


def _iso(ts_ns: int) -> str:
    return datetime.fromtimestamp(ts_ns / NS_PER_S, tz=UTC).isoformat()


def render_drive(scenario: Scenario, p: PlannedDrive, index: WindowIndex | None = None
                 ) -> tuple[np.ndarray, np.ndarray, list[list[tuple[int, np.ndarray, str]]]]:
    """Sensor frames of one planned drive from the TRUE world at its TRUE poses.

    Returns frames (F, 3, H, W) float32, observed (F, H, W) bool and the true ego vectors per frame."""
    cfg = scenario.config
    index = index if index is not None else WindowIndex(scenario.true_elements)
    by_id = {e.id: e for e in scenario.true_elements}
    rng = np.random.default_rng([cfg.seed, 2, p.night, p.index])
    frames, vectors = [], []
    for i in range(len(p.drive)):
        pose = p.drive.true_poses.pose(i)
        vecs = index.query(*pose)
        frames.append(render_frame(vecs, rng, cfg.sensor, pose=pose, dashed=dashed_flags(vecs, by_id)))
        vectors.append([(v.cls, v.pts, v.element_id) for v in vecs])
    f = np.stack(frames)  # (F, 3, H, W)
    obs = np.stack([observed_mask(x) for x in frames])  # (F, H, W)
    return f, obs, vectors


def write_night(scenario: Scenario, out: str | Path, night: int,
                progress: Callable[[str], None] | None = None) -> list[Path]:
    """Write the logs of one night under `out/` and their ground truth under `<out>.gt/`; returns the log folders."""
    out = Path(out)
    index = WindowIndex(scenario.true_elements)
    changes = [r.to_dict() for r in scenario.records]
    written = []
    for p in scenario.night_plan(night):
        frames, obs, vectors = render_drive(scenario, p, index)
        meta = LogMeta(log_id=p.log_id, region=scenario.region.name,
                       vehicle=f"sim-{p.index % scenario.config.fleet_size}",
                       start_time=_iso(int(p.drive.poses.timestamp_ns[0])),
                       extra={"scenario": scenario.scenario_id, "night": night})
        log_dir = write_log(out / p.log_id, meta, p.drive.poses, frames, obs)
        write_ground_truth(log_dir, GroundTruth(log_id=p.log_id, vectors=vectors, true_poses=p.drive.true_poses,
                                                changes=changes))
        written.append(log_dir)
        if progress is not None:
            progress(p.log_id)
    return written


def _feature(geom: BaseGeometry, region: Region, props: dict) -> dict:
    g = shapely.transform(geom, lambda xy: np.column_stack(region.to_wgs84(xy[:, 0], xy[:, 1])))
    gj = json.loads(shapely.to_geojson(g))
    gj = json.loads(json.dumps(gj), parse_float=lambda s: round(float(s), GEOJSON_DECIMALS))
    return {"type": "Feature", "geometry": gj, "properties": props}


def _collection(features: list[dict]) -> str:
    return json.dumps({"type": "FeatureCollection", "features": features}, separators=(",", ":"))


def write_truth(scenario: Scenario, out: str | Path) -> Path:
    """Write the scenario-level ground truth into `<out>.gt/`; returns that folder."""
    d = truth_dir(out)
    d.mkdir(parents=True, exist_ok=True)
    reg = scenario.region
    els = scenario.true_elements
    (d / WORLD_GEOJSON).write_text(_collection([
        _feature(e.geom, reg, {"element_id": e.id, "class": CLASS_NAMES[e.cls], "attrs": e.attrs}) for e in els]))
    (d / CHANGES_GEOJSON).write_text(_collection([
        _feature(r.area, reg, {"change": k, "change_type": r.change_type, "added": r.added, "removed": r.removed,
                               "moved": sorted(r.moved)})
        for k, r in enumerate(scenario.records) if not r.area.is_empty]))
    pq.write_table(pa.table({
        "element_id": pa.array([e.id for e in els], pa.string()),
        "cls": pa.array([e.cls for e in els], pa.int8()),
        "attrs": pa.array([json.dumps(e.attrs, sort_keys=True, default=str) for e in els], pa.string()),
        "wkb": pa.array([shapely.to_wkb(e.geom) for e in els], pa.binary()),
    }), d / WORLD_PARQUET)
    cfg = scenario.config
    info = {
        "scenario": scenario.scenario_id, "region": reg.name, "base_version": scenario.base_version,
        "seed": cfg.seed, "n_changes": cfg.n_changes, "n_drives": cfg.n_drives, "nights": cfg.nights,
        "prior_elements": len(scenario.prior), "true_elements": len(els),
        "changes": [r.to_dict() for r in scenario.records],
        "logs": {str(k): [p.log_id for p in scenario.night_plan(k)] for k in range(1, cfg.nights + 1)},
        "targets": {p.log_id: p.target for p in scenario.plan},
    }
    (d / SCENARIO_FILE).write_text(json.dumps(info, indent=2))
    return d


@dataclass
class SimulationResult:
    scenario: Scenario
    out: Path
    truth: Path
    logs: dict[int, list[Path]]  # night -> log folders written

    def summary(self) -> dict:
        s = self.scenario
        return {"scenario": s.scenario_id, "region": s.region.name, "base_version": s.base_version,
                "out": str(self.out), "ground_truth": str(self.truth),
                "changes": [{"change_type": r.change_type, "added": len(r.added), "removed": len(r.removed),
                             "moved": len(r.moved), "attr_changed": len(r.attr_changed),
                             "area_m2": round(float(r.area.area), 1)} for r in s.records],
                "nights": {str(k): [p.name for p in v] for k, v in self.logs.items()},
                "logs": sum(len(v) for v in self.logs.values()),
                "frames": sum(len(p.drive) for p in s.plan if p.night in self.logs)}


def simulate(store, region: str, out: str | Path, cfg: SimulateConfig = SimulateConfig(),
             nights: list[int] | None = None, progress: Callable[[str], None] | None = None) -> SimulationResult:
    """Scenario from the store's prior, then the logs of `nights` (default all) and the ground truth."""
    scenario = scenario_from_store(store, region, cfg)
    todo = list(range(1, cfg.nights + 1)) if nights is None else sorted(set(nights))
    for k in todo:
        scenario.night_plan(k)  # validates the night number before anything is written
    truth = write_truth(scenario, out)
    logs = {k: write_night(scenario, out, k, progress) for k in todo}
    return SimulationResult(scenario, Path(out), truth, logs)


# ---------------------------------------------------------------- reading the truth back


@dataclass
class TruthChange:
    """A change record as read back from scenario.json (what `changedet.bench.metrics` needs: `.area`)."""

    change_type: str
    area: BaseGeometry
    added: list[str]
    removed: list[str]
    moved: list[str]


def read_truth(out: str | Path) -> dict:
    """scenario.json of a simulated logs folder, with `changes` as TruthChange objects; ValueError when absent."""
    p = truth_dir(out) / SCENARIO_FILE
    if not p.is_file():
        raise ValueError(f"{out}: no scenario ground truth at {p} (was it written by `changedet simulate`?)")
    info = json.loads(p.read_text())
    info["changes"] = [TruthChange(c["change_type"], shapely.from_wkt(c["area_wkt"]), list(c["added"]),
                                   list(c["removed"]), sorted(c["moved"])) for c in info["changes"]]
    return info


def read_true_elements(out: str | Path) -> list[MapElement]:
    """The true world's elements (region frame) of a simulated logs folder."""
    t = pq.read_table(truth_dir(out) / WORLD_PARQUET).to_pydict()
    return [MapElement(id=i, cls=int(c), geom=shapely.from_wkb(w), attrs=json.loads(a))
            for i, c, a, w in zip(t["element_id"], t["cls"], t["attrs"], t["wkb"])]


__all__ = ["PlannedDrive", "Scenario", "SimulateConfig", "SimulationResult", "TruthChange",
           "make_scenario", "read_true_elements", "read_truth", "recent_start_ns", "render_drive", "scenario_from_store", "simulate",
           "truth_dir", "write_night", "write_truth"]
