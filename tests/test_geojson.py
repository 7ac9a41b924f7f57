"""GeoJSON export / import (RFC 7946), CRS round trips, and the init / import / export commands."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely
from cli_run import run_cli
from shapely.geometry import LineString, Polygon

from mapstore.crs import av2_city_region, tmerc_region, utm_region, utm_region_at
from mapstore.elements import MapElement
from mapstore.geojson_io import export_features, export_geojson, read_geojson
from mapstore.importers import ImportFormatError, ImportResult
from mapstore.store import MapStore
from mapstore.tiles import tile_id

PIT = av2_city_region("PIT", "pit")


def sample_map() -> list[MapElement]:
    # the crossing is given clockwise: the export must turn it counter-clockwise
    return [
        MapElement("d1", 0, LineString([(0, 0), (40, 0.5), (80, 3)]), {"mark_type": "DASHED_WHITE", "n": 2}),
        MapElement("p1", 1, Polygon([(10, -2), (10, 6), (14, 6), (14, -2)])),
        MapElement(
            "b1", 2, LineString([(0, -5), (60, -5), (120, -4)]), {"source": {"kind": "drivable_area"}}
        ),
        MapElement("far", 2, LineString([(1000, 1000), (1030, 1000)])),
    ]


@pytest.fixture()
def store(tmp_path: Path):
    s = MapStore.open(tmp_path / "g.db")
    s.import_result(ImportResult(PIT, sample_map(), source="test"))
    yield s
    s.close()


def snapshot(store: MapStore) -> tuple:
    return tuple(
        store.con.execute(f"SELECT * FROM {t} ORDER BY ALL").fetchall()
        for t in ("regions", "map_versions", "elements")
    )


# ---------------------------------------------------------------- CRS


@pytest.mark.parametrize(
    "region",
    [
        av2_city_region("PIT"),
        av2_city_region("MIA"),
        av2_city_region("PAO"),
        utm_region("u32", 32),
        utm_region_at("ka", 8.41, 49.0),
        tmerc_region("tm", 8.41, 49.0),
    ],
)
def test_crs_round_trip_below_a_millimetre(region):
    rng = np.random.default_rng(0)
    lon0, lat0 = region.wgs84_origin() if region.offset_x or region.kind == "tmerc" else (9.0, 49.0)
    x0, y0 = region.from_wgs84(np.array([lon0]), np.array([lat0]))
    x = x0 + rng.uniform(-5000, 5000, 500)
    y = y0 + rng.uniform(-5000, 5000, 500)
    lon, lat = region.to_wgs84(x, y)
    x2, y2 = region.from_wgs84(lon, lat)
    assert np.max(np.hypot(x2 - x, y2 - y)) < 1e-3


def test_av2_city_origin_is_zero():
    lon, lat = PIT.wgs84_origin()
    assert (lat, lon) == pytest.approx((40.44177902989321, -80.01294377242584), abs=1e-9)


# ---------------------------------------------------------------- export


def test_export_is_rfc7946(store: MapStore, tmp_path: Path):
    out = tmp_path / "m.geojson"
    n = export_geojson(store, "pit", out)
    doc = json.loads(out.read_text())
    assert n == 4 and doc["type"] == "FeatureCollection" and "crs" not in doc
    for f in doc["features"]:
        p = f["properties"]
        assert set(p) == {"element_id", "class", "attrs", "version_added", "version_retired", "region"}
        assert p["region"] == "pit" and p["version_added"] == 1 and p["version_retired"] is None
        flat = np.asarray(
            f["geometry"]["coordinates"][0]
            if f["geometry"]["type"] == "Polygon"
            else f["geometry"]["coordinates"]
        )
        assert np.all(np.abs(flat[:, 0] + 80.0) < 0.1) and np.all(
            np.abs(flat[:, 1] - 40.44) < 0.1
        )  # lon, lat
        assert np.array_equal(flat, np.round(flat, 7))
    # at most 7 decimals as written in the file
    raw = json.loads(out.read_text(), parse_float=str)
    for f in raw["features"]:
        c = f["geometry"]["coordinates"]
        texts = (
            [v for ring in c for p in ring for v in p]
            if f["geometry"]["type"] == "Polygon"
            else [v for p in c for v in p]
        )
        assert texts and all(len(t.split(".")[1]) <= 7 for t in texts if "." in t)
    by = {f["properties"]["element_id"]: f for f in doc["features"]}
    assert by["p1"]["geometry"]["type"] == "Polygon" and by["p1"]["properties"]["class"] == "ped_crossing"
    ring = by["p1"]["geometry"]["coordinates"][0]
    assert ring[0] == ring[-1] and shapely.LinearRing(ring).is_ccw  # right-hand rule
    assert by["d1"]["properties"]["attrs"] == {"mark_type": "DASHED_WHITE", "n": 2}  # nested attrs
    assert by["b1"]["properties"]["attrs"] == {"source": {"kind": "drivable_area"}}


def test_pyogrio_reads_back_within_a_centimetre(store: MapStore, tmp_path: Path):
    pyogrio = pytest.importorskip("pyogrio")
    out = tmp_path / "m.geojson"
    export_geojson(store, "pit", out)
    gdf = pyogrio.read_dataframe(out)
    assert gdf.crs is not None and gdf.crs.to_epsg() == 4326
    stored = {e.id: e for e in store.elements("pit")}
    assert sorted(gdf["element_id"]) == sorted(stored)
    for eid, cls, geom in zip(gdf["element_id"], gdf["class"], gdf.geometry):
        back = shapely.transform(geom, lambda c: np.column_stack(PIT.from_wgs84(c[:, 0], c[:, 1])))
        want = stored[eid].geom
        assert cls == stored[eid].class_name
        assert shapely.get_num_coordinates(back) == shapely.get_num_coordinates(want)
        a = shapely.get_coordinates(back.exterior if isinstance(back, Polygon) else back)
        b = shapely.get_coordinates(want.exterior if isinstance(want, Polygon) else want)
        if isinstance(want, Polygon):  # the export may reverse the ring: compare as point sets
            d = np.min(np.linalg.norm(a[:, None] - b[None], axis=2), axis=1)
        else:
            d = np.linalg.norm(a - b, axis=1)
        assert d.max() < 0.01


def test_export_filters(store: MapStore, tmp_path: Path):
    ids = lambda fc: sorted(f["properties"]["element_id"] for f in fc["features"])
    assert ids(export_features(store, "pit", bbox=(-1, -1, 20, 1))) == ["d1", "p1"]
    assert ids(export_features(store, "pit", tiles=[int(tile_id(20, 20))])) == ["far"]
    assert ids(export_features(store, "pit", tiles=[int(tile_id(5, 5))])) == []
    lon, lat = PIT.to_wgs84(np.array([990.0, 1040.0]), np.array([990.0, 1010.0]))
    assert ids(export_features(store, "pit", wgs84_bbox=(lon[0], lat[0], lon[1], lat[1]))) == ["far"]
    store.import_result(ImportResult(PIT, [MapElement("d1", 0, LineString([(0, 9), (40, 9)]))]))
    v1 = export_features(store, "pit", version=1)
    v2 = export_features(store, "pit")
    assert ids(v1) == ids(v2) and v1 != v2
    with pytest.raises(ValueError, match="no version 7"):
        export_features(store, "pit", version=7)


def test_export_import_round_trip(store: MapStore, tmp_path: Path):
    out = tmp_path / "m.geojson"
    export_geojson(store, "pit", out)
    res = read_geojson(out, PIT)
    assert [e.id for e in res.elements] == [e.id for e in store.elements("pit")]
    before = snapshot(store)
    assert store.import_result(res) == 1  # same content within 1 cm: no new version
    assert snapshot(store) == before
    stored = {e.id: e for e in store.elements("pit")}
    for e in res.elements:
        assert e.cls == stored[e.id].cls and e.attrs == stored[e.id].attrs
        assert shapely.hausdorff_distance(e.geom, stored[e.id].geom) < 0.01
    # into a different frame: same places on the earth
    tm = read_geojson(out, tmerc_region("tm", *PIT.wgs84_origin()))
    for e in tm.elements:
        c = shapely.get_coordinates(e.geom)
        lon, lat = tm.region.to_wgs84(c[:, 0], c[:, 1])
        x, y = PIT.from_wgs84(lon, lat)
        assert (
            shapely.hausdorff_distance(
                LineString(np.c_[x, y]), LineString(shapely.get_coordinates(stored[e.id].geom))
            )
            < 0.01
        )


# ---------------------------------------------------------------- malformed input


def _fc(*features) -> str:
    return json.dumps({"type": "FeatureCollection", "features": list(features)})


def _feat(cls="divider", gtype="LineString", coords=((-80.01, 40.44), (-80.0101, 40.4401)), **props):
    return {
        "type": "Feature",
        "geometry": {"type": gtype, "coordinates": coords},
        "properties": {"class": cls, **props},
    }


GOOD = _fc(_feat(element_id="ok1"))
BAD_INPUTS = {
    "empty": ("", "file is empty"),
    "truncated": (GOOD[: len(GOOD) // 2], "not valid JSON"),
    "not_fc": (json.dumps({"type": "Feature"}), "not a GeoJSON FeatureCollection"),
    "list": ("[1, 2]", "not a GeoJSON FeatureCollection"),
    "unknown_class": (
        _fc(_feat(element_id="a"), _feat(cls="stop_line", element_id="b")),
        "feature 1 .*stop_line",
    ),
    "no_class": (
        _fc({"type": "Feature", "geometry": _feat()["geometry"], "properties": {}}),
        "missing 'class'",
    ),
    "type_mismatch": (_fc(_feat(cls="ped_crossing")), "needs a Polygon geometry, got LineString"),
    "empty_geometry": (_fc(_feat(coords=[])), "empty geometry"),
    "null_geometry": (
        _fc({"type": "Feature", "geometry": None, "properties": {"class": "divider"}}),
        "null geometry",
    ),
    "metres": (_fc(_feat(coords=[[583710.0, 4477260.0], [583750.0, 4477260.0]])), "not WGS84 lon/lat"),
    "wrong_place": (_fc(_feat(coords=[[8.41, 49.0], [8.411, 49.0]])), "far from region pit"),
    "degenerate": (_fc(_feat(coords=[[-80.01, 40.44], [-80.01, 40.44]])), "degenerate"),
    "open_ring": (
        _fc(
            _feat(
                cls="ped_crossing",
                gtype="Polygon",
                coords=[[[-80.01, 40.44], [-80.0101, 40.44], [-80.0101, 40.4401]]],
            )
        ),
        "linear ring",
    ),
    "crs_member": (
        json.dumps({"type": "FeatureCollection", "crs": {"type": "name"}, "features": []}),
        "'crs' member",
    ),
    "duplicate_ids": (_fc(_feat(element_id="a"), _feat(element_id="a")), "already used by feature 0"),
}


@pytest.mark.parametrize("case", sorted(BAD_INPUTS))
def test_malformed_geojson_clear_error_store_unchanged(case, store: MapStore, tmp_path: Path):
    text, pattern = BAD_INPUTS[case]
    path = tmp_path / f"{case}.geojson"
    path.write_text(text)
    before = snapshot(store)
    with pytest.raises(ImportFormatError, match=pattern) as err:
        store.import_result(read_geojson(path, PIT))
    assert str(path) in str(err.value)
    assert snapshot(store) == before


def test_good_geojson_imports(store: MapStore, tmp_path: Path):
    path = tmp_path / "good.geojson"
    path.write_text(
        _fc(
            _feat(element_id="ok1", lane="x"),
            _feat(cls=2, coords=[[-80.01, 40.44, 250.0], [-80.011, 40.44, 251.0]]),
        )
    )
    res = read_geojson(path, PIT)
    assert [e.id for e in res.elements] == ["ok1", "feature1"]
    assert res.elements[0].attrs == {"lane": "x"} and res.elements[1].cls == 2
    assert store.import_result(res) == 2


# ---------------------------------------------------------------- command line


def test_cli_import_export_round_trip(tmp_path: Path, capsys):
    db, db2 = tmp_path / "a.db", tmp_path / "b.db"
    with MapStore.open(db) as s:
        s.import_result(ImportResult(PIT, sample_map()))
    out = tmp_path / "x.geojson"
    code, stdout, err = run_cli(["export", "--db", str(db), "--region", "pit", str(out), "--json"], capsys)
    assert code == 0, err
    assert json.loads(stdout)["features"] == 4
    code, stdout, err = run_cli(
        ["export", "--db", str(db), "--region", "pit", "--bbox", "-1,-1,20,1", str(out)], capsys
    )
    assert code == 0 and "wrote 2 features" in stdout
    with MapStore.open(db, read_only=True) as ro:  # the whole map again (the bbox export overwrote it)
        export_geojson(ro, "pit", out)
    # a new region needs --crs; with it, the map lands at the data's centroid
    code, stdout, err = run_cli(["import", "geojson", str(out), "--db", str(db2), "--region", "g"], capsys)
    assert code == 1 and err.count("\n") == 1 and "--crs" in err
    code, stdout, err = run_cli(
        ["import", "geojson", str(out), "--db", str(db2), "--region", "g", "--crs", "utm", "--json"], capsys
    )
    assert code == 0, err
    info = json.loads(stdout)
    assert info["imported"] == {"divider": 1, "ped_crossing": 1, "boundary": 2} and info["version"] == 1
    code, stdout, err = run_cli(["import", "geojson", str(out), "--db", str(db2), "--region", "g"], capsys)
    assert code == 0 and "unchanged at version 1" in stdout


def test_cli_errors_are_one_line(tmp_path: Path, capsys):
    db = tmp_path / "a.db"
    bad = tmp_path / "bad.geojson"
    bad.write_text('{"type": "FeatureCollection", "features": [')
    run_cli(["init", "--db", str(db)], capsys)
    with MapStore.open(db) as s:
        s.import_result(ImportResult(PIT, sample_map()))
        before = snapshot(s)
    for args, needle, exit_code in [  # failures exit 1, usage errors (a malformed option) 2
        (["import", "geojson", str(bad), "--db", str(db), "--region", "pit"], "not valid JSON", 1),
        (["import", "shapefile", str(bad), "--db", str(db), "--region", "pit"], "unknown import format", 2),
        (
            ["export", "--db", str(tmp_path / "none.db"), "--region", "pit", str(tmp_path / "o.geojson")],
            "no store", 1,
        ),
        (["export", "--db", str(db), "--region", "nope", str(tmp_path / "o.geojson")], "unknown region", 1),
        (
            ["export", "--db", str(db), "--region", "pit", "--bbox", "1,2", str(tmp_path / "o.geojson")],
            "--bbox", 2,
        ),
    ]:
        code, stdout, err = run_cli(args, capsys)
        assert code == exit_code, (args, stdout, err)
        assert err.startswith("error: ") and err.count("\n") == 1 and needle in err, err
    with MapStore.open(db, read_only=True) as s:
        assert snapshot(s) == before
