"""Vetting of candidate patches: configurable rules, each failure with a reason string.

Per operation ("op rules": a failing op is DROPPED from the patch, with its reason):
  * support       - add / replace(moved) need >= `min_support` distinct traversals; a retire (or a
                    trim) needs its cells observed by >= `min_support` traversals (median);
  * geometry      - valid, non-degenerate (validate_element), lines simple (no self-crossing);
  * length        - lines >= `min_length_m`, crossings >= `min_crossing_area_m2`;
  * reliable      - never retire or trim an element whose observed cells are mostly reliable
                    (rel_share > `max_retire_rel_share`);
  * new place     - a moved line or crossing, and a crossing added from the drives' vectors, need paint at
                    the new place: >= `min_new_place_cells` of the cells only the new geometry passes through
                    seen by enough traversals, with a mean P(erroneous) >= `min_new_place_err`
                    (`changedet.patches.build.new_place_evidence`).
Per patch ("review rules": the patch needs a person):
  * spread        - traversals disagree: an op's spread > `max_spread_m`;
  * continuity    - an end point of a new or moved line meets nothing: no prior element (other
                    than itself), no other new geometry of the patch, within `continuity_tol_m`;
  * size          - the patch retires more than `max_retire_share` of a tile's live elements, or
                    has more than `max_ops` operations;
  * lanelet2      - in a region with lanes, the map around the patch (`lanelet2_margin_m`) written as Lanelet2,
                    loaded and routed by Lanelet2 itself, shows an error the same map without the patch does not
                    have (`mapstore.lanelet2_validation`: load errors, checkValidity(), crossing bounds, dangling
                    successors, crosswalks with no road under them). Skipped when lanelet2 is not installed.
  * crossing_overlap - a new or moved crossing covers more than `max_crossing_overlap_share` of another live
                    crossing (or the other of it): one crossing drawn twice. Off in the shipped rule set.
  * divider_outside_road - a new or moved divider has, over more than `max_outside_share` of its length, a road
                    edge (boundary) within `road_reach_m` on one side only: it lies beyond the kerb. Off in the
                    shipped rule set.
The op rule "geometry" is split in the rule set as geometry (valid, non-degenerate; cannot be turned off),
self_intersection and length. Which rules run, and their numbers, come from a region's rule set
(`changedet.patches.vet_rules`, the shipped `vet_rules.json`); a rule in `VetConfig.off` does not run.
Outcome: `rejected` when no op survives the op rules; else `needs_review` when any review rule
fires; else `approved`. Reasons name the op (kind, element id) and the numbers; `VetResult.findings` says which
rule gave each (`changedet.patches.vet_rules.vet_report` is the JSON of one patch's vetting).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Point, Polygon

from changedet.patches.model import Patch, patch_confidence
from mapstore import tiles
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, MapElement, validate_element
from mapstore.store import MapStore
from mapstore.versioning import Op


@dataclass(frozen=True)
class VetConfig:
    min_support: int = 3  # = decide.min_traversals: independent traversals behind every op (issue 6)
    min_length_m: float = 2.0  # shortest new line: one dash of a dashed divider is ~3 m; shorter is noise
    min_crossing_area_m2: float = 4.0  # a crossing is >= ~2 m x 3 m; smaller outlines are fragments
    max_retire_rel_share: float = 0.5  # an element whose observed cells are mostly reliable is never retired
    # a moved element's new place must read as paint the prior lacks. Training towns (Kotka, Krems, Monaco; 21
    # true re-stripings, network frames): mean P(erroneous) there 0.22-0.48 over >= 28 cells; their unchanged
    # lines offset 0.6-1.0 m (a network line sitting off a real one) read <= 0.11 (q99 0.03)
    min_new_place_cells: int = 4  # = PatchConfig.retire_min_cells: 2 m of line
    min_new_place_err: float = 0.15
    max_spread_m: float = 0.5  # traversals disagreeing by more need a person (patch error target 0.3 m)
    continuity_tol_m: float = 1.0  # end points this close to other map geometry are connected (= snap_tol_m)
    max_retire_share: float = 0.5  # retiring more than half a tile's elements needs manual approval
    max_ops: int = 50  # a patch larger than this needs manual approval (a group of tiles has ~10-30 elements)
    check_continuity: bool = True  # off for a region's first map (changedet.patches.bootstrap: no map to meet)
    check_lanelet2: bool = True  # the lanelet2 rule (regions without lanes never run it)
    # how far around the patch's geometry the lanelet2 rule builds the map: a lanelet is <= ~30 m long in city
    # maps (mapping_example.osm: median 11 m), so its neighbours and successors are inside
    lanelet2_margin_m: float = 30.0
    # two drawn crossings may touch (outlines +- 0.3 m over a ~4 m wide crossing: < 10 % of either); more overlap
    # is one crossing drawn twice
    max_crossing_overlap_share: float = 0.1
    road_reach_m: float = 20.0  # a road edge this far from a divider counts: 6 lanes x 3.5 m is ~21 m kerb to kerb
    max_outside_share: float = 0.5  # more than half a divider's length with a road edge on one side only
    road_sample_step_m: float = 1.0  # where along a divider the road edges are looked for
    # rules that do not run (names of changedet.patches.vet_rules.RULES); the shipped rule set leaves the two rules
    # added with it (issue 32) off, so vetting is what it was before rule sets
    off: frozenset[str] = frozenset({"crossing_overlap", "divider_outside_road"})
    rule_set: str = ""  # the rule set these numbers came from: "name@digest" (changedet.patches.vet_rules), "" = code

    def runs(self, rule: str) -> bool:
        """Whether a rule runs under this config."""
        legacy = {"continuity": self.check_continuity, "lanelet2": self.check_lanelet2}
        return rule not in self.off and legacy.get(rule, True)


@dataclass(frozen=True)
class Finding:
    """One rule's complaint: `kind` "drop" (an op rule: the op is dropped) or "review" (the patch needs a person)."""

    rule: str
    kind: str
    message: str
    element_id: str | None = None
    op: str | None = None

    def to_json(self) -> dict:
        return {"rule": self.rule, "kind": self.kind, "op": self.op, "element_id": self.element_id,
                "message": self.message}


@dataclass
class VetResult:
    status: str  # approved | needs_review | rejected
    reasons: list[str]
    kept: list[Op]
    dropped: list[tuple[Op, list[str]]]
    findings: list[Finding] = field(default_factory=list)


def _name(op: Op) -> str:
    return f"{op.kind} {op.element_id}"


def op_reasons(op: Op, cfg: VetConfig) -> list[str]:
    """Why an op must be dropped (empty: it passes the op rules)."""
    return [msg for _, msg in op_findings(op, cfg)]


def op_findings(op: Op, cfg: VetConfig) -> list[tuple[str, str]]:
    """(rule, reason) for every op rule the op fails (empty: it passes)."""
    out: list[tuple[str, str]] = []
    ev = op.evidence
    removes = op.kind == "retire" or ev.get("kind") == "trimmed"
    if removes:
        t = int(ev.get("traversals", 0))
        if cfg.runs("support") and t < cfg.min_support:
            out.append(("support", f"{_name(op)}: its cells were observed by {t} traversals < {cfg.min_support}"))
        rel = float(ev.get("rel_share", 0.0))
        if cfg.runs("reliable") and rel > cfg.max_retire_rel_share:
            out.append(("reliable", f"{_name(op)}: its cells are mostly reliable (reliable share {rel:.2f} > "
                                    f"{cfg.max_retire_rel_share})"))
    else:
        s = int(ev.get("support", 0))
        if cfg.runs("support") and s < cfg.min_support:
            out.append(("support", f"{_name(op)}: support {s} traversal(s) < {cfg.min_support}"))
        if cfg.runs("new_place"):
            out += [("new_place", r) for r in _new_place_reasons(op, cfg)]
    if op.geom is not None:
        try:
            validate_element(MapElement(op.element_id, op.cls, op.geom))
        except ValueError as e:
            out.append(("geometry", f"{_name(op)}: invalid geometry ({e})"))
            return out
        if isinstance(op.geom, LineString):
            if cfg.runs("self_intersection") and not op.geom.is_simple:
                out.append(("self_intersection", f"{_name(op)}: line crosses itself"))
            if cfg.runs("length") and op.geom.length < cfg.min_length_m:
                out.append(("length", f"{_name(op)}: length {op.geom.length:.2f} m < {cfg.min_length_m} m"))
        elif isinstance(op.geom, Polygon) and cfg.runs("length") and op.geom.area < cfg.min_crossing_area_m2:
            out.append(("length", f"{_name(op)}: area {op.geom.area:.2f} m^2 < {cfg.min_crossing_area_m2} m^2"))
    return out


def _new_place_reasons(op: Op, cfg: VetConfig) -> list[str]:
    """A move or a new crossing whose new place shows no paint: the drives' vectors sit off a line that did not
    move, or copy one nearby. Ops without `new_place` evidence (made by hand, or before this rule) are not
    judged by it."""
    place = op.evidence.get("new_place")
    if place is None:
        return []
    n, err = int(place["observed_cells"]), float(place["err_mean"])
    if n < cfg.min_new_place_cells:
        return [(f"{_name(op)}: {n} cell(s) of its new place seen well < {cfg.min_new_place_cells}: "
                 "nothing there confirms it")]
    if err < cfg.min_new_place_err:
        return [(f"{_name(op)}: its new place reads erroneous {err:.2f} < {cfg.min_new_place_err} over {n} cells: "
                 "no new paint there")]
    return []


def _continuity(store: MapStore, patch: Patch, ops: list[Op], cfg: VetConfig) -> list[str]:
    """End points of new / moved lines that meet no other geometry."""
    new = [op for op in ops if op.geom is not None and isinstance(op.geom, LineString)
           and op.evidence.get("kind") != "trimmed"]
    if not new:
        return []
    removed = {op.element_id for op in ops if op.kind in ("retire", "replace")}
    box = shapely.union_all([op.geom for op in new]).buffer(cfg.continuity_tol_m).bounds
    others = [e.geom for e in store.elements(patch.region, patch.base_version, bbox=box) if e.id not in removed]
    out = []
    for op in new:
        # the element's own old end points count as met: a replace keeps the prior's topology
        own = [Point(op.old_geom.coords[0]), Point(op.old_geom.coords[-1])] if isinstance(op.old_geom, LineString) else []
        near = others + own + [o.geom for o in ops if o is not op and o.geom is not None]
        for end in (Point(op.geom.coords[0]), Point(op.geom.coords[-1])):
            d = min((end.distance(g) for g in near), default=np.inf)
            if d > cfg.continuity_tol_m:
                out.append(f"{_name(op)}: end point ({end.x:.1f}, {end.y:.1f}) meets nothing within "
                           f"{cfg.continuity_tol_m} m (nearest {d:.1f} m)")
    return out


def _size(store: MapStore, patch: Patch, ops: list[Op], cfg: VetConfig) -> list[str]:
    out = []
    if len(ops) > cfg.max_ops:
        out.append(f"patch has {len(ops)} operations > {cfg.max_ops}")
    retired = [op.old_geom for op in ops if op.kind == "retire" and op.old_geom is not None]
    if not retired:
        return out
    for t in patch.tiles:
        xmin, ymin, xmax, ymax = (float(v) for v in tiles.tile_bounds(np.int64(t)))
        box = shapely.box(xmin, ymin, xmax, ymax)
        live = [e for e in store.elements(patch.region, patch.base_version, bbox=(xmin, ymin, xmax, ymax))
                if e.geom.intersects(box)]
        n_ret = sum(1 for g in retired if g.intersects(box))
        if live and n_ret / len(live) > cfg.max_retire_share:
            out.append(f"tile {t}: retires {n_ret} of its {len(live)} elements (> {cfg.max_retire_share:.0%})")
    return out


def _lanelet2(store: MapStore, patch: Patch, ops: list[Op], cfg: VetConfig) -> list[str]:
    """Errors Lanelet2 finds in the map around the patch with its ops applied and not without them."""
    geoms = [g for op in ops for g in (op.geom, op.old_geom) if g is not None]
    if not geoms:
        return []
    try:
        from mapstore.lanelet2_validation import new_issues
    except ModuleNotFoundError:  # the lanelet2 package is optional at run time
        return []
    box = shapely.union_all(geoms).buffer(cfg.lanelet2_margin_m).bounds
    lanes = store.lanes(patch.region, bbox=box)
    if not lanes:
        return []
    v = store.current_version(patch.region) if patch.base_version is None else patch.base_version
    els = store.elements(patch.region, v, bbox=box)
    return [f"lanelet2: {i.message} (the map without the patch has no such error)"
            for i in new_issues(store.get_region(patch.region), v, els, lanes, ops)]


def _crossing_overlap(store: MapStore, patch: Patch, ops: list[Op], cfg: VetConfig) -> list[str]:
    """New or moved crossings that cover another crossing (live at the base version, or new in the patch)."""
    new = [op for op in ops if op.cls == PED_CROSSING and isinstance(op.geom, Polygon) and op.geom.area > 0]
    if not new:
        return []
    removed = {op.element_id for op in ops if op.kind in ("retire", "replace")}
    box = shapely.union_all([op.geom for op in new]).bounds
    others = [(e.id, e.geom) for e in store.elements(patch.region, patch.base_version, bbox=box, classes=[PED_CROSSING])
              if e.id not in removed and isinstance(e.geom, Polygon) and e.geom.area > 0]
    out, seen = [], set()
    for op in new:
        for oid, g in others + [(o.element_id, o.geom) for o in new if o is not op]:
            pair = frozenset((op.element_id, oid))
            if pair in seen:
                continue
            seen.add(pair)
            share = op.geom.intersection(g).area / min(op.geom.area, g.area)
            if share > cfg.max_crossing_overlap_share:
                out.append(f"{_name(op)}: overlaps crossing {oid} by {share:.0%} of the smaller "
                           f"(> {cfg.max_crossing_overlap_share:.0%}): one crossing drawn twice?")
    return out


def _one_sided_share(line: LineString, edges: shapely.STRtree, cfg: VetConfig) -> tuple[float, int]:
    """(share of the judged samples along `line` with a road edge on one side only, number judged): a sample is
    judged when a perpendicular ray of `road_reach_m` meets a road edge on at least one side."""
    at = np.arange(cfg.road_sample_step_m / 2, line.length, cfg.road_sample_step_m)  # (S,)
    if len(at) == 0:
        return 0.0, 0
    eps = min(cfg.road_sample_step_m / 4, line.length / 4)
    p = shapely.get_coordinates(line.interpolate(at))  # (S, 2)
    a = shapely.get_coordinates(line.interpolate(np.maximum(at - eps, 0.0)))  # (S, 2)
    b = shapely.get_coordinates(line.interpolate(np.minimum(at + eps, line.length)))  # (S, 2)
    t = b - a
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-9)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1) * cfg.road_reach_m  # (S, 2) left normal
    hit = []
    for sign in (1.0, -1.0):
        rays = shapely.linestrings(np.stack([p, p + sign * n], axis=1))  # (S,) two-point rays
        idx = edges.query(rays, predicate="intersects")  # (2, K): ray index, edge index
        h = np.zeros(len(at), dtype=bool)
        h[idx[0]] = True
        hit.append(h)
    judged = hit[0] | hit[1]
    if not judged.any():
        return 0.0, 0
    return float((hit[0] ^ hit[1])[judged].mean()), int(judged.sum())


def _outside_road(store: MapStore, patch: Patch, ops: list[Op], cfg: VetConfig) -> list[str]:
    """New or moved dividers with a road edge on one side only over most of their length."""
    new = [op for op in ops if op.cls == DIVIDER and isinstance(op.geom, LineString)
           and op.evidence.get("kind") != "trimmed"]
    if not new:
        return []
    removed = {op.element_id for op in ops if op.kind in ("retire", "replace")}
    box = shapely.union_all([op.geom for op in new]).buffer(cfg.road_reach_m).bounds
    edges = [e.geom for e in store.elements(patch.region, patch.base_version, bbox=box, classes=[BOUNDARY])
             if e.id not in removed] + [op.geom for op in ops if op.cls == BOUNDARY and op.geom is not None]
    if not edges:  # no road edge known here: nothing to be outside of
        return []
    tree = shapely.STRtree(edges)
    out = []
    for op in new:
        share, judged = _one_sided_share(op.geom, tree, cfg)
        if judged and share > cfg.max_outside_share:
            out.append(f"{_name(op)}: {share:.0%} of its length has a road edge on one side only within "
                       f"{cfg.road_reach_m} m (> {cfg.max_outside_share:.0%}): it lies outside the road")
    return out


def vet(store: MapStore, patch: Patch, cfg: VetConfig = VetConfig()) -> VetResult:
    """Run every rule on a patch (does not write)."""
    kept, dropped, reasons, findings = [], [], [], []
    for op in patch.ops:
        r = op_findings(op, cfg)
        if r:
            dropped.append((op, [m for _, m in r]))
            reasons += [f"dropped {m}" for _, m in r]
            findings += [Finding(rule, "drop", m, op.element_id, op.kind) for rule, m in r]
        else:
            kept.append(op)
    if not kept:
        return VetResult("rejected", reasons or ["no operations"], kept, dropped, findings)
    review: list[tuple[str, str]] = []
    if cfg.runs("spread"):
        review += [("spread", (f"{_name(op)}: traversals disagree by {op.evidence['spread_m']:.2f} m > "
                               f"{cfg.max_spread_m} m"))
                   for op in kept if op.geom is not None and float(op.evidence.get("spread_m", 0.0)) > cfg.max_spread_m]
    for rule, check in (("continuity", _continuity), ("size", _size), ("crossing_overlap", _crossing_overlap),
                        ("divider_outside_road", _outside_road), ("lanelet2", _lanelet2)):
        if cfg.runs(rule):
            review += [(rule, m) for m in check(store, patch, kept, cfg)]
    findings += [Finding(rule, "review", m) for rule, m in review]
    status = "needs_review" if review else "approved"
    return VetResult(status, reasons + [m for _, m in review] or ["all rules passed"], kept, dropped, findings)


def vet_patch(store: MapStore, patch: Patch, cfg: VetConfig = VetConfig()) -> Patch:
    """Vet a stored candidate and write the outcome: status, reasons, kept ops (dropped ones go to
    provenance['dropped_ops'])."""
    from changedet.patches.lifecycle import save_patch

    res = vet(store, patch, cfg)
    patch.status = res.status
    patch.reasons = res.reasons
    patch.provenance["vet"] = {"rule_set": cfg.rule_set, "findings": [f.to_json() for f in res.findings]}
    if res.dropped:
        patch.provenance["dropped_ops"] = (patch.provenance.get("dropped_ops", [])
                                           + [op.to_json() | {"reasons": r} for op, r in res.dropped])
    if res.kept:
        patch.ops = res.kept
        patch.confidence = patch_confidence(res.kept, patch.provenance)
    with store.transaction():
        save_patch(store, patch)
    return patch


def vet_candidates(store: MapStore, region: str, cfg: VetConfig = VetConfig()) -> list[Patch]:
    """Vet every candidate patch of a region; returns them with their new status."""
    from changedet.patches.lifecycle import list_patches

    return [vet_patch(store, p, cfg) for p in list_patches(store, region, "candidate")]
