"""Lane-graph edits that keep a world's lanes consistent with its changed elements.

A world change moves, adds or removes lines (`changedet.synth.changes`); the drives of a scenario follow
the world's lane centrelines (`changedet.synth.drives`). Each lane-structure operator therefore hands
back, in its ChangeRecord, a `LaneEdit` (lanes before -> lanes after) made from the same field or cut:

  * a lateral warp (widening, narrowing, re-striping, local warp) moves the centrelines with the field
    that moved the lines, so a centre between two lines moves by the mean of their moves;
  * a lane added at the curb: the lanes of the outer lane are copied one lane width outward over the
    stretch (tapering back onto the original outside it) and linked into the graph beside them;
  * a lane removed at the curb: the lanes of the removed lane merge into the next lane over the stretch;
  * a rigid move (rotation, translation) moves the lanes it covers like the elements.

Operators that only repaint (divider deleted, dashed / solid, crosswalks) leave the lanes as they are.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
from shapely.geometry import LineString

from changedet.synth.lanegroups import Axis, LateralMap, Window, warp_elements
from mapstore.elements import DIVIDER, Lane, MapElement

LaneEdit = Callable[[list[Lane]], list[Lane]]


def _as_lines(lanes: list[Lane]) -> list[MapElement]:
    return [MapElement(ln.id, DIVIDER, ln.centerline) for ln in lanes]


def lanes_in_band(lanes: list[Lane], axis: Axis, window: Window, n_lo: float, n_hi: float) -> set[str]:
    """Ids of the lanes whose centreline, where the window reaches it, lies between offsets n_lo < n < n_hi
    of the axis (median offset of its points inside the window's support)."""
    s_a, s_b = window.support(axis)
    out = set()
    for ln in lanes:
        s, n = axis.project(np.asarray(ln.centerline.coords)[:, :2])
        inside = (s >= s_a) & (s <= s_b)
        if inside.any() and n_lo < float(np.median(n[inside])) < n_hi:
            out.add(ln.id)
    return out


def warp_lanes(axis: Axis, gmap: LateralMap, window: Window, spacing: float, eps_m: float,
               band: tuple[float, float] | None = None) -> LaneEdit:
    """An edit moving lane centrelines by dn(s, n) = window(s) * gmap(n), as `warp_elements` moves lines;
    with `band` (n_lo, n_hi) only the lanes in that band move."""

    def edit(lanes: list[Lane]) -> list[Lane]:
        only = lanes_in_band(lanes, axis, window, *band) if band is not None else None
        res = warp_elements(_as_lines(lanes), axis, gmap, window, spacing, eps_m, only_ids=only)
        return [ln if e.geom is ln.centerline or e.id not in res.moved else replace(ln, centerline=e.geom)
                for ln, e in zip(lanes, res.elements)]

    return edit


def add_parallel_lanes(axis: Axis, shift_m: float, window: Window, band: tuple[float, float], spacing: float,
                       eps_m: float, tag: str) -> LaneEdit:
    """An edit adding, for each lane in `band`, a copy shifted `shift_m` sideways under `window` (the new
    lane). A copy keeps its original's successors (copies where those were copied too), and every lane that
    leads into an original not itself copied may lead into the copy as well."""
    n_lo, n_hi = band
    pad = abs(shift_m) + 1.0
    gmap = LateralMap((n_lo - pad, n_hi + pad), (shift_m, shift_m))  # a constant shift across the band

    def edit(lanes: list[Lane]) -> list[Lane]:
        ids = lanes_in_band(lanes, axis, window, n_lo, n_hi)
        if not ids:
            return lanes
        res = warp_elements(_as_lines(lanes), axis, gmap, window, spacing, eps_m, only_ids=ids)
        copy_of = {ln.id: f"{ln.id}~{tag}" for ln in lanes if ln.id in res.moved}
        out = []
        for ln in lanes:
            extra = [copy_of[s] for s in ln.successors if s in copy_of and ln.id not in copy_of]
            out.append(replace(ln, successors=list(ln.successors) + extra) if extra else ln)
        for ln, e in zip(lanes, res.elements):
            if ln.id in copy_of:
                out.append(Lane(copy_of[ln.id], e.geom, ln.width, [copy_of.get(s, s) for s in ln.successors],
                                dict(ln.attrs, synth="lane_addition")))
        return out

    return edit


def rigid_lanes(fn: Callable[[np.ndarray], np.ndarray], covers: Callable[[LineString], bool]) -> LaneEdit:
    """An edit moving every lane whose centreline `covers` accepts by the rigid map fn ((N, 2) -> (N, 2))."""

    def edit(lanes: list[Lane]) -> list[Lane]:
        out = []
        for ln in lanes:
            if covers(ln.centerline):
                xy = np.asarray(ln.centerline.coords)[:, :2]
                ln = replace(ln, centerline=LineString(fn(xy)))
            out.append(ln)
        return out

    return edit


def lanes_after(lanes: list[Lane], edits: list[LaneEdit | None]) -> list[Lane]:
    """The lanes after a sequence of changes (their edits in order; None leaves the lanes as they are)."""
    for edit in edits:
        if edit is not None:
            lanes = edit(lanes)
    return lanes


__all__ = ["LaneEdit", "add_parallel_lanes", "lanes_after", "lanes_in_band", "rigid_lanes", "warp_lanes"]
