"""Benchmark: PGMapNet's frame mAP with and without a map memory, on the real-map validation frames.

For each checkpoint, the 160 validation frames (seed 1000, mixed bias; changedet.training.RunConfig) are scored
twice: memory "simulated" (a memory in every frame, the default simulation: SD map + one earlier night) and
"none" (SD map only: the first night). A PriorMaskMap-family checkpoint (e.g. the no-prior baseline) is scored
once on the same frames, as the baseline row. Prints one line per (checkpoint, mode) and writes them to OUT.

    .venv/bin/python -m bench.bench_pg_memory OUT.json CKPT [CKPT ...]
"""

from __future__ import annotations

import json
import sys

import torch

from changedet.bench.model import BenchConfig, score_set, summary_row
from changedet.frames.model_zoo import load_network, network_grid, reads_sd_inputs
from changedet.synth.dataset import build_split
from changedet.synth.pg_inputs import MEMORY_MODES, PGInputConfig, build_pg_split
from changedet.training import RunConfig


def main(out_path: str, checkpoints: list[str]) -> dict:
    torch.set_num_threads(1)
    run, out = RunConfig(), {}
    for ck in checkpoints:
        model, spec, _ = load_network(ck)
        for mode in MEMORY_MODES if reads_sd_inputs(model) else (None,):
            if mode is None:
                val = build_split("val", run.val_frames, run.val_seed, "mixed")
            else:
                val = build_pg_split("val", run.val_frames, run.val_seed, "mixed", False, network_grid(model),
                                     pg=PGInputConfig(eval_memory=mode))
            row = summary_row(score_set(model, val, BenchConfig()))
            out[f"{ck} ({spec.name}) memory={mode or '-'}"] = row
            print(ck, spec.name, mode or "-", row, flush=True)
            with open(out_path, "w") as f:
                json.dump(out, f, indent=1)
    return out


if __name__ == "__main__":
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2:])
