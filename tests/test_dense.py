"""The dense perception path (models.dense, models.dense_losses, models.vectorize) and its model-zoo wiring.

Vectorizer: hand-made probability rasters (a straight line, a curve, two parallel lines 3 m apart, two
lines crossing, a rotated crossing rectangle) are decoded back to their vectors within CHAMFER_M (mean
of the two directed mean point distances, resampled to 100 points as the evaluator does). Network: output
shapes, the labels, the losses falling on an overfit of 2 synthetic frames within 50 steps, the decoded
vectors read by postprocess, and a save / load round trip through the model zoo.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from changedet.frames.model_zoo import build_network, load_network, loss_function, name_of, parse_model
from models.bev import DEFAULT_GRID, rasterize
from models.dense import DenseNet, pack_vectors
from models.dense_config import DenseConfig, tiny
from models.dense_losses import class_labels, dense_losses, direction_labels
from models.evaluator import chamfer_pairs, resample_lines
from models.priormaskmap import postprocess
from models.synthetic import synthetic_batch
from models.train import save_weights
from models.vectorize import VectorizeConfig, vectorize

CHAMFER_M = 0.3  # a recovered vector is within one cell (0.3 m) of the drawn one
LINE_P = 0.9  # probability painted on a drawn element's cells
SMALL = DenseConfig(embed_dim=16, stem_channels=8, encoder_blocks=1, head_channels=8, head_layers=1)
OVERFIT_STEPS = 50
OVERFIT_LR = 5e-3
WHOLE = VectorizeConfig(line_hypotheses=((0.0, 1.0),))  # each line once, whole (no piece hypotheses)


def _chamfer(a: np.ndarray, b: np.ndarray) -> float:
    ra, rb = resample_lines([a], 100), resample_lines([b], 100)
    return float(chamfer_pairs(ra, rb)[0])


def _dense_inputs(vectors: list[tuple[int, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """True vectors (ego metres) -> probs (3, H, W) (lines 3 cells wide, crossings filled) and the direction
    field (2, H, W) of the labels."""
    probs = LINE_P * rasterize(vectors, DEFAULT_GRID, thickness=3, fill_crossings=True).astype(np.float32)
    gt = {"labels": torch.tensor([c for c, _ in vectors]),
          "pts": torch.tensor(np.stack([DEFAULT_GRID.normalize(p) for _, p in vectors]))}
    direction, _ = direction_labels([gt], tiny())
    return probs, direction[0].numpy()


def _assert_recovered(vectors, dets):
    assert len(dets) == len(vectors), [(c, s) for c, _, s in dets]
    for c, p in vectors:
        d = min(_chamfer(p, q) for k, q, _ in dets if k == c)
        assert d < CHAMFER_M, (c, d)
    for _, q, s in dets:
        assert q.shape == (20, 2)
        assert s == pytest.approx(LINE_P, abs=1e-6)


def _line(x0, y0, x1, y1, n=20):
    return np.stack([np.linspace(x0, x1, n), np.linspace(y0, y1, n)], axis=-1)


def test_vectorizer_recovers_a_straight_line():
    vecs = [(0, _line(-20.0, 2.0, 20.0, 4.0))]
    _assert_recovered(vecs, vectorize(*_dense_inputs(vecs), WHOLE))


def test_vectorizer_recovers_a_curve():
    t = np.linspace(-0.6, 0.6, 20)
    arc = np.stack([40.0 * np.sin(t), 40.0 * (1 - np.cos(t)) - 6.0], axis=-1)  # radius 40 m
    vecs = [(2, arc)]
    _assert_recovered(vecs, vectorize(*_dense_inputs(vecs), WHOLE))


def test_vectorizer_keeps_two_parallel_lines_three_metres_apart():
    vecs = [(0, _line(-25.0, -1.5, 25.0, -1.5)), (0, _line(-25.0, 1.5, 25.0, 1.5))]
    _assert_recovered(vecs, vectorize(*_dense_inputs(vecs), WHOLE))


def test_vectorizer_follows_two_lines_through_their_junction():
    vecs = [(0, _line(-25.0, 0.0, 25.0, 0.0)), (0, _line(-12.0, -12.0, 12.0, 12.0))]
    _assert_recovered(vecs, vectorize(*_dense_inputs(vecs), WHOLE))


def test_vectorizer_recovers_a_crossing_rectangle():
    a = np.deg2rad(10.0)
    u, v = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
    corners = np.array([5.0, 1.0]) + np.array([[-2, -6], [2, -6], [2, 6], [-2, 6], [-2, -6]]) @ np.stack([u, v])
    vecs = [(1, corners)]
    dets = vectorize(*_dense_inputs(vecs), WHOLE)
    _assert_recovered(vecs, dets)
    assert np.allclose(dets[0][1][0], dets[0][1][-1])  # closed ring, as the ground truth


def test_vectorizer_splits_the_crossing_ring_of_a_junction():
    """Four crossings around a junction that share their corner squares (as AV2 draws them) -> four rectangles."""
    def rect(x0, x1, y0, y1):
        return np.array([[x0, y0], [x1, y0], [x1, y1], [x0, y1], [x0, y0]])

    vecs = [(1, rect(8.0, 11.0, -9.0, 9.0)), (1, rect(-11.0, -8.0, -9.0, 9.0)),
            (1, rect(-11.0, 11.0, 6.0, 9.0)), (1, rect(-11.0, 11.0, -9.0, -6.0))]
    dets = vectorize(*_dense_inputs(vecs), WHOLE)
    assert len(dets) == 4
    for _, p in vecs:
        assert min(_chamfer(p, q) for _, q, _ in dets) < 2 * CHAMFER_M


def test_long_lines_also_come_in_pieces_at_lower_scores():
    vecs = [(0, _line(-28.0, 2.0, 28.0, 2.0))]
    dets = vectorize(*_dense_inputs(vecs))  # default hypotheses: whole, ~12 m pieces, ~6 m pieces
    scores = sorted({round(s, 6) for _, _, s in dets}, reverse=True)
    assert scores == pytest.approx([LINE_P, LINE_P * 0.5, LINE_P * 0.25])
    assert [round(s, 6) for _, _, s in dets] == sorted([round(s, 6) for _, _, s in dets], reverse=True)
    whole = [q for _, q, s in dets if s == pytest.approx(LINE_P)]
    assert len(whole) == 1 and _chamfer(whole[0], vecs[0][1]) < CHAMFER_M
    pieces = [q for _, q, s in dets if s == pytest.approx(LINE_P * 0.5)]
    assert len(pieces) == 5  # 56 m in pieces of about 12 m
    assert all(np.linalg.norm(np.diff(q, axis=0), axis=1).sum() == pytest.approx(55.7 / 5, abs=0.6) for q in pieces)


def test_vectorizer_drops_specks_and_empty_rasters():
    probs = np.zeros((3, 200, 100), np.float32)
    assert vectorize(probs, np.zeros((2, 200, 100), np.float32)) == []
    probs[0, 50:52, 50:52] = 0.9
    probs[1, 100:104, 20:24] = 0.9
    assert vectorize(probs, np.zeros((2, 200, 100), np.float32), VectorizeConfig()) == []


def test_labels_have_the_grid_shape_and_fill_crossings():
    batch = synthetic_batch(2, seed=3)
    labels = class_labels(batch["gt_raster"], batch["gt"], tiny())
    assert labels.shape == (2, 3, 200, 100)
    assert ((labels == 0) | (labels == 1)).all()
    assert labels[:, 0].sum() > 2 * batch["gt_raster"][:, 0].sum()  # the lines are dilated
    assert labels[:, 1].sum() >= batch["gt_raster"][:, 1].sum()  # crossings filled
    target, mask = direction_labels(batch["gt"], tiny())
    assert target.shape == (2, 2, 200, 100) and mask.shape == (2, 200, 100)
    norm = target.norm(dim=1)[mask]
    assert torch.allclose(norm, torch.ones_like(norm), atol=1e-5)  # (cos 2t, sin 2t) is a unit vector


def test_shapes_and_decoded_vectors():
    torch.manual_seed(0)
    net = DenseNet(SMALL)
    batch = synthetic_batch(2, seed=0)
    out = net.train()(batch)
    assert out["seg_logits"].shape == (2, 3, 200, 100) and out["dir"].shape == (2, 2, 200, 100)
    assert "pred_logits" not in out  # training: dense outputs only
    with torch.no_grad():
        out = net.eval()(batch)
    assert out["pred_logits"].shape[0] == 2 and out["pred_logits"].shape[2] == 3
    assert out["pred_pts"].shape[1:] == (out["pred_logits"].shape[1], 20, 2)
    assert out["pace_logits"] is None


def test_packed_vectors_read_back_through_postprocess():
    dets = [[(0, _line(-10.0, 1.0, 10.0, 1.0), 0.8), (1, _line(0.0, 0.0, 4.0, 3.0), 0.6)], []]
    got = postprocess(pack_vectors(dets, 3, 20))
    assert [len(g) for g in got] == [2, 0]
    for (c, p, s), (c2, p2, s2) in zip(dets[0], got[0]):
        assert c == c2 and s == pytest.approx(s2, abs=1e-5)
        assert np.abs(p - p2).max() < 1e-4


def test_dense_losses_fall_on_an_overfit_of_two_frames():
    torch.manual_seed(0)
    torch.set_num_threads(1)
    batch = synthetic_batch(2, seed=1)
    net = DenseNet(SMALL).train()
    opt = torch.optim.AdamW(net.parameters(), lr=OVERFIT_LR, weight_decay=0.0)
    first = None
    for _ in range(OVERFIT_STEPS):
        losses = dense_losses(net(batch), batch, SMALL)
        first = first or {k: float(v.detach()) for k, v in losses.items()}
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
    last = {k: float(v.detach()) for k, v in dense_losses(net(batch), batch, SMALL).items()}
    assert last["total"] < 0.5 * first["total"], (first, last)
    for k in ("focal", "dice", "dir"):
        assert last[k] < first[k], (k, first[k], last[k])


def test_model_zoo_builds_trains_saves_and_loads_the_dense_net(tmp_path):
    spec = parse_model("dense", "tiny")
    assert spec.name == "dense" and spec.family == "dense" and isinstance(spec.cfg, DenseConfig)
    assert name_of(SMALL) == "dense"
    torch.manual_seed(0)
    net = build_network(dataclasses.replace(spec, cfg=SMALL))
    batch = synthetic_batch(1, seed=2)
    losses = loss_function(net)(net.train()(batch), batch)
    assert set(losses) == {"focal", "dice", "dir", "total"}
    path = tmp_path / "dense.pt"
    save_weights(net, path, {"model": "dense", "family": "dense"})
    back, spec2, _ = load_network(path, expect="dense")
    assert spec2.cfg == SMALL and isinstance(back, DenseNet)
    with torch.no_grad():
        a, b = net.eval()(batch), back(batch)
    assert torch.equal(a["seg_logits"], b["seg_logits"]) and torch.equal(a["pred_pts"], b["pred_pts"])
    with pytest.raises(ValueError, match="holds a 'dense' model"):
        load_network(path, expect="noprior")
