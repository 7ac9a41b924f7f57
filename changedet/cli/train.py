"""`changedet train`: train a network on the geography-split training worlds."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from changedet.cli.app import app, echo_json, fail, usage

# ---- training and the model benchmark (issue 5) ----

TRAIN_MODELS = ("priormaskmap", "hrmapnet", "noprior", "pgmapnet", "dense")


@app.command("train")
def train_cmd(
    config: str = typer.Option("tiny", "--config", help="Model config: tiny | paper."),
    model: str = typer.Option("priormaskmap", "--model", help="priormaskmap | hrmapnet | noprior | pgmapnet | dense "
                              "(the dense perception network, sensor only), or an "
                              "ablation: priormaskmap-{novec,noscp,nocrm}, pgmapnet-{nosd,nomem,nossm,noanchor} (combinable)."),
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
    paint_context: bool = typer.Option(False, "--paint-context", help="With --init: give a PriorMaskMap checkpoint "
                                       "without it PACE's paint-context input (new weights zero; issue 28)."),
    kerb_context: bool = typer.Option(False, "--kerb-context", help="With --init: give a PriorMaskMap checkpoint "
                                      "without it PACE's kerb-context input (new weights zero; issue 28)."),
    as_json: bool = typer.Option(False, "--json"),
) -> None:
    """Train a model on the geography-split train set (resumes an interrupted run of the same --out)."""
    import dataclasses

    from changedet.frames.model_zoo import parse_model, with_ablations
    from changedet.training import RECIPES, STAGES, RunConfig, finish, run_training

    try:
        model = with_ablations(model, no_vector_prior, no_scp, no_crm)
        parse_model(model, config, range_name)  # unknown names, ranges, configs fail here, before any work
    except ValueError as e:
        fail(str(e))
    if steps is None and minutes is None and not finish_only:
        usage("give --steps N or --minutes M (or both)")
    if init is not None and not init.is_file():
        fail(f"{init}: no such checkpoint to start from (--init)")
    if stage not in STAGES:
        usage(f"--stage must be one of {', '.join(STAGES)}, got {stage!r}")
    if recipe not in RECIPES:
        usage(f"--recipe must be one of {', '.join(RECIPES)}, got {recipe!r}")
    try:
        run = RunConfig(train_frames=train_frames, threads=threads)
        rec = RECIPES[recipe]
        data_cfg = dataclasses.replace(rec.data, train_segments=None) if no_segments else rec.data
        labels = (rec.pace_tolerance_cells, rec.pace_ignore_cells, rec.pace_err_weight)
        meta = finish(out, run) if finish_only else run_training(config, model, out, steps, minutes, run,
                                                                 data_cfg=data_cfg, do_validate=not no_validate,
                                                                 range_name=range_name, init=init, stage=stage,
                                                                 pace_labels=labels, device=device, pg_cfg=rec.pg,
                                                                 paint_context=paint_context,
                                                                 kerb_context=kerb_context)
    except ValueError as e:
        fail(str(e))
    if as_json:
        echo_json(meta)
    else:
        v = meta.get("validation", {})
        typer.echo(f"{out}: {meta['steps']} steps in {meta['training_time_s']:.0f} s; "
                   f"validation mAP {v.get('mAP', 'n/a')} ({v.get('frames', 0)} real-map frames, mixed bias)")


@app.command("average")
def average_cmd(base: Path = typer.Argument(..., help="The checkpoint fine-tuning started from."),
                tuned: Path = typer.Argument(..., help="The fine-tuned checkpoint (same model config)."),
                out: Path = typer.Option(..., "--out", help="Where to write the averaged checkpoint."),
                alpha: float = typer.Option(0.5, "--alpha", help="Weight of the fine-tuned checkpoint: "
                                            "(1 - alpha) * base + alpha * tuned (WiSE-FT)."),
                as_json: bool = typer.Option(False, "--json", help="Print the new checkpoint's lineage as JSON.")) -> None:
    """Interpolate two checkpoints of one network in weight space (models.weight_average)."""
    from models.weight_average import average_checkpoints

    if not 0.0 <= alpha <= 1.0:
        usage(f"--alpha must be in [0, 1], got {alpha}")
    if out.resolve() in (base.resolve(), tuned.resolve()):
        usage(f"--out {out} would overwrite an input checkpoint")
    try:
        meta = average_checkpoints(base, tuned, alpha, out)
    except ValueError as e:
        fail(str(e))
    if as_json:
        echo_json(meta["weight_average"])
    else:
        typer.echo(f"wrote {out}: {1 - alpha:g} x {base} + {alpha:g} x {tuned}")
