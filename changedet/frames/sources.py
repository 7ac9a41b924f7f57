"""Frame sources by name: what `changedet run --frames model|oracle [--model ...]` hands the flow."""

from __future__ import annotations

from pathlib import Path

from changedet.frames.dense_source import DenseFrameSource
from changedet.frames.descriptions import DENSE, NETWORKS, PGMAPNET, NetworkDescription, SpecError, parse_spec
from changedet.frames.network import (
    DEFAULT_CHECKPOINT,
    FRAME_SOURCES,
    FrameSource,
    InferConfig,
    ModelFrameSource,
    OracleFrameSource,
)
from changedet.frames.pg_source import PG_SPEC, PGFrameSource

# the frame source of each network that gives the vectors beside PriorMaskMap's PACE (descriptions.NETWORKS)
VECTOR_SOURCE_CLASSES: dict[str, type[ModelFrameSource]] = {PGMAPNET.name: PGFrameSource, DENSE.name: DenseFrameSource}


def network_source(desc: NetworkDescription, vector_checkpoint: str | Path | None, checkpoint: str | Path | None = None,
                   config: InferConfig = InferConfig()) -> ModelFrameSource:
    """The frame source of network `desc` (PGMapNet or dense) with its checkpoint `vector_checkpoint` (None: its
    default) and PriorMaskMap's `checkpoint` for PACE (None: the shipped one); nothing loads before `check()`."""
    return VECTOR_SOURCE_CLASSES[desc.name](vector_checkpoint, checkpoint, config)


def make_source(kind: str, checkpoint: str | Path | None = None, seed: int = 0, backend: str = "torch") -> FrameSource:
    """A frame source by name: "model" or "oracle".

    backend: the network's inference path for "model" (`InferConfig.backend`: torch, onnx, onnx-int8); the
    oracle runs no network, so any backend other than torch is refused for it.

    For "model", `checkpoint` is a PriorMaskMap checkpoint (default the shipped one), or "pgmapnet" /
    "pgmapnet:PATH" or "dense" / "dense:PATH": the shipped PriorMaskMap for PACE and PGMapNet (default
    models/weights/pgmapnet_tiny.pt; changedet.frames.pg_source.PGFrameSource) or the dense network (default
    models/weights/dense_tiny.pt; changedet.frames.dense_source.DenseFrameSource) for the vectors. SpecError
    (a ValueError) for "pgmapnet:" / "dense:" with no path."""
    parsed = parse_spec(checkpoint)
    if kind == "model":
        config = InferConfig(backend=backend)  # ValueError naming the backends for an unknown one
        if parsed is not None:
            return network_source(parsed[0], parsed[1], config=config)
        return ModelFrameSource(checkpoint, config)
    if kind == "oracle":
        if backend != "torch":
            raise ValueError(f"--backend {backend}: the oracle frame source runs no network (use --frames model)")
        if parsed is not None:
            raise ValueError(f"--model {checkpoint}: {parsed[0].title} vectors need the model frame source "
                             f"(--frames model)")
        return OracleFrameSource(seed=seed)
    raise ValueError(f"unknown frame source {kind!r}; expected one of {', '.join(FRAME_SOURCES)}")


def model_for_run(kind: str, checkpoint: str | Path | None, bootstrap: bool) -> str | Path | None:
    """The --model of a run: as given; with none given, PGMapNet's vectors ("pgmapnet") when the run's
    regions include one with no HD map yet (`MapStore.is_bootstrap`: its map is drawn from the vectors)."""
    if kind == "model" and checkpoint is None and bootstrap:
        return PG_SPEC
    return checkpoint


def bootstrap_model(vectors: str | Path | None) -> str:
    """The --model of a run that maps a region with no HD map, from a --vectors value: None -> "pgmapnet" (the
    default, as `model_for_run`), else a network that draws roads without a prior (`maps_without_prior`:
    pgmapnet[:PATH], dense[:PATH]) as given; SpecError for anything else."""
    if vectors is None:
        return PG_SPEC
    parsed = parse_spec(vectors, "--vectors")
    if parsed is None or not parsed[0].maps_without_prior:
        words = [d.spec + "[:PATH]" for d in NETWORKS.values() if d.maps_without_prior and d.takes_path]
        raise SpecError(f"--vectors must be one of {', '.join(words)} for a region with no HD map, got {str(vectors)!r}")
    return str(vectors)


def default_source_kind() -> str:
    """"model" when the shipped checkpoint exists, else "oracle" (the demo's fallback)."""
    return "model" if DEFAULT_CHECKPOINT.is_file() else "oracle"


__all__ = ["VECTOR_SOURCE_CLASSES", "bootstrap_model", "default_source_kind", "make_source", "model_for_run",
           "network_source"]
