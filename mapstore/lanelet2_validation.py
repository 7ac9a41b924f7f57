"""Lanelet2's own checks on a map, and the rules the project adds on top of them.

The pip package has no `lanelet2_validation` tool, so a map (a region's elements and lanes) is written as Lanelet2
(`mapstore.lanelet2_export`) to a temporary file and:
  * load            - read back with `lanelet2.io.loadRobust`: every error it reports;
  * routing         - given the traffic rules of `Lanelet2ValidationConfig` (Germany, vehicle), a routing graph is
                      built: every message of its `checkValidity()`;
and, on top:
  * bounds_cross    - a lanelet whose left and right bounds cross;
  * dangling_successor - a lane whose lane-graph successor Lanelet2 does not see follow it (their bounds do not
                      share end points: the lanelet leads nowhere);
  * crosswalk_without_road - a crosswalk lanelet that overlaps no vehicle lanelet.
Each issue has a key made of its rule and the ids it names; ids are stable across versions (the export keeps
source ids and hashes stored ids), so the issues of a base map and of the same map with a patch applied compare:
`new_issues` is what the patch adds. Geometry: region frame (metres).
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import lanelet2
import shapely
from shapely.geometry import LineString, Polygon

from mapstore.crs import Region
from mapstore.elements import Lane, MapElement
from mapstore.lanelet2_export import Lanelet2ExportConfig, build_lanelet2_map
from mapstore.versioning import Op

RULES = ("load", "routing", "bounds_cross", "dangling_successor", "crosswalk_without_road")


@dataclass(frozen=True)
class Lanelet2ValidationConfig:
    location: str = "Germany"  # lanelet2.traffic_rules.Locations member (the only one the package ships)
    participant: str = "Vehicle"  # lanelet2.traffic_rules.Participants member the routing graph is built for
    # A crosswalk lanelet must overlap a road lanelet by at least this much to have a road under it: lanelets that
    # only touch along an edge overlap by ~0 (float noise); a real crossing covers a lane's width x ~3 m.
    min_crosswalk_road_m2: float = 0.5
    export: Lanelet2ExportConfig = field(default_factory=Lanelet2ExportConfig)


@dataclass(frozen=True)
class Issue:
    rule: str  # one of RULES
    key: str  # stable across versions: the rule and the ids it names
    message: str


def _xy(ls) -> list[tuple[float, float]]:
    return [(p.x, p.y) for p in ls]


def validate_map(region: Region, version: int, elements: list[MapElement], lanes: list[Lane],
                 cfg: Lanelet2ValidationConfig | None = None) -> list[Issue]:
    """Every issue of the map (see the module docstring), sorted by key."""
    cfg = cfg or Lanelet2ValidationConfig()
    lmap0, rep, proj = build_lanelet2_map(region, version, elements, lanes, cfg.export)
    with tempfile.TemporaryDirectory(prefix="changedet-l2v-") as d:
        path = Path(d) / "map.osm"
        lanelet2.io.write(str(path), lmap0, proj)
        lmap, errors = lanelet2.io.loadRobust(str(path), proj)
    issues = [Issue("load", f"load:{e}", f"Lanelet2 cannot load it: {e}") for e in errors]
    rules = lanelet2.traffic_rules.create(getattr(lanelet2.traffic_rules.Locations, cfg.location),
                                          getattr(lanelet2.traffic_rules.Participants, cfg.participant))
    graph = lanelet2.routing.RoutingGraph(lmap, rules)
    issues += [Issue("routing", f"routing:{m}", f"routing graph: {m}") for m in graph.checkValidity()]

    vehicle, crosswalks = [], []
    for ll in lmap.laneletLayer:
        left, right = LineString(_xy(ll.leftBound)), LineString(_xy(ll.rightBound))
        if left.crosses(right):
            issues.append(Issue("bounds_cross", f"bounds_cross:{ll.id}",
                                f"lanelet {ll.id}: its left bound {ll.leftBound.id} crosses its right bound "
                                f"{ll.rightBound.id}"))
        sub = ll.attributes["subtype"] if "subtype" in ll.attributes else ""  # noqa: SIM401 (no get on AttributeMap)
        poly = shapely.make_valid(Polygon(_xy(ll.leftBound) + _xy(ll.rightBound)[::-1]))
        (crosswalks if sub == "crosswalk" else vehicle).append((ll.id, poly))
    if crosswalks:
        tree = shapely.STRtree([p for _, p in vehicle])
        for cid, poly in crosswalks:
            hits = tree.query(poly)
            if not any(poly.intersection(vehicle[int(i)][1]).area >= cfg.min_crosswalk_road_m2 for i in hits):
                issues.append(Issue("crosswalk_without_road", f"crosswalk_without_road:{cid}",
                                    f"crosswalk lanelet {cid} has no road under it"))

    following = {ll.id: {f.id for f in graph.following(ll, False)} for ll in graph.passableLaneletSubmap().laneletLayer}
    for ln in lanes:
        me = rep.lanelet_of.get(ln.id)
        if me is None or me not in following:
            continue
        for s in ln.successors:
            other = rep.lanelet_of.get(s)
            if other is not None and other in following and other not in following[me]:
                issues.append(Issue("dangling_successor", f"dangling_successor:{me}->{other}",
                                    f"lanelet {me} (lane {ln.id}): its successor {other} (lane {s}) does not follow "
                                    f"it in Lanelet2 (their bounds do not meet)"))
    return sorted(issues, key=lambda i: i.key)


def apply_ops_to(elements: list[MapElement], ops: list[Op]) -> list[MapElement]:
    """The elements with the ops applied in memory (retire drops, replace swaps geometry / attrs, add adds)."""
    by_id = {e.id: e for e in elements}
    for op in ops:
        old = by_id.pop(op.element_id, None)
        if op.kind == "retire":
            continue
        attrs = dict(old.attrs) if op.attrs is None and old is not None else dict(op.attrs or {})
        by_id[op.element_id] = MapElement(op.element_id, op.cls, op.geom, attrs)
    return sorted(by_id.values(), key=lambda e: e.id)


def new_issues(region: Region, version: int, elements: list[MapElement], lanes: list[Lane], ops: list[Op],
               cfg: Lanelet2ValidationConfig | None = None) -> list[Issue]:
    """The issues of the map with `ops` applied that the map without them (`elements` at `version`) lacks."""
    before = {i.key for i in validate_map(region, version, elements, lanes, cfg)}
    after = validate_map(region, version, apply_ops_to(elements, ops), lanes, cfg)
    return [i for i in after if i.key not in before]


__all__ = ["RULES", "Issue", "Lanelet2ValidationConfig", "apply_ops_to", "new_issues", "validate_map"]
