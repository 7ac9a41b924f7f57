"""One plain description per network that gives a frame source its vectors (issue 30, item 4).

Every stage that used to ask "is it PGMapNet?" reads the description of the frame source it was handed
instead: the decisions (`changedet.decide`: whose PACE decides, hence which floors), the patch builder
(`changedet.patches.build`: may the vectors retire elements on their own), the nightly flow (does the
source read the region's SD layer and memory; can it map a region with no HD map), the command line
(`--model WORD[:PATH]`, `--vectors WORD[:PATH]`, the checkpoint it defaults to, the command that trains one).

`NETWORKS` maps a frame source's `.name` to its description; a plain dict of frozen dataclasses, nothing
registers itself. The oracle is no network (ground truth plus noise) and has none.

    describe(name)             -> NetworkDescription of a source name (ValueError naming the known ones)
    parse_spec(value, option)  -> (description, checkpoint Path) for "WORD" / "WORD:PATH" of a network with a
                                  spec word, None for anything else (a plain PriorMaskMap checkpoint path);
                                  SpecError (a ValueError) for "WORD:" with no path
    missing_checkpoint(d, p)   -> the one-line message for a checkpoint that is not there
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from changedet.paths import ROOT

WEIGHTS = ROOT / "models" / "weights"
PACE_NETWORK = "priormaskmap"  # every network source takes PACE (and beta) from PriorMaskMap today


class SpecError(ValueError):
    """A `--model` / `--vectors` value that names a network wrongly (a usage error on the command line)."""


@dataclass(frozen=True)
class NetworkDescription:
    """What the pipeline needs to know about one frame source's networks (module doc)."""

    name: str  # the frame source's `.name`: what decide / patches / night are handed
    vectors: str  # the source's `.vectors`: the network whose vectors build the patches (reports, bench keys)
    spec: str  # the word of `--vectors WORD` (and `--model WORD[:PATH]` where `takes_path`)
    takes_path: bool  # "WORD:PATH" selects another checkpoint (PriorMaskMap: --model PATH / --checkpoint PATH)
    reads: tuple[str, ...]  # the vector network's inputs (its batch keys)
    outputs: tuple[str, ...]  # the FrameOutputs fields the source fills from its networks
    decoding: str  # how the vectors come out of the network
    pace: str  # the network whose PACE decides the tiles: the decision floors are calibrated for it (decide)
    vectors_decide: bool  # its vectors may retire a prior element on their own (PatchConfig.retire_by_vectors)
    needs_context: bool  # reads the region's RegionContext (SD layer, memory) through the PriorSnapshot
    maps_without_prior: bool  # its vectors can draw a region that has no HD map (changedet.patches.bootstrap)
    default_checkpoint: Path  # the vector network's checkpoint when none is named
    title: str  # the network's name in messages
    train: str  # how to train its checkpoint (named in the missing-checkpoint error)


PRIORMASKMAP = NetworkDescription(
    name="model", vectors="priormaskmap", spec="priormaskmap", takes_path=False,
    reads=("sensor", "prior_pts", "prior_cls", "prior_valid", "prior_raster"),
    outputs=("pace_probs", "beta", "vectors", "class_probs"),
    decoding="set prediction (models.priormaskmap.postprocess)",
    pace=PACE_NETWORK, vectors_decide=True, needs_context=False, maps_without_prior=False,
    default_checkpoint=WEIGHTS / "priormaskmap_tiny.pt", title="PriorMaskMap",
    train="changedet train --config tiny --out {path} --minutes M")

PGMAPNET = NetworkDescription(
    name="pgmapnet", vectors="pgmapnet", spec="pgmapnet", takes_path=True,
    reads=("sensor", "sd_raster", "memory_raster", "anchor_pts", "anchor_cls", "anchor_valid"),
    outputs=("pace_probs", "beta", "vectors", "class_probs"),  # PACE, beta, classes: PriorMaskMap's
    decoding="set prediction (models.priormaskmap.postprocess on PGMapNet's grid)",
    # issue 8: its vectors build patches but do not decide
    pace=PACE_NETWORK, vectors_decide=False, needs_context=True, maps_without_prior=True,
    default_checkpoint=WEIGHTS / "pgmapnet_tiny.pt", title="PGMapNet",
    train="changedet train --model pgmapnet --config tiny --out {path} --minutes M")

DENSE = NetworkDescription(
    name="dense", vectors="dense", spec="dense", takes_path=True,
    reads=("sensor",),
    outputs=("pace_probs", "beta", "vectors", "class_probs"),  # PACE, beta: PriorMaskMap's; classes: the dense net's
    decoding="per-cell classes and direction, vectorised (models.vectorize; changedet.frames.dense_source)",
    # as PGMapNet's: a second network's vectors build patches, PriorMaskMap's PACE decides
    pace=PACE_NETWORK, vectors_decide=False, needs_context=False, maps_without_prior=True,
    default_checkpoint=WEIGHTS / "dense_tiny.pt", title="dense",
    train="changedet train --model dense --config tiny --recipe nightly --stage full --out {path} --minutes M")

NETWORKS: dict[str, NetworkDescription] = {d.name: d for d in (PRIORMASKMAP, PGMAPNET, DENSE)}


def describe(name: str) -> NetworkDescription:
    """The description of the frame source named `name` (a source's `.name`); ValueError for another name."""
    try:
        return NETWORKS[name]
    except KeyError:
        raise ValueError(f"no network frame source {name!r}; expected one of {', '.join(NETWORKS)}") from None


def spec_words(with_path: bool = False) -> list[str]:
    """The spec words, as help texts write them: priormaskmap, pgmapnet[:PATH], dense[:PATH]."""
    return [d.spec + ("[:PATH]" if with_path and d.takes_path else "") for d in NETWORKS.values()]


def parse_spec(value: str | Path | None, option: str = "--model") -> tuple[NetworkDescription, Path] | None:
    """'WORD' -> (its description, its default checkpoint), 'WORD:PATH' -> (its description, PATH), for the
    networks that take a path (pgmapnet, dense); None for anything else (no value, or a checkpoint path).
    SpecError for 'WORD:' with no path (the message names `option`)."""
    if value is None:
        return None
    text = str(value)
    for d in NETWORKS.values():
        if not d.takes_path:
            continue
        if text == d.spec:
            return d, d.default_checkpoint
        if text.startswith(d.spec + ":"):
            path = text[len(d.spec) + 1:]
            if not path:
                raise SpecError(f"{option} {text!r}: give the checkpoint after '{d.spec}:' (or just '{d.spec}')")
            return d, Path(path)
    return None


def missing_checkpoint(d: NetworkDescription, path: Path) -> str:
    """One line: no checkpoint of network `d` at `path`, and the command that trains one."""
    return f"no {d.title} checkpoint at {path}; train one with `{d.train.format(path=path)}`"


__all__ = ["DENSE", "NETWORKS", "PGMAPNET", "PRIORMASKMAP", "NetworkDescription", "SpecError", "describe",
           "missing_checkpoint", "parse_spec", "spec_words"]
