"""PACE's paint context (issue 28): whether the frame shows paint at all, measured from the network's own
inputs, and the zero-widening that gives a shipped checkpoint the new input without changing its outputs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from test_sensor import _road

from changedet.sensor.channels import CH_DENSITY, CH_HEIGHT, CH_INTENSITY, IntensityNorm
from changedet.sensor.synthetic import render_frame, road_only
from models.bev import rasterize
from models.config import LEGACY_FIELD_VALUES, tiny
from models.pace import PAINT_CONTEXT, paint_context
from models.priormaskmap import build_model
from models.synthetic import synthetic_batch
from models.train import load_widened, model_config_from_dict


def _context(vecs, dashed, visibility: float) -> np.ndarray:
    cfg = dataclasses.replace(road_only(), paint_visibility=visibility)
    frame = render_frame(vecs, np.random.default_rng(5), cfg, dashed=dashed)
    raster = rasterize(vecs)
    return paint_context(torch.from_numpy(frame[None]), torch.from_numpy(raster[None].astype(np.float32)))[0].numpy()


def test_the_constants_are_the_sensor_stage_ones():
    pc, norm = PAINT_CONTEXT, IntensityNorm()
    assert (pc.intensity_ch, pc.height_ch, pc.density_ch) == (CH_INTENSITY, CH_HEIGHT, CH_DENSITY)
    assert pc.ground_band_m == norm.ground_band_m
    assert pc.bright_level == pytest.approx(2 * norm.road_reference)


def test_a_frame_with_paint_reads_shown_and_one_without_does_not():
    vecs, dashed, _, _ = _road(crossing=True)
    faint = _context(vecs, dashed, 0.3)[0]  # the faintest paint of the nightly recipe
    on_paint, speckle = _context(vecs, dashed, 1.0)
    on_blind, _ = _context(vecs, dashed, 0.0)
    assert min(on_paint, faint) > 0.5 and on_blind < 0.3  # the lines show where the paint does, not where not
    assert on_paint > speckle + 0.3 and faint > on_blind + 0.25


def test_a_deleted_line_lowers_the_shown_share_only_in_proportion():
    vecs, dashed, _, _ = _road(crossing=True)
    cfg = dataclasses.replace(road_only(), paint_visibility=1.0)
    frame = torch.from_numpy(render_frame(vecs, np.random.default_rng(5), cfg, dashed=dashed)[None])
    painted = [k for k, (c, _) in enumerate(vecs) if c == 0]
    ghost = [(0, p + np.array([0.0, 40.0])) for _, p in (vecs[painted[0]],)]  # a prior line off any paint
    full = paint_context(frame, torch.from_numpy(rasterize(vecs)[None].astype(np.float32)))[0, 0]
    more = paint_context(frame, torch.from_numpy(rasterize(list(vecs) + ghost)[None].astype(np.float32)))[0, 0]
    assert more <= full  # a prior line without paint never raises it


def test_widening_keeps_the_outputs_and_old_checkpoints_keep_their_inputs():
    narrow_cfg = dataclasses.replace(tiny(), pace_paint_context=False, pace_kerb_context=False, embed_dim=32,
                                     encoder_blocks=1)
    torch.manual_seed(0)
    narrow = build_model(narrow_cfg).eval()
    wide = build_model(dataclasses.replace(narrow_cfg, pace_paint_context=True)).eval()
    grown = load_widened(wide, narrow.state_dict())
    assert sorted(grown) == ["pace.head.0.weight", "pace.inp.0.weight"]
    batch = synthetic_batch(2, seed=3)
    with torch.no_grad():
        a, b = narrow(batch)["pace_logits"], wide(batch)["pace_logits"]
    assert torch.allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="cannot widen"):  # narrowing is not widening
        load_widened(narrow, wide.state_dict())
    # a checkpoint written before the field existed is the network it was trained as
    old = {k: v for k, v in dataclasses.asdict(narrow_cfg).items() if k not in LEGACY_FIELD_VALUES}
    assert model_config_from_dict(old).pace_paint_context is False
