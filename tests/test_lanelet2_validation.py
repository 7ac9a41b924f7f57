"""Validation by Lanelet2 as a vet rule (mapstore.lanelet2_validation, changedet.patches.vet `lanelet2`): a patch
that adds an error the map without it lacks goes to needs_review with the message; a harmless one is approved."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import shapely
from shapely.geometry import LineString

pytest.importorskip("lanelet2", reason="the lanelet2 package is not installed")

from changedet.patches.model import Patch
from changedet.patches.vet import VetConfig, vet
from mapstore.elements import DIVIDER, PED_CROSSING
from mapstore.importers.lanelet2 import read_lanelet2
from mapstore.lanelet2_validation import validate_map
from mapstore.store import MapStore
from mapstore.versioning import Op

REGION = "karlsruhe"
EVIDENCE = {"support": 5, "spread_m": 0.1, "confidence": 0.9}


@pytest.fixture(scope="module")
def store(lanelet2_osm: Path, tmp_path_factory):
    s = MapStore.open(tmp_path_factory.mktemp("l2v") / "m.duckdb")
    s.import_result(read_lanelet2(lanelet2_osm, REGION))
    yield s
    s.close()


def patch_of(store: MapStore, *ops: Op) -> Patch:
    return Patch("Pl2", REGION, [], list(ops), {"base_version": store.current_version(REGION), "evidence": {}}, 0.9)


def bound_divider(store: MapStore):
    """(a lane, its left bound divider element, the lane's right bound points (R, 2)) with a divider on the left."""
    live = {e.id: e for e in store.elements(REGION)}
    for ln in store.lanes(REGION):
        b = ln.attrs["bounds"]
        el = live.get(f"{ln.id.rsplit(':ll', 1)[0]}:w{b['left']['way']}")
        if el is not None and el.cls == DIVIDER and len(el.geom.coords) >= 2 and ln.centerline.length > 8:
            return ln, el, np.asarray(b["right"]["xy"])
    raise AssertionError("no lane with a divider on its left")


def replace_op(store: MapStore, el, geom) -> Op:
    return Op("replace", el.id, el.cls, geom=geom, old_geom=el.geom, base_hash=store.element_hash(el),
              evidence=dict(EVIDENCE))


def test_the_original_map_loads_and_routes(store):
    issues = validate_map(store.get_region(REGION), 1, store.elements(REGION), store.lanes(REGION))
    assert not [i for i in issues if i.rule in ("load", "routing", "bounds_cross")]


def test_a_divider_moved_across_the_lane_needs_review(store):
    ln, el, right = bound_divider(store)
    c = np.asarray(ln.centerline.coords)
    mid = c[len(c) // 2]
    across = mid + 2.0 * (right[np.argmin(np.linalg.norm(right - mid, axis=1))] - mid)  # beyond the right bound
    g = np.asarray(el.geom.coords)
    bad = LineString([tuple(g[0]), tuple(across), tuple(g[-1])])
    res = vet(store, patch_of(store, replace_op(store, el, bad)))
    assert res.status == "needs_review", res.reasons
    assert any(r.startswith("lanelet2: lanelet ") and "crosses its right bound" in r for r in res.reasons), res.reasons


def test_a_small_move_passes(store):
    _, el, _ = bound_divider(store)
    g = np.asarray(el.geom.coords)
    n = np.array([-(g[-1] - g[0])[1], (g[-1] - g[0])[0]]) / np.linalg.norm(g[-1] - g[0])
    res = vet(store, patch_of(store, replace_op(store, el, LineString(g + 0.1 * n))))
    assert not [r for r in res.reasons if r.startswith("lanelet2")], res.reasons
    assert res.status == "approved", res.reasons


def test_a_crossing_with_no_road_under_it_needs_review(store):
    lanes = store.lanes(REGION)
    road = shapely.union_all([ln.centerline.buffer((ln.width or 3.5) / 2 + 1.0) for ln in lanes])
    x0, y0, x1, y1 = road.bounds
    spot = None
    for x in np.linspace(x0, x1, 40):
        for y in np.linspace(y0, y1, 40):
            box = shapely.box(x - 2, y - 4, x + 2, y + 4)
            if not box.intersects(road) and box.distance(road) < 10:
                spot = box
                break
        if spot is not None:
            break
    assert spot is not None
    add = Op("add", "patch:xw", PED_CROSSING, geom=spot, attrs={}, evidence=dict(EVIDENCE))
    res = vet(store, patch_of(store, add), VetConfig(check_continuity=False))
    assert res.status == "needs_review", res.reasons
    assert any("has no road under it" in r for r in res.reasons), res.reasons
    assert vet(store, patch_of(store, add), VetConfig(check_continuity=False, check_lanelet2=False)).status == "approved"
