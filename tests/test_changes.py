"""Change operators, the change record, the TbV mix and biased priors: on the procedural world and real maps.

Every record is checked against a geometric diff computed here from the two maps (ids present in
one map only, and common ids whose geometry differs by Hausdorff distance).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from shapely import affinity
from shapely.geometry import LineString, box

from changedet.synth import changes as C
from changedet.synth import mix as M
from changedet.synth.bias import TOPOLOGY_BIASES, biased_prior
from changedet.synth.lanegroups import GroupConfig, group_at
from changedet.synth.procedural import procedural_world
from mapstore.elements import DIVIDER, PED_CROSSING, validate_element
from models.bev import resample_polyline

SIZES = M.ChangeSizes()
SITE_LEN = SIZES.site_length_m + 2 * SIZES.taper_m
MOVE_TOL = 0.02  # m: the operators call anything under 1 cm "not moved"; simplification adds 1 mm


@pytest.fixture(scope="module")
def world():
    return procedural_world()


def _real_elements(kind: str, path: Path):
    try:
        if kind == "av2":
            from mapstore.importers.av2 import read_av2

            return read_av2(sorted(p for p in path.iterdir() if p.is_dir())[2]).elements
        from mapstore.importers.lanelet2 import read_lanelet2

        return read_lanelet2(path).elements
    except ImportError as exc:  # importer not there yet
        pytest.skip(f"{kind} importer not importable: {exc}")


@pytest.fixture(scope="module")
def av2_elements(av2_dir):
    return _real_elements("av2", av2_dir)


@pytest.fixture(scope="module")
def lanelet2_elements(lanelet2_osm):
    return _real_elements("lanelet2", lanelet2_osm)


# ------------------------------------------------------------------ independent checks


def geometric_diff(old, new):
    """(added ids, removed ids, {moved id: hausdorff}) from the two element lists alone."""
    o, n = {e.id: e for e in old}, {e.id: e for e in new}
    moved = {}
    for i in set(o) & set(n):
        h = o[i].geom.hausdorff_distance(n[i].geom)
        if h > MOVE_TOL:
            moved[i] = h
    return set(n) - set(o), set(o) - set(n), moved


def check_valid(elements):
    ids = [e.id for e in elements]
    assert len(ids) == len(set(ids)), "duplicate ids"
    for e in elements:
        validate_element(e)


def check_record(old, new, rec):
    added, removed, moved = geometric_diff(old, new)
    assert set(rec.added) == added
    assert set(rec.removed) == removed
    # recorded moved = geometrically moved (ids moved by < MOVE_TOL may be recorded, not the reverse)
    assert set(moved) <= set(rec.moved)
    for i, h in moved.items():
        assert rec.moved[i].max_m >= h - 1e-3  # a point map moves no point by less than the Hausdorff
    o_, n_ = {e.id: e for e in old}, {e.id: e for e in new}
    for i in set(rec.moved) - set(moved):  # recorded but under MOVE_TOL: still a real (tiny) change
        assert o_[i].geom.hausdorff_distance(n_[i].geom) > 0.005
    o, n = {e.id: e for e in old}, {e.id: e for e in new}
    for i in rec.attr_changed:
        assert i in n and (i not in o or o[i].attrs != n[i].attrs)
    # the affected area holds all geometry that changed
    area = rec.area.buffer(1e-6)
    old_union = shapely.union_all([e.geom.boundary if e.cls == PED_CROSSING else e.geom for e in old])
    for i in set(moved) | added:
        g = n[i].geom.exterior if n[i].cls == PED_CROSSING else n[i].geom
        pts = shapely.points(np.asarray(shapely.segmentize(g, 0.5).coords))
        off = pts[shapely.distance(pts, old_union) > 0.05]
        assert shapely.contains(area, off).all(), f"{i}: changed geometry outside the recorded area"


def crossing_pairs(elements):
    lines = [e for e in elements if e.cls != PED_CROSSING]
    tree = shapely.STRtree([e.geom for e in lines])
    a, b = tree.query([e.geom for e in lines], predicate="crosses")
    return {tuple(sorted((lines[i].id, lines[j].id))) for i, j in zip(a, b)}


def base_id(i: str) -> str:
    return i.split("~")[0]


def check_no_new_crossings(old, new):
    before = {tuple(sorted(map(base_id, p))) for p in crossing_pairs(old)}
    after = {tuple(sorted(map(base_id, p))) for p in crossing_pairs(new)}
    assert after <= before, f"lines cross after the change: {sorted(after - before)[:5]}"


def cross_section_offsets(elements, axis, s, n_lo, n_hi):
    """Sorted offsets where the cross-section at s meets line elements (distinct within 0.3 m)."""
    sec = LineString(axis.at(np.array([s, s]), np.array([n_lo, n_hi])))
    hits = []
    for e in elements:
        if e.cls == PED_CROSSING:
            continue
        x = sec.intersection(e.geom)
        for p in getattr(x, "geoms", [x]):
            if p.geom_type == "Point":
                hits.append(axis.project(np.asarray(p.coords))[1][0])
    hits = np.sort(np.array(hits))
    return hits[np.concatenate([[True], np.diff(hits) > 0.3])] if len(hits) else hits


def site_at(world, seed_id, s_center):
    g = group_at(world.elements, world.element(seed_id), s_center, SITE_LEN, GroupConfig())
    assert g is not None and g.clean
    return C.Site.stretch(g, SIZES.taper_m)


SITES = [("west:median", 50.0), ("south:div:in1", 70.0), ("east:bnd:left", 80.0), ("north:div:out1", 60.0)]


# ------------------------------------------------------------------ property test over all site operators


def _site_op(name, site):
    return {
        "widen": (C.widen_lane, C.LaneScaleParams(1.2, site)),
        "narrow": (C.narrow_lane, C.LaneScaleParams(0.8, site)),
        "add": (C.add_lane, C.LaneCountParams(site)),
        "reduce": (C.reduce_lane, C.LaneCountParams(site)),
        "warp": (C.warp_group, C.WarpParams(1.0, site)),
        "shift": (C.shift_divider, C.DividerShiftParams(site=site)),
        "deldiv": (C.delete_divider, C.LineEditParams(site)),
        "dash": (C.toggle_dashed, C.LineEditParams(site)),
        "insxw": (C.insert_crosswalk, C.CrosswalkInsertParams(site=site)),
    }[name]


SITE_OPS = ["widen", "narrow", "add", "reduce", "warp", "shift", "deldiv", "dash", "insxw"]


@settings(max_examples=30, deadline=None)
@given(op=st.sampled_from(SITE_OPS), seed=st.integers(0, 2**31 - 1))
def test_site_operators_property(world, op, seed):
    rng = np.random.default_rng(seed)
    for _ in range(50):  # some sites do not allow some changes (a crossing nearby, one lane only)
        site = C.propose_site(world.elements, None, rng, SITE_LEN, SIZES.taper_m)
        if site is None:
            continue
        fn, params = _site_op(op, site)
        try:
            new, rec = fn(world.elements, rng, params)
            break
        except C.ChangeNotApplicable:
            continue
    else:
        pytest.fail(f"{op}: no applicable site in 50 proposals")
    check_valid(new)
    check_record(world.elements, new, rec)
    check_no_new_crossings(world.elements, new)
    assert rec.changed_ids and not rec.area.is_empty
    untouched = {e.id for e in world.elements} - rec.changed_ids
    by_new = {e.id: e for e in new}
    assert all(by_new[i] is next(e for e in world.elements if e.id == i) for i in list(untouched)[:10])


# ------------------------------------------------------------------ semantics of each type


@pytest.mark.parametrize("seed_id,s_center", SITES)
@pytest.mark.parametrize("factor", [1.2, 0.8])
def test_scale_changes_lane_width_by_factor(world, seed_id, s_center, factor):
    site = site_at(world, seed_id, s_center)
    g = site.group
    fn = C.widen_lane if factor > 1 else C.narrow_lane
    new, rec = fn(world.elements, np.random.default_rng(0), C.LaneScaleParams(factor, site))
    j = rec.params["lane_index"]
    a, b = site.s_range()
    before = np.stack([cross_section_offsets(world.elements, g.axis, s, -20, 20) for s in np.linspace(a, b, 7)])
    after = np.stack([cross_section_offsets(new, g.axis, s, -20, 20) for s in np.linspace(a, b, 7)])
    assert before.shape == after.shape  # same lines, none lost or gained
    wb, wa = np.diff(before, axis=1), np.diff(after, axis=1)  # (7, K-1) lane widths along the stretch
    assert np.allclose(wa[:, j], wb[:, j] * factor, rtol=0.01)
    others = [k for k in range(wb.shape[1]) if k != j]
    assert np.allclose(wa[:, others], wb[:, others], atol=0.02)  # neighbours stay parallel, same widths
    delta = (factor - 1) * wb[0, j] / 2
    assert np.allclose(after[:, : j + 1] - before[:, : j + 1], -delta, atol=0.02)  # pushed out / pulled in
    assert np.allclose(after[:, j + 1:] - before[:, j + 1:], delta, atol=0.02)
    check_no_new_crossings(world.elements, new)


@pytest.mark.parametrize("seed_id,s_center", SITES)
@pytest.mark.parametrize("side", ["right", "left"])
def test_addition_and_reduction_change_line_count(world, seed_id, s_center, side):
    site = site_at(world, seed_id, s_center)
    g = site.group
    s_mid = site.s_center()
    k0 = len(cross_section_offsets(world.elements, g.axis, s_mid, g.offsets[0] - 6, g.offsets[-1] + 6))
    assert k0 == len(g.slots)
    added, rec_a = C.add_lane(world.elements, np.random.default_rng(1), C.LaneCountParams(site, side))
    offs = cross_section_offsets(added, g.axis, s_mid, g.offsets[0] - 6, g.offsets[-1] + 6)
    assert len(offs) == k0 + 1
    outer_gap = offs[1] - offs[0] if side == "right" else offs[-1] - offs[-2]
    assert outer_gap == pytest.approx(rec_a.params["lane_width_m"], abs=0.05)  # the new lane is one lane wide
    assert len(rec_a.added) >= 1 and all(e.cls == DIVIDER for e in added if e.id in rec_a.added)
    reduced, rec_r = C.reduce_lane(world.elements, np.random.default_rng(1), C.LaneCountParams(site, side))
    offs_r = cross_section_offsets(reduced, g.axis, s_mid, g.offsets[0] - 6, g.offsets[-1] + 6)
    assert len(offs_r) == k0 - 1
    # the curb moved in onto where the removed divider was
    removed_slot = g.offsets[1] if side == "right" else g.offsets[-2]
    assert (offs_r[0] if side == "right" else offs_r[-1]) == pytest.approx(removed_slot, abs=0.05)
    for new, rec in ((added, rec_a), (reduced, rec_r)):
        check_valid(new)
        check_record(world.elements, new, rec)
        check_no_new_crossings(world.elements, new)


@settings(max_examples=10, deadline=None)
@given(target=st.floats(0.1, 0.9), d=st.sampled_from([0.5, 1.0, 1.5]), seed=st.integers(0, 1000))
def test_rotation_hits_target_fraction(world, target, d, seed):
    patch = box(-140, -12, 0, 12)  # the west arm: 5 lines and 2 crossings
    dense = [e.with_geom(shapely.segmentize(e.geom, 2.0)) for e in world.elements if patch.contains(e.geom)]
    new, rec = C.rotate_patch(dense, np.random.default_rng(seed), C.RotationParams(target, d))
    old_xy = np.concatenate([shapely.get_coordinates(e.geom) for e in dense])
    new_xy = np.concatenate([shapely.get_coordinates(e.geom) for e in new])
    frac = np.mean(np.linalg.norm(new_xy - old_xy, axis=1) > d)
    assert abs(frac - target) <= 0.02
    # rigid: distances between points are kept
    i = np.random.default_rng(0).integers(len(old_xy), size=(200, 2))
    assert np.allclose(np.linalg.norm(old_xy[i[:, 0]] - old_xy[i[:, 1]], axis=1),
                       np.linalg.norm(new_xy[i[:, 0]] - new_xy[i[:, 1]], axis=1), atol=1e-6)
    check_record(dense, new, rec)


def test_rotation_patch_only_moves_elements_inside(world):
    xw = world.element("west:xw:mid")
    patch = xw.geom.centroid.buffer(15.0)
    dense = [e.with_geom(shapely.segmentize(e.geom, 0.5)) for e in world.elements]
    new, rec = C.rotate_patch(dense, np.random.default_rng(0), C.RotationParams(0.6, 0.5, patch))
    assert set(rec.moved) == {"west:xw:mid"}
    check_record(dense, new, rec)
    with pytest.raises(C.ChangeNotApplicable):  # too small a patch to move 90 % of points by 1.5 m
        C.rotate_patch(dense, np.random.default_rng(0), C.RotationParams(0.999, 50.0, patch))


def test_translation_and_warp(world):
    new, rec = C.translate(world.elements, np.random.default_rng(0), C.TranslationParams(1.5))
    assert set(rec.moved) == {e.id for e in world.elements}
    assert all(abs(d.max_m - 1.5) < 1e-9 for d in rec.moved.values())
    check_record(world.elements, new, rec)
    site = site_at(world, "west:median", 50.0)
    new, rec = C.warp_group(world.elements, np.random.default_rng(0), C.WarpParams(1.2, site))
    offs_b = cross_section_offsets(world.elements, site.group.axis, site.s_center(), -20, 20)
    offs_a = cross_section_offsets(new, site.group.axis, site.s_center(), -20, 20)
    assert np.allclose(offs_a - offs_b, rec.params["amplitude_m"], atol=0.02)  # whole section bent, peak at centre
    check_record(world.elements, new, rec)
    check_no_new_crossings(world.elements, new)


def test_crosswalk_insertion_lies_across_road(world):
    for seed_id, s_center in SITES:
        site = site_at(world, seed_id, s_center)
        g = site.group
        new, rec = C.insert_crosswalk(world.elements, np.random.default_rng(0), C.CrosswalkInsertParams(4.0, site=site))
        (xw,) = [e for e in new if e.id in rec.added]
        assert xw.cls == PED_CROSSING and xw.geom.is_valid and xw.geom.area > 0
        by_id = {e.id: e for e in world.elements}
        for slot in (g.slots[0], g.slots[-1]):  # curb to curb
            assert min(xw.geom.distance(by_id[i].geom) for i in slot.element_ids) < 0.05
        for slot in g.slots[1:-1]:  # across every divider
            assert any(xw.geom.intersects(by_id[i].geom) for i in slot.element_ids)
        road_width = g.offsets[-1] - g.offsets[0]
        assert xw.geom.area == pytest.approx(4.0 * road_width, rel=0.1)  # a trapezoid in the curve
        assert not any(xw.geom.intersects(e.geom) for e in world.elements if e.cls == PED_CROSSING)
        check_record(world.elements, new, rec)


def test_crosswalk_insertion_refuses_near_existing(world):
    site = site_at(world, "west:median", 72.0)  # the mid-block crossing is at 70-74 m
    with pytest.raises(C.ChangeNotApplicable):
        C.insert_crosswalk(world.elements, np.random.default_rng(0), C.CrosswalkInsertParams(site=site))


def test_crosswalk_deletion(world):
    new, rec = C.delete_crosswalk(world.elements, np.random.default_rng(0), C.CrosswalkDeleteParams("west:xw:mid"))
    assert rec.removed == ["west:xw:mid"] and len(new) == len(world.elements) - 1
    check_record(world.elements, new, rec)
    with pytest.raises(C.ChangeNotApplicable):
        C.delete_crosswalk(world.elements, np.random.default_rng(0), C.CrosswalkDeleteParams("nope"))


def test_divider_deletion_and_dashed_solid(world):
    site = site_at(world, "west:median", 40.0)
    a, b = site.s_range()
    div_len = sum(e.geom.length for e in world.elements if e.cls == DIVIDER)
    new, rec = C.delete_divider(world.elements, np.random.default_rng(0), C.LineEditParams(site))
    assert div_len - sum(e.geom.length for e in new if e.cls == DIVIDER) == pytest.approx(b - a, abs=2.0)
    check_record(world.elements, new, rec)
    new, rec = C.toggle_dashed(world.elements, np.random.default_rng(0), C.LineEditParams(site))
    check_record(world.elements, new, rec)
    by_new = {e.id: e for e in new}
    old = {e.id: e for e in world.elements}
    assert rec.attr_changed
    for i in rec.attr_changed:
        src = old[i.split("~")[0]]
        assert by_new[i].attrs["dashed"] != src.attrs["dashed"]
        assert by_new[i].attrs["mark_type"] != src.attrs["mark_type"]
        assert by_new[i].geom.length == pytest.approx(b - a, abs=2.0)
    assert C.flip_dashed({"mark_type": "DASH_SOLID_YELLOW"}) is None
    assert C.flip_dashed({"mark_type": "DOUBLE_SOLID_YELLOW"})["mark_type"] == "DOUBLE_DASH_YELLOW"


def test_full_group_mode_without_site(world):
    """With no site an operator picks a whole group itself (the training-prior use)."""
    clip = box(-100, -20, -40, 20)  # a window of the west arm
    els = [e.with_geom(e.geom.intersection(clip)) for e in world.elements if e.geom.intersects(clip)]
    els = [e for e in els if not e.geom.is_empty and e.geom.geom_type in ("LineString", "Polygon")]
    for fn in (C.widen_lane, C.narrow_lane, C.add_lane, C.reduce_lane, C.warp_group, C.shift_divider):
        new, rec = fn(els, np.random.default_rng(0))
        check_valid(new)
        check_record(els, new, rec)
        check_no_new_crossings(els, new)


# ------------------------------------------------------------------ world changes and the mix


def test_apply_world_changes(world):
    mix = M.ChangeMix({t: 1.0 for t in C.SITE_TYPES | {M.DELETE_CROSSWALK}})
    new, recs = C.apply_world_changes(world, 5, np.random.default_rng(7), mix=mix, min_separation_m=20.0)
    assert len(recs) == 5
    check_valid(new)
    check_no_new_crossings(world.elements, new)
    for i in range(len(recs)):
        for j in range(i + 1, len(recs)):
            assert recs[i].area.distance(recs[j].area) >= 20.0 - 1e-6
    added, removed, moved = geometric_diff(world.elements, new)
    rec_added = set().union(*[r.added for r in recs])
    rec_removed = set().union(*[r.removed for r in recs])
    assert added == rec_added - rec_removed and removed == rec_removed - rec_added
    assert set(moved) <= set().union(*[r.moved for r in recs])
    _, recs2 = C.apply_world_changes(world, 5, np.random.default_rng(7), mix=mix, min_separation_m=20.0)
    assert [r.change_type for r in recs2] == [r.change_type for r in recs]  # seeded: reproducible
    with pytest.raises(C.ChangeNotApplicable, match=r"only \d+ of \d+ world changes fit"):
        C.apply_world_changes(world, 40, np.random.default_rng(0), mix=mix, min_separation_m=60.0,
                              config=C.WorldChangeConfig(attempts_per_change=10, type_draws_per_change=2))


def test_default_mix_matches_tbv_file(tbv_json):
    logs = json.loads(Path(tbv_json).read_text())
    counts: dict[str, int] = {}
    for log in logs:
        for ev in log["events"]:
            counts[ev["change_type"]] = counts.get(ev["change_type"], 0) + 1
    mix = M.default_mix(tbv_json)
    assert mix.weights == {k: float(v) for k, v in counts.items()}
    assert M.TBV_FALLBACK_COUNTS == counts  # the documented constant is the file's numbers
    assert M.DEFAULT_MIX.weights == mix.weights


def test_mix_validation_and_sampling(tmp_path):
    with pytest.raises(ValueError, match="unknown change types"):
        M.ChangeMix({"teleport": 1.0})
    with pytest.raises(ValueError, match="all weights are zero"):
        M.ChangeMix({M.LANE_WIDENING: 0.0})
    bad = tmp_path / "tbv.json"
    bad.write_text('{"not": "a list"}')
    with pytest.raises(ValueError, match=str(bad)):
        M.default_mix(bad)
    assert M.default_mix(tmp_path / "missing.json").weights == M.DEFAULT_MIX.weights  # fallback
    rng = np.random.default_rng(0)
    draws = [M.DEFAULT_MIX.sample(rng) for _ in range(4000)]
    assert np.mean([d == M.LANE_GEOMETRY_CHANGE for d in draws]) == pytest.approx(147 / 213, abs=0.03)


# ------------------------------------------------------------------ real maps


@pytest.mark.parametrize("which", ["av2", "lanelet2"])
def test_operators_on_real_maps(which, request):
    elements = request.getfixturevalue(f"{which}_elements")
    rng = np.random.default_rng(3)
    tree = shapely.STRtree([e.geom for e in elements])
    done = set()
    for op in SITE_OPS:
        for _ in range(300):
            site = C.propose_site(elements, tree, rng, SITE_LEN, SIZES.taper_m)
            if site is None:
                continue
            fn, params = _site_op(op, site)
            try:
                new, rec = fn(elements, rng, params)
            except C.ChangeNotApplicable:
                continue
            check_valid(new)
            check_record(elements, new, rec)
            # moved lines cross nothing they did not cross before
            before = crossing_pairs(elements)
            after = crossing_pairs(new)
            moved_pairs = {p for p in after if set(p) & set(rec.moved)}
            assert moved_pairs <= before, f"{op}: {sorted(moved_pairs - before)[:3]}"
            done.add(op)
            break
    assert done == set(SITE_OPS), set(SITE_OPS) - done  # every operator finds a site on real maps
    new, recs = C.apply_world_changes(elements, 3, np.random.default_rng(5))
    check_valid(new)
    assert len(recs) == 3 and all(r.change_type in M.TBV_TYPES for r in recs)


# ------------------------------------------------------------------ biased priors (ego frame)


def ego_vectors(elements, x, y, yaw, n_points=20):
    """Vectors of a 60 x 30 m window at pose (x, y, yaw): (cls, (20, 2)) in the ego frame."""
    win = box(-30, -15, 30, 15)
    out = []
    for e in elements:
        g = affinity.rotate(affinity.translate(e.geom, -x, -y), -yaw, origin=(0, 0), use_radians=True)
        c = g.intersection(win)
        for p in getattr(c, "geoms", [c]):
            if e.cls == PED_CROSSING and p.geom_type == "Polygon" and p.area > 1:
                out.append((e.cls, resample_polyline(np.asarray(p.exterior.coords), n_points)))
            elif e.cls != PED_CROSSING and p.geom_type == "LineString" and p.length > 1:
                out.append((e.cls, resample_polyline(np.asarray(p.coords), n_points)))
    return out


def test_biased_prior_types(world):
    vecs = ego_vectors(world.elements, -60.0, -2.0, 0.1)  # west arm, one group of 5 lines + a crossing
    n_lines = sum(c != PED_CROSSING for c, _ in vecs)
    same, recs = biased_prior(vecs, "none", 0.6, np.random.default_rng(0))
    assert not recs and all(np.array_equal(a[1], b[1]) for a, b in zip(vecs, same))
    for bt, dn in (("widening", 0), ("narrowing", 0), ("addition", 1), ("reduction", -1), ("warp", 0)):
        out, recs = biased_prior(vecs, bt, 1.0, np.random.default_rng(0))
        assert len(recs) == 1, bt
        assert sum(c != PED_CROSSING for c, _ in out) == n_lines + dn, bt
        assert all(p.shape == (20, 2) and np.isfinite(p).all() for _, p in out)
    out, recs = biased_prior(vecs, "rotation", 0.6, np.random.default_rng(0))
    old = np.concatenate([p for _, p in vecs])
    new = np.concatenate([p for _, p in out])
    assert abs(np.mean(np.linalg.norm(new - old, axis=1) > 1.0) - 0.6) <= 0.02
    types = {biased_prior(vecs, "random", 1.0, np.random.default_rng(s))[1][0].change_type for s in range(30)}
    assert len(types) == 4 and types <= {"lane_widening", "lane_narrowing", "lane_addition", "lane_reduction"}
    with pytest.raises(ValueError):
        biased_prior(vecs, "melt", 0.6, np.random.default_rng(0))
    with pytest.raises(ValueError):
        biased_prior(vecs, "widening", 1.5, np.random.default_rng(0))


def test_biased_prior_ratio_is_fraction_of_groups(world):
    vecs = ego_vectors(world.elements, -60.0, -2.0, 0.0)
    changed = [len(biased_prior(vecs, "widening", 0.6, np.random.default_rng(s))[1]) for s in range(100)]
    assert np.mean(changed) == pytest.approx(0.6, abs=0.15)  # one group: changed with probability 0.6 (3 sd)


def test_biased_prior_on_real_map(av2_elements):
    lanes = [e for e in av2_elements if e.cls == DIVIDER and e.geom.length > 20]
    got = 0
    for e in lanes[:10]:
        p = e.geom.interpolate(0.5, normalized=True)
        q = e.geom.interpolate(0.5 * e.geom.length + 1.0)
        yaw = float(np.arctan2(q.y - p.y, q.x - p.x))
        vecs = ego_vectors(av2_elements, p.x, p.y, yaw)
        for bt in TOPOLOGY_BIASES:
            out, recs = biased_prior(vecs, bt, 1.0, np.random.default_rng(0))
            assert all(pts.shape == (20, 2) and np.isfinite(pts).all() for _, pts in out)
            got += bool(recs)
    assert got >= 10  # lane groups are found on real AV2 windows
