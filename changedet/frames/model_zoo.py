"""Model names -> networks: which network (and ablation) a name on the command line means, and back.

A model name is a base name plus ablation suffixes, joined by "-":

  priormaskmap[-novec][-noscp][-nocrm]   PriorMaskMap; paper Table 4 ablations switch off the DPQG
                                         vector prior, spatial confidence propagation, the CRM
  hrmapnet, noprior                      the baselines (models/config.py variants)
  pgmapnet[-nosd][-nomem][-nossm][-noanchor]
                                         PGMapNet; its paper's Table 2: without the SD-map fusion, the
                                         global map memory, the multi-point SSM decoder (attention
                                         decoder instead). pgmapnet-nosd-nomem-nossm is the baseline row.
                                         -noanchor: learned queries, as the paper (ours: anchored at the
                                         memory's and the SD roads' candidate vectors; changedet.synth.sd_anchors)
  dense                                  the dense perception network (models/dense.py): per-cell class and
                                         direction heads on the BEV encoder, vectorised; sensor only (the
                                         no-prior row's network, issue 30)

Suffixes are written in the order above (``canonical_name``). A checkpoint records its model in
``meta["model"]`` and ``meta["family"]`` (written by changedet.training); the name is also
recoverable from the config flags, so checkpoints written before these keys existed still load.
PGMapNet has two perception ranges ("60x30", "100x50"; models/pgmapnet_config.py RANGES); the
PriorMaskMap family has the 60 m x 30 m one only.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from torch import nn

from models.bev import DEFAULT_GRID, BEVGrid
from models.config import LEGACY_FIELD_VALUES, ModelConfig, config_by_name
from models.dense import DenseNet, build_dense
from models.dense_config import DenseConfig, dense_config_by_name
from models.dense_losses import dense_losses
from models.evaluator import EvalConfig
from models.pgmapnet import PGMapNet, build_pgmapnet
from models.pgmapnet_config import RANGES, PGMapNetConfig, pgmapnet_config_by_name
from models.pgmapnet_losses import compute_pgmapnet_losses
from models.priormaskmap import PriorMaskMap, build_model
from models.train import read_checkpoint

PMM_BASES = ("priormaskmap", "hrmapnet", "noprior")
PG_BASE = "pgmapnet"
DENSE_BASE = "dense"
BASE_MODELS = PMM_BASES + (PG_BASE, DENSE_BASE)
# suffix -> the config flag it switches off, in canonical order
PMM_ABLATIONS: dict[str, str] = {"novec": "use_vector_prior", "noscp": "use_scp", "nocrm": "use_crm"}
PG_ABLATIONS: dict[str, str] = {"nosd": "use_sd", "nomem": "use_global_memory", "nossm": "use_ssm_decoder",
                                "noanchor": "use_anchors"}
DEFAULT_RANGE = "60x30"
# the named ablations of the two papers' tables (for help texts and benchmarks)
PMM_TABLE4 = ("priormaskmap", "priormaskmap-novec", "priormaskmap-noscp", "priormaskmap-nocrm")
PG_TABLE2 = ("pgmapnet-nosd-nomem-nossm", "pgmapnet-nomem-nossm", "pgmapnet-nossm", "pgmapnet")

Network = PriorMaskMap | PGMapNet | DenseNet
AnyConfig = ModelConfig | PGMapNetConfig | DenseConfig


@dataclass(frozen=True)
class ModelSpec:
    """A parsed model name: canonical name, family ("priormaskmap", "pgmapnet" or "dense") and config."""

    name: str
    family: str
    cfg: AnyConfig


def _split(name: str) -> tuple[str, list[str]]:
    base, *suffixes = name.strip().lower().split("-")
    if base not in BASE_MODELS:
        raise ValueError(f"unknown model {name!r}; expected one of {', '.join(BASE_MODELS)} "
                         f"(with ablations: priormaskmap-{{{','.join(PMM_ABLATIONS)}}}, "
                         f"pgmapnet-{{{','.join(PG_ABLATIONS)}}})")
    allowed = PG_ABLATIONS if base == PG_BASE else PMM_ABLATIONS if base == "priormaskmap" else {}
    for s in suffixes:
        if s not in allowed:
            raise ValueError(f"model {name!r}: {s!r} is no ablation of {base}"
                             + (f" (expected {', '.join(allowed)})" if allowed else " (it has none)"))
    if len(set(suffixes)) != len(suffixes):
        raise ValueError(f"model {name!r}: an ablation is named twice")
    return base, suffixes


def canonical_name(name: str) -> str:
    """'pgmapnet-nossm-nosd' -> 'pgmapnet-nosd-nossm' (ValueError for an unknown name or suffix)."""
    base, suffixes = _split(name)
    order = PG_ABLATIONS if base == PG_BASE else PMM_ABLATIONS
    return "-".join([base] + [s for s in order if s in suffixes])


def with_ablations(name: str, no_vector_prior: bool = False, no_scp: bool = False, no_crm: bool = False) -> str:
    """The model name with the CLI's PriorMaskMap ablation flags added as suffixes."""
    extra = [s for s, on in (("novec", no_vector_prior), ("noscp", no_scp), ("nocrm", no_crm)) if on]
    if not extra:
        return canonical_name(name)
    base, suffixes = _split(name)
    if base != "priormaskmap":
        raise ValueError(f"--no-vector-prior / --no-scp / --no-crm are PriorMaskMap ablations, not for {name!r}")
    return canonical_name("-".join([base] + sorted(set(suffixes) | set(extra))))


def parse_model(name: str, config: str = "tiny", range_name: str = DEFAULT_RANGE) -> ModelSpec:
    """A model name, a size config ('tiny' | 'paper') and a range -> ModelSpec."""
    base, suffixes = _split(name)
    if range_name not in RANGES:
        raise ValueError(f"unknown range {range_name!r}; expected one of {', '.join(RANGES)}")
    if base == PG_BASE:
        cfg = dataclasses.replace(pgmapnet_config_by_name(config, range_name),
                                  **{PG_ABLATIONS[s]: False for s in suffixes})
        return ModelSpec(canonical_name(name), PG_BASE, cfg)
    if range_name != DEFAULT_RANGE:
        if base == DENSE_BASE:
            raise ValueError(f"model {name!r}: only PGMapNet has the {range_name} range (dense: {DEFAULT_RANGE})")
        raise ValueError(f"model {name!r}: only PGMapNet has the {range_name} range (PriorMaskMap: {DEFAULT_RANGE})")
    if base == DENSE_BASE:
        return ModelSpec(DENSE_BASE, DENSE_BASE, dense_config_by_name(config))
    cfg = dataclasses.replace(config_by_name(config, base), **{PMM_ABLATIONS[s]: False for s in suffixes})
    return ModelSpec(canonical_name(name), "priormaskmap", cfg)


def name_of(cfg: AnyConfig) -> str:
    """The canonical model name of a config (from its variant and ablation flags)."""
    if isinstance(cfg, PGMapNetConfig):
        return "-".join([PG_BASE] + [s for s, flag in PG_ABLATIONS.items() if not getattr(cfg, flag)])
    if isinstance(cfg, DenseConfig):
        return DENSE_BASE
    if cfg.variant != "priormaskmap":
        return cfg.variant
    return "-".join(["priormaskmap"] + [s for s, flag in PMM_ABLATIONS.items() if not getattr(cfg, flag)])


def spec_of(cfg: AnyConfig) -> ModelSpec:
    return ModelSpec(name_of(cfg), family_of(cfg).name, cfg)


@dataclass(frozen=True)
class Family:
    """What training, the benchmarks and the frame sources need to know about one family of networks: they
    read this instead of asking which network it is (issue 30, item 4). A new network is its model file
    and one entry of FAMILIES (plus a frame source and its `changedet.frames.descriptions` entry if the
    nightly flow is to run it)."""

    name: str  # the family's base model name (ModelSpec.family, checkpoint meta["family"])
    config_cls: type  # its config dataclass
    network_cls: type  # its nn.Module
    build: Callable[[AnyConfig], Network]
    losses: Callable[[dict, dict, AnyConfig], dict] | None  # (out, batch, cfg) -> losses; None: models.train's
    sd_inputs: bool  # reads the SD raster, the map memory and the anchors (changedet.synth.pg_inputs frames)
    own_grid: bool  # its config carries its BEV grid and evaluation thresholds (cfg.grid(), cfg.eval_config())


FAMILIES: dict[str, Family] = {f.name: f for f in (
    Family("priormaskmap", ModelConfig, PriorMaskMap, build_model, None, sd_inputs=False, own_grid=False),
    Family(PG_BASE, PGMapNetConfig, PGMapNet, build_pgmapnet, compute_pgmapnet_losses, sd_inputs=True, own_grid=True),
    Family(DENSE_BASE, DenseConfig, DenseNet, build_dense, dense_losses, sd_inputs=False, own_grid=False),
)}


def family_of(net_or_cfg: nn.Module | AnyConfig) -> Family:
    """The Family of a network or of a config (ValueError for anything else)."""
    for f in FAMILIES.values():
        if isinstance(net_or_cfg, (f.network_cls, f.config_cls)):
            return f
    raise ValueError(f"no network family for {type(net_or_cfg).__name__}")


def build_network(spec: ModelSpec | AnyConfig) -> Network:
    cfg = spec.cfg if isinstance(spec, ModelSpec) else spec
    return family_of(cfg).build(cfg)


def reads_sd_inputs(model: nn.Module) -> bool:
    """Does the network read the SD raster, memory and anchors (its frames need changedet.synth.pg_inputs)?"""
    return family_of(model).sd_inputs


def has_pace(model: nn.Module) -> bool:
    """Does the network give PACE outputs (PriorMaskMap and its ablations; not the baselines, PGMapNet, dense)?"""
    return getattr(model, "pace", None) is not None


def network_grid(model: nn.Module) -> BEVGrid:
    """The BEV grid the network's inputs and outputs live on."""
    return model.cfg.grid() if family_of(model).own_grid else DEFAULT_GRID


def network_eval_config(model: nn.Module) -> EvalConfig:
    """Chamfer thresholds of the network's range (60x30: 0.5 / 1.0 / 1.5 m; 100x50: 1.0 / 1.5 / 2.0 m)."""
    return model.cfg.eval_config() if family_of(model).own_grid else EvalConfig()


def loss_function(model: nn.Module) -> Callable[[dict, dict], dict] | None:
    """The training loss of the network (None: models.train's default, PriorMaskMap's compute_losses)."""
    losses = family_of(model).losses
    return None if losses is None else (lambda out, batch: losses(out, batch, model.cfg))


def _from_dict(cls, d: dict):
    fields = cls.__dataclass_fields__
    if cls is ModelConfig:
        d = {**LEGACY_FIELD_VALUES, **d}  # a checkpoint older than a field gets the value it was trained with
    return cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in d.items() if k in fields})


def checkpoint_spec(ck: dict) -> ModelSpec:
    """The ModelSpec of a raw checkpoint dict (models.train.read_checkpoint)."""
    meta = ck.get("meta", {})
    keys = ck["model_config"]
    family = meta.get("family") or (PG_BASE if "use_ssm_decoder" in keys else DENSE_BASE if "head_channels" in keys
                                    else "priormaskmap")
    config_cls = FAMILIES[family].config_cls if family in FAMILIES else ModelConfig
    cfg = _from_dict(config_cls, ck["model_config"])
    return spec_of(cfg)


def load_network(checkpoint: Path | str, expect: str | None = None) -> tuple[Network, ModelSpec, dict]:
    """(network in eval mode, its ModelSpec, meta) from a checkpoint; ValueError when it holds another
    model than `expect` (a model name) or its weights do not fit its config."""
    ck = read_checkpoint(checkpoint)
    spec = checkpoint_spec(ck)
    if expect is not None and spec.name != canonical_name(expect):
        raise ValueError(f"{checkpoint}: holds a {spec.name!r} model, not {canonical_name(expect)!r}")
    model = build_network(spec)
    try:
        model.load_state_dict(ck["model"])
    except RuntimeError as e:
        raise ValueError(f"{checkpoint}: the weights do not fit the {spec.name!r} config ({e})") from None
    model.eval()
    return model, spec, ck.get("meta", {})


__all__ = [
    "BASE_MODELS", "DENSE_BASE", "FAMILIES", "PG_ABLATIONS", "PG_TABLE2", "PMM_ABLATIONS", "PMM_TABLE4", "Family",
    "ModelSpec", "build_network", "canonical_name", "checkpoint_spec", "family_of", "has_pace", "load_network",
    "loss_function", "name_of", "network_eval_config", "network_grid", "parse_model", "reads_sd_inputs", "spec_of",
    "with_ablations",
]
