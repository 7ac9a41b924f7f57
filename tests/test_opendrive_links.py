"""OpenDRIVE links that point at what the file lacks (issue 29): a road / junction / lane link to a missing road,
junction or lane is refused in one line naming the file and the missing ids, the store unchanged; `--lenient`
imports without those links and a warning counts them."""

from __future__ import annotations

import json

import pytest
from cli_run import run
from test_bad_inputs import checksum, one_line_error
from test_import_opendrive import lane, line, road, write, xodr

from mapstore.importers.opendrive import OpenDriveConfig, read_opendrive_with_summary

LANE_LINK = '<link><successor id="{}"/></link>'
SUCC_ROAD = '<successor elementType="road" elementId="{}" contactPoint="start"/>'
SUCC_JUNCTION = '<successor elementType="junction" elementId="{}"/>'


def _net(link_a: str = SUCC_ROAD.format("2"), lane_a: str = "<link/>", junctions: str = "",
         junction_b: str = "-1") -> str:
    """Road 1 (one lane) then road 2 (one lane), 20 m each along +x; the link of road 1 and its lane as given."""
    a = road("1", line(0, 0, 0, 0, 20), right=(lane(-1, link=lane_a),), link=link_a)
    b = road("2", line(0, 20, 0, 0, 20), right=(lane(-1),), junction=junction_b)
    return xodr(a, b, junctions=junctions)


def _connection(incoming: str = "1", connecting: str = "2", frm: int = -1, to: int = -1) -> str:
    return (f'<junction id="9" name="j"><connection id="0" incomingRoad="{incoming}" connectingRoad="{connecting}" '
            f'contactPoint="start"><laneLink from="{frm}" to="{to}"/></connection></junction>')


BROKEN = [  # (network, what the message names)
    (_net(link_a=SUCC_ROAD.format("99")), "road 1 successor -> road 99"),
    (_net(link_a=SUCC_JUNCTION.format("7")), "road 1 successor -> junction 7"),
    (_net(lane_a=LANE_LINK.format(-3)), "road 1 lane -1 successor -> lane -3 of road 2"),
    (_net(link_a=SUCC_JUNCTION.format("9"), junctions=_connection(connecting="44")),
     "junction 9 connection 0 connectingRoad -> road 44"),
    (_net(link_a=SUCC_JUNCTION.format("9"), junctions=_connection(to=-5)),
     "junction 9 connection 0 laneLink to -> lane -5 of road 2"),
    (_net(junction_b="8"), "road 2 junction -> junction 8"),
]
IDS = ["road->road", "road->junction", "lane->lane", "connection->road", "laneLink->lane", "connector->junction"]


@pytest.fixture()
def good_db(monkeypatch, capsys, tmp_path):
    """A store holding a whole two-road network as region `od`."""
    db = tmp_path / "od.duckdb"
    code, _, err = run(monkeypatch, capsys, "import", "opendrive", write(tmp_path, _net(), "good.xodr"),
                       "--db", db, "--region", "od")
    assert code == 0, err
    return db


@pytest.mark.parametrize("text,named", BROKEN, ids=IDS)
def test_a_link_to_what_the_file_lacks_is_refused_naming_it(monkeypatch, capsys, tmp_path, good_db, text, named):
    before = checksum(good_db)
    bad = write(tmp_path, text, "bad.xodr")
    code, _, err = run(monkeypatch, capsys, "import", "opendrive", bad, "--db", good_db, "--region", "od")
    one_line_error(code, err, str(bad), "1 link(s) point at", named, "--lenient")
    assert checksum(good_db) == before


def test_lenient_imports_without_the_links_and_counts_them(monkeypatch, capsys, tmp_path):
    bad = write(tmp_path, _net(link_a=SUCC_ROAD.format("99"), lane_a=LANE_LINK.format(-1)), "bad.xodr")
    db = tmp_path / "len.duckdb"
    code, out, err = run(monkeypatch, capsys, "import", "opendrive", bad, "--db", db, "--region", "od",
                         "--lenient", "--json")
    assert code == 0, err
    assert err.startswith(f"warning: {bad}: dropped 1 link(s)") and err.count("\n") == 1, err
    assert "road 1 successor -> road 99" in err
    info = json.loads(out)
    assert info["lanes"] == 2 and len(info["warnings"]) == 1
    res, summary = read_opendrive_with_summary(bad, config=OpenDriveConfig(lenient=True))
    assert summary["dropped_references"] == 1
    assert all(ln.successors == [] for ln in res.lanes)  # the link to road 99 is gone, nothing else invented


def test_lenient_names_at_most_a_few_ids(tmp_path):
    cfg = OpenDriveConfig(lenient=False, max_named_references=2)
    roads = [road(str(i), line(0, 30 * i, 0, 0, 20), right=(lane(-1),), link=SUCC_ROAD.format(f"9{i}"))
             for i in range(4)]
    bad = write(tmp_path, xodr(*roads), "many.xodr")
    with pytest.raises(ValueError, match=r"4 link\(s\) point at .*road 0 successor -> road 90; road 1 successor "
                                         r"-> road 91; and 2 more"):
        read_opendrive_with_summary(bad, config=cfg)


def test_lenient_is_for_opendrive_only(monkeypatch, capsys, tmp_path):
    gj = tmp_path / "m.geojson"
    gj.write_text('{"type": "FeatureCollection", "features": []}')
    code, _, err = run(monkeypatch, capsys, "import", "geojson", gj, "--db", tmp_path / "x.duckdb",
                       "--region", "r", "--lenient")
    assert code == 2 and "--lenient applies to opendrive imports only" in err and err.count("\n") == 1, err
    assert not (tmp_path / "x.duckdb").exists()
