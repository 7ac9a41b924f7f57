"""Frames with more prior instances than the network's N = 35: evaluation samples carry them all
(nearest first), and the network examines every further chunk of N with its own anchored decoder
pass, so a dense real-map frame's prior is not cut to its 35 nearest lines."""

from __future__ import annotations

import numpy as np
import torch

from changedet.synth import dataset as D
from mapstore.elements import DIVIDER
from models.bev import DEFAULT_GRID
from models.config import tiny
from models.priormaskmap import build_model, postprocess
from models.synthetic import synthetic_batch


def _lines(n: int) -> list[tuple[int, np.ndarray]]:
    """n short dividers spread over the window, listed farthest first."""
    xs = np.linspace(28.0, -28.0, n)
    return [(DIVIDER, np.array([[x, -2.0 + 0.05 * k], [x, 2.0 + 0.05 * k]])) for k, x in enumerate(xs)]


def test_evaluation_samples_carry_every_instance_nearest_first():
    cfg = D.DatasetConfig()
    frames = D.generate_frames(D.load_world("procedural:0"), 1, np.random.default_rng(0), cfg)
    prior = _lines(40)
    s = D.make_sample(frames, 0, prior, cfg, capacity=cfg.eval_prior_capacity)
    assert s["prior_pts"].shape[0] == cfg.eval_prior_capacity and s["prior_valid"].sum() == 40
    ego = [DEFAULT_GRID.denormalize(p.astype(np.float64)) for p in s["prior_pts"][:40]]  # (20, 2) metres each
    d = [float(np.min(np.hypot(p[:, 0], p[:, 1]))) for p in ego]
    assert np.all(np.diff(d) >= -1e-2)  # (float32 slots) distance to the ego vehicle grows slot by slot
    train = D.make_sample(frames, 0, prior, cfg)  # training: the network's N nearest, as the paper trains
    assert train["prior_pts"].shape[0] == cfg.max_prior and train["prior_valid"].sum() == cfg.max_prior
    np.testing.assert_array_equal(train["prior_pts"], s["prior_pts"][: cfg.max_prior])
    few = D.make_sample(frames, 0, prior[:5], cfg, capacity=cfg.eval_prior_capacity)
    assert few["prior_valid"].sum() == 5


def _dense_batch(n_valid: int, slots: int = 70) -> dict:
    b = synthetic_batch(2, seed=3)
    rng = np.random.default_rng(0)
    pts = torch.zeros((2, slots, 20, 2))
    t = torch.linspace(0.0, 1.0, 20)
    for k in range(n_valid):
        start = torch.tensor(rng.uniform(0.1, 0.9, 2), dtype=torch.float32)
        pts[:, k] = start + 0.05 * t[:, None] * torch.tensor([1.0, 0.5])
    valid = torch.zeros((2, slots), dtype=torch.bool)
    valid[0, :n_valid] = True
    valid[1, :3] = True  # the second frame is sparse: its later slots are padding
    b.update(prior_pts=pts, prior_cls=torch.zeros((2, slots), dtype=torch.long), prior_valid=valid)
    return b


def test_every_prior_instance_gets_an_anchored_output():
    """An untrained anchored network reproduces its anchors; instances past the 35th get outputs too,
    at their own points, and padding slots give no detection."""
    torch.manual_seed(0)
    cfg = tiny()
    model = build_model(cfg).eval()
    batch = _dense_batch(44)
    with torch.no_grad():
        out = model(batch)
    q, n = cfg.num_queries, cfg.num_prior_instances
    assert out["pred_logits"].shape[:2] == (2, q + 70 - n)
    extra = out["pred_pts"][0, q : q + 44 - n]  # instances 36..44 of the dense frame
    assert torch.allclose(extra, batch["prior_pts"][0, n:44].clamp(1e-5, 1 - 1e-5), atol=1e-4)
    assert torch.equal(out["pred_logits"][0, q : q + 44 - n].argmax(-1), torch.zeros(44 - n, dtype=torch.long))
    dets = postprocess(out)
    assert len(dets[0]) == q + 44 - n  # every real output, none for the 26 padding slots
    assert len(dets[1]) == q  # the sparse frame: only the first chunk's queries
    model.train()  # training sees the first N instances only (the paper's N), outputs Q queries
    assert model(batch)["pred_logits"].shape[1] == q
