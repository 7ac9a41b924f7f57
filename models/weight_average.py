"""Weight-space interpolation of two checkpoints of one network (WiSE-FT, Wortsman et al., CVPR 2022).

A network fine-tuned for a new input distribution (here: PriorMaskMap on the realistic, randomised sensor of issue
28, fine-tuned from the old-sensor checkpoint) often loses some of what it did well before. Because fine-tuning
starts from the other checkpoint, the two lie in one low-loss basin, and the straight line between their weights
trades one behaviour for the other smoothly:

    w(alpha) = (1 - alpha) * w_base + alpha * w_tuned

`alpha` = 1 is the fine-tuned network, 0 the base. Floating-point tensors are interpolated; integer buffers (counters)
are taken from the fine-tuned checkpoint. Both checkpoints must hold the same model config.
"""

from __future__ import annotations

from pathlib import Path

import torch

from models.train import _atomic_save, read_checkpoint


def average_weights(base: dict[str, torch.Tensor], tuned: dict[str, torch.Tensor], alpha: float
                    ) -> dict[str, torch.Tensor]:
    """state dicts (same keys and shapes) -> (1 - alpha) * base + alpha * tuned, per floating-point tensor."""
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got {alpha}")
    if base.keys() != tuned.keys():
        raise ValueError(f"the checkpoints hold different parameters: {sorted(set(base) ^ set(tuned))[:5]}")
    out = {}
    for k, t in tuned.items():
        b = base[k]
        if b.shape != t.shape:
            raise ValueError(f"parameter {k}: shape {tuple(b.shape)} in the base, {tuple(t.shape)} in the tuned one")
        out[k] = ((1.0 - alpha) * b.float() + alpha * t.float()).to(t.dtype) if t.is_floating_point() else t.clone()
    return out


def average_checkpoints(base: Path | str, tuned: Path | str, alpha: float, out: Path | str) -> dict:
    """Write the interpolated checkpoint to `out` (the tuned one's config and metadata, with the lineage added);
    returns its meta. ValueError when the files are not checkpoints of one model config."""
    a, b = read_checkpoint(base), read_checkpoint(tuned)
    if a["model_config"] != b["model_config"]:
        raise ValueError(f"{base} and {tuned} hold different model configs: they cannot be averaged")
    meta = dict(b["meta"])
    meta["weight_average"] = {"base": str(base), "tuned": str(tuned), "alpha": alpha,
                              "base_steps": a["meta"].get("total_steps", a["meta"].get("steps")),
                              "tuned_steps": b["meta"].get("total_steps", b["meta"].get("steps"))}
    _atomic_save({"model": average_weights(a["model"], b["model"], alpha), "model_config": b["model_config"],
                  "meta": meta}, Path(out))
    return meta


__all__ = ["average_checkpoints", "average_weights"]
