"""Biased training priors: an ego-frame map window changed the way PriorMaskMap trains (Syn-D-Maps).

`biased_prior(vectors, bias_type, ratio, rng)` takes the true vectors of one frame, each ``(cls, pts)``
with ``pts`` (P, 2) in the ego frame (a crossing as its outline), and returns the prior the network
sees: for the four topology-altering types (widening, narrowing, addition, reduction) a fraction
`ratio` of the frame's lane groups is changed (stochastic rounding, so the expected fraction is exact;
PriorMaskMap trains with 0.6); ``"random"`` draws one of the four uniformly per frame, as the seed
paper trains. For ``"rotation"`` the whole frame rotates about the centroid of its points and `ratio` is
the target fraction of points moved more than `BiasConfig.rotation_distance_m`. Output vectors are
resampled to the input's point count (crossings as closed outlines, first point == last).

`local_prior(vectors, rng)` is the nightly alternative: the truth with one or two small local world
changes (the scenario engine's operators), what a mostly-correct stale map looks like.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from changedet.synth import changes as C
from changedet.synth import mix as M
from changedet.synth.lanegroups import find_lane_groups
from mapstore.elements import PED_CROSSING, MapElement
from models.bev import NUM_POINTS, resample_polyline

TOPOLOGY_BIASES: tuple[str, ...] = ("widening", "narrowing", "addition", "reduction")
BIAS_TYPES: tuple[str, ...] = TOPOLOGY_BIASES + ("rotation", "translation", "warp", "random", "none")

Vector = tuple[int, np.ndarray]  # (class id, (P, 2) ego-frame points)


@dataclass(frozen=True)
class BiasConfig:
    """Sizes of the training-prior biases (Syn-D-Maps / PriorMaskMap values)."""

    widening_factor: float = 1.2  # Syn-D-Maps lane widening
    narrowing_factor: float = 0.8  # Syn-D-Maps lane narrowing
    rotation_distance_m: float = 1.0  # Syn-D-Maps distance levels 0.5 / 1.0 / 1.5 ("medium")
    translation_m: float = 1.0  # global shift
    warp_amplitude_m: float = 1.0  # Bezier bend peak
    op: C.OpConfig = C.OpConfig(compute_area=False)  # a training prior needs no affected area


def _vector_element(i: int, cls: int, pts: np.ndarray) -> MapElement | None:
    pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
    if cls == PED_CROSSING:
        if len(pts) < 3:
            return None
        poly = Polygon(pts)
        if not poly.is_valid:
            fixed = shapely.make_valid(poly)
            polys = [g for g in getattr(fixed, "geoms", [fixed]) if isinstance(g, Polygon)]
            if not polys:
                return None
            poly = max(polys, key=lambda g: g.area)
        return MapElement(f"v{i}", cls, poly) if poly.area > 0 else None
    line = LineString(pts)
    return MapElement(f"v{i}", int(cls), line) if line.length > 0 else None


def _element_vector(el: MapElement, n_points: int) -> Vector:
    """(cls, (n_points, 2)); coordinates kept as they are when the count already fits (rigid changes
    keep point correspondence), else resampled by arc length (crossings closed: first == last)."""
    xy = np.asarray(el.geom.exterior.coords if isinstance(el.geom, Polygon) else el.geom.coords)[:, :2]
    return el.cls, (xy.copy() if len(xy) == n_points else resample_polyline(xy, n_points))


def _as_elements(vectors: Sequence[Vector]) -> tuple[list[MapElement], list[Vector], dict[str, Vector]]:
    """Vectors -> (elements "v<index>" the operators can change, the vectors that make no element (kept as
    they are), and each element's original vector)."""
    elements, passthrough, original = [], [], {}
    for i, (cls, pts) in enumerate(vectors):
        el = _vector_element(i, int(cls), pts)
        if el is None:
            passthrough.append((int(cls), np.asarray(pts, dtype=np.float64).copy()))
        else:
            elements.append(el)
            original[el.id] = (int(cls), np.asarray(pts, dtype=np.float64).copy())
    return elements, passthrough, original


def _as_vectors(elements: list[MapElement], records: list[C.ChangeRecord], original: dict[str, Vector],
                n_points: int) -> list[Vector]:
    """Elements after the changes -> vectors: an unchanged element gives back its original points exactly."""
    changed = set().union(*[r.changed_ids for r in records]) if records else set()
    return [original[e.id] if e.id in original and e.id not in changed else _element_vector(e, n_points)
            for e in elements]


def _stochastic_round(x: float, rng: np.random.Generator) -> int:
    return int(math.floor(x + rng.random()))


def biased_prior(
    vectors: Sequence[Vector],
    bias_type: str,
    ratio: float,
    rng: np.random.Generator,
    config: BiasConfig = BiasConfig(),
) -> tuple[list[Vector], list[C.ChangeRecord]]:
    """The biased prior of one frame and the records of what changed (ids are "v<index>")."""
    if bias_type not in BIAS_TYPES:
        raise ValueError(f"unknown bias type {bias_type!r}; expected one of {', '.join(BIAS_TYPES)}")
    if not 0.0 <= ratio <= 1.0:
        raise ValueError(f"bias ratio must be in [0, 1], got {ratio}")
    n_points = int(np.asarray(vectors[0][1]).shape[0]) if len(vectors) else NUM_POINTS
    elements, passthrough, original = _as_elements(vectors)
    if bias_type == "random":
        bias_type = TOPOLOGY_BIASES[int(rng.integers(len(TOPOLOGY_BIASES)))]
    records: list[C.ChangeRecord] = []
    op = config.op
    try:
        if bias_type == "rotation":
            if ratio > 0:
                elements, rec = C.rotate_patch(elements, rng, C.RotationParams(ratio, config.rotation_distance_m,
                                                                               None, op))
                records.append(rec)
        elif bias_type == "translation":
            elements, rec = C.translate(elements, rng, C.TranslationParams(config.translation_m, None, op))
            records.append(rec)
        elif bias_type != "none":
            groups = find_lane_groups(elements, op.group)
            k = min(len(groups), _stochastic_round(ratio * len(groups), rng))
            for gi in rng.permutation(len(groups))[:k]:
                site = C.Site.full(groups[int(gi)])
                fn, prm = {
                    "widening": (C.widen_lane, C.LaneScaleParams(config.widening_factor, site, None, op)),
                    "narrowing": (C.narrow_lane, C.LaneScaleParams(config.narrowing_factor, site, None, op)),
                    "addition": (C.add_lane, C.LaneCountParams(site, None, op)),
                    "reduction": (C.reduce_lane, C.LaneCountParams(site, None, op)),
                    "warp": (C.warp_group, C.WarpParams(config.warp_amplitude_m, site, op)),
                }[bias_type]
                try:
                    elements, rec = fn(elements, rng, prm)
                except C.ChangeNotApplicable:
                    continue  # this group cannot take the change (e.g. one lane left); others still can
                records.append(rec)
    except C.ChangeNotApplicable:
        pass  # a frame the bias cannot apply to (e.g. too few points to rotate): the prior stays true
    return _as_vectors(elements, records, original, n_points) + passthrough, records


@dataclass(frozen=True)
class LocalChangeConfig:
    """Local changes of one frame's prior: the world-change operators of a scenario, sized for a 60 m frame.

    Every kind the scenario engine makes at night (weights: TbV's lane-geometry / crosswalk frequencies for
    those three, the rest one share each between them): the prior then differs from the truth in one to
    `max_changes` small places, as a stale map does, instead of in 60 % of its lane groups."""

    weights: tuple[tuple[str, float], ...] = (
        (M.LANE_GEOMETRY_CHANGE, 0.30), (M.DELETE_CROSSWALK, 0.12), (M.INSERT_CROSSWALK, 0.12),
        (M.DELETE_DIVIDER, 0.10), (M.LANE_ADDITION, 0.08), (M.LANE_REDUCTION, 0.08), (M.LANE_WIDENING, 0.06),
        (M.LANE_NARROWING, 0.06), (M.LOCAL_WARP, 0.08))
    max_changes: int = 2  # ours: 1..max_changes changes per frame
    site_length_m: float = 10.0  # ours: full-effect stretch (a scenario uses 20 m; a frame is 60 m long)
    taper_m: float = 5.0  # ours: ramps on each side (a scenario uses 10 m)
    min_separation_m: float = 5.0  # ours: two changes of one frame stay this far apart
    attempts_per_change: int = 8  # ours: site proposals per change (a frame has few lane groups; each costs ~5 ms)
    type_draws_per_change: int = 2

    def mix(self) -> M.ChangeMix:
        return M.ChangeMix(dict(self.weights), M.ChangeSizes(site_length_m=self.site_length_m, taper_m=self.taper_m))


def _local_changes(vectors: Sequence[Vector], rng: np.random.Generator, config: LocalChangeConfig
                   ) -> tuple[list[MapElement], list[Vector], dict[str, Vector], list[C.ChangeRecord], int]:
    """1..max_changes local world changes of one frame's vectors: (elements after them, passthrough vectors,
    original vectors by element id, records, points per vector)."""
    n_points = int(np.asarray(vectors[0][1]).shape[0]) if len(vectors) else NUM_POINTS
    elements, passthrough, original = _as_elements(vectors)
    wcfg = C.WorldChangeConfig(attempts_per_change=config.attempts_per_change,
                               type_draws_per_change=config.type_draws_per_change, restarts=0)
    records: list[C.ChangeRecord] = []
    for k in range(1 + int(rng.integers(config.max_changes)), 0, -1):  # fewer when the frame has no room
        try:
            elements, records = C.apply_world_changes(elements, k, rng, config.mix(), config.min_separation_m, wcfg)
            break
        except C.ChangeNotApplicable:
            continue
    return elements, passthrough, original, records, n_points


def local_prior(vectors: Sequence[Vector], rng: np.random.Generator,
                config: LocalChangeConfig = LocalChangeConfig()) -> tuple[list[Vector], list[C.ChangeRecord]]:
    """The prior of one frame with 1..max_changes local world changes (ids "v<index>"); the vectors as they
    are when the frame has no site for any (a short or empty street)."""
    elements, passthrough, original, records, n_points = _local_changes(vectors, rng, config)
    return _as_vectors(elements, records, original, n_points) + passthrough, records


def _min_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Smallest distance between the points of (P, 2) a and (Q, 2) b."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    return float(np.min(np.linalg.norm(a[:, None, :] - b[None, :, :], axis=-1)))


def local_world(vectors: Sequence[Vector], dashed: Sequence[bool], rng: np.random.Generator,
                config: LocalChangeConfig = LocalChangeConfig()
                ) -> tuple[list[Vector], list[bool], list[C.ChangeRecord]]:
    """The WORLD of one frame with 1..max_changes local changes, as a sensor sees a road rebuilt since the map
    was drawn: (vectors, one dashed flag per vector, records). The changes are `local_prior`'s; what differs is
    the side they are put on (the prior then is the map as it was, the frame's true vectors). A line keeps
    its dashed flag through a change; a new line (an added lane's divider) is painted like the nearest line
    of its class, a crossing is never dashed."""
    if len(dashed) != len(vectors):
        raise ValueError(f"local_world: {len(dashed)} dashed flags for {len(vectors)} vectors")
    elements, passthrough, original, records, n_points = _local_changes(vectors, rng, config)
    out = _as_vectors(elements, records, original, n_points)
    flags = []
    for e, (cls, pts) in zip(elements, out):
        if e.id in original:
            flags.append(bool(dashed[int(e.id[1:])]))
            continue
        same = [int(k[1:]) for k, (c, _) in original.items() if c == cls]
        if cls == PED_CROSSING or not same:
            flags.append(False)
            continue
        near = min(same, key=lambda j: _min_distance(original[f"v{j}"][1], pts))
        flags.append(bool(dashed[near]))
    return out + passthrough, flags + [False] * len(passthrough), records


__all__ = ["BIAS_TYPES", "TOPOLOGY_BIASES", "BiasConfig", "LocalChangeConfig", "Vector", "biased_prior", "local_prior",
           "local_world"]
