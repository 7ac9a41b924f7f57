"""HD-map granularity for the training worlds: long lines cut into lane-segment-length pieces.

A real HD map stores its lines in short pieces: AV2 cuts every lane boundary at each lane segment,
Lanelet2 at each lanelet. Measured on the validation maps (``/work/diag``-style count, see
docs/decisions.md "Training worlds cut into lane-segment pieces"): AV2 dividers have a median
length of 10-15 m (p90 24-34 m), Lanelet2 dividers 11.7 m and its road boundaries 6.8 m. The
generated training worlds draw each line in one piece per road edge: Helsinki dividers 16.7 m median
but p90 60 m, Kotka 89 m, the procedural junctions 120 m. A 60 m x 30 m frame of a real map holds
about twice as many instances (18.8 mean, up to 54) as one of the training worlds (8.5, up to 27),
so a network trained on the worlds as generated never sees a dense frame and never uses its
later prior-anchored queries.

`segment_world` cuts every divider and boundary of a world at seeded random arc lengths drawn
uniformly from a class's piece range (the seed is the element id, so a world is cut the same way in
every process). Pieces keep the element's class and attributes; ids get a ``#k`` suffix. Crossings
(polygons) stay whole. Only the training worlds are cut: the validation maps are real.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass

import numpy as np
from shapely.geometry import LineString
from shapely.ops import substring

from changedet.synth.world import World
from mapstore.elements import BOUNDARY, DIVIDER, MapElement


@dataclass(frozen=True)
class SegmentConfig:
    """Piece lengths (metres, uniform in [lo, hi]) per class (ours, from the measurements above)."""

    divider_piece_m: tuple[float, float] = (5.0, 20.0)  # median 12.5 m: AV2 dividers' median is 10-15 m
    # mean 22.5 m: between Lanelet2's boundaries (6.8 m median) and AV2's (one piece per road side)
    boundary_piece_m: tuple[float, float] = (5.0, 40.0)


def cut_lengths(total_m: float, lo: float, hi: float, rng: np.random.Generator) -> list[float]:
    """Arc-length cut positions (strictly inside (0, total_m)) for pieces of length in [lo, hi].

    Pieces are drawn one after another; the last one takes what is left, and when that would be
    shorter than lo it joins the piece before it (so no piece is shorter than lo unless the line is).
    """
    if not 0.0 < lo <= hi:
        raise ValueError(f"piece lengths need 0 < lo <= hi, got ({lo}, {hi})")
    cuts: list[float] = []
    s = 0.0
    while True:
        s += float(rng.uniform(lo, hi))
        if s >= total_m - lo:
            return cuts
        cuts.append(s)


def segment_line(line: LineString, lo: float, hi: float, seed_key: str) -> list[LineString]:
    """One line -> its pieces, cut at seeded random lengths (seed: crc32 of seed_key)."""
    rng = np.random.default_rng(zlib.crc32(seed_key.encode()))
    cuts = cut_lengths(float(line.length), lo, hi, rng)
    if not cuts:
        return [line]
    ends = [0.0] + cuts + [float(line.length)]
    return [substring(line, a, b) for a, b in zip(ends[:-1], ends[1:])]


def segment_world(world: World, cfg: SegmentConfig = SegmentConfig()) -> World:
    """The world with its dividers and boundaries cut into pieces (lanes and crossings unchanged)."""
    ranges = {DIVIDER: cfg.divider_piece_m, BOUNDARY: cfg.boundary_piece_m}
    out: list[MapElement] = []
    for e in world.elements:
        if e.cls not in ranges or not isinstance(e.geom, LineString):
            out.append(e)
            continue
        lo, hi = ranges[e.cls]
        pieces = segment_line(e.geom, lo, hi, f"{world.name}/{e.id}")
        if len(pieces) == 1:
            out.append(e)
            continue
        out.extend(MapElement(id=f"{e.id}#{k}", cls=e.cls, geom=p, attrs=dict(e.attrs)) for k, p in enumerate(pieces))
    return dataclasses.replace(world, elements=out)  # a subclass (OSMWorld) keeps its fields, e.g. sd_roads


__all__ = ["SegmentConfig", "cut_lengths", "segment_line", "segment_world"]
