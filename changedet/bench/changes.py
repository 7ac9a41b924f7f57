"""End-to-end change-detection benchmark: a real map, world changes, a fleet, nightly runs, metrics.

`run_change_benchmark(map_source, n_changes, traversals, seed, frames)` does, in a temporary store:

  1. import the map (an AV2 log folder / map JSON, a Lanelet2 .osm, a GeoJSON file, osm:helsinki /
     osm:kotka, procedural[:k]; several sources go into ONE region, reprojected into the first's frame);
  2. apply `n_changes` real-world changes (TbV mix by default) to make the true world and plan the fleet
     (`changedet.synth.simulate`): `traversals` nights, each with one drive over every change site
     (round robin) plus `random_drives_per_night` random routes, so every change is traversed at least
     `traversals` times, once per night, and the random routes are the false-alarm control;
  3. per night: write that night's logs, then the nightly steps as plain functions (`changedet.night`:
     discover, run_log per log with the chosen frame source, merge, decide / patch / vet, auto-apply of
     the approved patches);
  4. score against the truth (`changedet.bench.metrics`): tile precision / recall / F1 of changed tiles, event
     recall and delay in traversals, false updates, chamfer AP in the changed areas of the map before
     (copy-prior) and after the update, patch geometry error and retire accuracy.

With `frames="model"`, `vectors` picks the network whose vectors build the patches: "priormaskmap" (the
one that also gives PACE), "pgmapnet" / "pgmapnet:PATH" (`changedet.frames.pg_source.PGFrameSource`) or
"dense" / "dense:PATH" (`changedet.frames.dense_source.DenseFrameSource`, the sensor alone); PACE still from
PriorMaskMap. The patch geometry error is also reported under a key naming that source,
``patch_geometry_error_<source>`` (source "oracle" with oracle frames), so runs with either compare.

It returns one JSON-able dict (the CLI `changedet bench changes` prints it). Nothing outside the
temporary folder is written unless `workdir` is given (then the store, logs and truth stay there).
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import shapely

from changedet.bench import metrics as M
from changedet.decide import MODEL_DECISION, DecisionConfig, default_decision
from changedet.frames.descriptions import PRIORMASKMAP, SpecError, parse_spec, spec_words
from changedet.frames.network import InferConfig, ModelFrameSource
from changedet.frames.snapshot import PriorSnapshot
from changedet.frames.sources import make_source, network_source
from changedet.night import NightConfig, discover_logs, merge_results, run_log, tile_states, update_region
from changedet.patches.build import patch_config_for_source
from changedet.patches.lifecycle import list_patches
from changedet.synth.drives import DriveConfig
from changedet.synth.mix import ChangeMix
from changedet.synth.simulate import SimulateConfig, make_scenario, write_night, write_truth
from mapstore.importers import ImportResult, drop_copies, reproject
from mapstore.store import MapStore

REGION = "bench"
VECTOR_SOURCES = tuple(spec_words())  # --vectors: priormaskmap, pgmapnet, dense (also pgmapnet:PATH, dense:PATH)


@dataclass(frozen=True)
class ChangeBenchConfig:
    random_drives_per_night: int = 2  # random routes per night besides one drive per change site: they mostly
    #                                   see unchanged streets (the false-update control)
    duration_s: float = 30.0  # one drive: 60 frames at 2 Hz, ~250 m of street past a change and beyond
    #                           (SimulateConfig's default drive)
    mix: ChangeMix | None = None  # None: the TbV default mix (changedet.synth.mix.default_mix)
    drivable_margin_m: float = 5.0  # world changes only on elements within this of a lane centreline (a lane's
    #                                 dividers are ~1.75 m from it): roads without a lane graph (Lanelet2 maps
    #                                 have some) are never driven, so a change there could not be found
    scenario_tries: int = 5  # scenario seeds tried when a change cannot be driven over (see _scenario)
    scenario_seed_step: int = 1000  # the k-th retry uses seed + k * 1000 (far from the seeds a user walks)
    min_separation_m: float = 30.0  # change areas at least this far apart (SimulateConfig default)
    night: NightConfig = field(default_factory=lambda: NightConfig(auto_apply=True))  # nightly stages, auto-apply
    decision: DecisionConfig | None = None  # the decisions (replaces night.decision); None: the frame source's
    #                                         default (changedet.decide.default_decision); MODEL_DECISION for the
    #                                         preset calibrated for network frames
    metrics: M.MetricsConfig = field(default_factory=M.MetricsConfig)
    quality: M.QualityConfig = field(default_factory=M.QualityConfig)
    # the targets (issue 6, "Targets"); the oracle's F1 target separates aggregation from the network
    target_f1_model: float = 0.90
    target_f1_oracle: float = 0.98
    target_false_update_share: float = 0.01
    target_ap_gain_points: float = 20.0
    target_geom_median_m: float = 0.3


# ---------------------------------------------------------------- the map


def read_map_source(source: str, region: str = REGION) -> ImportResult:
    """An ImportResult (region frame, elements, lanes) from anything `changedet import` reads, or procedural[:k].

    The format is `mapstore.sources.detect_format`'s (every command reads maps the same way); an OSM extract
    (osm:NAME, .osm, .osm.gz, .pbf) becomes the drivable world the scenario engine builds from it. ValueError
    naming the source when it is missing, of an unknown format, or has no lanes to drive on."""
    from mapstore.sources import detect_format, read_source

    text = str(source)
    if text.startswith("procedural"):
        from changedet.synth.dataset import procedural_worlds
        from changedet.synth.procedural import procedural_world
        from mapstore.crs import tmerc_region

        if ":" in text:  # procedural:k - the k-th training variant (changedet.synth.dataset)
            k, worlds = int(text.split(":")[1]), procedural_worlds()
            if not 0 <= k < len(worlds):
                raise ValueError(f"{text}: procedural world index must be in 0..{len(worlds) - 1}")
            w = worlds[k]
        else:  # the default junction world
            w = procedural_world()
        return ImportResult(tmerc_region(region, 24.94, 60.17), w.elements, w.lanes, source=text)
    fmt = detect_format(text)
    if fmt == "osm":
        from changedet.synth.osm_world import build_osm_world, osm_source

        reg, w = build_osm_world(osm_source(text) if text.startswith("osm:") else Path(text), region)
        return ImportResult(reg, w.elements, w.lanes, w.sd_roads, source=text)
    if fmt == "geojson":
        from mapstore.crs import utm_region_at
        from mapstore.elements import DIVIDER, Lane
        from mapstore.geojson_io import geojson_centroid

        res = read_source(text, region, fmt, geojson_region=utm_region_at(region, *geojson_centroid(text)))
        if not res.lanes:  # drives follow the dividers of a map without a lane graph
            res = replace(res, lanes=[Lane(id=f"lane:{e.id}", centerline=e.geom) for e in res.elements
                                      if e.cls == DIVIDER])
    else:
        res = read_source(text, region, fmt)
    if not res.lanes:
        raise ValueError(f"{text}: the map has no lanes to drive along")
    return res


def import_sources(store: MapStore, sources: Sequence[str], region: str = REGION) -> int:
    """Import every source into `region` (later ones reprojected into the first's frame); the map version."""
    if not sources:
        raise ValueError("no map source given")
    version = 0
    for src in sources:
        res = read_map_source(src, region)
        existing = {r.name: r for r in store.regions()}.get(region)
        if existing is not None and existing != res.region:
            res = reproject(res, existing)
        if existing is not None:  # overlapping maps (AV2 logs) repeat their shared elements under other ids
            res, _ = drop_copies(res, store.elements(region))
        version = store.import_result(res, region=region)
    return version


# ---------------------------------------------------------------- the run


def _simulate_config(n_changes: int, traversals: int, seed: int, cfg: ChangeBenchConfig) -> SimulateConfig:
    per_night = n_changes + cfg.random_drives_per_night
    share = n_changes / per_night if per_night else 0.0  # round(share * per_night) == n_changes exactly
    return SimulateConfig(n_changes=n_changes, n_drives=traversals * per_night, nights=traversals, seed=seed,
                          changed_share=share, min_separation_m=cfg.min_separation_m, mix=cfg.mix,
                          drive=DriveConfig(duration_s=cfg.duration_s))


def split_drivable(prior: list, lanes: list, margin: float) -> tuple[list, list]:
    """(elements within `margin` of a lane centreline, the others): world changes go only where drives go."""
    if not lanes:
        return list(prior), []
    cl = shapely.union_all(np.array([ln.centerline for ln in lanes], dtype=object)).buffer(margin)
    near = shapely.intersects(np.array([e.geom for e in prior], dtype=object), cl)
    return [e for e, k in zip(prior, near) if k], [e for e, k in zip(prior, near) if not k]


def _scenario(prior, lanes, region, base_version: int, n_changes: int, traversals: int, seed: int,
              cfg: ChangeBenchConfig):
    """make_scenario with the benchmark's seed; when no drive can be planned over one of the changes (a change
    next to the edge of a cropped map, where every route dead-ends before it), the next scenario seed
    (seed + k * `scenario_seed_step`) is tried, up to `scenario_tries` times. -> (scenario, seed used)."""
    drivable, rest = split_drivable(prior, lanes, cfg.drivable_margin_m)
    err: ValueError | None = None
    for k in range(cfg.scenario_tries):
        s = seed + k * cfg.scenario_seed_step
        try:
            sc = make_scenario(drivable, lanes, region, base_version, _simulate_config(n_changes, traversals, s, cfg))
        except ValueError as e:
            if "could not plan a traversal" not in str(e):
                raise
            err = e
            continue
        # the elements no lane reaches are part of both worlds, unchanged
        return replace(sc, prior=list(prior), true_elements=list(sc.true_elements) + rest), s
    raise ValueError(f"no scenario with drives over every change in {cfg.scenario_tries} seeds from {seed}: {err}")


def _states(store: MapStore, region: str, which: tuple[str, ...]) -> set[int]:
    return {s["tile_id"] for s in tile_states(store, region) if s["state"] in which}


def vector_source(frames: str, vectors: str, checkpoint: str | Path | None = None, seed: int = 0,
                  backend: str = "torch"):
    """(frame source, name of the vector source) for `frames` ("model" | "oracle") and `vectors`
    ("priormaskmap" | "pgmapnet[:PATH]" | "dense[:PATH]", changedet.frames.descriptions), the network on
    inference path `backend` (`InferConfig.backend`); SpecError for an unknown `vectors`, ValueError for an
    impossible choice."""
    parsed = parse_spec(vectors, "--vectors")
    if parsed is None and vectors != PRIORMASKMAP.spec:
        raise SpecError(f"--vectors must be one of {', '.join(spec_words(with_path=True))}, got {vectors!r}")
    if parsed is None:
        source = make_source(frames, checkpoint, seed, backend)
        return source, ("oracle" if frames == "oracle" else PRIORMASKMAP.vectors)
    desc, path = parsed
    if frames != "model":
        raise ValueError(f"--vectors {vectors}: {desc.title} vectors need --frames model (got --frames {frames})")
    return network_source(desc, path, checkpoint, InferConfig(backend=backend)), desc.vectors


def run_change_benchmark(map_source: str | Sequence[str], n_changes: int, traversals: int, seed: int = 0,
                         frames: str = "oracle", cfg: ChangeBenchConfig = ChangeBenchConfig(),
                         checkpoint: str | Path | None = None, workdir: str | Path | None = None,
                         vectors: str = "priormaskmap", backend: str = "torch") -> dict[str, Any]:
    """The whole benchmark (module docstring); returns the metrics as a JSON-able dict."""
    if n_changes < 0:
        raise ValueError(f"--changes must be >= 0, got {n_changes}")
    if traversals < 1:
        raise ValueError(f"--traversals must be >= 1, got {traversals}")
    sources = [map_source] if isinstance(map_source, str) else list(map_source)
    source, vectors_name = vector_source(frames, vectors, checkpoint, seed, backend)
    if isinstance(source, ModelFrameSource):
        source.check()  # a missing checkpoint fails before anything is simulated
    decision = cfg.decision if cfg.decision is not None else default_decision(source.name)
    cfg = replace(cfg, night=replace(cfg.night, decision=decision,
                                     patch=replace(cfg.night.patch, retire_by_vectors=patch_config_for_source(source.name)
                                                   .retire_by_vectors)))
    if workdir is not None:
        Path(workdir).mkdir(parents=True, exist_ok=True)
        res = _run(sources, n_changes, traversals, seed, frames, source, cfg, Path(workdir))
    else:
        with tempfile.TemporaryDirectory(prefix="changedet-bench-") as tmp:
            res = _run(sources, n_changes, traversals, seed, frames, source, cfg, Path(tmp))
    g = res["patch_geometry_error"]
    res["vectors"] = vectors_name
    res["decision"] = {"preset": _preset_name(decision),
                       "vote_share": decision.vote_share, "min_err_mass": decision.min_err_mass,
                       "err_cell_level": decision.err_cell_level, "vec_min_m": decision.vec_min_m,
                       "vec_share": decision.vec_share, "elem_vote_share": decision.elem_vote_share,
                       "elem_min_mass": decision.elem_min_mass}
    res[f"patch_geometry_error_{vectors_name}"] = {k: g[k] for k in ("median_m", "p90_m", "n", "unmatched")}
    res[f"patch_geometry_error_built_{vectors_name}"] = {k: res["patch_geometry_error_built"][k]
                                                         for k in ("median_m", "p90_m", "n", "unmatched")}
    return res


def _preset_name(decision: DecisionConfig) -> str:
    """"oracle" / "model" for the two presets of changedet.decide, "custom" for any other config."""
    return {DecisionConfig(): "oracle", MODEL_DECISION: "model"}.get(decision, "custom")


def _run(sources: list[str], n_changes: int, traversals: int, seed: int, frames: str, source,
         cfg: ChangeBenchConfig, work: Path) -> dict[str, Any]:
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    logs = work / "logs"
    with MapStore.open(work / "bench.duckdb") as store:
        base_version = import_sources(store, sources, REGION)
        region = store.get_region(REGION)
        prior, lanes = store.elements(REGION), store.lanes(REGION)
        scenario, scenario_seed = _scenario(prior, lanes, region, base_version, n_changes, traversals, seed, cfg)
        write_truth(scenario, logs)
        timings["import_and_plan"] = time.perf_counter() - t0
        timings.update(simulate=0.0, process=0.0, merge=0.0, decide_patch_vet_apply=0.0)
        traversal_tiles: list[set[int]] = []
        voting_tiles: list[set[int]] = []  # per traversal: tiles it saw well enough to vote on (changedet.decide)
        changed_after: list[set[int]] = []
        detected: set[int] = set()
        n_frames = 0
        nights = []
        for k in range(1, scenario.config.nights + 1):
            t = time.perf_counter()
            write_night(scenario, logs, k)
            timings["simulate"] += time.perf_counter() - t
            t = time.perf_counter()
            disc = discover_logs(store, logs)
            snap = PriorSnapshot.from_store(store, REGION, context=source.needs_context)
            results = [run_log(snap, p, source, cfg.night.evidence, cfg.night.infer) for p in disc.pending]
            timings["process"] += time.perf_counter() - t
            t = time.perf_counter()
            outcomes = merge_results(store, results)
            timings["merge"] += time.perf_counter() - t
            t = time.perf_counter()
            upd = update_region(store, REGION, cfg.night, new_logs=any(o.status == "ingested" for o in outcomes))
            timings["decide_patch_vet_apply"] += time.perf_counter() - t
            before = changed_after[-1] if changed_after else set()
            flagged = _states(store, REGION, ("changed", "patched"))
            detected |= flagged
            done = [r for r in sorted(results, key=lambda r: r.log_id) if r.evidence is not None]
            for j, r in enumerate(done):  # decisions run once a night: its traversals count up to its end
                traversal_tiles.append({int(x) for x in r.evidence.tile_ids})
                voting_tiles.append(_voting_tiles(r.evidence, cfg.night.decision))
                changed_after.append(flagged if j == len(done) - 1 else before)
                n_frames += r.evidence.frames
            nights.append({"night": k, "logs": len(results),
                           "ingested": sum(o.status == "ingested" for o in outcomes),
                           "quarantined": sum(o.status == "quarantined" for o in outcomes),
                           "patches_built": len(upd.built), "patches_applied": len(upd.applied),
                           "conflicts": len(upd.conflicts), "flagged_tiles": len(flagged),
                           "version_after": upd.version_after})
        t = time.perf_counter()
        patches = list_patches(store, REGION)
        current = store.elements(REGION)
        observed = set().union(*traversal_tiles)  # from the evidence itself: a patch resets its tiles' rows
        final_states = {s["tile_id"]: s["state"] for s in tile_states(store, REGION)}
        versions = store.current_version(REGION)
    res = score(scenario, prior, current, lanes, patches, detected, traversal_tiles, changed_after, observed, cfg,
                voting_tiles)
    timings["metrics"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    targets = cfg.target_f1_oracle if frames == "oracle" else cfg.target_f1_model
    res.update({
        "map": sources if len(sources) > 1 else sources[0], "frames": frames, "seed": seed,
        "scenario_seed": scenario_seed, "random_drives_per_night": cfg.random_drives_per_night,
        "elements_off_the_lane_graph": len(split_drivable(prior, lanes, cfg.drivable_margin_m)[1]),
        "changes_requested": n_changes, "traversals": traversals, "nights": nights,
        "logs": sum(n["logs"] for n in nights), "frames_total": n_frames,
        "prior_elements": len(prior), "current_elements": len(current), "map_version": versions,
        "base_version": base_version,
        "final_tile_states": {s: sum(v == s for v in final_states.values()) for s in sorted(set(final_states.values()))},
        "timings_s": {k: round(v, 2) for k, v in timings.items()},
    })
    res["targets"] = target_check(res, targets, cfg)
    return res


def _voting_tiles(ev, dcfg) -> set[int]:
    """Tiles a traversal observed well enough to cast a vote (cells seen, occupied mass: changedet.decide)."""
    occ = np.asarray(ev.tile_err_mass) + np.asarray(ev.tile_rel_mass)
    ok = (np.asarray(ev.tile_cells_observed) >= dcfg.min_cells_observed) & (occ >= dcfg.min_occupied_mass)
    return {int(t) for t in np.asarray(ev.tile_ids)[ok]}


def score(scenario, prior, current, lanes, patches, detected: set[int], traversal_tiles: list[set[int]],
          changed_after: list[set[int]], observed: set[int], cfg: ChangeBenchConfig = ChangeBenchConfig(),
          voting_tiles: list[set[int]] | None = None) -> dict[str, Any]:
    """All metrics of one finished run against the scenario's truth (see `changedet.bench.metrics`)."""
    records = scenario.records
    ev_tiles = M.event_tiles(records, cfg.metrics, prior, scenario.true_elements)
    truth, ignore = M.truth_tiles(records, cfg.metrics, prior, scenario.true_elements)
    tiles = M.tile_scores(detected, truth, ignore)
    area_truth, area_ignore = M.truth_tiles(records, cfg.metrics)  # ungraded: every tile the change area covers
    tiles_area = M.tile_scores(detected, area_truth, area_ignore)
    events = M.event_detection(ev_tiles, traversal_tiles, changed_after)
    applied = [p for p in patches if p.status == "applied"]
    modified = M.modified_tiles(applied, cfg.quality)
    unchanged = observed - truth - ignore
    fu = M.false_update_share(modified, truth, observed, ignore)
    windows = M.change_windows([r.area for r in records], lanes, cfg.quality)
    poses = [p for w in windows for p in w]
    quality = M.map_quality(prior, current, scenario.true_elements, poses)
    area_quality = M.change_area_quality(prior, current, scenario.true_elements, [r.area for r in records], windows,
                                         cfg.quality)
    per_change = []
    for i, (r, w, d) in enumerate(zip(records, windows, events.delays)):
        q = M.change_area_quality(prior, current, scenario.true_elements, [r.area], [w], cfg.quality) if w else None
        per_change.append({"change_type": r.change_type, "added": len(r.added), "removed": len(r.removed),
                           "moved": len(r.moved), "area_m2": round(float(r.area.area), 1),
                           "traversals_planned": sum(p.target == i for p in scenario.plan),
                           "traversals_voting": None if voting_tiles is None else
                           sum(bool(ev_tiles[i] & v) for v in voting_tiles),
                           "detected_after_traversals": d, "windows": len(w),
                           "area_mAP_present_copy_prior": _r(q, "copy_prior"),
                           "area_mAP_present_updated": _r(q, "updated")})
    removed = {i for r in records for i in r.removed}
    retired_ids = {op.element_id for p in applied for op in p.ops if op.kind == "retire"}
    ops = {k: sum(op.kind == k for p in applied for op in p.ops) for k in ("add", "retire", "replace")}
    return {
        "changes": per_change,
        "tiles": tiles.to_dict() | {"truth": len(truth), "ignored": len(ignore), "detected": len(detected),
                                    "truth_ids": sorted(truth), "ignored_ids": sorted(ignore),
                                    "observed_ids": sorted(observed)},
        "tiles_ungraded_truth": tiles_area.to_dict() | {"truth": len(area_truth), "ignored": len(area_ignore)},
        "events": events.to_dict(),
        "false_updates": {"share": fu, "modified_tiles": len(modified),
                          "modified_unchanged_tiles": len(modified & unchanged), "unchanged_tiles": len(unchanged),
                          "observed_tiles": len(observed)},
        "patches": {"built": len(patches),
                    "by_status": {s: sum(p.status == s for p in patches) for s in sorted({p.status for p in patches})},
                    "applied_ops": ops},
        "retired_truly_removed": {"removed_in_truth": len(removed), "retired": len(retired_ids & removed)},
        "map_quality": _compact_quality(quality),
        "change_area_quality": _compact_quality(area_quality),
        "patch_geometry_error": M.patch_geometry_error(applied, scenario.true_elements, cfg.quality),
        # every built patch as stored, whatever vetting decided: compares the vector sources without the vetting
        "patch_geometry_error_built": M.patch_geometry_error(patches, scenario.true_elements, cfg.quality),
        "retire_accuracy": M.retire_accuracy(applied, scenario.true_elements, cfg.quality),
    }


def _r(q: dict[str, Any] | None, key: str) -> float | None:
    v = None if q is None or q.get(key) is None else q[key]["mAP_present"]
    return None if v is None else round(v, 4)


def _compact_quality(q: dict[str, Any]) -> dict[str, Any]:
    """mAP (all classes, and over the classes with truth) and per class AP / precision / recall of both maps."""
    if not q["windows"]:
        return q

    def per_class(r):
        return {name: {"AP": round(v["mean"], 4), "precision": round(v["precision"], 4),
                       "recall": round(v["recall"], 4)} for name, v in r["AP"].items()}
    gp = q["gain_points_present"]
    return {"windows": q["windows"], "ground_truth": q["updated"]["gts"],
            "copy_prior_mAP": round(q["copy_prior"]["mAP"], 4), "updated_mAP": round(q["updated"]["mAP"], 4),
            "gain_points": round(q["gain_points"], 2),
            "copy_prior_mAP_present": _r(q, "copy_prior"), "updated_mAP_present": _r(q, "updated"),
            "gain_points_present": None if gp is None else round(gp, 2),
            "copy_prior_AP": per_class(q["copy_prior"]), "updated_AP": per_class(q["updated"])}


def target_check(res: dict[str, Any], f1_target: float, cfg: ChangeBenchConfig = ChangeBenchConfig()
                 ) -> dict[str, Any]:
    """The issue's targets against one result: value, target and whether it is met (None: not measurable)."""
    def row(value, target, ok):
        return {"value": value, "target": target, "met": None if value is None else bool(ok)}
    q, qa, g = res["map_quality"], res["change_area_quality"], res["patch_geometry_error"]
    gain, gain_area, med = q.get("gain_points"), qa.get("gain_points_present"), g.get("median_m")
    return {
        "tile_f1": row(res["tiles"]["f1"], f">= {f1_target}", res["tiles"]["f1"] >= f1_target),
        "false_update_share": row(res["false_updates"]["share"], f"<= {cfg.target_false_update_share}",
                                  res["false_updates"]["share"] <= cfg.target_false_update_share),
        "window_ap_gain_points": row(gain, f">= {cfg.target_ap_gain_points}",
                                     gain is not None and gain >= cfg.target_ap_gain_points),
        "change_area_ap_gain_points": row(gain_area, f">= {cfg.target_ap_gain_points}",
                                          gain_area is not None and gain_area >= cfg.target_ap_gain_points),
        "patch_geometry_median_m": row(med, f"<= {cfg.target_geom_median_m}",
                                       med is not None and med <= cfg.target_geom_median_m),
    }


__all__ = [
    "REGION",
    "VECTOR_SOURCES",
    "ChangeBenchConfig",
    "import_sources",
    "read_map_source",
    "run_change_benchmark",
    "score",
    "split_drivable",
    "target_check",
    "vector_source",
]
