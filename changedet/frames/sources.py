"""Frame sources by name: what `changedet run --frames model|oracle [--model ...]` hands the flow."""

from __future__ import annotations

from pathlib import Path

from changedet.frames.network import (
    DEFAULT_CHECKPOINT,
    FRAME_SOURCES,
    FrameSource,
    InferConfig,
    ModelFrameSource,
    OracleFrameSource,
)
from changedet.frames.pg_source import PG_SPEC, PGFrameSource, parse_pg_spec


def make_source(kind: str, checkpoint: str | Path | None = None, seed: int = 0, backend: str = "torch") -> FrameSource:
    """A frame source by name: "model" or "oracle".

    backend: the network's inference path for "model" (`InferConfig.backend`: torch, onnx, onnx-int8); the
    oracle runs no network, so any backend other than torch is refused for it.

    For "model", `checkpoint` is a PriorMaskMap checkpoint (default the shipped one), or "pgmapnet" /
    "pgmapnet:PATH": the shipped PriorMaskMap for PACE and PGMapNet (default models/weights/pgmapnet_tiny.pt)
    for the vectors (changedet.frames.pg_source.PGFrameSource)."""
    pg = parse_pg_spec(checkpoint)
    if kind == "model":
        config = InferConfig(backend=backend)  # ValueError naming the backends for an unknown one
        return PGFrameSource(pg, config=config) if pg is not None else ModelFrameSource(checkpoint, config)
    if kind == "oracle":
        if backend != "torch":
            raise ValueError(f"--backend {backend}: the oracle frame source runs no network (use --frames model)")
        if pg is not None:
            raise ValueError(f"--model {checkpoint}: PGMapNet vectors need the model frame source (--frames model)")
        return OracleFrameSource(seed=seed)
    raise ValueError(f"unknown frame source {kind!r}; expected one of {', '.join(FRAME_SOURCES)}")


def model_for_run(kind: str, checkpoint: str | Path | None, bootstrap: bool) -> str | Path | None:
    """The --model of a run: as given; with none given, PGMapNet's vectors ("pgmapnet") when the run's
    regions include one with no HD map yet (`MapStore.is_bootstrap`: its map is drawn from the vectors)."""
    if kind == "model" and checkpoint is None and bootstrap:
        return PG_SPEC
    return checkpoint


def default_source_kind() -> str:
    """"model" when the shipped checkpoint exists, else "oracle" (the demo's fallback)."""
    return "model" if DEFAULT_CHECKPOINT.is_file() else "oracle"


__all__ = ["default_source_kind", "make_source", "model_for_run"]
