"""Crossings painted where the prior has nothing, found in the pooled PACE cells (changedet.patches.cell_crossings)
and added by the patch builder when the drives' vectors do not draw them."""

from __future__ import annotations

import numpy as np
import patch_scenarios as S
import pytest
from shapely.geometry import LineString, Polygon

from changedet.patches.build import PatchConfig, diff_group
from changedet.patches.cell_crossings import CellCrossingConfig, painted_crossings

NEW_XWALK = Polygon([(35, 10), (39, 10), (39, 24), (35, 24)])  # 4 m along the road, kerb (y 10) to kerb (y 24)


@pytest.fixture()
def store(tmp_path):
    s = S.make_store(tmp_path / "map.db")
    yield s
    s.close()


def _stripes(x0: float, x1: float, y0: float, y1: float, step: float = 0.5) -> list[LineString]:
    return [LineString([(x, y0), (x, y1)]) for x in np.arange(x0 + step / 2, x1, step)]


def _drive_past(store, painted: list[LineString], traversals: int = 3, err: float = 0.5) -> None:
    """`traversals` drives see the road as the prior has it (their vectors draw no new crossing), and PACE reads
    the `painted` cells erroneous; the road's own cells read reliable."""
    for i in range(traversals):
        S.add_traversal(store, f"log{i}", S.road_world(), seed=60 + i)
    for g in (S.B1, S.B2, S.D1, S.C1):
        S.write_cells(store, g, traversals, rel=0.9, err=0.05)
    for line in painted:
        S.write_cells(store, line, traversals, rel=0.05, err=err)
    S.set_tile(store, support=traversals)


def test_a_crossing_painted_where_the_prior_has_none_is_added_kerb_to_kerb(store):
    _drive_past(store, _stripes(34, 40, 10.5, 23.5))  # PACE's cells reach ~1 m past the paint along the road
    ops, _ = diff_group(store, S.REGION, [S.TILE])
    (op,) = [o for o in ops if o.kind == "add"]
    assert op.cls == 1 and op.evidence["found_by"] == "cells" and op.evidence["support"] == 3
    iou = op.geom.intersection(NEW_XWALK).area / op.geom.union(NEW_XWALK).area
    assert iou >= 0.9  # its sides follow the road, its ends reach the kerbs past the cells they left out
    assert abs(op.geom.bounds[1] - 10) < 0.3 and abs(op.geom.bounds[3] - 24) < 0.3
    assert not [o for o in ops if o.kind != "add"]  # the prior is left as it is


@pytest.mark.parametrize("case", ["strip", "two_traversals", "faint", "off"])
def test_no_crossing_from_a_strip_from_too_few_drives_or_faint_cells(store, case):
    """A re-striped line's new place (a 1 m strip along the road), cells only two drives saw, cells read below
    the erroneous level, and the rule switched off: no add."""
    strip = [LineString([(30, y), (49, y)]) for y in (12.75, 13.25)]  # 1 m wide, 19 m along the road
    _drive_past(store, strip if case == "strip" else _stripes(35, 39, 10.5, 23.5),
                traversals=2 if case == "two_traversals" else 3, err=0.3 if case == "faint" else 0.5)
    cfg = PatchConfig(cell_crossings=None) if case == "off" else PatchConfig()
    ops, _ = diff_group(store, S.REGION, [S.TILE], cfg)
    assert not [o for o in ops if o.kind == "add"]
    if case == "strip":  # what keeps it out is its shape
        narrow = PatchConfig(cell_crossings=CellCrossingConfig(min_width_m=0.5, max_along_m=30.0, kerb_reach_m=12.0))
        assert [o.kind for o in diff_group(store, S.REGION, [S.TILE], narrow)[0]] == ["add"]


def test_lines_moved_side_by_side_are_not_a_crossing(store):
    """Three re-striped lines 2 m apart: their new cells merge into one group 4 m across the road, but 24 m
    along it (`max_along_m`): no crossing."""
    _drive_past(store, [LineString([(25, y), (49, y)]) for y in (11.5, 13.5, 15.5)])
    assert not [o for o in diff_group(store, S.REGION, [S.TILE])[0] if o.kind == "add"]
    long_ok = PatchConfig(cell_crossings=CellCrossingConfig(max_along_m=30.0, kerb_reach_m=12.0))
    assert [o.kind for o in diff_group(store, S.REGION, [S.TILE], long_ok)[0]] == ["add"]


def test_cells_that_stop_in_the_middle_of_the_road_are_not_a_crossing(store):
    """A crossing runs from kerb to kerb: a group of cells 6 m x 5 m that reaches the kerb on one side only."""
    _drive_past(store, _stripes(34, 40, 10.5, 15.5))
    assert not [o for o in diff_group(store, S.REGION, [S.TILE])[0] if o.kind == "add"]
    far_reach = PatchConfig(cell_crossings=CellCrossingConfig(kerb_reach_m=12.0))
    assert [o.kind for o in diff_group(store, S.REGION, [S.TILE], far_reach)[0]] == ["add"]


def test_cells_near_the_prior_are_its_own_evidence(store):
    """Erroneous cells around the prior crossing (its paint gone) give no new crossing there."""
    _drive_past(store, _stripes(20, 24, 10.5, 23.5))
    prior = store.elements(S.REGION)
    assert painted_crossings(store, S.REGION, [S.TILE], prior) == []
    assert len(painted_crossings(store, S.REGION, [S.TILE], [e for e in prior if e.id != "c1"])) == 1


def test_config_is_checked():
    with pytest.raises(ValueError, match="err_level"):
        CellCrossingConfig(err_level=1.5)
    with pytest.raises(ValueError, match="min_cells"):
        CellCrossingConfig(min_cells=0)


def test_a_fragment_one_drive_drew_does_not_hide_the_painted_crossing(store):
    """One drive's vectors drew a 1 m^2 scrap of the new crossing: the crossing is still added from its cells
    (and the scrap is left to vetting, which drops it for its single drive)."""
    _drive_past(store, _stripes(34, 40, 10.5, 23.5))
    S.add_traversal(store, "log-scrap", [(1, Polygon([(36, 15), (37, 15), (37, 16), (36, 16)]))], seed=70)
    ops, _ = diff_group(store, S.REGION, [S.TILE])
    found = [o for o in ops if o.kind == "add" and o.evidence.get("found_by") == "cells"]
    assert len(found) == 1 and found[0].geom.intersection(NEW_XWALK).area / NEW_XWALK.area > 0.9
    cfg = PatchConfig(cell_crossings=CellCrossingConfig(min_traversals=1))  # one drive now counts as drawing it
    assert not [o for o in diff_group(store, S.REGION, [S.TILE], cfg)[0] if o.evidence.get("found_by") == "cells"]
