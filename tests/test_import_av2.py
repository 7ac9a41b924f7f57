"""Argoverse 2 importer on the real shared archives: counts against independent counts from the raw
JSON, geometry equal to the raw city frame, the PIT frame's WGS84 position, malformed inputs, and the
overlapping pair 7fab2350 / 3bffdcff describing the same streets in the same place."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely
from pyproj import Transformer
from shapely.geometry import Polygon

from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, validate_element
from mapstore.importers import ImportFormatError
from mapstore.importers.av2 import read_av2

# Published per-log counts (shared/data/README.md): lane segments, crosswalks, drivable areas.
README_COUNTS = {"7fab2350": (183, 11, 13), "adcf7d18": (199, 11, 8), "3bffdcff": (211, 14, 15)}
PIT_ORIGIN_LATLON = (40.44177902989321, -80.01294377242584)  # README / av2 devkit geometry/utm.py
PIT_UTM_EPSG = 32617  # UTM zone 17N, WGS84


def _archive(av2_dir: Path, log8: str) -> Path:
    found = sorted(av2_dir.glob(f"{log8}*/map/log_map_archive_*.json"))
    if not found:
        pytest.skip(f"AV2 log {log8} not found under {av2_dir}")
    return found[0]


@pytest.fixture(scope="module")
def raw(av2_dir: Path) -> dict[str, dict]:
    return {k: json.loads(_archive(av2_dir, k).read_text()) for k in README_COUNTS}


@pytest.fixture(scope="module")
def results(av2_dir: Path):
    return {k: read_av2(_archive(av2_dir, k).parents[1]) for k in README_COUNTS}  # read from the log folder


def _pts(points: list[dict]) -> np.ndarray:
    return np.array([[p["x"], p["y"]] for p in points])  # (N, 2)


def _independent_painted(seg_map: dict) -> int:
    """Distinct painted boundaries, keyed differently from the importer: point count + unordered endpoints."""
    keys = set()
    for seg in seg_map.values():
        for side in ("left", "right"):
            if seg[f"{side}_lane_mark_type"] != "NONE":
                b = seg[f"{side}_lane_boundary"]
                ends = frozenset(
                    {(round(b[0]["x"], 2), round(b[0]["y"], 2)), (round(b[-1]["x"], 2), round(b[-1]["y"], 2))}
                )
                keys.add((len(b), ends))
    return len(keys)


def test_counts_match_the_raw_archives(raw, results):
    for log8, res in results.items():
        data = raw[log8]
        n_seg, n_xw, n_da = README_COUNTS[log8]
        assert (
            len(data["lane_segments"]),
            len(data["pedestrian_crossings"]),
            len(data["drivable_areas"]),
        ) == (n_seg, n_xw, n_da)
        by_cls = {c: [e for e in res.elements if e.cls == c] for c in (DIVIDER, PED_CROSSING, BOUNDARY)}
        assert len(by_cls[DIVIDER]) == _independent_painted(data["lane_segments"]), log8
        painted_total = sum(
            s[f"{k}_lane_mark_type"] != "NONE"
            for s in data["lane_segments"].values()
            for k in ("left", "right")
        )
        assert len(by_cls[DIVIDER]) < painted_total, "shared boundaries must appear once"
        assert len(by_cls[PED_CROSSING]) == n_xw and len(res.lanes) == n_seg
        assert {e.attrs["drivable_area"] for e in by_cls[BOUNDARY]} == set(data["drivable_areas"])  # each outline,
        assert len(by_cls[BOUNDARY]) >= n_da  # cut into pieces at the seams with its neighbours
        assert res.region.name == "av2_pit" and res.source == f"av2:{log8}"


def test_ids_unique_and_stable_across_archives(av2_dir, results):
    ids = [e.id for r in results.values() for e in r.elements]
    assert len(ids) == len(set(ids))
    again = read_av2(_archive(av2_dir, "7fab2350"), region_name="pit2")  # the JSON path itself
    assert [e.id for e in again.elements] == [e.id for e in results["7fab2350"].elements]
    assert again.region.name == "pit2"


def test_geometry_is_the_raw_city_frame(raw, results):
    for log8, res in results.items():
        segs = raw[log8]["lane_segments"]
        for e in res.elements:
            validate_element(e)
            if e.cls == DIVIDER:
                seg = segs[e.attrs["lane_segment"]]
                side = e.attrs["side"]
                np.testing.assert_array_equal(np.asarray(e.geom.coords), _pts(seg[f"{side}_lane_boundary"]))
                mt = seg[f"{side}_lane_mark_type"]
                assert e.attrs["mark_type"] == mt and e.attrs["dashed"] == ("DASH" in mt)
                assert e.attrs["solid"] == ("SOLID" in mt) and e.attrs["color"] in mt.lower()
            elif e.cls == BOUNDARY:
                ring = _pts(raw[log8]["drivable_areas"][e.attrs["drivable_area"]]["area_boundary"])
                coords = np.asarray(e.geom.coords)
                if e.attrs.get("seam_cut"):  # a piece of the outline, between seams with other areas
                    assert shapely.LineString(np.vstack([ring, ring[:1]])).distance(shapely.Point(coords[0])) < 1e-6
                    assert shapely.LineString(np.vstack([ring, ring[:1]])).buffer(1e-6).contains(e.geom)
                else:
                    assert e.geom.is_closed
                    np.testing.assert_array_equal(coords[: len(ring)], ring)
            else:
                xw = raw[log8]["pedestrian_crossings"][e.attrs["crossing"]]
                corners = np.vstack([_pts(xw["edge1"]), _pts(xw["edge2"])])
                assert e.geom.is_valid and e.geom.exterior.is_ccw
                assert {tuple(p) for p in np.asarray(e.geom.exterior.coords)} == {tuple(p) for p in corners}
                assert e.geom.area == pytest.approx(
                    shapely.convex_hull(shapely.multipoints(corners)).area, rel=1e-6
                )


def test_lanes_follow_the_segments(raw, results):
    res, segs = results["7fab2350"], raw["7fab2350"]["lane_segments"]
    widths = []
    for lane in res.lanes:
        seg = segs[lane.id.rsplit(":ls", 1)[1]]
        left, right = _pts(seg["left_lane_boundary"]), _pts(seg["right_lane_boundary"])
        c = np.asarray(lane.centerline.coords)
        np.testing.assert_allclose(c[0], (left[0] + right[0]) / 2, atol=1e-9)  # direction of travel kept
        np.testing.assert_allclose(c[-1], (left[-1] + right[-1]) / 2, atol=1e-9)
        assert lane.successors == [f"av2:7fab2350:ls{s}" for s in seg["successors"]]
        if seg["lane_type"] == "VEHICLE" and not seg["is_intersection"]:
            widths.append(lane.width)
    assert 2.7 < float(np.median(widths)) < 4.5  # US urban lanes 2.7-3.7 m, wider beside parking


def test_pit_origin_is_the_published_wgs84_point(results):
    region = results["7fab2350"].region
    lon, lat = region.wgs84_origin()
    assert (lat, lon) == pytest.approx(PIT_ORIGIN_LATLON, abs=1e-9)
    # A city-frame point is the UTM 17N point (E0 + x, N0 + y): check with a transformer built here.
    utm = Transformer.from_crs(4326, PIT_UTM_EPSG, always_xy=True)
    e0, n0 = utm.transform(PIT_ORIGIN_LATLON[1], PIT_ORIGIN_LATLON[0])
    x, y = np.asarray(results["7fab2350"].elements[0].geom.coords)[0]
    lon_r, lat_r = region.to_wgs84(np.array([x]), np.array([y]))
    lon_u, lat_u = Transformer.from_crs(PIT_UTM_EPSG, 4326, always_xy=True).transform(e0 + x, n0 + y)
    assert abs(lon_r[0] - lon_u) < 1e-9 and abs(lat_r[0] - lat_u) < 1e-9
    assert 40.3 < lat_r[0] < 40.6 and -80.2 < lon_r[0] < -79.8  # Pittsburgh


# ---- malformed inputs ----

NAME = "log_map_archive_00000000-0000-0000-0000-000000000000____PIT_city_1.json"


def _bad_inputs(src: str, data: dict) -> dict[str, tuple[str, str]]:
    """case -> (file name, content)."""
    non_numeric = json.loads(src)
    seg = next(iter(non_numeric["lane_segments"].values()))
    seg["left_lane_boundary"][0]["x"] = "abc"
    missing = {k: v for k, v in data.items() if k != "drivable_areas"}
    utm_coords = json.loads(src)
    for p in next(iter(utm_coords["pedestrian_crossings"].values()))["edge1"]:
        p["x"] += 589_000.0  # a UTM easting, not a city-frame coordinate
    return {
        "truncated": (NAME, src[: len(src) // 2]),
        "unknown city": (NAME.replace("____PIT_", "____XYZ_"), src),
        "empty": (NAME, ""),
        "missing key": (NAME, json.dumps(missing)),
        "non-numeric": (NAME, json.dumps(non_numeric)),
        "wrong crs": (NAME, json.dumps(utm_coords)),
        "empty archive": (
            NAME,
            json.dumps({"lane_segments": {}, "pedestrian_crossings": {}, "drivable_areas": {}}),
        ),
    }


def test_malformed_inputs_raise_naming_the_file(av2_dir, raw, tmp_path):
    src = _archive(av2_dir, "7fab2350").read_text()
    for i, (case, (name, content)) in enumerate(_bad_inputs(src, raw["7fab2350"]).items()):
        p = tmp_path / str(i) / name
        p.parent.mkdir()
        p.write_text(content)
        with pytest.raises(ImportFormatError) as exc:
            read_av2(p)
        assert str(p) in str(exc.value), case
    with pytest.raises(ImportFormatError, match="XYZ"):
        read_av2(tmp_path / "1" / NAME.replace("____PIT_", "____XYZ_"))


def test_malformed_import_leaves_the_store_unchanged(av2_dir, raw, tmp_path):
    store_mod = pytest.importorskip("mapstore.store")
    src = _archive(av2_dir, "7fab2350").read_text()
    with store_mod.MapStore.open(tmp_path / "map.duckdb") as store:
        v = store.import_result(read_av2(_archive(av2_dir, "7fab2350")))
        before = sorted((e.id, e.geom.wkb) for e in store.elements("av2_pit"))
        for i, (case, (name, content)) in enumerate(_bad_inputs(src, raw["7fab2350"]).items()):
            p = tmp_path / str(i) / name
            p.parent.mkdir()
            p.write_text(content)
            with pytest.raises(ImportFormatError):
                store.import_result(read_av2(p))
        assert store.current_version("av2_pit") == v
        assert sorted((e.id, e.geom.wkb) for e in store.elements("av2_pit")) == before


# ---- the overlapping pair ----

MATCH_TOL_M = 0.5  # Hausdorff tolerance of the README's overlap figure (73 of 80 lanes within 0.5 m)
# Lanes: README and our measurement agree on 73 of 80 (0.91); the 7 others are segments one archive splits or
# extends differently. Dividers clipped to the area both archives map as lanes: 41 of 42 (A -> B) and 42 of 42
# (B -> A) within 0.5 m; the miss is a stub at the edge of one archive's coverage. 0.85 leaves room for
# such edge effects and still fails for an offset between the archives (a 1 m shift gives 0.21).
MIN_SHARE = 0.85
SHIFT_CONTROL_M = 1.0  # shifting one archive east by this much must break the match (lanes are ~3.5 m apart)


def _da_union(raw_archive):
    """The drivable area of one archive (its outlines as polygons; the elements keep only the kerbs)."""
    return shapely.union_all([Polygon(_pts(a["area_boundary"])).buffer(0)
                              for a in raw_archive["drivable_areas"].values()])


def _lane_area(lanes):
    return shapely.union_all([ln.centerline.buffer(ln.width / 2) for ln in lanes])


def _divider_share(ea, eb, area, shift=0.0) -> tuple[float, int]:
    """Share of A's dividers, clipped to `area`, whose every point (every 0.1 m) lies within MATCH_TOL_M of
    B's dividers: a directed Hausdorff against the union, so the two archives' segmentation does not matter."""
    ub = shapely.transform(
        shapely.union_all([e.geom for e in eb if e.cls == DIVIDER]), lambda c: c + np.array([shift, 0.0])
    )
    ok = n = 0
    for e in ea:
        if e.cls != DIVIDER:
            continue
        piece = e.geom.intersection(area)
        if piece.length < 1.0:
            continue
        pts = shapely.points(shapely.get_coordinates(shapely.segmentize(piece, 0.1)))
        n += 1
        ok += float(shapely.distance(pts, ub).max()) <= MATCH_TOL_M
    return ok / max(n, 1), n


def test_overlapping_pair_shows_the_same_streets(av2_dir, tmp_path, raw):
    store_mod = pytest.importorskip("mapstore.store")
    ra, rb = read_av2(_archive(av2_dir, "7fab2350")), read_av2(_archive(av2_dir, "3bffdcff"))
    with store_mod.MapStore.open(tmp_path / "map.duckdb") as store:
        store.import_result(ra, region="av2_pit")
        store.import_result(rb, region="av2_pit")
        stored = store.elements("av2_pit")
        lanes = store.lanes("av2_pit")
    ea = [e for e in stored if e.id.startswith("av2:7fab2350:")]
    eb = [e for e in stored if e.id.startswith("av2:3bffdcff:")]
    assert len(ea) == len(ra.elements) and len(eb) == len(rb.elements)
    la = [ln for ln in lanes if ln.id.startswith("av2:7fab2350:")]
    lb = [ln for ln in lanes if ln.id.startswith("av2:3bffdcff:")]

    overlap = _da_union(raw["7fab2350"]).intersection(_da_union(raw["3bffdcff"]))
    assert overlap.area > 5000  # README: about 9,000 m^2

    # Lanes of A crossing the overlap: nearest lane of B by Hausdorff.
    near = [ln for ln in la if ln.centerline.intersection(overlap).length > 1.0]
    hd = np.array([min(shapely.hausdorff_distance(ln.centerline, m.centerline) for m in lb) for ln in near])
    assert len(near) >= 50 and (hd <= MATCH_TOL_M).mean() >= MIN_SHARE

    # Dividers inside the area both archives map as lanes, in both directions; a 1 m shift breaks it.
    common = overlap.intersection(_lane_area(la)).intersection(_lane_area(lb))
    for x, y in ((ea, eb), (eb, ea)):
        share, n = _divider_share(x, y, common)
        assert n >= 30 and share >= MIN_SHARE, (share, n)
    shifted, _ = _divider_share(ea, eb, common, shift=SHIFT_CONTROL_M)
    assert shifted < 0.5, shifted

    # Crosswalks present in both: identical polygons.
    xa = [e.geom for e in ea if e.cls == PED_CROSSING]
    xb = [e.geom for e in eb if e.cls == PED_CROSSING]
    ious = []
    for a in xa:
        best = max(a.intersection(b).area / a.union(b).area for b in xb)
        if best > 0:
            ious.append(best)
    assert len(ious) >= 4 and min(ious) > 0.95, ious


def test_a_second_overlapping_log_adds_no_element_twice(av2_dir, results, tmp_path, capsys):
    """`changedet import av2` of 3bffdcff into a region that holds 7fab2350: the elements both archives share
    (identical to the centimetre, under other ids) are skipped and the user is told how many."""
    from cli_run import run_cli

    db = tmp_path / "map.duckdb"
    code, out, _ = run_cli(["import", "av2", _archive(av2_dir, "7fab2350"), "--db", db, "--region", "pit"], capsys)
    assert code == 0 and "skipped" not in out
    code, out, err = run_cli(["import", "av2", _archive(av2_dir, "3bffdcff"), "--db", db, "--region", "pit",
                              "--json"], capsys)
    assert code == 0, err
    info = json.loads(out)
    assert 30 <= info["copies_skipped"] <= 100  # 54: 39 dividers, 10 boundaries, 5 crossings
    store_mod = pytest.importorskip("mapstore.store")
    with store_mod.MapStore.open(db, read_only=True) as store:
        stored = store.elements("pit")
    keys = [(e.cls, shapely.to_wkb(shapely.normalize(shapely.set_precision(e.geom, 0.01)))) for e in stored]
    assert len(set(keys)) == len(keys)  # no element twice
    n_logs = len(results["7fab2350"].elements) + len(results["3bffdcff"].elements)
    assert len(stored) == n_logs - info["copies_skipped"]  # nothing else lost
    # importing the same log again changes nothing (its elements are live under their own ids)
    code, out, _ = run_cli(["import", "av2", _archive(av2_dir, "3bffdcff"), "--db", db, "--region", "pit"], capsys)
    assert code == 0 and "identical content" in out


def test_no_boundary_at_the_seams_between_drivable_areas(raw, results):
    """Adjacent drivable-area polygons share edges inside the road: those seams are not kerbs."""
    for log8, res in results.items():
        areas = [shapely.Polygon(_pts(a["area_boundary"])).buffer(0) for a in raw[log8]["drivable_areas"].values()]
        inner = shapely.union_all(areas).buffer(-0.5)
        bounds = [e.geom for e in res.elements if e.cls == BOUNDARY]
        total = sum(g.length for g in bounds)
        raw_len = sum(a.exterior.length for a in areas)
        assert sum(g.intersection(inner).length for g in bounds) < 1e-6 * total
        assert 0.9 * raw_len < total < 0.99 * raw_len  # 4-7 % of the outline length were seams
