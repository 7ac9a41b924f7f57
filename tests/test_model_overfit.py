"""The tiny PriorMaskMap overfits four synthetic samples: the loss falls by more than 10x and every
ground-truth vector gets a prediction of the right class within 0.5 m (mean point distance).

Line-only scenes (dividers and boundaries): closed crossings converge much more slowly when
overfitting (docs/model.md, "Known limits"). Eq. 3 mixing is off (mix_alpha = 0) so that training
and evaluation see the same raster; the mixing itself is tested in test_model_modules.py.
300 training steps, ~2.5 min on one quiet thread: far enough past convergence that the result does not
depend on the CPU's kernels. At 100 steps the worst sample's mean point error was 0.43-1.1 m depending
on ATEN_CPU_CAPABILITY (default / avx2 / avx512: the float rounding of each kernel sends the trajectory
elsewhere); at 300 it is under 0.06 m with each, a tenfold margin below the 0.5 m tolerance. The matched
queries have the right class but need not outscore their unmatched duplicates yet, so scores are not
ranked here.
"""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from models.config import tiny
from models.losses import build_matcher, compute_losses
from models.priormaskmap import build_model, postprocess
from models.synthetic import SynthConfig, synthetic_batch

STEPS = 300  # see the docstring: a margin no CPU's float rounding crosses
LR = 3e-3
GRAD_CLIP = 35.0  # MapTR's grad_clip max_norm
METRES = torch.tensor([60.0, 30.0])  # normalised -> metres (x, y extents)
TOLERANCE_M = 0.5


@pytest.mark.slow
def test_tiny_model_overfits_four_samples():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    batch = synthetic_batch(4, seed=1, cfg=SynthConfig(crossing_prob=0.0))
    cfg = replace(tiny(), mix_alpha=0.0)
    model = build_model(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=LR, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=LR, total_steps=STEPS, pct_start=0.1)
    first = None
    for _ in range(STEPS):
        losses = compute_losses(model(batch), batch, cfg)
        first = float(losses["total"].detach()) if first is None else first
        opt.zero_grad()
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), GRAD_CLIP)
        opt.step()
        sched.step()

    model.eval()
    with torch.no_grad():
        out = model(batch)
        final = float(compute_losses(out, batch, cfg)["total"])
    assert final < first / 10, f"loss {first:.2f} -> {final:.2f}"

    matcher = build_matcher(cfg)
    matches = matcher(out["pred_logits"], out["pred_pts"], batch["gt"], matcher.permutations(batch["gt"]))
    dets = postprocess(out)
    for i, (qi, gi, best) in enumerate(matches):
        assert len(gi) == len(batch["gt"][i]["labels"])
        dist = ((out["pred_pts"][i, qi] - best) * METRES).norm(dim=-1).mean(dim=1)  # (K,) metres
        assert torch.all(dist < TOLERANCE_M), f"sample {i}: mean point errors {dist.tolist()} m"
        labels = batch["gt"][i]["labels"][gi]
        assert torch.equal(out["pred_logits"][i, qi].argmax(-1), labels)
        assert len(dets[i]) == cfg.num_queries
