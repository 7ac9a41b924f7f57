"""One drive log -> its `TraversalEvidence`: read and validate the log, run a frame source, gather the evidence.

Pure (it writes nothing), so workers run it in parallel and the nightly flow, the single writer, merges
what they return."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from changedet.evidence.traversal import EvidenceConfig, TraversalEvidence, traversal_evidence
from changedet.evidence.vectors import traversal_box, vector_disagreement
from changedet.frames.logs import read_log
from changedet.frames.network import FrameSource, InferConfig
from changedet.frames.snapshot import PriorSnapshot
from mapstore.window import WindowIndex


def process_log(prior: PriorSnapshot | WindowIndex | Any, log_dir: str | Path, source: FrameSource,
                evidence_config: EvidenceConfig = EvidenceConfig(), config: InferConfig = InferConfig()
                ) -> TraversalEvidence:
    """Evidence of one drive log (pure: reads the log, writes nothing).

    prior: a PriorSnapshot of the log's region, a WindowIndex (no RegionContext: not for PGMapNet), or an open
    MapStore (its region's current prior and context are read). LogError for a defective log, FrameSourceError when the source cannot run,
    ValueError when the log belongs to another region than the snapshot."""
    log_dir = Path(log_dir)
    bounds, context = None, None
    if isinstance(prior, PriorSnapshot):
        bounds = prior.bounds(config.region_margin_m)
    log = read_log(log_dir, bounds)
    if isinstance(prior, PriorSnapshot):
        if log.meta.region != prior.region:
            raise ValueError(f"log {log.log_id} is for region {log.meta.region!r}, the prior is of {prior.region!r}")
        index, context = prior.index, prior.context
    elif isinstance(prior, WindowIndex):
        index = prior
    else:  # a MapStore
        snap = PriorSnapshot.from_store(prior, log.meta.region)
        log = read_log(log_dir, snap.bounds(config.region_margin_m))
        index, context = snap.index, snap.context
    frames = source.frames(log, index, context)
    ev = traversal_evidence(frames, evidence_config)
    return vector_disagreement(ev, prior_near(index, ev), ev.observations, evidence_config)


def prior_near(index: WindowIndex, ev: TraversalEvidence) -> list:
    """The prior elements whose bbox meets the tiles the traversal observed (region frame)."""
    box = traversal_box(ev)
    return [] if box is None else index.elements_in_box(*box)


__all__ = ["prior_near", "process_log"]
