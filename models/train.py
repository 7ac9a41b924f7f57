"""The training loop of PriorMaskMap and its baselines: tensors in, checkpoints and loss logs out.

Plain PyTorch, no project imports beyond ``models``: the caller hands in the model and a *batch
stream* ``stream(start_step) -> iterator of batch dicts`` that yields the batch of step
``start_step`` first, so that a resumed run sees exactly the batches it would have seen.

Recipe (MapTR/MapTRv2 schedule where it gives a value): AdamW; linear warm-up then cosine decay to
``min_lr_ratio`` of the base rate over the horizon; gradient-norm clipping; the PACE U-Net gets its
own parameter group at ``fast_lr_mult`` x the base rate (PriorMaskMap paper: 2x). A run has two
budgets: ``max_steps`` (the schedule's horizon) and ``max_minutes`` (wall clock). With a minutes
budget and no step budget the cosine follows the fraction of the wall-clock budget used (so the
rate anneals to its floor when time runs out even if the shared machine slows down); the step
horizon shown and saved is re-estimated every ``calib_steps`` steps from the measured step time.

Every ``checkpoint_every`` steps (and at the end) the full state is written atomically to the
resume file: model, optimizer, step, horizon, elapsed time, torch RNG state. Restarting with the
same resume file continues from there and gives the same parameters as an uninterrupted run.
A CSV of the losses per step and a PNG of the loss curve are written beside the weights.
"""

from __future__ import annotations

import csv
import math
import os
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from models.config import LEGACY_FIELD_VALUES, ModelConfig
from models.losses import compute_losses


@dataclass(frozen=True)
class TrainConfig:
    batch_size: int = 4  # ours: CPU budget (MapTR: 4 per GPU x 8 GPUs)
    lr: float = 1e-3  # ours for batch 4 and a ~1,700-step CPU budget (MapTR: 6e-4 at batch 32, 24 epochs)
    weight_decay: float = 0.01  # MapTR AdamW weight_decay
    betas: tuple[float, float] = (0.9, 0.999)  # AdamW defaults (MapTR)
    fast_lr_mult: float = 2.0  # PriorMaskMap paper: the PACE U-Net trains at 2x the base rate
    fast_prefixes: tuple[str, ...] = ("pace.",)  # parameter names that get the fast rate
    warmup_steps: int = 100  # ours (MapTR: 500 iterations at 1/3 of the rate)
    warmup_ratio: float = 1.0 / 3.0  # MapTR warmup_ratio: the rate starts at 1/3
    min_lr_ratio: float = 1e-3  # MapTR CosineAnnealing min_lr_ratio
    grad_clip: float = 35.0  # MapTR grad_clip max_norm
    max_steps: int | None = None  # schedule horizon and step budget (None: from max_minutes)
    max_minutes: float | None = None  # wall-clock budget (None: steps only)
    calib_steps: int = 20  # steps timed to estimate the horizon from max_minutes
    horizon_safety: float = 0.95  # the estimated horizon is this fraction of the steps that fit
    checkpoint_every: int = 100  # steps between resume checkpoints
    log_every: int = 1  # steps between CSV rows
    seed: int = 0
    device: str = "cpu"  # "cpu" (the default, what this project trains on) or "cuda" when a GPU is lent
    amp: bool = True  # on CUDA: bfloat16 autocast (mixed precision); ignored on the CPU

    def __post_init__(self) -> None:
        if self.max_steps is None and self.max_minutes is None:
            raise ValueError("TrainConfig needs max_steps or max_minutes")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"TrainConfig.max_steps must be >= 1, got {self.max_steps}")
        if self.device not in ("cpu", "cuda"):
            raise ValueError(f"TrainConfig.device must be cpu or cuda, got {self.device!r}")
        if self.device == "cuda" and not torch.cuda.is_available():
            raise ValueError("TrainConfig.device is cuda but no CUDA device is available (train on the cpu)")


def to_device(batch: dict, device: str) -> dict:
    """A collated batch (tensors and the ragged "gt" list of dicts of tensors) on `device`."""
    if device == "cpu":
        return batch
    out = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items() if k != "gt"}
    if "gt" in batch:
        out["gt"] = [{k: v.to(device, non_blocking=True) for k, v in g.items()} for g in batch["gt"]]
    return out


@dataclass
class TrainResult:
    steps: int  # steps done in total (over all resumed runs)
    horizon: int  # the schedule's horizon
    elapsed_s: float  # training wall time over all runs
    last_loss: float  # mean total loss of the last logged window
    history: list[dict] = field(default_factory=list)  # the rows of this run


def lr_factor(step: int, horizon: int, cfg: TrainConfig, time_frac: float | None = None) -> float:
    """Multiplier of the base rate at `step` (0-based): linear warm-up, then cosine to min_lr_ratio.

    The cosine runs over the steps after warm-up up to `horizon`, or, when `time_frac` is given (a
    minutes-only budget), over the fraction of the wall-clock budget used, so that the rate still
    anneals when the machine slows down mid-run."""
    warm = min(cfg.warmup_steps, max(1, horizon // 10))
    if step < warm:
        return cfg.warmup_ratio + (1.0 - cfg.warmup_ratio) * step / warm
    t = time_frac if time_frac is not None else (step - warm) / max(1, horizon - warm)
    t = min(1.0, max(0.0, t))
    return cfg.min_lr_ratio + (1.0 - cfg.min_lr_ratio) * 0.5 * (1.0 + math.cos(math.pi * t))


def param_groups(model: nn.Module, cfg: TrainConfig) -> list[dict]:
    """Two AdamW groups: the PACE parameters at fast_lr_mult x lr, everything else at lr."""
    fast, base = [], []
    for name, p in model.named_parameters():
        if p.requires_grad:
            (fast if name.startswith(cfg.fast_prefixes) else base).append(p)
    groups = [{"params": base, "lr": cfg.lr, "lr_mult": 1.0}]
    if fast:
        groups.append({"params": fast, "lr": cfg.lr * cfg.fast_lr_mult, "lr_mult": cfg.fast_lr_mult})
    return groups


def config_to_dict(cfg) -> dict:
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in cfg.__dict__.items()}


def model_config_from_dict(d: dict) -> ModelConfig:
    fields = ModelConfig.__dataclass_fields__
    d = {**LEGACY_FIELD_VALUES, **d}  # a checkpoint older than a field gets the value it was trained with
    return ModelConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in fields})


def _atomic_save(obj, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def save_weights(model: nn.Module, path: Path, meta: dict) -> None:
    """The shipped checkpoint: float32 weights, the model config and free-form metadata (no optimizer)."""
    _atomic_save({"model": model.state_dict(), "model_config": config_to_dict(model.cfg), "meta": meta}, Path(path))


def read_checkpoint(path: Path | str, map_location: str = "cpu") -> dict:
    """The raw dict {"model": state_dict, "model_config": dict, "meta": dict} of a save_weights file."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path}: no such checkpoint")
    try:
        ck = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # a truncated or foreign file
        raise ValueError(f"{path}: not a readable checkpoint ({e.__class__.__name__}: {e})") from None
    if not isinstance(ck, dict) or "model" not in ck or "model_config" not in ck:
        raise ValueError(f"{path}: not a changedet model checkpoint (needs 'model' and 'model_config')")
    return ck


class WrongFamilyError(ValueError):
    """A checkpoint of another network family (PGMapNet, the dense net) where a PriorMaskMap-family one is read;
    `family` names what it holds."""

    def __init__(self, message: str, family: str) -> None:
        super().__init__(message)
        self.family = family


def load_weights(path: Path | str, map_location: str = "cpu") -> tuple[dict, ModelConfig, dict]:
    """-> (state_dict, ModelConfig, meta) of a PriorMaskMap-family checkpoint written by save_weights (or a
    resume file); WrongFamilyError for a checkpoint of another family, PGMapNet or the dense net (load those
    with changedet.frames.model_zoo.load_network)."""
    ck = read_checkpoint(path, map_location)
    meta = ck.get("meta", {})
    family = meta.get("family", "priormaskmap")  # checkpoints older than the field are PriorMaskMap-family
    if family != "priormaskmap":
        raise WrongFamilyError(f"{path}: holds a {family} network ({meta.get('model', family)!r}), not a "
                               f"PriorMaskMap-family one", family)
    return ck["model"], model_config_from_dict(ck["model_config"]), meta


def load_widened(model: nn.Module, state: dict) -> list[str]:
    """Load `state` into `model` whose layers may read more input channels than the checkpoint's (a new input
    appended last, e.g. PACE's paint context): matching tensors are copied; a weight that differs only in its
    input-channel dim (dim 1) gets the checkpoint's slice and zeros for the new channels, so the network's
    outputs are unchanged until fine-tuning learns to use them. Returns the widened names; ValueError for
    any other mismatch, a missing or an unexpected tensor."""
    own = model.state_dict()
    if set(own) != set(state):
        raise ValueError(f"checkpoint does not fit the network: missing {sorted(set(own) - set(state))[:4]}, "
                         f"unexpected {sorted(set(state) - set(own))[:4]}")
    grown, new = [], {}
    for k, w in own.items():
        old = state[k]
        if old.shape == w.shape:
            new[k] = old
        elif (old.dim() == w.dim() >= 2 and old.shape[0] == w.shape[0] and old.shape[2:] == w.shape[2:]
              and old.shape[1] < w.shape[1]):
            t = torch.zeros_like(w)
            t[:, : old.shape[1]] = old
            new[k], _ = t, grown.append(k)
        else:
            raise ValueError(f"{k}: checkpoint {tuple(old.shape)} cannot widen to {tuple(w.shape)}")
    model.load_state_dict(new)
    return grown


def plot_losses(csv_path: Path, png_path: Path) -> None:
    """Loss curve (total, and its EMA) from the CSV, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(csv_path) as f:
        rows = list(csv.DictReader(f))
    if not rows:
        return
    steps = [int(r["step"]) for r in rows]
    total = [float(r["total"]) for r in rows]
    ema, acc = [], total[0]
    for v in total:
        acc = 0.98 * acc + 0.02 * v  # ours: ~50-step smoothing
        ema.append(acc)
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax.plot(steps, total, lw=0.5, alpha=0.4, label="total loss")
    ax.plot(steps, ema, lw=1.5, label="EMA")
    for key in ("pts", "cls", "pace", "seg"):
        if key in rows[0]:
            ax.plot(steps, [float(r[key]) for r in rows], lw=0.6, alpha=0.6, label=key)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(png_path)
    plt.close(fig)


def _check_resume_matches(resume_path: Path, ck: dict, model: nn.Module, cfg: TrainConfig) -> None:
    """ValueError when a resume file belongs to another run (another model config or step budget):
    continuing it would silently train past its schedule's horizon or mix two runs."""
    was_model, was_train = ck.get("model_config"), ck.get("train_config") or {}
    if was_model is not None and was_model != config_to_dict(model.cfg):
        raise ValueError(f"{resume_path}: this resume file was written for another model config; delete it "
                         f"to start over, or train to another --out")
    for key in ("max_steps", "max_minutes"):
        if was_train.get(key) != getattr(cfg, key):
            raise ValueError(f"{resume_path}: this resume file is of a run with {key}={was_train.get(key)}, "
                             f"not {getattr(cfg, key)}; delete it to start over, or train to another --out")


def train(
    model: nn.Module,
    stream: Callable[[int], Iterator[dict]],
    cfg: TrainConfig,
    resume_path: Path | str,
    log_csv: Path | str,
    loss_fn: Callable[[dict, dict], dict] | None = None,
    stop_after: int | None = None,
    progress: bool = True,
) -> TrainResult:
    """Train (or resume) `model` on the batch stream; see the module docstring.

    loss_fn(outputs, batch) -> dict with "total" (default: models.losses.compute_losses with model.cfg).
    stop_after: stop (checkpointed) after this step even if budget is left (an interruption, for tests).
    """
    from tqdm import tqdm

    resume_path, log_csv = Path(resume_path), Path(log_csv)
    loss_fn = loss_fn or (lambda out, batch: compute_losses(out, batch, model.cfg))
    model.to(cfg.device)  # before the optimizer, so its state lives on the device too
    opt = torch.optim.AdamW(param_groups(model, cfg), lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)
    step, elapsed, horizon = 0, 0.0, cfg.max_steps
    if resume_path.is_file():
        ck = torch.load(resume_path, map_location=cfg.device, weights_only=False)
        _check_resume_matches(resume_path, ck, model, cfg)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        step, elapsed, horizon = ck["step"], ck["elapsed_s"], ck["horizon"]
        torch.set_rng_state(ck["torch_rng"].cpu())
    else:
        torch.manual_seed(cfg.seed)
        log_csv.parent.mkdir(parents=True, exist_ok=True)
        if log_csv.exists():
            log_csv.unlink()

    def save() -> None:
        _atomic_save({"model": model.state_dict(), "optimizer": opt.state_dict(), "step": step, "elapsed_s": elapsed,
                      "horizon": horizon, "torch_rng": torch.get_rng_state(),
                      "model_config": config_to_dict(model.cfg), "train_config": config_to_dict(cfg)}, resume_path)

    budget_s = cfg.max_minutes * 60.0 if cfg.max_minutes is not None else math.inf
    model.train()
    history: list[dict] = []
    writer, fh = None, None
    bar = tqdm(total=horizon, initial=step, disable=not progress, mininterval=10.0, dynamic_ncols=True)
    it = stream(step)
    run_start = time.perf_counter() - elapsed
    calib_from = (step, elapsed)
    try:
        while (cfg.max_steps is None or step < cfg.max_steps) and elapsed < budget_s:
            batch = to_device(next(it), cfg.device)
            by_time = cfg.max_steps is None
            f = lr_factor(step, horizon or cfg.calib_steps * 1000, cfg, elapsed / budget_s if by_time else None)
            for g in opt.param_groups:
                g["lr"] = cfg.lr * g["lr_mult"] * f
            with torch.autocast("cuda", dtype=torch.bfloat16, enabled=cfg.device == "cuda" and cfg.amp):
                out = model(batch)
                losses = loss_fn(out, batch)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            gnorm = torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
            opt.step()
            step += 1
            elapsed = time.perf_counter() - run_start
            if cfg.max_steps is None and step - calib_from[0] >= cfg.calib_steps and step % cfg.calib_steps == 0:
                rate = (elapsed - calib_from[1]) / (step - calib_from[0])  # s per step
                horizon = step + int(cfg.horizon_safety * (budget_s - elapsed) / rate)
                bar.reset(total=horizon)
                bar.update(step)
            row = {"step": step, "elapsed_s": round(elapsed, 2), "lr": cfg.lr * f, "grad_norm": float(gnorm)}
            row.update({k: float(v.detach()) for k, v in losses.items() if "." not in k})
            history.append(row)
            if step % cfg.log_every == 0:
                if writer is None:
                    new = not log_csv.exists()
                    fh = open(log_csv, "a", newline="")
                    writer = csv.DictWriter(fh, fieldnames=list(row), extrasaction="ignore")
                    if new:
                        writer.writeheader()
                writer.writerow(row)
                fh.flush()
            bar.update(1)
            bar.set_postfix(loss=f"{row['total']:.3f}", lr=f"{row['lr']:.2e}", refresh=False)
            if step % cfg.checkpoint_every == 0:
                save()
            if stop_after is not None and step >= stop_after:
                break
        if horizon is None:  # budget ran out before calibration finished
            horizon = step
        save()
    finally:
        bar.close()
        if fh is not None:
            fh.close()
    model.to("cpu")  # the shipped weights and evaluation live on the CPU
    window = history[-50:]
    last = sum(r["total"] for r in window) / len(window) if window else float("nan")
    return TrainResult(steps=step, horizon=horizon or step, elapsed_s=elapsed, last_loss=last, history=history)


__all__ = ["TrainConfig", "TrainResult", "WrongFamilyError", "load_weights", "read_checkpoint", "lr_factor", "param_groups", "plot_losses", "save_weights",
           "train"]
