"""Benchmark: the trained models and copy-the-prior on the real-map validation split (paper Tables 1, 2).

For every model with a checkpoint (and copy-the-prior, which needs none) and every bias set, the
val split's frames (three AV2 logs + the Lanelet2 map, never seen in training; same frames for
every set, priors seeded per set) are scored with the chamfer-AP evaluator. Also: PACE per-class
IoU (reliable / erroneous / empty) against the strict Eq. 2 labels of the same frames and against the nightly
recipe's tolerant training labels (ignore band left out), the dense segmentation's per-class IoU
(sigmoid(seg_logits) > 0.5 against gt_raster, every network with seg_logits: issue 30's measure), and model
inference frames/s in the same run. Prints markdown tables; --json-out writes everything.

Model names are those of changedet.frames.model_zoo, so the ablations are scored too: the PriorMaskMap
ones (paper Table 4, on the rotation set) and the PGMapNet ones (its paper's Table 2; PGMapNet
reads the SD map and the memory, not the biased HD prior, so its rows do not depend on the bias).
A model's checkpoint is ``<checkpoint-dir>/<name>_tiny.pt`` and must hold that model; ``--checkpoint
LABEL=MODEL:PATH`` adds a row LABEL for another checkpoint of MODEL (e.g. the paper-recipe PriorMaskMap
beside the shipped nightly one); a LABEL that names a row of --models replaces its network, so
``--checkpoint noprior=dense:data/dense.pt`` scores the dense perception network as the no-prior row.

    .venv/bin/python -m bench.bench_train_eval [--frames 160] [--biases mixed,addition,...]
        [--models copy-prior,noprior,hrmapnet,priormaskmap] [--checkpoint-dir models/weights] [--json-out F]
        [--checkpoint priormaskmap-paper=priormaskmap:models/weights/priormaskmap_paper_tiny.pt]
    # paper Table 4 (ablations on rotation bias):
    .venv/bin/python -m bench.bench_train_eval --biases rotation \
        --models priormaskmap,priormaskmap-novec,priormaskmap-noscp,priormaskmap-nocrm
    # PGMapNet's Table 2 (on the same validation maps):
    .venv/bin/python -m bench.bench_train_eval --biases mixed \
        --models priormaskmap,pgmapnet-nosd-nomem-nossm,pgmapnet-nomem-nossm,pgmapnet-nossm,pgmapnet
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from changedet.bench.model import WEIGHTS_DIR, BenchConfig, score_set, summary_row
from changedet.frames.model_zoo import (
    PMM_ABLATIONS,
    canonical_name,
    load_network,
    network_grid,
    reads_sd_inputs,
)
from changedet.synth.dataset import EVAL_BIASES, build_split, collate
from changedet.synth.pg_inputs import split_worlds, with_pg_inputs
from changedet.training import RECIPES, RunConfig
from models.bev import DEFAULT_GRID
from models.pace import EMPTY, ERRONEOUS, IGNORE, RELIABLE, pace_labels, tolerant_pace_labels

PACE_NAMES = {RELIABLE: "reliable", ERRONEOUS: "erroneous", EMPTY: "empty"}


NIGHTLY = RECIPES["nightly"]  # its training labels: the tolerant IoU below scores every model against them


SEG_THRESHOLD = 0.5  # a cell is drawn as a class where sigmoid(seg_logits) > this (and true where gt_raster > it)
CLASS_NAMES = ("divider", "ped_crossing", "boundary")


@torch.no_grad()
def seg_iou(model, fs, batch_size: int = 8) -> dict[str, float] | None:
    """Per-class IoU of the dense segmentation, sigmoid(seg_logits) (B, 3, H, W) > SEG_THRESHOLD, against
    gt_raster > SEG_THRESHOLD over the frames of `fs`; None for a network without seg_logits."""
    inter, union = torch.zeros(3), torch.zeros(3)
    for a in range(0, len(fs), batch_size):
        batch = collate([fs.sample(i) for i in range(a, min(len(fs), a + batch_size))])
        seg = model(batch).get("seg_logits")
        if seg is None:
            return None
        pred, gt = seg.sigmoid() > SEG_THRESHOLD, batch["gt_raster"] > SEG_THRESHOLD  # (B, 3, H, W)
        inter += (pred & gt).sum((0, 2, 3)).float()
        union += (pred | gt).sum((0, 2, 3)).float()
    return {c: round(float(inter[k] / union[k]), 3) if union[k] > 0 else None for k, c in enumerate(CLASS_NAMES)}


@torch.no_grad()
def pace_iou(model, fs, batch_size: int = 8) -> dict[str, dict[str, float]]:
    """Per-class IoU of the PACE argmax against the labels of the GT raster vs the prior the model saw, and the
    erroneous class's precision and recall: {"strict": Eq. 2, "tolerant": the nightly recipe's training labels
    (a prior cell within its tolerance of a true line is reliable; cells of the ignore band count in neither the
    intersection nor the union)}. "strict" also has "missed_in_band": the share of the strict erroneous cells the
    argmax misses that the tolerant labels do not call erroneous (within tolerance + ignore of the other line),
    and "label_ceiling": the strict erroneous IoU of the tolerant labels themselves with the ignore band called
    erroneous (the best a PACE that learnt those labels exactly could score)."""
    tol = (NIGHTLY.pace_tolerance_cells, NIGHTLY.pace_ignore_cells)
    kinds = ("strict", "tolerant")
    inter = {k: torch.zeros(3) for k in kinds}
    union = {k: torch.zeros(3) for k in kinds}
    pred_err = {k: torch.zeros(()) for k in kinds}  # cells called erroneous, of the scored ones
    lab_err = {k: torch.zeros(()) for k in kinds}  # cells labelled erroneous
    missed = torch.zeros(2)  # strict erroneous cells missed, of them not erroneous under the tolerant labels
    ceiling = torch.zeros(2)  # strict erroneous intersection, union of the tolerant labels (ignore -> erroneous)
    for a in range(0, len(fs), batch_size):
        batch = collate([fs.sample(i) for i in range(a, min(len(fs), a + batch_size))])
        out = model(batch)
        pred = out["pace_logits"].argmax(1)  # (B, H, W)
        labels = {"strict": pace_labels(batch["gt_raster"], out["prior_raster_used"]),
                  "tolerant": tolerant_pace_labels(batch["gt_raster"], out["prior_raster_used"], *tol)}  # (B, H, W)
        for name, lab in labels.items():
            scored = lab != IGNORE
            for k in range(3):
                inter[name][k] += ((pred == k) & (lab == k)).sum()
                union[name][k] += (((pred == k) | (lab == k)) & scored).sum()
            pred_err[name] += ((pred == ERRONEOUS) & scored).sum()
            lab_err[name] += (lab == ERRONEOUS).sum()
        miss = (labels["strict"] == ERRONEOUS) & (pred != ERRONEOUS)
        missed += torch.stack([miss.sum(), (miss & (labels["tolerant"] != ERRONEOUS)).sum()]).float()
        learnt = (labels["tolerant"] == ERRONEOUS) | (labels["tolerant"] == IGNORE)
        strict_err = labels["strict"] == ERRONEOUS
        ceiling += torch.stack([(learnt & strict_err).sum(), (learnt | strict_err).sum()]).float()
    scores: dict[str, dict[str, float]] = {}
    for name in kinds:
        tp = inter[name][ERRONEOUS]
        scores[name] = {PACE_NAMES[k]: round(float(inter[name][k] / union[name][k].clamp(min=1)), 3) for k in range(3)}
        scores[name] |= {"err_precision": round(float(tp / pred_err[name].clamp(min=1)), 3),
                         "err_recall": round(float(tp / lab_err[name].clamp(min=1)), 3)}
    scores["strict"]["missed_in_band"] = round(float(missed[1] / missed[0].clamp(min=1)), 3)
    scores["strict"]["label_ceiling"] = round(float(ceiling[0] / ceiling[1].clamp(min=1)), 3)
    return scores


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=RunConfig().val_frames)
    ap.add_argument("--seed", type=int, default=RunConfig().val_seed)
    ap.add_argument("--biases", default=",".join(EVAL_BIASES))
    ap.add_argument("--models", default="copy-prior,noprior,hrmapnet,priormaskmap")
    ap.add_argument("--checkpoint-dir", type=Path, default=WEIGHTS_DIR)
    ap.add_argument("--checkpoint", action="append", default=[], metavar="LABEL=MODEL:PATH",
                    help="one more row: LABEL scored with the MODEL checkpoint at PATH (repeatable)")
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)

    biases = [b for b in args.biases.split(",") if b]
    models = {}
    for name in args.models.split(","):
        if name == "copy-prior":
            models[name] = None
            continue
        name = canonical_name(name)
        ckpt = args.checkpoint_dir / f"{name}_tiny.pt"
        if ckpt.is_file():
            models[name] = load_network(ckpt, expect=name)[0]
        else:
            print(f"(skipping {name}: no checkpoint {ckpt})")
    labels = set()  # rows added by --checkpoint (PACE IoU is reported for them too)
    for spec in args.checkpoint:
        label, sep, rest = spec.partition("=")
        model_name, sep2, path = rest.partition(":")
        if not (sep and sep2 and label and path):
            ap.error(f"--checkpoint {spec!r}: expected LABEL=MODEL:PATH")
        models[label] = load_network(Path(path), expect=canonical_name(model_name))[0]
        labels.add(label)
    results: dict = {"frames": args.frames, "seed": args.seed, "sets": {}, "pace_iou": {}, "seg_iou": {},
                     "frames_per_s": {}}
    val_worlds = split_worlds("val") if any(m is not None and reads_sd_inputs(m) for m in models.values()) else []
    for bias in biases:
        sets = {DEFAULT_GRID: build_split("val", args.frames, args.seed, bias)}
        results["sets"][bias] = {}
        for name, model in models.items():
            if name == "copy-prior" and bias == "none":
                continue
            grid = network_grid(model) if model is not None else DEFAULT_GRID
            if grid not in sets:
                sets[grid] = build_split("val", args.frames, args.seed, bias, grid=grid)
            fs = sets[grid]
            if model is not None and reads_sd_inputs(model):
                fs = with_pg_inputs(fs, val_worlds, training=False)
            res = score_set(model, fs, BenchConfig())
            results["sets"][bias][name] = {"row": summary_row(res), "full": res}
            if model is not None:
                results["frames_per_s"].setdefault(name, []).append(res["frames_per_s"])
                iou = seg_iou(model, fs)
                if iou is not None:
                    results["seg_iou"].setdefault(name, {})[bias] = iou
            has_pace = getattr(model, "pace", None) is not None  # not the baselines, PGMapNet or the dense net
            if (name == "priormaskmap" or name in labels) and has_pace and bias in ("mixed", "rotation", "clean"):
                results["pace_iou"].setdefault(name, {})[bias] = pace_iou(model, fs)
            print(f"[{bias}] {name}: {results['sets'][bias][name]['row']}", flush=True)

    print("\n### AP per class and mAP (x100), real-map validation split\n")
    for bias in biases:
        print(f"\n**bias: {bias}** ({args.frames} frames)\n")
        print("| model | divider | ped_crossing | boundary | mAP |\n| --- | --- | --- | --- | --- |")
        for name, r in results["sets"][bias].items():
            row = r["row"]
            print(f"| {name} | {row['divider']} | {row['ped_crossing']} | {row['boundary']} | {row['mAP']} |")
    if results["seg_iou"]:
        print(f"\n### Dense segmentation IoU, sigmoid(seg_logits) > {SEG_THRESHOLD} against gt_raster\n")
        print("| model | bias | " + " | ".join(CLASS_NAMES) + " |\n| --- | --- |" + " --- |" * len(CLASS_NAMES))
        for name, per_bias in results["seg_iou"].items():
            for bias, iou in per_bias.items():
                print(f"| {name} | {bias} | " + " | ".join(str(iou[c]) for c in CLASS_NAMES) + " |")
    if len(biases) > 1:
        print("\n### mAP per bias type\n")
        names = list(models)
        print("| model | " + " | ".join(biases) + " |\n| --- |" + " --- |" * len(biases))
        for name in names:
            cells = [str(results["sets"][b].get(name, {}).get("row", {}).get("mAP", "-")) for b in biases]
            print(f"| {name} | " + " | ".join(cells) + " |")
    ablations = [n for n in models if n.startswith("priormaskmap")]
    if "rotation" in biases and len(ablations) > 1:
        print("\n### PriorMaskMap ablations, rotation bias (paper Table 4)\n")
        print("| model | vector prior | SCP | CRM | divider | ped_crossing | boundary | mAP |\n"
              "| --- | --- | --- | --- | --- | --- | --- | --- |")
        for n in ablations:
            row = results["sets"]["rotation"][n]["row"]
            flags = ["-" if s in n.split("-") else "yes" for s in PMM_ABLATIONS]
            print(f"| {n} | " + " | ".join(flags) + f" | {row['divider']} | {row['ped_crossing']} | "
                  f"{row['boundary']} | {row['mAP']} |")
    if results["pace_iou"]:
        print("\n### PACE IoU against Eq. 2 labels (strict) and the nightly recipe's tolerant labels\n\n"
              "| model | bias | labels | reliable | erroneous | empty | erroneous precision / recall | "
              "strict erroneous missed within the band | strict erroneous IoU of the tolerant labels |\n"
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, per_bias in results["pace_iou"].items():
            for bias, by_labels in per_bias.items():
                for kind, iou in by_labels.items():
                    print(f"| {name} | {bias} | {kind} | {iou['reliable']} | {iou['erroneous']} | {iou['empty']} | "
                          f"{iou['err_precision']} / {iou['err_recall']} | {iou.get('missed_in_band', '-')} | "
                          f"{iou.get('label_ceiling', '-')} |")
    if results["frames_per_s"]:
        print("\n### Inference speed (frames/s, batch 8, 1 thread, this run)\n\n| model | frames/s |\n| --- | --- |")
        for name, v in results["frames_per_s"].items():
            print(f"| {name} | {sorted(v)[len(v) // 2]:.1f} |")
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps(results, indent=2, default=str))


if __name__ == "__main__":
    main()
