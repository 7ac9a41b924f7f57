"""OpenDRIVE importer: tiny synthetic networks with known geometry (line + arc, clothoid, poly3 / paramPoly3,
width cubics, lane offsets, marks, junction connectors, back-to-back roads, crosswalk objects), the malformed
inputs (each a clear ImportFormatError naming the file and the place), and the real SUMO-made Bautzen network
(lands in Bautzen, dividers / boundaries / crossings / lanes, and `changedet import opendrive` into a store)."""

from __future__ import annotations

import gzip
import json
import math
from pathlib import Path

import numpy as np
import pytest
from cli_run import run_cli
from shapely.geometry import LineString, Point

from changedet.synth.dataset import load_world
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, validate_element
from mapstore.importers import ImportFormatError
from mapstore.importers.opendrive import read_opendrive, read_opendrive_with_summary

UTM33 = "+proj=utm +zone=33 +ellps=WGS84 +datum=WGS84 +units=m +no_defs"
OFFSET = (457815.82, 5670704.04)  # bautzen.xodr.gz's header offset: local (0, 0) is in Bautzen
BAUTZEN_LON_LAT = (14.41, 51.19)  # the old town (README: the OSM extract 51.187-51.192 N, 14.408-14.416 E)
NEAR_DEG = 0.05  # the network spans about 1.6 x 2.7 km around it
EPS = 1e-6  # analytic geometry: metres
INTEGRATION_TOL = 1e-4  # numerically integrated / arc-length-inverted geometry: metres


def header(geo: str | None = UTM33, offset: tuple[float, float] | None = OFFSET) -> str:
    g = f"<geoReference><![CDATA[{geo}]]></geoReference>" if geo is not None else ""
    o = f'<offset x="{offset[0]}" y="{offset[1]}" z="0" hdg="0"/>' if offset is not None else ""
    return f'<header revMajor="1" revMinor="4" name="t">{g}{o}</header>'


def road_mark(mark: str | None, color: str = "standard") -> str:
    return (
        f'<roadMark sOffset="0" type="{mark}" weight="standard" color="{color}" width="0.13"/>'
        if mark
        else ""
    )


def lane(
    lid: int,
    typ: str = "driving",
    widths: str = '<width sOffset="0" a="3.0" b="0" c="0" d="0"/>',
    mark: str | None = "solid",
    link: str = "<link/>",
    color: str = "standard",
) -> str:
    return f'<lane id="{lid}" type="{typ}" level="false">{link}{widths}{road_mark(mark, color)}</lane>'


def line(s: float, x: float, y: float, hdg: float, length: float, curve: str = "<line/>") -> str:
    return f'<geometry s="{s}" x="{x}" y="{y}" hdg="{hdg}" length="{length}">{curve}</geometry>'


def road(
    rid: str,
    geometry: str,
    right: tuple[str, ...] = (),
    left: tuple[str, ...] = (),
    junction: str = "-1",
    link: str = "",
    center_mark: str = "solid",
    lane_offset: str = "",
    objects: str = "",
    plan_view: bool = True,
) -> str:
    pv = f"<planView>{geometry}</planView>" if plan_view else ""
    lf = f"<left>{''.join(left)}</left>" if left else ""
    rt = f"<right>{''.join(right)}</right>" if right else ""
    centre = f'<center><lane id="0" type="none"><link/>{road_mark(center_mark)}</lane></center>'
    return (
        f'<road name="r{rid}" length="1" id="{rid}" junction="{junction}"><link>{link}</link>{pv}'
        f'<lanes>{lane_offset}<laneSection s="0">{lf}{centre}{rt}</laneSection></lanes>'
        f"<objects>{objects}</objects></road>"
    )


def xodr(*roads: str, head: str | None = None, junctions: str = "") -> str:
    return (
        f'<?xml version="1.0"?>\n<OpenDRIVE>\n{header() if head is None else head}\n'
        + "\n".join(roads)
        + (f"\n{junctions}\n</OpenDRIVE>\n")
    )


def write(tmp_path: Path, text: str, name: str = "net.xodr") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def by_cls(res, cls: int) -> list:
    return [e for e in res.elements if e.cls == cls]


# ---------------------------------------------------------------- geometry


def test_line_then_arc_reference_line_and_frame(tmp_path):
    radius = 10.0
    quarter = math.pi / 2 * radius
    geo = line(0, 0, 0, 0, 10) + line(10, 10, 0, 0, quarter, f'<arc curvature="{1 / radius}"/>')
    res = read_opendrive(write(tmp_path, xodr(road("1", geo, right=(lane(-1),)))), "tiny")
    assert res.region.kind == "utm" and "+zone=33" in res.region.crs
    assert (res.region.offset_x, res.region.offset_y) == OFFSET
    (ln,) = res.lanes
    pts = np.asarray(ln.centerline.coords)  # (n, 2), t = -1.5 (lane -1, 3 m wide)
    assert np.allclose(pts[0], [0, -1.5], atol=EPS)
    assert np.allclose(
        pts[-1], [radius + radius + 1.5, radius], atol=EPS
    )  # arc centre (10, 10), heading north
    arc = pts[pts[:, 0] > 10 + EPS]
    assert np.allclose(np.hypot(arc[:, 0] - 10, arc[:, 1] - 10), radius + 1.5, atol=EPS)
    assert ln.centerline.length == pytest.approx(10 + (radius + 1.5) * math.pi / 2, abs=1e-2)
    assert ln.width == pytest.approx(3.0)
    lon, lat = res.region.to_wgs84(pts[:1, 0], pts[:1, 1])
    assert abs(lon[0] - BAUTZEN_LON_LAT[0]) < NEAR_DEG and abs(lat[0] - BAUTZEN_LON_LAT[1]) < NEAR_DEG


def _reference(res) -> np.ndarray:
    """The reference line (n, 2) of a one-road network: its boundary at t = 0 (lane -1's inner border)."""
    (b,) = [e for e in by_cls(res, BOUNDARY) if e.attrs["border"] == 0]
    return np.asarray(b.geom.coords)


def test_spiral_poly3_and_param_poly3(tmp_path):
    # clothoid from curvature 0 to 0.1 over 10 m: end heading 0.5 rad; end point by a fine independent sum
    c1, length = 0.1, 10.0
    res = read_opendrive(
        write(
            tmp_path,
            xodr(
                road(
                    "1",
                    line(0, 0, 0, 0, length, f'<spiral curvStart="0" curvEnd="{c1}"/>'),
                    right=(lane(-1, mark="none"),),
                )
            ),
        )
    )
    q = np.linspace(0, length, 200_001)
    th = 0.5 * c1 / length * q**2
    want = [np.trapezoid(np.cos(th), q), np.trapezoid(np.sin(th), q)]
    assert np.allclose(_reference(res)[-1], want, atol=INTEGRATION_TOL)

    # poly3 v = 0.02 u^2 of arc length 10: the end lies on the parabola, points every 0.5 m of arc
    res = read_opendrive(
        write(
            tmp_path,
            xodr(road("1", line(0, 0, 0, 0, 10, '<poly3 a="0" b="0" c="0.02" d="0"/>'), right=(lane(-1),))),
        )
    )
    ref = _reference(res)
    assert np.allclose(ref[:, 1], 0.02 * ref[:, 0] ** 2, atol=EPS)
    assert LineString(ref).length == pytest.approx(10.0, abs=1e-3)
    assert np.allclose(np.linalg.norm(np.diff(ref, axis=0), axis=1), 0.5, atol=1e-3)

    # paramPoly3, normalized and arcLength: the same cubic curve, ends at (u(1), v(1)) rotated by hdg
    u = (0.0, 12.0, -2.0, 0.0)
    v = (0.0, 0.0, 3.0, -1.0)
    hdg = 0.3
    p = np.linspace(0, 1, 100_001)
    arc = float(np.sum(np.hypot(np.diff(np.polyval(u[::-1], p)), np.diff(np.polyval(v[::-1], p)))))
    for prange, pmax in (("normalized", 1.0), ("arcLength", arc)):  # arcLength: p runs over [0, length]
        cu = [c / pmax**i for i, c in enumerate(u)]
        cv = [c / pmax**i for i, c in enumerate(v)]
        attrs = " ".join(f'{k}U="{a!r}" {k}V="{b!r}"' for k, a, b in zip("abcd", cu, cv, strict=True))
        pp = f'<paramPoly3 {attrs} pRange="{prange}"/>'
        res = read_opendrive(write(tmp_path, xodr(road("1", line(0, 5, 5, hdg, arc, pp), right=(lane(-1),)))))
        end = _reference(res)[-1]
        want = [
            5 + sum(u) * math.cos(hdg) - sum(v) * math.sin(hdg),
            5 + sum(u) * math.sin(hdg) + sum(v) * math.cos(hdg),
        ]
        assert np.allclose(end, want, atol=INTEGRATION_TOL), prange


def test_width_cubics_and_lane_offset(tmp_path):
    widths = '<width sOffset="0" a="3" b="0.1" c="0.01" d="0.001"/><width sOffset="10" a="5" b="-0.1" c="0" d="0"/>'
    offset = '<laneOffset s="0" a="0.5" b="0" c="0" d="0"/>'
    res = read_opendrive(
        write(
            tmp_path,
            xodr(road("1", line(0, 0, 0, 0, 20), right=(lane(-1, widths=widths),), lane_offset=offset)),
        )
    )
    (outer,) = [e for e in by_cls(res, BOUNDARY) if e.attrs["border"] == -1]
    (inner,) = [e for e in by_cls(res, BOUNDARY) if e.attrs["border"] == 0]
    pts = np.asarray(outer.geom.coords)
    for x, w in ((0.0, 3.0), (5.0, 3 + 0.5 + 0.25 + 0.125), (10.0, 5.0), (16.0, 5 - 0.6)):
        (i,) = np.flatnonzero(np.isclose(pts[:, 0], x))
        assert pts[i, 1] == pytest.approx(0.5 - w, abs=EPS), x
    assert np.allclose(np.asarray(inner.geom.coords)[:, 1], 0.5)  # the centre lane shifted by laneOffset
    assert res.lanes[0].width == pytest.approx(np.mean(0.5 - pts[:, 1]), rel=0.02)


# ---------------------------------------------------------------- classes


def test_two_lanes_with_a_broken_mark_give_one_dashed_divider_and_two_boundaries(tmp_path):
    net = xodr(road("7", line(0, 0, 0, 0, 30), right=(lane(-1, mark="broken"), lane(-2, mark="solid"))))
    res, summary = read_opendrive_with_summary(write(tmp_path, net))
    (div,) = by_cls(res, DIVIDER)
    assert div.attrs["mark_type"] == "DASHED_WHITE" and div.attrs["dashed"] and not div.attrs["solid"]
    assert np.allclose(np.asarray(div.geom.coords)[:, 1], -3.0)
    bounds = by_cls(res, BOUNDARY)
    assert sorted(round(float(np.mean(np.asarray(b.geom.coords)[:, 1])), 6) for b in bounds) == [-6.0, 0.0]
    assert len(res.lanes) == 2 and summary["lanes"] == 2
    for ln in res.lanes:  # right lanes drive along +s
        assert ln.centerline.coords[0][0] < ln.centerline.coords[-1][0]
        assert ln.id.startswith("opendrive:net:7:0:")
    for el in res.elements:
        validate_element(el)


def test_marks_colours_and_unpainted_borders(tmp_path):
    lanes = (
        lane(-1, mark="solid solid", color="yellow"),
        lane(-2, mark="none"),
        lane(-3, mark="broken solid"),
        lane(-4, "sidewalk", mark="solid"),
    )
    res, summary = read_opendrive_with_summary(
        write(tmp_path, xodr(road("1", line(0, 0, 0, 0, 20), right=lanes)))
    )
    marks = sorted(e.attrs["mark_type"] for e in by_cls(res, DIVIDER))
    assert marks == ["DOUBLE_SOLID_YELLOW"]  # -2 | -3 unpainted: no divider (the AV2 importer skips NONE too)
    assert summary["unpainted_border"] == 1
    # -3 | sidewalk is a boundary whatever its paint; the sidewalk's outer edge is nothing
    assert sorted(e.attrs["border"] for e in by_cls(res, BOUNDARY)) == [-3, 0]
    assert len(res.lanes) == 3


def test_left_lanes_follow_decreasing_s(tmp_path):
    net = xodr(road("1", line(0, 0, 0, 0, 20), left=(lane(1),), right=(lane(-1),), center_mark="broken"))
    res = read_opendrive(write(tmp_path, net))
    (div,) = by_cls(res, DIVIDER)
    assert div.attrs["border"] == 0 and div.attrs["dashed"]
    lanes = {ln.attrs["lane"]: ln for ln in res.lanes}
    assert lanes[1].centerline.coords[0][0] > lanes[1].centerline.coords[-1][0]
    assert lanes[-1].centerline.coords[0][0] < lanes[-1].centerline.coords[-1][0]
    assert len(by_cls(res, BOUNDARY)) == 2


def test_back_to_back_roads_share_one_centre_divider(tmp_path):
    # SUMO's two-way street: one road per direction, right lanes only, reference lines on the centre line
    a = road("1", line(0, 0, 0, 0, 40), right=(lane(-1),))
    b = road("2", line(0, 40, 0, math.pi, 40), right=(lane(-1),))
    res = read_opendrive(write(tmp_path, xodr(a, b)))
    (div,) = by_cls(res, DIVIDER)
    assert div.attrs["mark_type"] == "SOLID_WHITE" and div.geom.length == pytest.approx(40)
    assert sorted(
        round(float(np.mean(np.asarray(e.geom.coords)[:, 1])), 6) for e in by_cls(res, BOUNDARY)
    ) == [-3, 3]


def test_junction_connector_gives_lanes_and_links_but_no_boundaries(tmp_path):
    a = road(
        "1", line(0, 0, 0, 0, 20), right=(lane(-1),), link='<successor elementType="junction" elementId="9"/>'
    )
    b = road(
        "2",
        line(0, 30, 0, 0, 20),
        right=(lane(-1),),
        link='<predecessor elementType="junction" elementId="9"/>',
    )
    c = road(
        "3",
        line(0, 20, 0, 0, 10),
        junction="9",
        right=(lane(-1, mark="broken", link='<link><predecessor id="-1"/><successor id="-1"/></link>'),),
        link='<predecessor elementType="road" elementId="1" contactPoint="end"/>'
        '<successor elementType="road" elementId="2" contactPoint="start"/>',
    )
    junction = (
        '<junction id="9" name="j"><connection id="0" incomingRoad="1" connectingRoad="3" contactPoint="start">'
        '<laneLink from="-1" to="-1"/></connection></junction>'
    )
    res = read_opendrive(write(tmp_path, xodr(a, b, c, junctions=junction)))
    assert {e.attrs["road"] for e in res.elements} == {"1", "2"}  # nothing from the connector
    lanes = {ln.attrs["road"]: ln for ln in res.lanes}
    assert set(lanes) == {"1", "2", "3"} and lanes["3"].attrs["junction"] == "9"
    assert lanes["1"].successors == [lanes["3"].id]
    assert lanes["3"].successors == [lanes["2"].id]
    assert lanes["2"].successors == []


def test_crosswalk_objects_become_polygons(tmp_path):
    local = (
        '<object id="c1" type="crosswalk" s="10" t="-3" hdg="0" length="4" width="6"><outline id="0">'
        + "".join(
            f'<cornerLocal u="{u}" v="{v}" z="0" height="0"/>'
            for u, v in ((2, -3), (2, 3), (-2, 3), (-2, -3))
        )
        + "</outline></object>"
    )
    rect = '<object id="c2" type="crosswalk" s="20" t="0" hdg="0" length="2" width="5"/>'
    corner_road = (
        '<object id="c3" type="crosswalk" s="0" t="0"><outline>'
        + "".join(
            f'<cornerRoad s="{s}" t="{t}" dz="0" height="0"/>'
            for s, t in ((30, 0), (32, 0), (32, -6), (30, -6))
        )
        + '</outline></object><object id="tree" type="tree" s="5" t="1"/>'
    )
    net = xodr(
        road("1", line(0, 0, 0, 0.5, 40), right=(lane(-1), lane(-2)), objects=local + rect + corner_road)
    )
    res = read_opendrive(write(tmp_path, net))
    xw = {e.attrs["object"]: e for e in by_cls(res, PED_CROSSING)}
    assert set(xw) == {"c1", "c2", "c3"}
    assert xw["c1"].geom.area == pytest.approx(24.0) and xw["c2"].geom.area == pytest.approx(10.0)
    assert xw["c3"].geom.area == pytest.approx(12.0)
    ch, sh = math.cos(0.5), math.sin(0.5)  # road heading 0.5 rad; (s, t) -> s * dir + t * left normal
    assert xw["c1"].geom.centroid.distance(Point(10 * ch + 3 * sh, 10 * sh - 3 * ch)) < EPS
    assert xw["c3"].geom.centroid.distance(Point(31 * ch + 3 * sh, 31 * sh - 3 * ch)) < EPS
    for e in xw.values():
        validate_element(e)
        assert e.geom.exterior.is_ccw


def test_gzip_and_load_world(tmp_path):
    text = xodr(road("1", line(0, 0, 0, 0, 30), right=(lane(-1, mark="broken"), lane(-2))))
    gz = tmp_path / "net.xodr.gz"
    gz.write_bytes(gzip.compress(text.encode()))
    plain, packed = read_opendrive(write(tmp_path, text)), read_opendrive(gz)
    assert [e.geom.wkt for e in plain.elements] == [e.geom.wkt for e in packed.elements]
    assert packed.source == "opendrive:net"
    world = load_world(gz)
    assert len(world.lanes) == 2 and world.name == "opendrive:net"


# ---------------------------------------------------------------- malformed input


def _raises(path: Path, *parts: str) -> str:
    with pytest.raises(ImportFormatError) as e:
        read_opendrive(path)
    msg = str(e.value)
    assert str(path) in msg, msg
    for p in parts:
        assert p in msg, msg
    return msg


def test_malformed_inputs_are_clear_errors(tmp_path):
    good = xodr(road("7", line(0, 0, 0, 0, 30), right=(lane(-1),)))
    _raises(write(tmp_path, good[: len(good) // 2], "cut.xodr"), "line", "malformed XML")
    gz = tmp_path / "cut.xodr.gz"
    gz.write_bytes(gzip.compress(good.encode())[:-30])
    _raises(gz, "gzip")
    _raises(write(tmp_path, "<osm version='0.6'/>", "osm.xodr"), "not an OpenDRIVE")
    _raises(
        write(tmp_path, xodr(road("7", line(0, 0, 0, 0, 30), right=(lane(-1),)), head=""), "nohead.xodr"),
        "no <header>",
    )
    _raises(
        write(tmp_path, xodr(road("7", "", right=(lane(-1),), plan_view=False)), "nopv.xodr"),
        "road 7",
        "planView",
    )
    _raises(
        write(tmp_path, good.replace('x="0"', 'x="abc"'), "nan.xodr"), "road 7", "x='abc'", "not a number"
    )
    _raises(
        write(tmp_path, good.replace('a="3.0"', 'a="wide"'), "nanw.xodr"), "road 7", "lane -1", "a='wide'"
    )
    _raises(
        write(tmp_path, xodr(road("7", line(0, 0, 0, 0, 30), right=(lane(-1, "sidewalk"),))), "empty.xodr"),
        "no drivable lanes",
    )
    _raises(
        write(
            tmp_path,
            xodr(road("7", line(0, 0, 0, 0, 30), right=(lane(-1),)), head=header(geo=None)),
            "nogeo.xodr",
        ),
        "geoReference",
    )
    _raises(
        write(
            tmp_path,
            xodr(
                road("7", line(0, 0, 0, 0, 30), right=(lane(-1),)),
                head=header(geo="+proj=tmerc +lat_0=51 +lon_0=14 +ellps=WGS84"),
            ),
            "tmerc.xodr",
        ),
        "not a UTM projection",
    )
    _raises(write(tmp_path, "", "blank.xodr"), "malformed XML")


# ---------------------------------------------------------------- real data


@pytest.fixture(scope="module")
def bautzen(data_dir: Path) -> Path:
    p = data_dir / "opendrive" / "bautzen.xodr.gz"
    if not p.is_file():
        pytest.skip(f"OpenDRIVE test data not found at {p}")
    return p


def test_bautzen_real_network(bautzen, tmp_path, capsys):
    res, summary = read_opendrive_with_summary(bautzen, "bautzen")
    divs, bounds, xws = by_cls(res, DIVIDER), by_cls(res, BOUNDARY), by_cls(res, PED_CROSSING)
    assert divs and bounds and xws and res.lanes
    assert any(
        d.attrs["dashed"] and not d.attrs["solid"] and d.attrs["mark_type"] == "DASHED_WHITE" for d in divs
    )
    assert any(d.attrs["solid"] for d in divs)
    assert len({e.id for e in res.elements}) == len(res.elements)
    for el in res.elements:
        validate_element(el)
    ids = {ln.id for ln in res.lanes}
    assert len(ids) == len(res.lanes)
    assert all(ln.centerline.length > 0 for ln in res.lanes)
    assert all(s in ids for ln in res.lanes for s in ln.successors)
    assert summary["lanes_with_successors"] >= 0.9 * len(res.lanes)  # junction laneLinks resolve
    xy = np.concatenate([np.asarray(ln.centerline.coords) for ln in res.lanes])  # (N, 2)
    lon, lat = res.region.to_wgs84(xy[:, 0], xy[:, 1])
    assert (
        abs(np.median(lon) - BAUTZEN_LON_LAT[0]) < NEAR_DEG
        and abs(np.median(lat) - BAUTZEN_LON_LAT[1]) < NEAR_DEG
    )
    assert np.abs(xy).max() < 5_000  # local metres around the header offset, not raw UTM

    db = tmp_path / "store.duckdb"
    code, out, err = run_cli(
        ["import", "opendrive", bautzen, "--db", db, "--region", "bautzen", "--json"], capsys
    )
    assert code == 0, err
    info = json.loads(out)
    assert info["imported"] == {"divider": len(divs), "ped_crossing": len(xws), "boundary": len(bounds)}
    assert info["lanes"] == len(res.lanes) and info["new_version"]
