"""`changedet bench ... / eval / scenario-pictures`: everything scored against the truth."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from changedet.cli.app import app, echo_json, fail, usage


@app.command("eval")
def eval_cmd(pred: Path = typer.Argument(..., help="Predictions JSON (vectors with a 'score')."),
             gt: Path = typer.Argument(..., help="Ground-truth JSON."),
             as_json: bool = typer.Option(False, "--json", help="Print {\"AP\": ..., \"mAP\": ...}.")) -> None:
    """Chamfer AP of predicted map vectors (MapTR nuScenes protocol: 0.5 / 1.0 / 1.5 m)."""
    from changedet.bench.evaljson import EvalJSONError, align, read_samples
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



# What --map takes (mapstore.sources: one reader for every command); an OSM extract becomes a drivable world.
_MAP_HELP = ("AV2 log folder / map JSON, Lanelet2 .osm, OpenDRIVE .xodr / .xodr.gz, OSM extract .osm / .osm.gz / "
             ".pbf or osm:helsinki|osm:kotka, GeoJSON")
bench_app = typer.Typer(help="Benchmarks: model quality on a map, change detection.", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


@bench_app.command("model")
def bench_model_cmd(
    map_path: str = typer.Option(..., "--map", help="AV2 log folder / map JSON, Lanelet2 .osm, "
                                 "OpenDRIVE .xodr / .xodr.gz, GeoJSON, osm:helsinki|osm:kotka|osm:PATH (an .osm / "
                                 ".osm.gz / .pbf extract), procedural[:k]."),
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

    from changedet.bench.model import bench_model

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
                                        "one region): " + _MAP_HELP + ", procedural[:k]."),
    changes: int = typer.Option(..., "--changes", help="World changes to apply (TbV mix)."),
    traversals: int = typer.Option(3, "--traversals", help="Nights; each drives every change site once."),
    seed: int = typer.Option(0, "--seed"),
    frames: str = typer.Option("oracle", "--frames", help="Frame source: oracle or model."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Model checkpoint (default: the shipped one)."),
    vectors: str = typer.Option("priormaskmap", "--vectors", help="With --frames model, the network whose vectors "
                                "build patches: priormaskmap, pgmapnet[:PATH] or dense[:PATH] (PACE stays "
                                "PriorMaskMap's)."),
    backend: str = typer.Option("torch", "--backend", help="With --frames model, the network's inference path: "
                                "torch (the reference), onnx or onnx-int8 (ONNX Runtime, CPU)."),
    random_drives: int = typer.Option(2, "--random-drives", help="Random routes per night (false-alarm control)."),
    duration: float = typer.Option(30.0, "--duration", help="Seconds per drive (2 frames a second; "
                                   "ChangeBenchConfig.duration_s)."),
    mix: Optional[str] = typer.Option(None, "--mix", help="Change types and weights, TYPE=WEIGHT,... (e.g. lane_addition=1,delete_crosswalk=2); default: the TbV mix."),
    keep: Optional[Path] = typer.Option(None, "--keep", help="Keep the store, logs and truth in this folder."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """End to end in a temporary store: import, world changes, drives, nightly runs, apply; metrics vs the truth."""
    import torch

    from changedet.bench.changes import ChangeBenchConfig, run_change_benchmark
    from changedet.frames.descriptions import SpecError
    from changedet.frames.network import INFER_BACKENDS, FrameSourceError
    from changedet.synth.mix import parse_mix

    torch.set_num_threads(1)
    if backend not in INFER_BACKENDS:
        usage(f"--backend must be one of {', '.join(INFER_BACKENDS)}, got {backend!r}")
    if backend != "torch" and frames != "model":
        usage(f"--backend {backend} needs --frames model (the oracle runs no network)")
    if random_drives < 0:
        fail(f"--random-drives must be >= 0, got {random_drives}")
    try:
        bench_cfg = ChangeBenchConfig(random_drives_per_night=random_drives, duration_s=duration,
                                      mix=parse_mix(mix) if mix is not None else None)
        res = run_change_benchmark(map_paths if len(map_paths) > 1 else map_paths[0], changes, traversals, seed,
                                   frames, bench_cfg,
                                   checkpoint=checkpoint, workdir=keep, vectors=vectors, backend=backend)
    except SpecError as e:  # raised before anything is simulated
        usage(str(e))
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


@bench_app.command("bootstrap")
def bench_bootstrap_cmd(
    map_path: str = typer.Option(..., "--map", help="The true world: " + _MAP_HELP + ", procedural[:k]. "
                                 "The store gets its SD layer only."),
    nights: int = typer.Option(3, "--nights", help="Nights of drives (one nightly run each)."),
    drives: int = typer.Option(8, "--drives", help="Random drives a night."),
    duration: float = typer.Option(30.0, "--duration", help="Seconds per drive (2 frames a second)."),
    seed: int = typer.Option(0, "--seed"),
    model: Optional[str] = typer.Option(None, "--model", help="pgmapnet:PATH for another PGMapNet checkpoint "
                                        "(default: the shipped one)."),
    vectors: Optional[str] = typer.Option(None, "--vectors", help="The network whose vectors map the region: "
                                          "pgmapnet[:PATH] (default) or dense[:PATH] (the sensor alone; default "
                                          "models/weights/dense_tiny.pt). PACE stays PriorMaskMap's."),
    out: Optional[Path] = typer.Option(None, "--out", help="Folder for the store, logs and truth (default: a temporary one)."),
    verbose: bool = typer.Option(False, "--verbose", help="Show Prefect's own logs."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Map a region with no HD map from its SD layer and nights of drives; the map's mAP against the truth each night."""
    import tempfile

    from rich.console import Console

    from changedet.bench.bootstrap import BootstrapRunConfig, run_bootstrap
    from changedet.bench.changes import read_map_source
    from changedet.cli.app import _quiet_prefect
    from changedet.frames.descriptions import SpecError
    from changedet.frames.network import FrameSourceError
    from changedet.frames.sources import bootstrap_model
    from flows.nightly import run_nightly

    _quiet_prefect(verbose)
    if model is not None and vectors is not None:
        usage("--model pgmapnet:PATH is --vectors pgmapnet:PATH: give one of them")
    if vectors is not None:
        try:
            model = bootstrap_model(vectors)
        except SpecError as e:
            usage(str(e))
    try:
        cfg = BootstrapRunConfig(nights=nights, drives_per_night=drives, duration_s=duration, seed=seed)
        truth = read_map_source(map_path, "bootstrap")
        with tempfile.TemporaryDirectory(prefix="changedet-bootstrap-") as tmp:
            res = run_bootstrap(run_nightly, truth, out or tmp, cfg, model=model, console=Console(stderr=True, quiet=as_json))
    except (ValueError, FileNotFoundError, FrameSourceError) as e:
        fail(str(e))
    if as_json:
        echo_json(res)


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

    from changedet.bench.model import DEFAULT_CHECKPOINT
    from changedet.bench.val_pictures import ValPictureConfig, save_val_pictures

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
