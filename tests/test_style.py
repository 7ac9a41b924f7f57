"""Training-world drawing style: companion lines beside kerbs and dividers (changedet.synth.style)."""

from __future__ import annotations

import dataclasses

import pytest
import shapely

from changedet.synth import dataset as D
from changedet.synth.segments import segment_world
from changedet.synth.style import StyleConfig, style_world
from mapstore.elements import BOUNDARY, DIVIDER

MANY = StyleConfig(edge_line_p=1.0, pair_p=1.0)  # every line gets a companion where there is room


@pytest.fixture(scope="module")
def world():
    return segment_world(D.load_world("procedural:0"))


def _companions(w):
    return [e for e in w.elements if "~" in e.id]


def test_styling_adds_lines_and_keeps_the_world(world):
    styled = style_world(world, MANY)
    assert styled.elements[: len(world.elements)] == world.elements  # the world's own lines untouched
    assert styled.lanes == world.lanes
    comps = _companions(styled)
    assert len(comps) > 20
    assert {e.cls for e in comps} == {DIVIDER}
    assert {e.attrs["synth"] for e in comps} == {"style_edge", "style_pair"}


def test_an_edge_line_lies_on_the_road_side_of_its_kerb(world):
    styled = style_world(world, MANY)
    lanes = shapely.union_all([ln.centerline for ln in world.lanes])
    by_id = {e.id: e for e in world.elements}
    edges = [e for e in _companions(styled) if e.attrs["synth"] == "style_edge"]
    assert edges
    for e in edges:
        kerb = by_id[e.id.split("~")[0]]
        assert kerb.cls == BOUNDARY
        mid = e.geom.interpolate(0.5, normalized=True)
        gap = kerb.geom.distance(mid)
        lo, hi = MANY.edge_offset_m
        assert lo - 0.05 <= gap <= hi + 0.05
        assert lanes.distance(mid) < lanes.distance(kerb.geom.interpolate(kerb.geom.project(mid)))


def test_no_companion_touches_another_line(world):
    styled = style_world(world, MANY)
    comps = _companions(styled)
    parent = {e.id: e.id.split("~")[0] for e in comps}
    lines = [e for e in styled.elements if e.cls in (DIVIDER, BOUNDARY)]
    for c in comps:
        for e in lines:
            if e.id in (c.id, parent[c.id]):
                continue
            assert c.geom.distance(e.geom) >= MANY.min_gap_m - 1e-6, (c.id, e.id)


def test_styling_is_seeded_and_off_at_zero(world):
    a, b = style_world(world, StyleConfig()), style_world(world, StyleConfig())
    assert [e.id for e in a.elements] == [e.id for e in b.elements]
    assert all(x.geom.equals_exact(y.geom, 1e-9) for x, y in zip(a.elements, b.elements))
    assert len(_companions(a)) < len(_companions(style_world(world, MANY)))
    assert style_world(world, StyleConfig(edge_line_p=0.0, pair_p=0.0)).elements == world.elements


def test_bad_style_config_is_refused():
    with pytest.raises(ValueError, match="edge_line_p"):
        StyleConfig(edge_line_p=1.5)
    with pytest.raises(ValueError, match="pair_offset_m"):
        StyleConfig(pair_offset_m=(1.0, 0.5))
    with pytest.raises(ValueError, match="cover"):
        StyleConfig(cover=(0.5, 1.5))


def test_styled_frames_are_cached_apart_and_hold_the_companions(tmp_path, monkeypatch):
    monkeypatch.setenv("CHANGEDET_HOME", str(tmp_path))
    cfg = dataclasses.replace(D.DatasetConfig(shard_size=4), train_style=MANY)
    plain = D.cached_frames("procedural:0", 4, 5, cfg, None, False, segments=cfg.train_segments)
    styled = D.cached_frames("procedural:0", 4, 5, cfg, None, False, segments=cfg.train_segments, style=MANY)
    assert len(list((tmp_path / "cache").iterdir())) == 2  # two cache folders: the style is in the key
    n_plain = sum(len(plain.full_vectors(i)) for i in range(4))
    n_styled = sum(len(styled.full_vectors(i)) for i in range(4))
    assert n_styled > n_plain
