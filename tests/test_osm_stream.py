"""The OSM XML importer streams (`mapstore.importers.osm`, iterparse + clear): an enormous file needs
memory for its node coordinates (24 bytes a node) and the kept ways, not for its element tree.

A 200,000-node extract (a 400 x 500 grid of nodes, 5,000 ten-node ways along every fourth row, one in
ten a residential street, the rest building outlines; node attributes as OSM writes them) is generated into tmp_path; its
import's Python heap peak (tracemalloc) must stay a small fraction of the file, and a truncated copy
fails with the file and line named and writes nothing to the store.
"""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from cli_run import run_cli

from mapstore.importers import ImportFormatError
from mapstore.importers.osm import load_osm, read_osm_sd
from mapstore.store import MapStore

ROWS, COLS = 400, 500  # 200,000 nodes
WAY_NODES = 10  # each way runs along one grid row: COLS / WAY_NODES = 50 ways a row ...
WAY_ROW_EVERY = 4  # ... on every fourth row: 5,000 ways (fewer elements keep the traced parse quick)
STREET_EVERY = 10  # one way in ten is a residential street (drivable), the others buildings
STEP_DEG = 1e-4  # grid spacing (~11 m north-south, ~6 m east-west at 60 N)
LON0, LAT0 = 24.9, 60.1
# The streaming reader's heap peak per byte of file: 24 bytes of kept coordinates per node against
# ~130 bytes per node line; a tree of the whole file (ET.parse) needs several times the file instead.
MAX_PEAK_PER_FILE_BYTE = 0.35


def _node_lonlat(i: int) -> tuple[float, float]:
    r, c = divmod(i, COLS)
    return round(LON0 + c * STEP_DEG, 7), round(LAT0 + r * STEP_DEG, 7)


def _write_extract(path: Path) -> dict[int, int]:
    """Write the generated extract; returns its drivable ways: way id -> index of its first node."""
    meta = 'version="3" timestamp="2024-05-01T02:00:00Z" changeset="150000000" uid="4242" user="mapper"'
    streets = {}
    with open(path, "w", encoding="utf-8") as f:
        f.write("<?xml version='1.0' encoding='UTF-8'?>\n<osm version=\"0.6\" generator=\"changedet test\">\n")
        f.write(f'  <bounds minlat="{LAT0}" minlon="{LON0}" maxlat="{LAT0 + ROWS * STEP_DEG}" '
                f'maxlon="{LON0 + COLS * STEP_DEG}"/>\n')
        for i in range(ROWS * COLS):
            lon, lat = _node_lonlat(i)
            f.write(f'  <node id="{i + 1}" {meta} lat="{lat}" lon="{lon}"/>\n')
        wid = 0
        for r in range(0, ROWS, WAY_ROW_EVERY):
            for c0 in range(0, COLS, WAY_NODES):
                wid += 1
                refs = "".join(f'<nd ref="{r * COLS + c + 1}"/>' for c in range(c0, c0 + WAY_NODES))
                if wid % STREET_EVERY == 0:
                    tags = f'<tag k="highway" v="residential"/><tag k="name" v="Street {wid}"/>'
                    streets[wid] = r * COLS + c0
                else:
                    tags = '<tag k="building" v="yes"/>'
                f.write(f'  <way id="{wid}" {meta}>{refs}{tags}</way>\n')
        f.write('  <relation id="1"><member type="way" ref="1" role="outer"/><tag k="type" v="multipolygon"/>'
                "</relation>\n</osm>\n")
    return streets


@pytest.fixture(scope="module")
def extract(tmp_path_factory) -> tuple[Path, dict[int, int]]:
    path = tmp_path_factory.mktemp("osm") / "big.osm"
    return path, _write_extract(path)


def test_big_extract_streams_in_bounded_memory(extract):
    path, streets = extract
    size = path.stat().st_size
    tracemalloc.start()
    try:
        ext = load_osm(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert [w.id for w in ext.ways] == sorted(streets) and not ext.crossing_ways and not ext.crossing_nodes
    assert peak < MAX_PEAK_PER_FILE_BYTE * size, f"heap peak {peak / 1e6:.1f} MB for a {size / 1e6:.1f} MB file"
    # the output is the same as a plain reading of the file would give
    w = ext.ways[len(ext.ways) // 2]
    want = np.array([_node_lonlat(streets[w.id] + k) for k in range(WAY_NODES)])  # (WAY_NODES, 2)
    assert w.tags == {"highway": "residential", "name": f"Street {w.id}"}
    assert w.lonlat.shape == (WAY_NODES, 2) and np.array_equal(w.lonlat, want)


def test_truncated_extract_names_file_and_line_and_writes_nothing(extract, tmp_path, capsys):
    path, _ = extract
    cut = tmp_path / "cut.osm"
    data = path.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.9)])  # cut inside the ways
    with pytest.raises(ImportFormatError, match=r"not well-formed OSM XML .*line \d+, column \d+") as e:
        read_osm_sd(cut)
    assert str(cut) in str(e.value)
    db = tmp_path / "map.db"
    code, _, err = run_cli(["import", "osm", cut, "--db", db, "--region", "big"], capsys)
    assert code == 1 and str(cut) in err and "line" in err, err
    with MapStore.open(db, read_only=True) as st:
        assert st.regions() == [] and st.con.execute("SELECT count(*) FROM sd_roads").fetchone()[0] == 0
