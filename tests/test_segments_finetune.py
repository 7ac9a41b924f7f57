"""Training worlds cut into lane-segment pieces, the full prior raster beside the N-instance vector
prior, and fine-tuning from a checkpoint (`changedet train --init`)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from shapely.geometry import LineString, Polygon

from changedet.synth import dataset as D
from changedet.synth.segments import SegmentConfig, cut_lengths, segment_world
from changedet.synth.world import World
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, MapElement
from models.bev import rasterize
from models.train import TrainConfig


@pytest.fixture()
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("CHANGEDET_HOME", str(tmp_path))
    return tmp_path


def _world() -> World:
    bend = LineString([(0, 0), (60, 0), (90, 30)])  # 102.4 m
    return World(name="t", elements=[
        MapElement(id="d", cls=DIVIDER, geom=bend, attrs={"dashed": True}),
        MapElement(id="b", cls=BOUNDARY, geom=LineString([(0, 5), (200, 5)])),
        MapElement(id="short", cls=DIVIDER, geom=LineString([(0, -5), (4, -5)])),
        MapElement(id="x", cls=PED_CROSSING, geom=Polygon([(10, -3), (14, -3), (14, 3), (10, 3)])),
    ])


def test_lines_are_cut_into_pieces_that_cover_them():
    cfg = SegmentConfig(divider_piece_m=(5.0, 20.0), boundary_piece_m=(5.0, 40.0))
    w = _world()
    seg = segment_world(w, cfg)
    by_parent: dict[str, list[MapElement]] = {}
    for e in seg.elements:
        by_parent.setdefault(e.id.split("#")[0], []).append(e)
    assert len({e.id for e in seg.elements}) == len(seg.elements)  # ids stay unique
    for e in w.elements:
        pieces = by_parent[e.id]
        if e.id in ("short", "x"):  # shorter than a piece / a polygon: kept whole, same object
            assert pieces == [e]
            continue
        lo, hi = cfg.divider_piece_m if e.cls == DIVIDER else cfg.boundary_piece_m
        assert len(pieces) >= e.geom.length / hi
        assert sum(p.geom.length for p in pieces) == pytest.approx(e.geom.length, abs=1e-6)
        for a, b in zip(pieces[:-1], pieces[1:]):  # consecutive pieces meet end to start
            np.testing.assert_allclose(a.geom.coords[-1], b.geom.coords[0], atol=1e-9)
        assert all(p.geom.length >= lo - 1e-9 for p in pieces)
        assert all(p.geom.length <= 2 * hi for p in pieces)  # the last one may absorb a short rest
        assert all(p.cls == e.cls and p.attrs == e.attrs for p in pieces)
    again = segment_world(w, cfg)  # seeded by the element ids: the same cuts in every process
    assert [e.geom.wkt for e in again.elements] == [e.geom.wkt for e in seg.elements]


def test_cut_lengths_rejects_a_bad_range():
    with pytest.raises(ValueError, match="0 < lo <= hi"):
        cut_lengths(50.0, 10.0, 5.0, np.random.default_rng(0))


def test_segmented_training_frames_hold_more_instances():
    """A frame of a world cut like an HD map holds more (shorter) instances than the world as drawn."""
    cfg = D.DatasetConfig(shard_size=4)
    world = D.load_world("procedural:2")
    plain = D.generate_frames(world, 6, np.random.default_rng(0), cfg)
    cut = D.generate_frames(segment_world(world, SegmentConfig()), 6, np.random.default_rng(0), cfg)
    n_plain = np.mean([len(plain.true_vectors(i)) for i in range(6)])
    n_cut = np.mean([len(cut.true_vectors(i)) for i in range(6)])
    assert n_cut > 1.5 * n_plain


def _many_lines(n: int) -> list[tuple[int, np.ndarray]]:
    """n dividers across the 60 m x 30 m window, the nearest first."""
    return [(DIVIDER, np.array([[x, -14.0], [x, 14.0]])) for x in np.linspace(0.5, 29.0, n)]


def test_prior_raster_shows_every_prior_line_not_only_the_nearest_n():
    cfg = D.DatasetConfig(max_prior=5)
    prior = _many_lines(12)
    frames = D.generate_frames(D.load_world("procedural:0"), 1, np.random.default_rng(0), cfg)
    s = D.make_sample(frames, 0, prior, cfg)
    assert s["prior_valid"].sum() == 5  # the vector prior: the N nearest instances
    np.testing.assert_array_equal(s["prior_raster"], rasterize(prior).astype(np.float32))  # the raster: all 12

    from changedet.frames.network import InferConfig, prior_inputs
    from mapstore.window import EgoVector

    vecs = [EgoVector(element_id=f"e{k}", cls=c, pts=p) for k, (c, p) in enumerate(prior)]
    inp = prior_inputs(vecs, InferConfig(max_prior=5, prior_capacity=8))
    assert inp["prior_valid"].sum() == 8  # the 8 nearest slots, examined 5 at a time
    np.testing.assert_array_equal(inp["prior_raster"], s["prior_raster"])


SMALL = dict(embed_dim=32, ffn_dim=64, stem_channels=8, pace_head_channels=8, num_queries=12,
             num_decoder_layers=1, max_raster_tokens=64)


def test_finetune_starts_from_the_checkpoint_and_records_it(home, data_dir):
    from changedet.frames.model_zoo import load_network
    from changedet.training import RunConfig, run_training, side_paths
    from models.config import tiny

    small = replace(tiny(), **SMALL)
    run, tc = RunConfig(train_frames=8, val_frames=4), TrainConfig(max_steps=1, batch_size=2, warmup_steps=1)
    first = home / "a" / "priormaskmap_tiny.pt"
    run_training("tiny", "priormaskmap", first, run=run, train_cfg=tc, do_validate=False, progress=False,
                 model_cfg=small)
    second = home / "b" / "priormaskmap_tiny.pt"  # same name, other folder: its own run, no resume of the first
    assert side_paths(first)["resume"] != side_paths(second)["resume"]
    meta = run_training("tiny", "priormaskmap", second, run=run, train_cfg=replace(tc, lr=0.0), do_validate=False,
                        progress=False, model_cfg=small, init=first)
    assert meta["steps"] == 1 and meta["total_steps"] == 2 and meta["init"]["checkpoint"] == str(first)
    a, _, _ = load_network(first)
    b, _, _ = load_network(second)
    for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values()):  # lr 0: the weights it started from
        if va.is_floating_point():
            torch.testing.assert_close(va, vb, msg=k)
    with pytest.raises(ValueError, match="not 'hrmapnet'"):
        run_training("tiny", "hrmapnet", home / "c.pt", run=run, train_cfg=tc, do_validate=False, progress=False,
                     init=first)
