"""PACE's kerb context (issue 28): whether a frame's ground marks the road boundaries at all (a kerb step, a
brighter sidewalk), measured from the network's own inputs; the label rule for frames where nothing does; the
randomisation that draws such frames; and the zero-widening that gives a checkpoint the new input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_sensor import _road
from test_sensor_realism import _raster

from changedet.sensor.randomize import SensorRandomization, draw_sensor, kerb_seen
from changedet.sensor.synthetic import SensorConfig, render_frame, road_only
from models.bev import rasterize
from models.config import LEGACY_FIELD_VALUES, tiny
from models.pace import (
    ERRONEOUS,
    IGNORE,
    KERB_CONTEXT_CHANNELS,
    kerb_blind_labels,
    kerb_context,
    tolerant_pace_labels,
)
from models.priormaskmap import build_model
from models.synthetic import synthetic_batch
from models.train import load_widened, model_config_from_dict

FLUSH = dict(curb_height_m=0.0, sidewalk_intensity=SensorConfig().asphalt_intensity)


def _context(**sensor) -> np.ndarray:
    vecs, dashed, _, _ = _road()
    cfg = dataclasses.replace(road_only(), **sensor)
    frame = render_frame(vecs, np.random.default_rng(5), cfg, dashed=dashed)
    raster = torch.from_numpy(rasterize(vecs)[None].astype(np.float32))
    return kerb_context(torch.from_numpy(frame[None]), raster)[0].numpy()


def test_a_kerb_step_reads_on_the_boundaries_and_flush_ground_does_not():
    step_on, step_off, walk = _context()  # the default sensor: a 0.15 m kerb, a concrete sidewalk
    no_step_on, no_step_off, bright_walk = _context(curb_height_m=0.0)
    flat_on, flat_off, flat_walk = _context(**FLUSH)
    assert step_on > step_off + 0.2  # the kerb stands out of the frame's height noise
    assert no_step_on < no_step_off + 0.05 and flat_on < flat_off + 0.05  # without a step it does not
    assert bright_walk > flat_walk + 0.2  # a brighter sidewalk marks the boundary; ground like the road does not


def test_a_frame_whose_ground_marks_no_boundary_does_not_teach_that_a_boundary_is_wrong():
    gt, prior = _raster({2: [10], 0: [30]}), _raster({2: [20], 0: [30]})  # a boundary moved 10 cells, a divider kept
    lab = tolerant_pace_labels(gt, prior, 1, 1)
    blind = kerb_blind_labels(lab, gt, prior, torch.tensor([False]), 2)
    seen = kerb_blind_labels(lab, gt, prior, torch.tensor([True]), 2)
    assert torch.equal(seen, lab)  # the other kerbs show: a boundary without one is the evidence
    assert bool((lab[0, 20, 5:35] == ERRONEOUS).all()) and bool((blind[0, 20, 5:35] == IGNORE).all())
    assert bool((blind[0, 10, 5:35] == IGNORE).all())
    assert torch.equal(blind[0, 30], lab[0, 30])  # the divider keeps its label
    moved_divider = tolerant_pace_labels(_raster({0: [10]}), _raster({0: [20]}), 1, 1)
    assert torch.equal(kerb_blind_labels(moved_divider, _raster({0: [10]}), _raster({0: [20]}),
                                         torch.tensor([False]), 2), moved_divider)  # paint is not the kerb's


def test_the_randomisation_draws_flush_ground_in_the_frames_without_a_kerb():
    rng, rnd = np.random.default_rng(0), SensorRandomization()
    draws = [draw_sensor(rng) for _ in range(400)]
    no_step = np.array([c.curb_height_m == 0 for c in draws])
    seen = np.array([kerb_seen(c) for c in draws])
    assert abs(no_step.mean() - rnd.p_no_kerb) < 0.08
    assert abs((~seen).mean() - rnd.p_no_kerb * rnd.p_flush_ground) < 0.08
    assert not (~seen & ~no_step).any()  # a frame with a kerb step always marks its boundaries
    assert kerb_seen(SensorConfig()) and not kerb_seen(dataclasses.replace(SensorConfig(), **FLUSH))


@pytest.mark.parametrize("paint", [False, True])
def test_widening_with_the_kerb_context_keeps_the_outputs(paint):
    base = dataclasses.replace(tiny(), pace_paint_context=paint, pace_kerb_context=False, embed_dim=32,
                               encoder_blocks=1)
    torch.manual_seed(0)
    narrow = build_model(base).eval()
    wide = build_model(dataclasses.replace(base, pace_paint_context=True, pace_kerb_context=True)).eval()
    assert sorted(load_widened(wide, narrow.state_dict())) == ["pace.head.0.weight", "pace.inp.0.weight"]
    assert wide.pace.context - narrow.pace.context == KERB_CONTEXT_CHANNELS + (0 if paint else 2)
    batch = synthetic_batch(2, seed=3)
    with torch.no_grad():
        assert torch.allclose(narrow(batch)["pace_logits"], wide(batch)["pace_logits"], atol=1e-5)
    old = {k: v for k, v in dataclasses.asdict(base).items() if k not in LEGACY_FIELD_VALUES}
    assert model_config_from_dict(old).pace_kerb_context is False  # older checkpoints keep their inputs
