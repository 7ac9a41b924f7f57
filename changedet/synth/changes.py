"""Map change operators and the change record: what a changed map differs in, and where.

Every operator is ``op(elements, rng, params) -> (new_elements, ChangeRecord)`` on a list of
MapElements in any metric frame (a region map or an ego-frame window): the same operators make the
biased training priors (`changedet.synth.bias`) and the localised world changes of a scenario
(`apply_world_changes`). Lane-structure operators act on a lane group (`lanegroups`): with
``params.site`` None they change a whole random group (the training-prior use); with a `Site` they
change one stretch of it, with smooth tapers (the world-change use). Lines of a group are moved by a
monotone lateral field, so they stay in order and never cross; crossings inside the band move with
the road. Unchanged elements are returned as the same objects.

Types (semantics of Syn-D-Maps as intended, and of TbV):
  lane_widening / lane_narrowing  one lane x1.2 / x0.8 across; lines on each side pushed out / pulled
                                  in by 0.1 lane width
  lane_addition                   a lane and its divider added at the group's outer edge; the curb
                                  moves out by one lane width
  lane_reduction                  the outermost lane and its divider removed; the curb moves in
  rotation                        rigid rotation of a patch about the centroid of its points; angle by
                                  bisection so a target fraction of points moves more than d
  translation, local_warp         a global shift; a smooth Bezier bend of a group
  lane_geometry_change            one divider shifted laterally over a stretch (re-striping)
  delete_crosswalk / insert_crosswalk, delete_divider, dashed_solid
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry
from shapely.geometry.polygon import orient

from changedet.synth import mix as M
from changedet.synth.drives import DriveConfig
from changedet.synth.lane_edits import LaneEdit, add_parallel_lanes, rigid_lanes, warp_lanes
from changedet.synth.lanegroups import (
    FULL_GROUP_CONFIG,
    GroupConfig,
    LaneGroup,
    LateralMap,
    Window,
    affected_area,
    cut_elements,
    faded,
    find_lane_groups,
    group_at,
    line_parts,
    warp_elements,
)
from changedet.synth.world import World
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, Lane, MapElement


class ChangeNotApplicable(ValueError):
    """The operator cannot change this map here (no suitable group, lane, crossing, ...)."""


@dataclass
class Displacement:
    max_m: float  # largest point displacement of the element
    mean_m: float  # mean over its points that moved (more than OpConfig.eps_m)


@dataclass
class ChangeRecord:
    """What one change did: ids added / removed / moved (with displacement), and where."""

    change_type: str
    added: list[str] = field(default_factory=list)
    removed: list[str] = field(default_factory=list)
    moved: dict[str, Displacement] = field(default_factory=dict)
    attr_changed: list[str] = field(default_factory=list)
    area: BaseGeometry = field(default_factory=Polygon)  # union of buffered changed geometry
    params: dict = field(default_factory=dict)  # what the operator chose (lane index, factor, angle, ...)
    # lanes before -> lanes after (changedet.synth.lane_edits); None: the change leaves the lane graph alone
    lane_edit: LaneEdit | None = field(default=None, repr=False, compare=False)

    @property
    def changed_ids(self) -> set[str]:
        return set(self.added) | set(self.removed) | set(self.moved) | set(self.attr_changed)

    def to_dict(self) -> dict:
        """JSON-ready form (area as WKT), for ground truth files."""
        return {
            "change_type": self.change_type,
            "added": list(self.added),
            "removed": list(self.removed),
            "moved": {k: {"max_m": v.max_m, "mean_m": v.mean_m} for k, v in self.moved.items()},
            "attr_changed": list(self.attr_changed),
            "area_wkt": self.area.wkt,
            "params": {k: (float(v) if isinstance(v, (np.floating, np.integer)) else v) for k, v in self.params.items()},
        }


@dataclass(frozen=True)
class OpConfig:
    """Geometry tolerances shared by the operators."""

    spacing_m: float = 1.0  # lines are densified to this before a field bends them
    eps_m: float = 0.01  # displacement below this is "not moved" (1 cm, far below any map accuracy)
    area_radius_m: float = 1.0  # buffer of changed geometry in the affected area
    min_piece_m: float = 1.0  # shorter leftovers of a cut are dropped
    slot_tolerance_m: float = 0.6  # lateral half-width of a slot when cutting or copying its lines
    compute_area: bool = True  # training priors skip the affected area (it costs ~a third of the time)
    group: GroupConfig = FULL_GROUP_CONFIG  # grouping when the operator picks a group itself


@dataclass
class Site:
    """Where a group-based change applies: a group and the along-axis window of the change."""

    group: LaneGroup
    window: Window

    @classmethod
    def full(cls, group: LaneGroup) -> Site:
        return cls(group, Window())

    @classmethod
    def stretch(cls, group: LaneGroup, taper_m: float) -> Site:
        """The group's own stretch: full effect inside, tapers of `taper_m` at both ends."""
        return cls(group, Window(group.s_lo + taper_m, group.s_hi - taper_m, taper_m, full=False))

    def s_center(self) -> float:
        if self.window.full:
            return 0.5 * (self.group.s_lo + self.group.s_hi)
        return 0.5 * (self.window.s_a + self.window.s_b)

    def s_range(self) -> tuple[float, float]:
        """Full-effect range (the group's stretch when full)."""
        if self.window.full:
            return self.group.s_lo, self.group.s_hi
        return self.window.s_a, self.window.s_b


# ------------------------------------------------------------------ params


@dataclass
class LaneScaleParams:
    factor: float = 1.2  # 1.2 widening, 0.8 narrowing (Syn-D-Maps)
    site: Site | None = None
    lane_index: int | None = None  # gap index in the group (None: random lane)
    op: OpConfig = OpConfig()


@dataclass
class LaneCountParams:
    site: Site | None = None
    side: str | None = None  # "right" (lowest offset) or "left"; None: random applicable side
    op: OpConfig = OpConfig()


@dataclass
class RotationParams:
    target_fraction: float = 0.6  # Syn-D-Maps default error ratio
    distance_m: float = 1.0  # Syn-D-Maps levels 0.5 / 1.0 / 1.5
    patch: Polygon | None = None  # elements wholly inside rotate; None: all elements
    op: OpConfig = OpConfig()


@dataclass
class TranslationParams:
    distance_m: float = 1.0
    direction_rad: float | None = None  # None: random direction
    op: OpConfig = OpConfig()


@dataclass
class WarpParams:
    amplitude_m: float = 1.0  # peak lateral bend; sign random
    site: Site | None = None
    op: OpConfig = OpConfig()


@dataclass
class DividerShiftParams:
    shift_fraction: tuple[float, float] = (0.25, 0.45)  # x the narrower neighbouring gap
    site: Site | None = None
    op: OpConfig = OpConfig()


@dataclass
class CrosswalkDeleteParams:
    element_id: str | None = None  # None: random crossing
    op: OpConfig = OpConfig()


@dataclass
class CrosswalkInsertParams:
    width_m: float = 4.0
    min_spacing_m: float = 20.0  # no existing crossing centroid this close along the road
    site: Site | None = None
    op: OpConfig = OpConfig()


@dataclass
class LineEditParams:
    site: Site | None = None
    op: OpConfig = OpConfig()


# ------------------------------------------------------------------ helpers


def _id_maker(rng: np.random.Generator, tag: str) -> Callable[[str, int], str]:
    h = f"{int(rng.integers(1 << 40)):010x}"
    return lambda base, k: f"{base}~{tag}{h}.{k}"


def _pick_site(elements, rng, site: Site | None, cfg: OpConfig, ok: Callable[[LaneGroup], bool], what: str) -> Site:
    if site is not None:
        if not ok(site.group):
            raise ChangeNotApplicable(f"{what}: the given site's group (seed {site.group.seed_id}) does not allow it")
        return site
    groups = [g for g in find_lane_groups(elements, cfg.group) if ok(g)]
    if not groups:
        raise ChangeNotApplicable(f"{what}: no lane group in {len(elements)} elements allows it")
    return Site.full(groups[int(rng.integers(len(groups)))])


def _record(change_type, warp=None, cut=None, added_elems=(), removed_elems=(), params=None, cfg=OpConfig(),
            attr_changed=()):
    rec = ChangeRecord(change_type, params=dict(params or {}))
    geoms, pts = [], []
    if cut is not None:
        rec.removed += cut.removed
        rec.added += cut.added
        geoms += cut.cut_geoms
    if warp is not None:
        rec.moved = {k: Displacement(*v) for k, v in warp.moved.items()}
        pts += warp.moved_points
    for e in added_elems:
        rec.added.append(e.id)
        geoms.append(e.geom)
    for e in removed_elems:
        rec.removed.append(e.id)
        geoms.append(e.geom)
    rec.attr_changed = list(attr_changed)
    rec.area = affected_area(geoms, pts, cfg.area_radius_m) if cfg.compute_area else Polygon()
    return rec


def _side_knots(g: LaneGroup, dn_by_slot: list[float], cfg: OpConfig) -> LateralMap:
    return faded(list(g.offsets), dn_by_slot, g_margin(cfg))


def g_margin(cfg: OpConfig) -> float:
    return cfg.group.band_margin_m


def _sides(g: LaneGroup, side: str | None, rng) -> list[str]:
    sides = ["right", "left"] if side is None else [side]
    if any(s not in ("right", "left") for s in sides):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    return [sides[i] for i in rng.permutation(len(sides))]


def _outer(g: LaneGroup, side: str) -> tuple[int, int, int]:
    """(outer slot, next slot, next-but-one slot) indices on a side (-1 where absent)."""
    K = len(g.slots)
    if side == "right":
        return 0, (1 if K > 1 else -1), (2 if K > 2 else -1)
    return K - 1, (K - 2 if K > 1 else -1), (K - 3 if K > 2 else -1)


def _slot_strip(site: Site, offset: float, cfg: OpConfig, s_range: tuple[float, float] | None = None) -> Polygon:
    ax = site.group.axis
    a, b = s_range if s_range is not None else site.window.support(ax)
    return ax.strip(a, b, offset - cfg.slot_tolerance_m, offset + cfg.slot_tolerance_m, cfg.spacing_m)


# ------------------------------------------------------------------ Syn-D-Maps topology operators


def _scale_lane(elements, rng, p: LaneScaleParams, change_type: str):
    cfg = p.op
    if p.factor <= 0:
        raise ValueError(f"{change_type}: factor must be > 0, got {p.factor}")

    def ok(g):
        return bool(g.lane_indices(cfg.group)) and (p.lane_index is None or p.lane_index in g.lane_indices(cfg.group))

    site = _pick_site(elements, rng, p.site, cfg, ok, change_type)
    g = site.group
    lanes = g.lane_indices(cfg.group)
    j = p.lane_index if p.lane_index is not None else lanes[int(rng.integers(len(lanes)))]
    w = float(g.gaps()[j])
    delta = (p.factor - 1.0) * w / 2.0  # each side of the lane moves out (in) by this
    dn = [-delta if k <= j else delta for k in range(len(g.slots))]
    gmap = _side_knots(g, dn, cfg)
    warp = warp_elements(elements, g.axis, gmap, site.window, cfg.spacing_m, cfg.eps_m)
    params = {"lane_index": j, "width_before_m": w, "width_after_m": w * p.factor, "factor": p.factor,
              "seed_id": g.seed_id, "offsets": g.offsets.tolist()}
    rec = _record(change_type, warp=warp, params=params, cfg=cfg)
    rec.lane_edit = warp_lanes(g.axis, gmap, site.window, cfg.spacing_m, cfg.eps_m)  # lane centres move with it
    return warp.elements, rec


def widen_lane(elements: list[MapElement], rng: np.random.Generator, params: LaneScaleParams | None = None):
    """Lane widening: one lane x factor (>1) across; the lines on each side move out by (f-1)/2 lane widths."""
    params = params if params is not None else LaneScaleParams(1.2)
    if params.factor <= 1:
        raise ValueError(f"lane_widening needs factor > 1, got {params.factor}")
    return _scale_lane(elements, rng, params, M.LANE_WIDENING)


def narrow_lane(elements: list[MapElement], rng: np.random.Generator, params: LaneScaleParams | None = None):
    """Lane narrowing: one lane x factor (<1) across; the lines on each side are pulled in."""
    params = params if params is not None else LaneScaleParams(0.8)
    if params.factor >= 1:
        raise ValueError(f"lane_narrowing needs factor < 1, got {params.factor}")
    return _scale_lane(elements, rng, params, M.LANE_NARROWING)


def add_lane(elements: list[MapElement], rng: np.random.Generator, params: LaneCountParams | None = None):
    """Lane addition at a group's outer edge: a divider where the curb was, the curb moved out one lane.

    Where the outer line is a divider (a window with no curb on that side), a new divider is added one
    lane width beyond it and nothing moves.
    """
    params = params if params is not None else LaneCountParams()
    cfg = params.op

    def ok(g):
        return bool(g.lane_indices(cfg.group))

    site = _pick_site(elements, rng, params.site, cfg, ok, M.LANE_ADDITION)
    g = site.group
    side = _sides(g, params.side, rng)[0]
    e0, e1, _ = _outer(g, side)
    w = float(abs(g.slots[e1].offset - g.slots[e0].offset))
    if not (cfg.group.lane_width_min_m <= w <= cfg.group.lane_width_max_m):
        w = float(np.median(g.gaps()[g.lane_indices(cfg.group)]))
    sign = -1.0 if side == "right" else 1.0
    outer = g.slots[e0]
    by_id = {e.id: e for e in elements}
    s_lo, s_hi = site.s_range()
    strip = _slot_strip(site, outer.offset, cfg, (s_lo, s_hi))
    src = [p for i in outer.element_ids for p in line_parts(by_id[i].geom.intersection(strip), cfg.min_piece_m)]
    if not src:
        raise ChangeNotApplicable(f"{M.LANE_ADDITION}: outer line of group {g.seed_id} has nothing in the stretch")
    new_id = _id_maker(rng, "add")
    attrs = {"mark_type": "DASHED_WHITE", "dashed": True, "solid": False, "color": "white", "synth": M.LANE_ADDITION}
    if outer.cls == BOUNDARY:
        new = [MapElement(new_id(f"{g.seed_id}:divider", k), DIVIDER, geom, dict(attrs)) for k, geom in enumerate(src)]
        dn = [0.0] * len(g.slots)
        dn[e0] = sign * w
        warp = warp_elements(elements, g.axis, _side_knots(g, dn, cfg), site.window, cfg.spacing_m, cfg.eps_m)
        out = warp.elements + new
    else:
        shift = LateralMap((outer.offset - 2 * w - 1, outer.offset - w, outer.offset + w, outer.offset + 2 * w + 1),
                           (sign * w, sign * w, sign * w, sign * w))
        tmp = [MapElement("tmp", DIVIDER, geom) for geom in src]
        moved = warp_elements(tmp, g.axis, shift, Window(), cfg.spacing_m, cfg.eps_m).elements
        new = [MapElement(new_id(f"{g.seed_id}:divider", k), DIVIDER, m.geom, dict(attrs)) for k, m in enumerate(moved)]
        warp, out = None, list(elements) + new
    params_out = {"side": side, "lane_width_m": w, "outer_cls": outer.cls, "seed_id": g.seed_id,
                  "offsets": g.offsets.tolist(), "slots_before": len(g.slots)}
    rec = _record(M.LANE_ADDITION, warp=warp, added_elems=new, params=params_out, cfg=cfg)
    # the new lane: the outer lane's lanes copied one lane width outward over the stretch
    band = (min(outer.offset, g.slots[e1].offset), max(outer.offset, g.slots[e1].offset))
    rec.lane_edit = add_parallel_lanes(g.axis, sign * w, site.window, band, cfg.spacing_m, cfg.eps_m,
                                       new_id("lane", 0).split("~", 1)[1])
    return out, rec


def reduce_lane(elements: list[MapElement], rng: np.random.Generator, params: LaneCountParams | None = None):
    """Lane reduction: the outermost lane and its divider removed, the curb moved in onto the divider's place.

    Needs at least two lanes on the group so one remains. Where the outer line is a divider, it is removed.
    """
    params = params if params is not None else LaneCountParams()
    cfg = params.op

    def side_ok(g, side):
        e0, e1, e2 = _outer(g, side)
        if e2 < 0 or g.slots[e1].cls != DIVIDER:
            return False
        return g.slots[e0].cls == DIVIDER or cfg.group.lane_width_min_m <= abs(g.slots[e1].offset - g.slots[e0].offset)

    def ok(g):
        return any(side_ok(g, s) for s in (("right", "left") if params.side is None else (params.side,)))

    site = _pick_site(elements, rng, params.site, cfg, ok, M.LANE_REDUCTION)
    g = site.group
    side = next(s for s in _sides(g, params.side, rng) if side_ok(g, s))
    e0, e1, e2 = _outer(g, side)
    outer, nxt = g.slots[e0], g.slots[e1]
    new_id = _id_maker(rng, "red")
    lane_edit = None  # an outer divider removed (no curb on that side): the lanes stay as they are
    if outer.cls == BOUNDARY:
        cut = cut_elements(elements, set(nxt.element_ids), _slot_strip(site, nxt.offset, cfg), cfg.min_piece_m, new_id)
        # Compress [outer, next-but-one] onto [next, next-but-one]: the curb lands where the divider was.
        knots_n = [g.slots[k].offset for k in range(len(g.slots)) if k != e1]
        dn = [0.0] * len(knots_n)
        dn[0 if side == "right" else -1] = nxt.offset - outer.offset
        warp = warp_elements(cut.elements, g.axis, faded(knots_n, dn, g_margin(cfg)), site.window,
                             cfg.spacing_m, cfg.eps_m)
        out = warp.elements
        # the removed lane's lanes merge into the next lane: centre (outer+next)/2 -> (next+next-but-one)/2
        o0, o1, o2 = outer.offset, nxt.offset, g.slots[e2].offset
        merge = 0.5 * (o2 - o0)
        band = (min(o0, o1), max(o0, o1))
        pad = abs(merge) + 1.0
        lane_edit = warp_lanes(g.axis, LateralMap((band[0] - pad, band[1] + pad), (merge, merge)), site.window,
                               cfg.spacing_m, cfg.eps_m, band=band)
    else:
        cut = cut_elements(elements, set(outer.element_ids), _slot_strip(site, outer.offset, cfg), cfg.min_piece_m,
                           new_id)
        warp, out = None, cut.elements
    if not cut.removed and not cut.added:
        raise ChangeNotApplicable(f"{M.LANE_REDUCTION}: nothing to remove in group {g.seed_id}")
    params_out = {"side": side, "lane_width_m": float(abs(nxt.offset - outer.offset)), "outer_cls": outer.cls,
                  "seed_id": g.seed_id, "offsets": g.offsets.tolist(), "slots_before": len(g.slots)}
    rec = _record(M.LANE_REDUCTION, warp=warp, cut=cut, params=params_out, cfg=cfg)
    rec.lane_edit = lane_edit
    return out, rec


def _element_coords(el: MapElement) -> list[np.ndarray]:
    if isinstance(el.geom, Polygon):
        return [np.asarray(r.coords) for r in [el.geom.exterior, *el.geom.interiors]]
    return [np.asarray(el.geom.coords)]


def _rebuild(el: MapElement, rings: list[np.ndarray]) -> MapElement:
    if isinstance(el.geom, Polygon):
        return el.with_geom(Polygon(rings[0], rings[1:]))
    return el.with_geom(LineString(rings[0]))


def _rigid(elements, selected: set[str], fn, change_type, params, cfg):
    out, moved, geoms = [], {}, []
    for el in elements:
        if el.id not in selected:
            out.append(el)
            continue
        rings = _element_coords(el)
        new = [fn(r[:, :2]) for r in rings]
        d = np.concatenate([np.linalg.norm(n - r[:, :2], axis=1) for n, r in zip(new, rings)])
        if d.max() < cfg.eps_m:
            out.append(el)
            continue
        sel = d >= cfg.eps_m
        moved[el.id] = Displacement(float(d.max()), float(d[sel].mean()))
        new_el = _rebuild(el, new)
        geoms += [el.geom, new_el.geom]
        out.append(new_el)
    rec = ChangeRecord(change_type, moved=moved, params=params)
    rec.area = affected_area(geoms, [], cfg.area_radius_m) if cfg.compute_area else Polygon()
    return out, rec


def rotation_fraction(points: np.ndarray, center: np.ndarray, angle: float, distance_m: float) -> float:
    """Fraction of (N, 2) points that a rotation by `angle` about `center` moves more than `distance_m`."""
    r = np.linalg.norm(points - center, axis=1)
    return float(np.mean(2.0 * r * abs(math.sin(angle / 2.0)) > distance_m))


def rotate_patch(elements: list[MapElement], rng: np.random.Generator, params: RotationParams | None = None):
    """Rigid rotation of a patch about the centroid of its points, angle by bisection on [0, pi].

    The moved fraction grows monotonically with the angle (a point at radius r moves 2 r sin(a/2)), so
    bisection finds the smallest angle reaching the target; of the two bracketing angles the one whose
    fraction is nearer the target is used. Points are the elements' vertices (ego vectors: 20 each).
    """
    params = params if params is not None else RotationParams()
    cfg = params.op
    if not 0 < params.target_fraction <= 1:
        raise ValueError(f"rotation: target_fraction must be in (0, 1], got {params.target_fraction}")
    sel = [e for e in elements if params.patch is None or params.patch.contains(e.geom)]
    if not sel:
        raise ChangeNotApplicable("rotation: no element inside the patch")
    pts = np.concatenate([c[:, :2] for e in sel for c in _element_coords(e)])  # (N, 2)
    center = pts.mean(axis=0)
    d = params.distance_m
    if rotation_fraction(pts, center, math.pi, d) < params.target_fraction:
        raise ChangeNotApplicable(f"rotation: patch too small to move {params.target_fraction:.0%} of points > {d} m")
    lo, hi = 0.0, math.pi
    for _ in range(60):  # 2^-60 of pi: far below any point's threshold spacing
        mid = 0.5 * (lo + hi)
        if rotation_fraction(pts, center, mid, d) >= params.target_fraction:
            hi = mid
        else:
            lo = mid
    f_lo, f_hi = rotation_fraction(pts, center, lo, d), rotation_fraction(pts, center, hi, d)
    angle = lo if abs(f_lo - params.target_fraction) < abs(f_hi - params.target_fraction) else hi
    achieved = f_lo if angle == lo else f_hi
    angle *= 1.0 if rng.random() < 0.5 else -1.0
    c, s = math.cos(angle), math.sin(angle)
    R = np.array([[c, -s], [s, c]])

    def fn(xy):
        return (xy - center) @ R.T + center

    prm = {"angle_rad": angle, "center": center.tolist(), "target_fraction": params.target_fraction,
           "achieved_fraction": achieved, "distance_m": d, "n_points": len(pts)}
    out, rec = _rigid(elements, {e.id for e in sel}, fn, M.ROTATION, prm, cfg)
    patch = params.patch
    rec.lane_edit = rigid_lanes(fn, (lambda cl: True) if patch is None else patch.contains)  # lanes like elements
    return out, rec


def translate(elements: list[MapElement], rng: np.random.Generator, params: TranslationParams | None = None):
    """Global translation of every element by `distance_m` in one direction."""
    params = params if params is not None else TranslationParams()
    phi = params.direction_rad if params.direction_rad is not None else float(rng.uniform(0, 2 * math.pi))
    v = params.distance_m * np.array([math.cos(phi), math.sin(phi)])
    prm = {"dx_m": float(v[0]), "dy_m": float(v[1])}
    out, rec = _rigid(elements, {e.id for e in elements}, lambda xy: xy + v, M.TRANSLATION, prm, params.op)
    rec.lane_edit = rigid_lanes(lambda xy: xy + v, lambda cl: True)
    return out, rec


def bernstein_bump(t: np.ndarray) -> np.ndarray:
    """Quartic Bezier profile with control values (0, 0, 8/3, 0, 0): 0 with zero slope at t=0,1, peak 1 at 0.5."""
    t = np.clip(t, 0.0, 1.0)
    return 16.0 * t**2 * (1 - t) ** 2


@dataclass(frozen=True)
class _BumpWindow(Window):
    """A Window whose weight is the Bezier bump over [s_a, s_b] (zero outside)."""

    def __call__(self, s):
        return bernstein_bump((np.asarray(s, dtype=np.float64) - self.s_a) / (self.s_b - self.s_a))

    def support(self, axis):
        return self.s_a, self.s_b


def warp_group(elements: list[MapElement], rng: np.random.Generator, params: WarpParams | None = None):
    """Local warp: the whole cross-section of a group bent sideways by a smooth Bezier bump."""
    params = params if params is not None else WarpParams()
    cfg = params.op
    site = _pick_site(elements, rng, params.site, cfg, lambda g: True, M.LOCAL_WARP)
    g = site.group
    if site.window.full:
        a, b = g.s_lo, g.s_hi
    else:
        a, b = site.window.support(g.axis)
    amp = params.amplitude_m * (1.0 if rng.random() < 0.5 else -1.0)
    gmap = faded(list(g.offsets), [amp] * len(g.slots), g_margin(cfg))
    bump = _BumpWindow(a, b, 0.0, False)
    warp = warp_elements(elements, g.axis, gmap, bump, cfg.spacing_m, cfg.eps_m)
    prm = {"amplitude_m": amp, "s_range": [a, b], "seed_id": g.seed_id}
    rec = _record(M.LOCAL_WARP, warp=warp, params=prm, cfg=cfg)
    rec.lane_edit = warp_lanes(g.axis, gmap, bump, cfg.spacing_m, cfg.eps_m)
    return warp.elements, rec


# ------------------------------------------------------------------ TbV and line operators


def _interior_dividers(g: LaneGroup, cfg: OpConfig) -> list[int]:
    gaps = g.gaps()
    return [j for j in range(1, len(g.slots) - 1)
            if g.slots[j].cls == DIVIDER and min(gaps[j - 1], gaps[j]) >= cfg.group.lane_width_min_m]


def shift_divider(elements: list[MapElement], rng: np.random.Generator,
                  params: DividerShiftParams | None = None):
    """Lane geometry change (TbV): one interior divider re-striped sideways over a stretch."""
    params = params if params is not None else DividerShiftParams()
    cfg = params.op
    site = _pick_site(elements, rng, params.site, cfg, lambda g: bool(_interior_dividers(g, cfg)),
                      M.LANE_GEOMETRY_CHANGE)
    g = site.group
    js = _interior_dividers(g, cfg)
    j = js[int(rng.integers(len(js)))]
    o = g.offsets
    frac = float(rng.uniform(*params.shift_fraction))
    delta = frac * min(o[j] - o[j - 1], o[j + 1] - o[j]) * (1.0 if rng.random() < 0.5 else -1.0)
    gmap = LateralMap((o[j - 1], o[j], o[j + 1]), (0.0, delta, 0.0))
    warp = warp_elements(elements, g.axis, gmap, site.window, cfg.spacing_m, cfg.eps_m)
    prm = {"slot_index": j, "shift_m": float(delta), "seed_id": g.seed_id, "offsets": o.tolist()}
    rec = _record(M.LANE_GEOMETRY_CHANGE, warp=warp, params=prm, cfg=cfg)
    rec.lane_edit = warp_lanes(g.axis, gmap, site.window, cfg.spacing_m, cfg.eps_m)  # both lanes' centres move
    return warp.elements, rec


def delete_divider(elements: list[MapElement], rng: np.random.Generator, params: LineEditParams | None = None):
    """Divider deleted: the paint of one interior divider removed over the stretch (no taper)."""
    params = params if params is not None else LineEditParams()
    cfg = params.op
    site = _pick_site(elements, rng, params.site, cfg, lambda g: bool(_interior_dividers(g, cfg)), M.DELETE_DIVIDER)
    g = site.group
    js = _interior_dividers(g, cfg)
    j = js[int(rng.integers(len(js)))]
    strip = _slot_strip(site, g.slots[j].offset, cfg, None if site.window.full else site.s_range())
    cut = cut_elements(elements, set(g.slots[j].element_ids), strip, cfg.min_piece_m, _id_maker(rng, "del"))
    if not cut.removed:
        raise ChangeNotApplicable(f"{M.DELETE_DIVIDER}: nothing of slot {j} in the stretch")
    prm = {"slot_index": j, "seed_id": g.seed_id}
    return cut.elements, _record(M.DELETE_DIVIDER, cut=cut, params=prm, cfg=cfg)


def flip_dashed(attrs: dict) -> dict | None:
    """Attrs of a pure dashed mark made solid or a pure solid mark made dashed; None for mixed marks."""
    mt = str(attrs.get("mark_type", "")).upper()
    dashed = bool(attrs.get("dashed", "DASH" in mt))
    solid = bool(attrs.get("solid", "SOLID" in mt or not mt))
    if dashed and solid:
        return None
    if dashed:
        new_mt = mt.replace("DASHED", "SOLID").replace("DASH", "SOLID") if mt else "SOLID_WHITE"
    else:
        new_mt = mt.replace("DOUBLE_SOLID", "DOUBLE_DASH").replace("SOLID", "DASHED") if mt else "DASHED_WHITE"
    return {"mark_type": new_mt, "dashed": not dashed, "solid": dashed}


def toggle_dashed(elements: list[MapElement], rng: np.random.Generator, params: LineEditParams | None = None):
    """Dashed <-> solid: an interior divider's mark type flipped over the stretch (attribute change)."""
    params = params if params is not None else LineEditParams()
    cfg = params.op
    by_id = {e.id: e for e in elements}

    def flippable(g):
        return [j for j in _interior_dividers(g, cfg)
                if all(flip_dashed(by_id[i].attrs) is not None for i in g.slots[j].element_ids)]

    site = _pick_site(elements, rng, params.site, cfg, lambda g: bool(flippable(g)), M.DASHED_SOLID)
    g = site.group
    js = flippable(g)
    j = js[int(rng.integers(len(js)))]
    strip = _slot_strip(site, g.slots[j].offset, cfg, None if site.window.full else site.s_range())
    new_id = _id_maker(rng, "flip")
    out, removed, added, cut_geoms, changed = list(elements), [], [], [], []
    for i in g.slots[j].element_ids:
        cut = cut_elements(out, {i}, strip, cfg.min_piece_m, new_id, inside_attrs=flip_dashed(by_id[i].attrs))
        out = cut.elements
        removed += cut.removed
        added += cut.added
        cut_geoms += cut.cut_geoms
        changed += cut.retagged
    if not cut_geoms:
        raise ChangeNotApplicable(f"{M.DASHED_SOLID}: nothing of slot {j} in the stretch")
    rec = ChangeRecord(M.DASHED_SOLID, added=added, removed=removed, attr_changed=changed,
                       params={"slot_index": j, "seed_id": g.seed_id})
    rec.area = affected_area(cut_geoms, [], cfg.area_radius_m)
    return out, rec


def delete_crosswalk(elements: list[MapElement], rng: np.random.Generator,
                     params: CrosswalkDeleteParams | None = None):
    """Crosswalk deleted (TbV): one pedestrian crossing removed."""
    params = params if params is not None else CrosswalkDeleteParams()
    xws = [e for e in elements if e.cls == PED_CROSSING]
    if params.element_id is not None:
        xws = [e for e in xws if e.id == params.element_id]
        if not xws:
            raise ChangeNotApplicable(f"{M.DELETE_CROSSWALK}: no crossing {params.element_id!r}")
    if not xws:
        raise ChangeNotApplicable(f"{M.DELETE_CROSSWALK}: no crossing among {len(elements)} elements")
    victim = xws[int(rng.integers(len(xws)))]
    out = [e for e in elements if e.id != victim.id]
    return out, _record(M.DELETE_CROSSWALK, removed_elems=[victim], params={"element_id": victim.id}, cfg=params.op)


def _edge_point(axis, s: float, n_expect: float, n_inner: float, lines: list) -> np.ndarray:
    """Where the cross-section at s meets the curb lines, nearest the expected offset (or the offset)."""
    p_exp = axis.at(np.array([s]), np.array([n_expect]))[0]
    sign = np.sign(n_expect - n_inner) or 1.0
    ray = LineString(axis.at(np.array([s, s]), np.array([n_inner, n_expect + sign * 2.0])))
    best = None
    for ln in lines:
        hit = ray.intersection(ln)
        for p in getattr(hit, "geoms", [hit]):
            if isinstance(p, Point) and (best is None or p.distance(Point(p_exp)) < best.distance(Point(p_exp))):
                best = p
    return np.asarray(best.coords[0]) if best is not None else p_exp


def insert_crosswalk(elements: list[MapElement], rng: np.random.Generator,
                     params: CrosswalkInsertParams | None = None):
    """Crosswalk inserted (TbV): a zebra across a road with curbs on both sides, curb to curb."""
    params = params if params is not None else CrosswalkInsertParams()
    cfg = params.op

    def ok(g):
        return len(g.slots) >= 2 and g.slots[0].cls == BOUNDARY and g.slots[-1].cls == BOUNDARY

    site = _pick_site(elements, rng, params.site, cfg, ok, M.INSERT_CROSSWALK)
    g = site.group
    ax = g.axis
    a, b = site.s_range()
    if b - a < params.width_m:
        raise ChangeNotApplicable(f"{M.INSERT_CROSSWALK}: stretch shorter than the crossing")
    s_c = float(rng.uniform(a + params.width_m / 2, b - params.width_m / 2)) if site.window.full else site.s_center()
    o = g.offsets
    for e in elements:
        if e.cls == PED_CROSSING:
            cs, cn = ax.project(np.asarray(e.geom.centroid.coords))
            if abs(cs[0] - s_c) < params.min_spacing_m and o[0] - 2 <= cn[0] <= o[-1] + 2:
                raise ChangeNotApplicable(f"{M.INSERT_CROSSWALK}: crossing {e.id} already within "
                                          f"{params.min_spacing_m} m")
    by_id = {e.id: e for e in elements}
    right = [by_id[i].geom for i in g.slots[0].element_ids]
    left = [by_id[i].geom for i in g.slots[-1].element_ids]
    mid = 0.5 * (o[0] + o[-1])
    s1, s2 = s_c - params.width_m / 2, s_c + params.width_m / 2
    ring = [_edge_point(ax, s1, o[0], mid, right), _edge_point(ax, s2, o[0], mid, right),
            _edge_point(ax, s2, o[-1], mid, left), _edge_point(ax, s1, o[-1], mid, left)]
    poly = orient(Polygon(ring), sign=1.0)
    if not poly.is_valid or poly.area <= 0:
        raise ChangeNotApplicable(f"{M.INSERT_CROSSWALK}: degenerate crossing at s={s_c:.1f}")
    el = MapElement(_id_maker(rng, "xw")(f"{g.seed_id}:crossing", 0), PED_CROSSING, poly,
                    {"kind": "zebra", "synth": M.INSERT_CROSSWALK})
    prm = {"s_m": s_c, "seed_id": g.seed_id, "width_m": params.width_m}
    return list(elements) + [el], _record(M.INSERT_CROSSWALK, added_elems=[el], params=prm, cfg=cfg)


# ------------------------------------------------------------------ world changes


def _op_for(change_type: str, sizes: M.ChangeSizes, site: Site | None, patch: Polygon | None):
    """(operator, params) for a change type at a site, sizes from the mix."""
    t = change_type
    if t == M.LANE_WIDENING:
        return widen_lane, LaneScaleParams(sizes.widening_factor, site)
    if t == M.LANE_NARROWING:
        return narrow_lane, LaneScaleParams(sizes.narrowing_factor, site)
    if t == M.LANE_ADDITION:
        return add_lane, LaneCountParams(site)
    if t == M.LANE_REDUCTION:
        return reduce_lane, LaneCountParams(site)
    if t == M.ROTATION:
        return rotate_patch, RotationParams(sizes.rotation_target_fraction, sizes.rotation_distance_m, patch)
    if t == M.TRANSLATION:
        return translate, TranslationParams(sizes.translation_m)
    if t == M.LOCAL_WARP:
        return warp_group, WarpParams(sizes.warp_amplitude_m, site)
    if t == M.LANE_GEOMETRY_CHANGE:
        return shift_divider, DividerShiftParams(sizes.lane_shift_fraction, site)
    if t == M.INSERT_CROSSWALK:
        return insert_crosswalk, CrosswalkInsertParams(sizes.crosswalk_width_m, sizes.crosswalk_min_spacing_m, site)
    if t == M.DELETE_DIVIDER:
        return delete_divider, LineEditParams(site)
    if t == M.DASHED_SOLID:
        return toggle_dashed, LineEditParams(site)
    raise ValueError(f"no operator for change type {change_type!r}")


SITE_TYPES = {M.LANE_WIDENING, M.LANE_NARROWING, M.LANE_ADDITION, M.LANE_REDUCTION, M.LOCAL_WARP,
              M.LANE_GEOMETRY_CHANGE, M.INSERT_CROSSWALK, M.DELETE_DIVIDER, M.DASHED_SOLID}


@dataclass(frozen=True)
class WorldChangeConfig:
    """How sites for world changes are searched."""

    attempts_per_change: int = 150  # site proposals per change before another type is drawn
    type_draws_per_change: int = 8  # change types tried per change before giving up
    group: GroupConfig = GroupConfig()  # strict grouping: slots must cover 80 % of the stretch
    min_lane_overlap_m: float = 6.0  # with lanes given, a change must have a lane centreline this long within
    #                                  lane_reach_m of its affected area, so a planned drive passes over it (a
    #                                  pose every 4-7 m at urban speeds and 2 Hz; the planner retries the phase)
    lane_reach_m: float = DriveConfig().cover_tolerance_m  # how near the area a planned drive must pass
    restarts: int = 4  # a greedy placement that got stuck starts again this many times (rare on a real map)


def propose_site(elements: list[MapElement], tree: shapely.STRtree | None, rng: np.random.Generator, length: float,
                 taper: float, gcfg: GroupConfig = GroupConfig()) -> Site | None:
    """A random clean site `length` long (seed lines weighted by length) with tapers, or None on a miss."""
    tree = tree if tree is not None else shapely.STRtree([e.geom for e in elements])
    lines = [e for e in elements if e.cls in (DIVIDER, BOUNDARY) and isinstance(e.geom, LineString)
             and e.geom.length >= length]
    if not lines:
        return None
    w = np.array([e.geom.length - length + 1e-6 for e in lines])
    seed = lines[int(rng.choice(len(lines), p=w / w.sum()))]
    s_c = float(rng.uniform(length / 2, seed.geom.length - length / 2))
    g = group_at(elements, seed, s_c, length, gcfg, tree)
    if g is None or not g.clean or len(g.slots) < 2:
        return None
    return Site.stretch(g, taper)


def lane_overlap_m(area: BaseGeometry, lanes: list[Lane], tree: shapely.STRtree, reach_m: float) -> float:
    """Longest stretch of one lane centreline within `reach_m` of `area` (metres): how well a drive
    planned over the change (changedet.synth.drives.plan_traversals) passes it."""
    zone = area.buffer(reach_m)
    hits = tree.query(zone, predicate="intersects")
    return max((lanes[int(k)].centerline.intersection(zone).length for k in hits), default=0.0)


def _type_order(mix: M.ChangeMix, rng: np.random.Generator, draws: int):
    """Change types to try for one change: `draws` draws from the mix (its frequencies), then every type of
    the mix not drawn yet, in a weighted random order, so a change is placed when any type of the mix fits
    somewhere (an AV2 map has few stretches long enough for a re-striping, but crossings to delete)."""
    tried = []
    for _ in range(draws):
        t = mix.sample(rng)
        tried.append(t)
        yield t
    rest = {t: w for t, w in mix.probabilities().items() if t not in tried}
    while rest:
        t = M.ChangeMix(rest, mix.sizes).sample(rng)
        del rest[t]
        yield t


def apply_world_changes(
    world_or_elements: World | list[MapElement],
    n_changes: int,
    rng: np.random.Generator,
    mix: M.ChangeMix | None = None,
    min_separation_m: float = 30.0,
    config: WorldChangeConfig = WorldChangeConfig(),
    lanes: list[Lane] | None = None,
) -> tuple[list[MapElement], list[ChangeRecord]]:
    """Apply `n_changes` localised changes, types drawn from `mix` (None: `default_mix()`, TbV).

    Each change is placed where its affected area stays at least `min_separation_m` from every
    earlier change's. With `lanes` (the lane graph drives follow), a change is only placed where a lane
    runs through it (`config.min_lane_overlap_m`, checked on the lanes as changed so far), so the fleet
    can see it. Placement is greedy; when it gets stuck it starts again (`config.restarts` times, the
    rng running on). Raises ChangeNotApplicable, saying how many fit, when the map has no room for that many.
    """
    elements0 = list(world_or_elements.elements if isinstance(world_or_elements, World) else world_or_elements)
    best = 0
    for _ in range(config.restarts + 1):
        elements, records = _place_changes(elements0, n_changes, rng, mix, min_separation_m, config, lanes)
        if len(records) == n_changes:
            return elements, records
        best = max(best, len(records))
    where = " where a lane passes" if lanes is not None else ""
    raise ChangeNotApplicable(f"only {best} of {n_changes} world changes fit on this map (each needs a site"
                              f"{where}, {min_separation_m:g} m from the others); ask for --changes {best} or fewer")


def _place_changes(elements: list[MapElement], n_changes: int, rng: np.random.Generator, mix: M.ChangeMix | None,
                   min_separation_m: float, config: WorldChangeConfig,
                   lanes: list[Lane] | None) -> tuple[list[MapElement], list[ChangeRecord]]:
    """One greedy placement of up to n_changes changes (see apply_world_changes): the elements and the
    records of the changes it placed before it got stuck (all n_changes when it did not)."""
    elements = list(elements)
    lanes_now = list(lanes) if lanes is not None else None
    lane_tree = shapely.STRtree([ln.centerline for ln in lanes_now]) if lanes_now else None
    mix = mix if mix is not None else M.default_mix()
    sizes = mix.sizes
    length = sizes.site_length_m + 2 * sizes.taper_m
    records: list[ChangeRecord] = []
    taken = Polygon()
    for _ in range(n_changes):
        placed = False
        for t in _type_order(mix, rng, config.type_draws_per_change):
            tree = shapely.STRtree([e.geom for e in elements])
            for _ in range(config.attempts_per_change):
                site, patch = None, None
                if t in SITE_TYPES:
                    site = propose_site(elements, tree, rng, length, sizes.taper_m, config.group)
                    if site is None:
                        continue
                    g = site.group
                    zone = g.axis.strip(g.s_lo, g.s_hi, g.offsets[0], g.offsets[-1], 2.0)
                    if not taken.is_empty and zone.distance(taken) < min_separation_m:
                        continue
                    fn, prm = _op_for(t, sizes, site, None)
                elif t == M.DELETE_CROSSWALK:
                    xws = [e for e in elements if e.cls == PED_CROSSING
                           and (taken.is_empty or e.geom.distance(taken) >= min_separation_m)]
                    if not xws:
                        break
                    fn, prm = delete_crosswalk, CrosswalkDeleteParams(xws[int(rng.integers(len(xws)))].id)
                elif t == M.ROTATION:
                    anchor = elements[int(rng.integers(len(elements)))].geom.representative_point()
                    patch = anchor.buffer(sizes.rotation_patch_radius_m)
                    if not taken.is_empty and patch.distance(taken) < min_separation_m:
                        continue
                    fn, prm = _op_for(t, sizes, None, patch)
                else:
                    fn, prm = _op_for(t, sizes, None, None)
                try:
                    new, rec = fn(elements, rng, prm)
                except ChangeNotApplicable:
                    continue
                if not rec.changed_ids:
                    continue
                if lanes_now is not None:
                    after = rec.lane_edit(lanes_now) if rec.lane_edit is not None else lanes_now
                    ltree = lane_tree if after is lanes_now else shapely.STRtree([ln.centerline for ln in after])
                    if not after or lane_overlap_m(rec.area, after, ltree, config.lane_reach_m) < config.min_lane_overlap_m:
                        continue  # no drive would pass over it: another site
                    lanes_now, lane_tree = after, ltree
                elements = new
                records.append(rec)
                taken = shapely.union_all([taken, rec.area]) if not taken.is_empty else rec.area
                placed = True
                break
            if placed:
                break
        if not placed:
            break
    return elements, records


__all__ = [
    "ChangeNotApplicable",
    "ChangeRecord",
    "CrosswalkDeleteParams",
    "CrosswalkInsertParams",
    "Displacement",
    "DividerShiftParams",
    "LaneCountParams",
    "LaneScaleParams",
    "LineEditParams",
    "OpConfig",
    "RotationParams",
    "Site",
    "TranslationParams",
    "WarpParams",
    "WorldChangeConfig",
    "add_lane",
    "apply_world_changes",
    "lane_overlap_m",
    "bernstein_bump",
    "delete_crosswalk",
    "delete_divider",
    "flip_dashed",
    "insert_crosswalk",
    "narrow_lane",
    "propose_site",
    "reduce_lane",
    "rotate_patch",
    "rotation_fraction",
    "shift_divider",
    "toggle_dashed",
    "translate",
    "warp_group",
    "widen_lane",
]
