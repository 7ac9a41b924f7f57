"""Drawing style of the training worlds: lines close together, as real HD maps draw them.

Our OSM and OpenDRIVE worlds draw one line per lane edge and one kerb per road side, each far from the
next: in a Krems frame 98 % of the prior's line cells have no other line within 1.5 m. Real maps do not:
in the AV2 validation logs 13-17 % of the line cells have another line 0.7-1.5 m away (an edge line
inside the kerb, a bike-lane or buffer line beside a lane line), and those cells hold 33-56 % of the
cells PACE calls erroneous on a correct prior (docs/results.md "Nightly recipe", PACE on correct priors).
The network never saw a correct prior with two lines that close, so it calls one of them wrong.

`style_world` adds such companion lines to a training world, seeded by element id (the same world is
styled the same way in every process):

  * an **edge line** (solid white divider) inside a kerb: per boundary, with probability
    `edge_line_p`, a line offset `edge_offset_m` toward the road (the side of the nearest lane);
  * a **line pair**: per divider, with probability `pair_p`, a second line `pair_offset_m` to a random
    side, solid or dashed;

each covering a random part of its parent (`cover`), so line ends fall inside frames. A companion that
would come within `min_gap_m` of any other line (or cross one) is not drawn. The lines are part of the
world: the sensor paints them, the truth and a correct prior hold them.
"""

from __future__ import annotations

import dataclasses
import zlib
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString
from shapely.ops import substring
from shapely.strtree import STRtree

from changedet.synth.world import World
from mapstore.elements import BOUNDARY, DIVIDER, MapElement

SOLID_WHITE = {"mark_type": "SOLID_WHITE", "dashed": False, "solid": True, "color": "white"}
DASHED_WHITE = {"mark_type": "DASHED_WHITE", "dashed": True, "solid": False, "color": "white"}
ROAD_SIDE_PROBE_M = 2.0  # ours: a kerb's road side is the side whose point this far off is nearer a lane
LANE_SEARCH_M = 10.0  # ours: lanes farther than this from that point do not count (a kerb with no lane near)


@dataclass(frozen=True)
class StyleConfig:
    """Companion lines per training world (ours: sized so that about as many line cells have another line
    0.7-1.5 m away as on the AV2 logs, 9-14 %; the styled towns have 5.5-16.6 %, docs/decisions.md)."""

    edge_line_p: float = 0.2  # share of kerbs (boundaries) given an edge line
    edge_offset_m: tuple[float, float] = (0.4, 1.5)  # edge line to kerb, uniform
    pair_p: float = 0.1  # share of dividers given a second line beside them
    pair_offset_m: tuple[float, float] = (0.6, 1.5)  # the pair's spacing, uniform
    pair_dashed_p: float = 0.5  # share of pair lines drawn dashed
    cover: tuple[float, float] = (0.4, 1.0)  # share of the parent's length a companion runs along
    min_gap_m: float = 0.3  # a companion this near another line (parent aside) is not drawn
    min_length_m: float = 3.0  # shorter companions are not drawn

    def __post_init__(self) -> None:
        for name in ("edge_line_p", "pair_p", "pair_dashed_p"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"StyleConfig.{name} must be in [0, 1], got {getattr(self, name)}")
        for name in ("edge_offset_m", "pair_offset_m", "cover"):
            lo, hi = getattr(self, name)
            if not 0.0 < lo <= hi or (name == "cover" and hi > 1.0):
                raise ValueError(f"StyleConfig.{name} needs 0 < lo <= hi (<= 1 for cover), got ({lo}, {hi})")


def _stretch(line: LineString, cover: tuple[float, float], rng: np.random.Generator) -> LineString:
    """A random part of `line` covering a share in `cover` of its length."""
    share = float(rng.uniform(*cover))
    start = float(rng.uniform(0.0, 1.0 - share)) * line.length
    return substring(line, start, start + share * line.length)


def _lane_distance(p, lanes: STRtree, centrelines: list) -> float:
    """Metres from point p to the nearest lane centreline within LANE_SEARCH_M (inf when none)."""
    near = lanes.query(p.buffer(LANE_SEARCH_M))
    return min(float(centrelines[i].distance(p)) for i in near) if len(near) else np.inf


def _road_side(line: LineString, lanes: STRtree | None, centrelines: list) -> float:
    """+1 when the road (the nearest lane centreline) lies left of the line, -1 when right."""
    if lanes is None:
        return 1.0
    mid = line.interpolate(0.5, normalized=True)
    ahead = line.interpolate(min(line.length, line.project(mid) + 0.5))
    d = np.asarray(ahead.coords[0]) - np.asarray(mid.coords[0])
    n = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9)  # (2,) left normal
    m = np.asarray(mid.coords[0])
    left = _lane_distance(shapely.points(m + ROAD_SIDE_PROBE_M * n), lanes, centrelines)
    right = _lane_distance(shapely.points(m - ROAD_SIDE_PROBE_M * n), lanes, centrelines)
    return 1.0 if left <= right else -1.0


def companion(e: MapElement, cfg: StyleConfig, side: float, rng: np.random.Generator) -> MapElement | None:
    """The companion line of one divider or kerb (or None when the draw gives it none)."""
    if e.cls == BOUNDARY:
        if rng.random() >= cfg.edge_line_p:
            return None
        offset, attrs, tag = side * float(rng.uniform(*cfg.edge_offset_m)), SOLID_WHITE, "edge"
    else:
        if rng.random() >= cfg.pair_p:
            return None
        offset = float(rng.choice([-1.0, 1.0])) * float(rng.uniform(*cfg.pair_offset_m))
        attrs, tag = (DASHED_WHITE if rng.random() < cfg.pair_dashed_p else SOLID_WHITE), "pair"
    part = _stretch(e.geom, cfg.cover, rng)
    if part.length < cfg.min_length_m:
        return None
    g = shapely.offset_curve(part, offset, join_style="round")  # + left, - right
    if not isinstance(g, LineString) or g.is_empty or g.length < cfg.min_length_m:
        return None
    return MapElement(id=f"{e.id}~{tag}", cls=DIVIDER, geom=g, attrs=dict(attrs) | {"synth": f"style_{tag}"})


def style_world(world: World, cfg: StyleConfig = StyleConfig()) -> World:
    """The world with companion lines added (its own elements and lanes unchanged)."""
    lines = [e for e in world.elements if e.cls in (DIVIDER, BOUNDARY) and isinstance(e.geom, LineString)]
    if not lines:
        return world
    geoms = [e.geom for e in world.elements if e.cls in (DIVIDER, BOUNDARY)]
    tree = STRtree(geoms)
    centrelines = [ln.centerline for ln in world.lanes]
    lanes = STRtree(centrelines) if centrelines else None
    added: list[MapElement] = []
    drawn: list = []  # companions kept so far (two companions must not touch either)
    for e in lines:
        rng = np.random.default_rng(zlib.crc32(f"{world.name}/{e.id}/style".encode()))
        side = _road_side(e.geom, lanes, centrelines) if e.cls == BOUNDARY else 1.0
        c = companion(e, cfg, side, rng)
        if c is None:
            continue
        zone = c.geom.buffer(cfg.min_gap_m)
        near = [geoms[i] for i in tree.query(zone, predicate="intersects")]
        if any(g is not e.geom for g in near) or any(zone.intersects(d) for d in drawn):
            continue
        added.append(c)
        drawn.append(c.geom)
    return dataclasses.replace(world, elements=list(world.elements) + added)


__all__ = ["StyleConfig", "companion", "style_world"]
