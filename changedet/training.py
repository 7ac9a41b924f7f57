"""Training glue: a config name and a model variant -> datasets -> models.train -> checkpoint + JSON.

`run_training` trains on the geography-split train set (OSM-generated + procedural worlds; cached
base frames, fresh biased priors each epoch), writes the shipped weights to `out` (model weights and
config only, a few MB), the loss CSV and loss-curve PNG beside them, the resume state under
``project_data_dir()/runs/<out stem>/``, then validates on the real HD maps (mixed bias) and
writes ``<out>.json``: config, data, steps, seed, validation mAP, training time.

The model is any name of changedet.frames.model_zoo (PriorMaskMap and its Table 4 ablations, the baselines,
PGMapNet and its Table 2 ablations, the dense perception network "dense"); the checkpoint's meta records it
("model", "family", "range"). The dense network trains on the same frames with its dense losses
(models.dense_losses) and reads only their sensor.
PGMapNet trains on the same cached frames (on its range's grid) with its SD-map and memory rasters
made at batch time (changedet.synth.pg_inputs: jittered SD, simulated memory) and its own loss.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

import torch

from changedet.bench.model import BenchConfig, score_set, summary_row
from changedet.frames.model_zoo import (
    AnyConfig,
    build_network,
    load_network,
    loss_function,
    network_grid,
    parse_model,
    reads_sd_inputs,
    spec_of,
)
from changedet.paths import project_data_dir
from changedet.sensor.randomize import SensorRandomization
from changedet.synth.dataset import DatasetConfig, NightlyPriorMix, build_split, validation_maps
from changedet.synth.pg_inputs import PGInputConfig, build_pg_split
from changedet.synth.style import StyleConfig
from models.config import ModelConfig
from models.losses import pace_stage_losses
from models.priormaskmap import PACEStage
from models.train import TrainConfig, config_to_dict, plot_losses, read_checkpoint, save_weights, train

STAGES: tuple[str, ...] = ("full", "pace")  # the whole network, or encoder + PACE alone (PACE-first stage)
PACE_STAGE_BATCH = 16  # ours: the PACE stage's batch (a dense head alone: 4x the full network's batch of 4)

# The nightly recipe's training geography: the OSM extracts of the shared data (towns in six countries,
# drawn by our generator), five of them as OpenDRIVE networks (drawn by SUMO's junction model: another
# drawing style), Kotka and the procedural junctions. Held out of training: Helsinki (the demo's world, so
# the demo runs on geography the network never saw) and Moscow (the town the recipe is chosen on).
NIGHTLY_WORLDS: tuple[str, ...] = (
    "osm:kotka", "osm:osm/bautzen.osm", "osm:osm/berlin-siegessaeule.osm.gz", "osm:osm/krems.osm.gz",
    "osm:osm/monaco.osm.gz", "osm:osm/north-bayreuth.osm.gz", "osm:osm/andorra.osm.pbf",
    "opendrive/bautzen.xodr.gz", "opendrive/berlin-siegessaeule.xodr.gz", "opendrive/krems.xodr.gz",
    "opendrive/monaco.xodr.gz", "opendrive/north-bayreuth.xodr.gz", "procedural")
# ours: shares of the training frames, more for the bigger towns (0.52 OSM, 0.33 OpenDRIVE, 0.15 procedural)
NIGHTLY_WORLD_WEIGHTS: tuple[float, ...] = (0.08, 0.04, 0.05, 0.09, 0.09, 0.09, 0.08,
                                            0.05, 0.06, 0.07, 0.07, 0.08, 0.15)
HELD_OUT_WORLDS: tuple[str, ...] = ("osm:helsinki", "osm:osm/moscow.osm.gz")


@dataclass(frozen=True)
class Recipe:
    """What a training run learns from: its data (worlds, prior mix) and its PACE labels."""

    name: str
    data: DatasetConfig
    pace_tolerance_cells: int = 0  # models.pace.tolerant_pace_labels; 0 and 0 = the paper's Eq. 2
    pace_ignore_cells: int = 0
    pace_err_weight: float = 1.0  # ModelConfig.pace_err_weight
    pg: PGInputConfig = PGInputConfig()  # PGMapNet's training memory (validation: always the default simulation)


RECIPES: dict[str, Recipe] = {
    # the seed paper's: Syn-D-Maps topology bias on every prior, strict Eq. 2 labels (the shipped checkpoints)
    "paper": Recipe("paper", DatasetConfig()),
    # what the network meets at night: mostly correct priors, local changes, more towns, tolerant labels
    # (1 cell = 0.3 m reliable, 1 more cell ignored, so a 0.6 m shift is erroneous) and erroneous cells
    # weighted 4x (measured: with weight 1, 2 ignore cells and half the priors clean, PACE learnt to call no
    # cell erroneous: no changed training tile got any erroneous mass)
    # Local changes are made to the world the sensor sees (world_side 1): made to the prior, they leave a
    # kink in it that PACE learnt to spot instead of reading the sensor (it then found 94 % of prior-side
    # re-stripings on held-out frames and none of a scenario's, where the prior is a clean old map)
    "nightly": Recipe("nightly", DatasetConfig(prior_mix="nightly", train_worlds=NIGHTLY_WORLDS,
                                               train_world_weights=NIGHTLY_WORLD_WEIGHTS,
                                               nightly=NightlyPriorMix(world_side=1.0),
                                               # lines close together, as real maps draw them
                                               train_style=StyleConfig(),
                                               # a sensor drawn per frame: the real lidars' range (issue 28)
                                               sensor_randomization=SensorRandomization()), 1, 1, 4.0,
                      # PGMapNet: the first night (no memory) in 40 % of the samples, and a memory with the
                      # errors of the store's fused predictions (part-seen lines, lines drawn a lane off); 30 %
                      # of the SD layers unshifted (a well-aligned OSM layer: SD anchors worth keeping)
                      PGInputConfig(mem_p_empty=0.4, mem_p_cut=0.3, mem_p_spurious=0.1, sd_p_exact=0.3)),
}


@dataclass(frozen=True)
class RunConfig:
    train_frames: int = 6000  # ours: base frames cached for training (~1 min per 3000 on one core)
    val_frames: int = 160  # ours: 40 per real map (3 AV2 logs + Lanelet2)
    train_seed: int = 0  # seeds of the train and val frames (val differs so no frame repeats)
    val_seed: int = 1000
    threads: int = 1  # torch threads: this machine's 2 cores are shared


def side_paths(out: Path) -> dict[str, Path]:
    out = Path(out)
    # keyed by the whole path: two runs writing checkpoints of the same name in different folders
    # (models/weights/priormaskmap_tiny.pt, data/ft/priormaskmap_tiny.pt) must not resume each other
    tag = hashlib.sha1(str(out.resolve()).encode()).hexdigest()[:8]
    run_dir = project_data_dir() / "runs" / f"{out.stem}-{tag}"
    return {"csv": out.with_suffix(".loss.csv"), "png": out.with_suffix(".loss.png"), "json": out.with_suffix(".json"),
            "resume": run_dir / "resume.pt"}


def validate(out: Path, run: RunConfig = RunConfig(), data_cfg: DatasetConfig = DatasetConfig(),
             bias: str = "mixed", pg_cfg: PGInputConfig = PGInputConfig()) -> dict:
    """Score the checkpoint `out` on the real-map validation set."""
    model, _, _ = load_network(out)
    if reads_sd_inputs(model):
        val = build_pg_split("val", run.val_frames, run.val_seed, bias, False, network_grid(model), data_cfg, pg_cfg)
    else:
        val = build_split("val", run.val_frames, run.val_seed, bias, data_cfg)
    return score_set(model, val, BenchConfig())


def run_training(config: str = "tiny", variant: str = "priormaskmap", out: Path | str = "model.pt",
                 steps: int | None = None, minutes: float | None = None, run: RunConfig = RunConfig(),
                 data_cfg: DatasetConfig = DatasetConfig(), train_cfg: TrainConfig | None = None,
                 do_validate: bool = True, progress: bool = True, range_name: str = "60x30",
                 model_cfg: AnyConfig | None = None, pg_cfg: PGInputConfig = PGInputConfig(),
                 init: Path | str | None = None, stage: str = "full",
                 pace_labels: tuple[int, int, float] | None = None, device: str = "cpu",
                 paint_context: bool = False, kerb_context: bool = False) -> dict:
    """Train (resuming if a resume file exists), save weights, validate, write the JSON; returns it.

    variant: a model name (changedet.frames.model_zoo, ablations included); range_name: PGMapNet's range;
    model_cfg: a config to use instead of the named one (tests: a smaller network); init: a checkpoint
    of the same model to start from (fine-tuning: its weights, a fresh optimizer and schedule; the
    JSON records it and the total steps); stage: "full" or "pace" (encoder + PACE alone, PACE_STAGE_BATCH);
    pace_labels: (tolerance cells, ignore cells, erroneous weight) of the PACE loss, set on the network's
    config (a recipe's); device: "cpu" or "cuda" (mixed precision), for a run that makes its own TrainConfig;
    paint_context, kerb_context: give an --init checkpoint without them PACE's paint- / kerb-context input
    (`widen_context`)."""
    if stage not in STAGES:
        raise ValueError(f"unknown stage {stage!r}; expected one of {', '.join(STAGES)}")
    torch.set_num_threads(run.threads)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    paths = side_paths(out)
    if train_cfg is None:
        if steps is None and minutes is None:
            raise ValueError("give --steps or --minutes (or both)")
        train_cfg = TrainConfig(max_steps=steps, max_minutes=minutes, device=device,
                                batch_size=PACE_STAGE_BATCH if stage == "pace" else TrainConfig.batch_size)
    spec = spec_of(model_cfg) if model_cfg is not None else parse_model(variant, config, range_name)
    model_cfg = spec.cfg
    if init is None:
        model, init_meta = build_network(spec), None
    else:  # fine-tuning: the checkpoint's network, config included (older checkpoints keep their options)
        model, spec, init_meta = _load_init(spec.name, Path(init))
        if paint_context or kerb_context:
            model, spec, grown = widen_context(model, spec, paint_context, kerb_context)
            init_meta["widened"] = grown
        model_cfg = spec.cfg
        model.train()
    pg = reads_sd_inputs(model)
    if pace_labels is not None and isinstance(model_cfg, ModelConfig):  # PACE's labels: PriorMaskMap's family
        model.cfg = model_cfg = dataclasses.replace(model.cfg, pace_tolerance_cells=pace_labels[0],
                                                    pace_ignore_cells=pace_labels[1], pace_err_weight=pace_labels[2])
    if stage == "pace" and (not isinstance(model_cfg, ModelConfig) or model_cfg.variant != "priormaskmap"):
        raise ValueError(f"--stage pace trains PriorMaskMap's PACE; {spec.name} has none")
    t0 = time.perf_counter()
    if pg:
        ds = build_pg_split("train", run.train_frames, run.train_seed, "train", True, network_grid(model), data_cfg,
                            pg_cfg, progress=progress)
    else:
        ds = build_split("train", run.train_frames, run.train_seed, "train", data_cfg, progress=progress)
    gen_s = time.perf_counter() - t0
    print(f"[train] {len(ds)} training frames ready in {gen_s:.0f} s; model {spec.name} "
          f"({sum(p.numel() for p in model.parameters()):,} parameters)", flush=True)
    if stage == "pace":
        trainee, loss_fn = PACEStage(model), (lambda out, batch: pace_stage_losses(out, batch, model.cfg))
    else:
        trainee, loss_fn = model, loss_function(model)
    res = train(trainee, lambda start: ds.forever(train_cfg.batch_size, start), train_cfg, paths["resume"],
                paths["csv"], loss_fn=loss_fn, progress=progress)
    plot_losses(paths["csv"], paths["png"])
    meta = {
        "config": config, "model": spec.name, "family": spec.family,
        "variant": model_cfg.variant if isinstance(model_cfg, ModelConfig) else spec.family,
        "range": model_cfg.range_name if pg else "60x30", "model_config": config_to_dict(model_cfg),
        "train_config": config_to_dict(train_cfg),
        "stage": stage,
        "data": {"train_worlds": list(data_cfg.train_worlds), "train_frames": len(ds), "train_seed": run.train_seed,
                 "prior_mix": data_cfg.prior_mix,
                 "bias": f"topology types {list(data_cfg.train_biases)} drawn per sample, ratio {data_cfg.bias_ratio}",
                 "val_maps": [str(p.name) for p in validation_maps()], "val_frames": run.val_frames,
                 "val_seed": run.val_seed, "dataset_config": dataclasses.asdict(data_cfg)},
        "steps": res.steps, "horizon": res.horizon, "seed": train_cfg.seed,
        "training_time_s": round(res.elapsed_s, 1), "final_loss": round(res.last_loss, 4),
        "parameters": sum(p.numel() for p in model.parameters()), "torch_threads": run.threads,
    }
    if pg:
        meta["pg_inputs"] = dataclasses.asdict(pg_cfg)
    if init_meta is not None:
        meta["init"] = init_meta
        meta["total_steps"] = init_meta.get("total_steps", init_meta.get("steps", 0)) + res.steps
        meta["total_training_time_s"] = round(init_meta.get("total_training_time_s",
                                                            init_meta.get("training_time_s", 0.0)) + res.elapsed_s, 1)
    save_weights(model, out, meta)
    if do_validate:
        val = validate(out, run, data_cfg)  # PGMapNet: the default memory simulation, for every recipe alike
        meta["validation"] = {"bias": "mixed", "frames": val["frames"], "AP": summary_row(val),
                              "mAP": round(100 * val["mAP"], 2), "frames_per_s": val.get("frames_per_s")}
        save_weights(model, out, meta)
    paths["json"].write_text(json.dumps(meta, indent=2))
    return meta


def widen_context(model: torch.nn.Module, spec, paint: bool, kerb: bool):
    """A PriorMaskMap without PACE's paint- and/or kerb-context input -> the same network with them
    (`models.pace.frame_context`), the new input weights zero (`models.train.load_widened`): identical outputs
    until fine-tuning uses them. Returns (network, spec, the config fields turned on)."""
    from models.priormaskmap import build_model
    from models.train import load_widened

    cfg = spec.cfg
    if not isinstance(cfg, ModelConfig) or cfg.variant != "priormaskmap":
        raise ValueError(f"--paint-context / --kerb-context widen PriorMaskMap's PACE; {spec.name} has none")
    if paint and not cfg.pace_paint_context and cfg.pace_kerb_context:  # new channels go last: paint must come first
        raise ValueError("this checkpoint reads the kerb context without the paint context; it cannot be widened")
    grown = [f for f, on in (("pace_paint_context", paint), ("pace_kerb_context", kerb)) if on and not getattr(cfg, f)]
    if not grown:
        return model, spec, grown
    wide = build_model(dataclasses.replace(cfg, **{f: True for f in grown}))
    load_widened(wide, model.state_dict())
    return wide, dataclasses.replace(spec, cfg=wide.cfg), grown


def _load_init(name: str, init: Path) -> tuple[torch.nn.Module, object, dict]:
    """The network of checkpoint `init` (it must hold model `name`), its ModelSpec, and what to record
    of it: path, steps, training time, data and validation of that run."""
    net, spec, init_meta = load_network(init, expect=name)
    keep = ("steps", "training_time_s", "total_steps", "total_training_time_s", "validation", "data", "init")
    return net, spec, {"checkpoint": str(init), **{k: init_meta[k] for k in keep if k in init_meta}}


def finish(out: Path | str, run: RunConfig = RunConfig(), data_cfg: DatasetConfig = DatasetConfig()) -> dict:
    """Validate an existing checkpoint and (re)write its JSON (for a run whose process ended early)."""
    out = Path(out)
    meta = read_checkpoint(out).get("meta", {})
    val = validate(out, run, data_cfg)
    meta["validation"] = {"bias": "mixed", "frames": val["frames"], "AP": summary_row(val),
                          "mAP": round(100 * val["mAP"], 2), "frames_per_s": val.get("frames_per_s")}
    side_paths(out)["json"].write_text(json.dumps(meta, indent=2))
    return meta


__all__ = ["HELD_OUT_WORLDS", "NIGHTLY_WORLDS", "RECIPES", "STAGES", "Recipe", "RunConfig", "finish", "run_training",
           "side_paths", "validate"]
