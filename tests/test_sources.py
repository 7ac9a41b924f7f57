"""One map-source reader (issue 29, item 6): `mapstore.sources` names every format the same way for import and
the benchmarks; the benchmarks read OpenDRIVE and OSM files too; the help texts list the formats."""

from __future__ import annotations

from pathlib import Path

import pytest

from mapstore.sources import MAP_FORMATS, detect_format, read_source

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
LANELET = """<?xml version="1.0"?><osm version="0.6"><node id="1" lat="49.0" lon="8.4"/>
<relation id="5"><tag k="type" v="lanelet"/></relation></osm>"""
PLAIN_OSM = """<?xml version="1.0"?><osm version="0.6"><node id="1" lat="49.0" lon="8.4"/>
<way id="2"><nd ref="1"/><tag k="highway" v="residential"/></way></osm>"""


def test_formats_by_name_and_content(tmp_path):
    (tmp_path / "ll.osm").write_text(LANELET)
    (tmp_path / "plain.osm").write_text(PLAIN_OSM)
    for name in ("a.xodr", "a.xodr.gz", "a.osm.gz", "a.pbf", "a.osm.pbf", "a.geojson", "log_map_archive_x.json"):
        (tmp_path / name).write_bytes(b"")
    (tmp_path / "log").mkdir()
    want = {"ll.osm": "lanelet2", "plain.osm": "osm", "a.xodr": "opendrive", "a.xodr.gz": "opendrive",
            "a.osm.gz": "osm", "a.pbf": "osm", "a.osm.pbf": "osm", "a.geojson": "geojson",
            "log_map_archive_x.json": "av2", "log": "av2"}
    assert {n: detect_format(tmp_path / n) for n in want} == want
    assert detect_format("osm:helsinki") == "osm" and set(want.values()) <= set(MAP_FORMATS)
    (tmp_path / "x.txt").write_text("")
    with pytest.raises(ValueError, match=r"x\.txt: unknown map format.*OpenDRIVE"):
        detect_format(tmp_path / "x.txt")
    with pytest.raises(ValueError, match="no such map file"):
        detect_format(tmp_path / "missing.osm")
    with pytest.raises(ValueError, match="no metric frame"):
        read_source(tmp_path / "a.geojson", "r")


@pytest.mark.skipif(not (DATA / "opendrive").is_dir() or not (DATA / "osm").is_dir(),
                    reason="../shared/data (opendrive, osm) is absent")
def test_the_change_benchmark_reads_what_import_reads():
    from changedet.bench.changes import read_map_source

    for src in (DATA / "opendrive" / "bautzen.xodr.gz", DATA / "osm" / "bautzen.osm"):
        res = read_map_source(str(src), "r")
        assert res.elements and res.lanes, src
    assert detect_format(DATA / "lanelet2" / "mapping_example.osm") == "lanelet2"
    assert read_source(DATA / "opendrive" / "bautzen.xodr.gz").region.name == "opendrive_bautzen"  # its own name


@pytest.mark.parametrize("args", [["bench", "changes", "--help"], ["bench", "bootstrap", "--help"],
                                  ["bench", "model", "--help"], ["import", "--help"]])
def test_help_texts_list_the_formats(args, capsys):
    from cli_run import run_cli

    code, out, _ = run_cli(args, capsys)
    text = " ".join(out.split())
    assert code == 0 and "xodr" in text and ".pbf" in text and "Lanelet2" in text, text
