"""Unit tests of the PriorMaskMap network: shapes of every module, each equation on hand-made
inputs (PACE labels and mixing, C_mask, SCP bands, beta), the matcher's permutation equivalence,
and a forward + backward pass of every variant and ablation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from models.bev import DEFAULT_GRID
from models.cgpf import CRM, SCP, confidence_bands, diffuse_bands, reliability_ratio
from models.config import ModelConfig, config_by_name, paper, tiny
from models.decoder import DeformableCrossAttention, MapDecoder
from models.dpqg import DPQG, cells_of_points, cmask_cells, sample_cells
from models.encoder import BEVEncoder
from models.losses import build_matcher, compute_losses
from models.matcher import gt_permutations, match_cost_matrix, points_cost
from models.pace import EMPTY, ERRONEOUS, PACE, RELIABLE, mix_prior_raster, pace_labels
from models.priormaskmap import build_model, postprocess
from models.synthetic import synthetic_batch

torch.set_num_threads(1)
B = 2


@pytest.fixture(scope="module")
def batch():
    return synthetic_batch(B, seed=3)


def _probs(rel, err, emp):
    """Lists of equal shape (H, W) -> (1, 3, H, W) tensor."""
    return torch.tensor(np.stack([rel, err, emp])[None], dtype=torch.float32)


# --------------------------------------------------------------------------- config
def test_config_validation_and_constructors():
    assert tiny().embed_dim == 64 and paper().embed_dim == 256 and paper().num_decoder_layers == 6
    assert config_by_name("tiny", "noprior").variant == "noprior"
    with pytest.raises(ValueError, match="variant"):
        ModelConfig(variant="bogus")
    with pytest.raises(ValueError, match="odd"):
        ModelConfig(scp_kernels=(2, 5, 7))
    with pytest.raises(ValueError, match="unknown model config"):
        config_by_name("huge")


# --------------------------------------------------------------------------- PACE
def test_pace_labels_eq2_union_of_classes():
    gt = torch.zeros(1, 3, 2, 3)
    prior = torch.zeros(1, 3, 2, 3)
    gt[0, 0, 0, 0] = 1; prior[0, 0, 0, 0] = 1  # both (same class): reliable
    gt[0, 0, 0, 1] = 1; prior[0, 2, 0, 1] = 1  # both occupied, other class: reliable (union)
    gt[0, 1, 0, 2] = 1  # GT only: erroneous (prior misses it)
    prior[0, 2, 1, 0] = 1  # prior only: erroneous
    lab = pace_labels(gt, prior)
    expect = torch.tensor([[[RELIABLE, RELIABLE, ERRONEOUS], [ERRONEOUS, EMPTY, EMPTY]]])
    assert torch.equal(lab, expect)
    with pytest.raises(ValueError):
        pace_labels(gt, prior[:, :, :1])


def test_mix_prior_raster_eq3_patchwise():
    prior = torch.zeros(3, 3, 200, 100)
    gt = torch.ones(3, 3, 200, 100)
    assert torch.equal(mix_prior_raster(prior, gt, patch=20, alpha=1.0), gt)
    assert torch.equal(mix_prior_raster(prior, gt, patch=20, alpha=0.0), prior)
    g1, g2 = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5)
    mixed = mix_prior_raster(prior, gt, patch=20, alpha=0.5, generator=g1)
    assert torch.equal(mixed, mix_prior_raster(prior, gt, patch=20, alpha=0.5, generator=g2))
    blocks = mixed[:, :, :, :].reshape(3, 3, 10, 20, 5, 20)  # (B, C, 10 patch rows, 20, 5 patch cols, 20)
    per_block = blocks.amax(dim=(3, 5))
    assert torch.equal(per_block, blocks.amin(dim=(3, 5))), "a patch is all GT or all prior"
    assert torch.equal(per_block[:, 0], per_block[:, 2]), "one draw for all classes"
    frac = per_block[:, 0].mean().item()
    assert 0.3 < frac < 0.7  # 150 Bernoulli(0.5) draws
    # a ragged last patch (200 = 3 * 64 + 8) still covers the grid
    assert mix_prior_raster(prior, gt, patch=64, alpha=0.5).shape == prior.shape


def test_pace_shapes(batch):
    cfg = tiny()
    enc, pace = BEVEncoder(cfg), PACE(cfg)
    f, stem = enc(batch["sensor"])
    assert f.shape == (B, 64, 50, 25) and stem.shape == (B, cfg.stem_channels, 200, 100)
    assert pace(f, stem, batch["prior_raster"], batch["sensor"]).shape == (B, 3, 200, 100)
    with pytest.raises(ValueError, match="needs the sensor frame"):  # the paint context reads the frame
        pace(f, stem, batch["prior_raster"])
    assert PACE(replace(cfg, pace_paint_context=False, pace_kerb_context=False))(f, stem, batch["prior_raster"]).shape == (B, 3, 200, 100)
    for stride in (1, 2):  # other feature resolutions build too
        c2 = replace(cfg, bev_stride=stride, embed_dim=32, encoder_blocks=1)
        f2, s2 = BEVEncoder(c2)(batch["sensor"][:1])
        assert f2.shape == (1, 32, 200 // stride, 100 // stride)
        assert PACE(c2)(f2, s2, batch["prior_raster"][:1], batch["sensor"][:1]).shape == (1, 3, 200, 100)


# --------------------------------------------------------------------------- DPQG
def test_cmask_rule_eq5_6():
    # cells: (a) confident reliable, (b) erroneous wins, (c) mostly empty, (d) occupied but rel == err
    probs = _probs([[0.7, 0.2, 0.3, 0.3]], [[0.2, 0.6, 0.1, 0.3]], [[0.1, 0.2, 0.6, 0.4]])
    assert cmask_cells(probs, tau=0.5).tolist() == [[[True, False, False, False]]]
    assert cmask_cells(probs, tau=0.3).tolist() == [[[True, False, True, False]]]


def test_points_map_to_their_grid_cells():
    xy = np.array([[29.9, 14.9], [-29.9, -14.9], [0.1, 0.1], [12.34, -5.67]])
    u = torch.tensor(DEFAULT_GRID.normalize(xy), dtype=torch.float32)
    row, col = cells_of_points(u, 200, 100)
    cr = np.floor(DEFAULT_GRID.ego_to_pixel(xy)).astype(int)
    assert row.tolist() == cr[:, 1].tolist() and col.tolist() == cr[:, 0].tolist()
    mask = torch.zeros(1, 200, 100, dtype=torch.bool)
    mask[0, cr[3, 1], cr[3, 0]] = True
    assert sample_cells(mask, u[None, None]).tolist() == [[[False, False, False, True]]]


def test_dpqg_tokens_and_masking(batch):
    cfg = tiny()
    dpqg = DPQG(cfg, use_vectors=True)
    n, m = cfg.num_prior_instances, cfg.num_points
    keep = torch.ones(B, n, m, dtype=torch.bool)
    keep[:, 0, :5] = False
    tok, pad = dpqg.vector_tokens(batch["prior_pts"], batch["prior_cls"], batch["prior_valid"], keep)
    assert tok.shape == (B, n * m, 64) and pad.shape == (B, n * m)
    valid = batch["prior_valid"][:, :, None].expand(B, n, m).reshape(B, -1)
    assert torch.equal(pad, ~(keep.reshape(B, -1) & valid))
    assert torch.all(tok[pad] == 0), "Eq. 7: masked points are zeroed"
    # raster tokens: one per occupied (class, cell) that the cell mask keeps, capped
    raster = torch.zeros(B, 3, 200, 100)
    raster[0, 0, 10, 10] = 1
    raster[0, 2, 10, 10] = 1
    raster[0, 1, 50, 50] = 1
    raster[1, 0, :, 5] = 1  # 200 cells
    cells = torch.ones(B, 200, 100, dtype=torch.bool)
    cells[0, 50, 50] = False
    rt, rpad = dpqg.raster_tokens(raster, cells)
    assert rt.shape == (B, cfg.max_raster_tokens, 64)
    assert (~rpad).sum(1).tolist() == [2, 200]
    small = replace(cfg, max_raster_tokens=16)
    _, rpad2 = DPQG(small, use_vectors=False).raster_tokens(raster, cells)
    assert (~rpad2).sum(1).tolist() == [2, 16]
    q = torch.randn(B, cfg.num_queries, 64)
    all_masked = (tok, torch.ones_like(pad))  # every prior token masked: the null token keeps it finite
    out = dpqg(q, [(rt, rpad), all_masked])
    assert out.shape == q.shape and torch.isfinite(out).all()


# --------------------------------------------------------------------------- CGPF
def test_scp_ratio_bands_and_diffusion_eq10_11():
    probs = _probs([[0.8, 0.5, 0.1, 0.3]], [[0.1, 0.4, 0.8, 0.1]], [[0.1, 0.1, 0.1, 0.6]])
    r = reliability_ratio(probs, tau_empty=0.5, eps=1e-6)
    expect = torch.tensor([0.8 / 0.9, 0.5 / 0.9, 0.1 / 0.9, 0.0])  # last cell: m_empty >= tau -> 0
    assert torch.allclose(r[0, 0, 0], expect, atol=1e-5)
    bands = confidence_bands(r, 3)
    assert bands[0, :, 0].tolist() == [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]
    # one cell per band on an empty grid: D_m = w_t / k_t^2 inside each k_t x k_t window
    r = torch.zeros(1, 1, 40, 40)
    r[0, 0, 5, 5], r[0, 0, 20, 20], r[0, 0, 33, 33] = 0.95, 0.5, 0.2
    d = diffuse_bands(confidence_bands(r, 3), (3, 7, 11), (1.0, 0.6, 0.3))
    assert d.shape == (1, 1, 40, 40)
    assert d[0, 0, 4, 6].item() == pytest.approx(1.0 / 9) and d[0, 0, 3, 5].item() == 0.0
    assert d[0, 0, 23, 17].item() == pytest.approx(0.6 / 49) and d[0, 0, 24, 20].item() == 0.0
    assert d[0, 0, 38, 28].item() == pytest.approx(0.3 / 121)
    assert d.sum().item() == pytest.approx(1.0 + 0.6 + 0.3, rel=1e-5)  # mass kept away from borders


def test_scp_enhancement_eq12():
    cfg = tiny()
    scp = SCP(cfg)
    f = torch.randn(1, 64, 50, 25)
    empty = torch.zeros(1, 3, 200, 100)
    empty[:, EMPTY] = 1.0
    small = torch.rand(1, 3, 50, 25)
    assert torch.equal(scp(f, empty, small), f), "no reliable cell: F_enh = F_BEV"
    probs = empty.clone()
    probs[:, :, 100, 50] = torch.tensor([1.0, 0.0, 0.0])
    d = scp.density(probs)
    out = scp(f, probs, small)
    changed = (out - f).abs().amax(1)[0] > 0
    assert changed[25, 12] and changed.sum() <= 4 and d[0, 0, 100, 50] == pytest.approx(1.0 / 9)


def test_crm_beta_is_mrel_times_gate_eq13_14():
    cfg = tiny()
    crm = CRM(cfg)
    with torch.no_grad():  # phi -> constant logit 0.7: G = sigmoid(0.7) everywhere
        crm.phi[-1].weight.zero_()
        crm.phi[-1].bias.fill_(0.7)
    probs = torch.rand(2, 3, 200, 100).softmax(1)
    raster = (torch.rand(2, 3, 200, 100) > 0.9).float()
    beta, ctx = crm(torch.randn(2, 64, 50, 25), probs, raster, torch.nn.functional.max_pool2d(raster, 4))
    assert beta.shape == (2, 1, 200, 100) and ctx.shape == (2, 64, 50, 25)
    assert torch.allclose(beta, probs[:, RELIABLE : RELIABLE + 1] * torch.sigmoid(torch.tensor(0.7)), atol=1e-6)


# --------------------------------------------------------------------------- decoder
def test_deformable_attention_samples_at_reference_cell():
    att = DeformableCrossAttention(dim=4, heads=1, points=2, dropout=0.0)
    with torch.no_grad():
        att.offsets.bias.zero_()  # sample exactly at the reference
        att.value.weight.copy_(torch.eye(4)[:, :, None, None])
        att.value.bias.zero_()
        att.out.weight.copy_(torch.eye(4))
        att.out.bias.zero_()
    value = torch.randn(1, 4, 50, 25)
    r, c = 17, 9
    u = torch.tensor([[[1 - (r + 0.5) / 50, 1 - (c + 0.5) / 25]]])  # centre of cell (17, 9)
    out = att(torch.randn(1, 1, 4), u, value)
    assert torch.allclose(out[0, 0], value[0, :, r, c], atol=1e-5)


def test_decoder_shapes_and_refinement():
    cfg = tiny()
    dec = MapDecoder(cfg)
    outs = dec(torch.randn(B, 50, 64), torch.randn(B, 64, 50, 25), None)
    assert len(outs) == cfg.num_decoder_layers
    for logits, pts in outs:
        assert logits.shape == (B, 50, 3) and pts.shape == (B, 50, 20, 2)
        assert torch.all((pts > 0) & (pts < 1))


# --------------------------------------------------------------------------- matcher
def _line(k, p=20):
    t = torch.linspace(0, 1, p)
    return torch.stack([0.2 + 0.6 * t, 0.1 + 0.1 * k + 0.05 * t**2], -1)


def _ring(p=20, closed=True):
    n = p - 1 if closed else p
    a = torch.linspace(0, 2 * np.pi, n + 1)[:-1]
    r = torch.stack([0.5 + 0.1 * a.cos(), 0.6 + 0.2 * a.sin()], -1)
    return torch.cat([r, r[:1]]) if closed else r


def test_gt_permutations_counts():
    pts = torch.stack([_line(0), _ring(closed=True), _ring(closed=False)])
    perms = gt_permutations(pts, torch.tensor([0, 1, 1]), closed_classes=(1,))
    assert perms.shape == (3, 40, 20, 2)
    assert len({tuple(x.flatten().tolist()) for x in perms[0]}) == 2
    uniq = {tuple(np.round(x.flatten().numpy(), 6)) for x in perms[1]}
    assert len(uniq) == 2 * 19 and all(torch.allclose(x[0], x[-1]) for x in perms[1])
    assert len({tuple(np.round(x.flatten().numpy(), 6)) for x in perms[2]}) == 40


def test_matcher_permutation_equivalence():
    cfg = tiny()
    matcher = build_matcher(cfg)
    gt_pts = torch.stack([_line(0), _line(3), _ring(closed=True), _ring(closed=False) * 0.5 + 0.1])
    labels = torch.tensor([0, 2, 1, 1])
    q = 6
    pred = torch.rand(q, 20, 2)
    order = [4, 1, 0, 5]  # query i predicts GT j exactly
    for j, i in enumerate(order):
        pred[i] = gt_pts[j]
    logits = torch.full((q, 3), -6.0)
    logits[order, labels] = 6.0
    shifted = gt_pts.clone()
    shifted[0] = gt_pts[0].flip(0)  # open: reversed
    shifted[1] = gt_pts[1].flip(0)
    ring = gt_pts[2][:-1]
    shifted[2] = torch.cat([torch.roll(ring, 7, 0), torch.roll(ring, 7, 0)[:1]]).flip(0)  # closed: shift + reverse
    shifted[3] = torch.roll(gt_pts[3], -11, 0)  # implicitly closed ring: any start point
    for target_pts in (gt_pts, shifted):
        target = {"labels": labels, "pts": target_pts}
        c_pts, _ = points_cost(pred, gt_permutations(target_pts, labels, cfg.closed_classes))
        assert torch.allclose(c_pts[order, torch.arange(4)], torch.zeros(4), atol=1e-5)
        (qi, gi, best), = matcher(logits[None], pred[None], [target], matcher.permutations([target]))
        assert dict(zip(gi.tolist(), qi.tolist())) == {j: i for j, i in enumerate(order)}
        assert torch.allclose(best, pred[qi], atol=1e-6), "GT returned in the order of the prediction"
    c0 = match_cost_matrix(matcher, logits, pred, {"labels": labels, "pts": gt_pts})
    c1 = match_cost_matrix(matcher, logits, pred, {"labels": labels, "pts": shifted})
    assert np.allclose(c0, c1, atol=1e-4)
    # an open polyline does not get cyclic shifts
    rolled = torch.roll(gt_pts[0], 5, 0)[None]
    c_open, _ = points_cost(pred[order[0]][None], gt_permutations(rolled, torch.tensor([0]), cfg.closed_classes))
    assert c_open.item() > 0.1


# --------------------------------------------------------------------------- full model
VARIANTS = [
    ("priormaskmap", {}),
    ("priormaskmap", {"use_vector_prior": False}),
    ("priormaskmap", {"use_scp": False}),
    ("priormaskmap", {"use_crm": False}),
    ("noprior", {}),
    ("hrmapnet", {}),
]


@pytest.mark.parametrize("variant,flags", VARIANTS, ids=[v + "".join(f"-{k}" for k in f) for v, f in VARIANTS])
def test_every_variant_forward_backward(batch, variant, flags):
    torch.manual_seed(0)
    cfg = replace(tiny(variant), **flags)
    model = build_model(cfg).train()
    out = model(batch)
    assert out["pred_logits"].shape == (B, 50, 3) and out["pred_pts"].shape == (B, 50, 20, 2)
    assert out["seg_logits"].shape == (B, 3, 200, 100)
    assert len(out["aux"]) == cfg.num_decoder_layers - 1
    has_pace = variant == "priormaskmap"
    assert (out["pace_logits"] is not None) == has_pace and (out["beta"] is not None) == has_pace
    if has_pace:
        assert out["pace_logits"].shape == (B, 3, 200, 100) and out["beta"].shape == (B, 1, 200, 100)
        assert torch.all((out["beta"] >= 0) & (out["beta"] <= 1))
    losses = compute_losses(out, batch, cfg)
    assert ("pace" in losses) == has_pace and {"cls", "pts", "dir", "seg", "d0.cls", "total"} <= set(losses)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    no_grad = [n for n, p in model.named_parameters() if p.grad is None]
    assert not no_grad, f"parameters without gradient: {no_grad[:5]}"


def test_anchored_queries_start_as_the_prior(batch):
    """Prior-anchored queries: an untrained network already outputs the valid prior instances with
    their class at score 0.5 (the copy-the-prior starting point training improves on)."""
    torch.manual_seed(0)
    model = build_model(tiny()).eval()
    with torch.no_grad():
        out = model(batch)
    valid = batch["prior_valid"].bool()  # (B, N)
    n = valid.shape[1]
    assert valid.any()
    pts = out["pred_pts"][:, :n][valid]  # (V, 20, 2)
    assert torch.allclose(pts, batch["prior_pts"][valid].clamp(1e-5, 1 - 1e-5), atol=1e-4)
    scores = out["pred_logits"][:, :n][valid].sigmoid()  # (V, 3)
    cls = batch["prior_cls"].long()[valid]
    assert torch.allclose(scores.gather(1, cls[:, None]).squeeze(1), torch.full_like(cls, 0.5, dtype=torch.float32), atol=0.2)
    assert torch.equal(scores.argmax(1), cls)
    # without anchors (or without the vector prior) nothing starts at the prior
    for flags in ({"anchor_queries": False}, {"use_vector_prior": False}):
        plain = build_model(replace(tiny(), **flags)).eval()
        with torch.no_grad():
            assert plain(batch)["pred_logits"].sigmoid().max() < 0.1


def test_checkpoints_older_than_anchors_load_without_them(tmp_path):
    from changedet.frames.model_zoo import load_network
    from models.train import config_to_dict, save_weights

    model = build_model(replace(tiny(), anchor_queries=False))
    path = tmp_path / "old.pt"
    save_weights(model, path, {"family": "priormaskmap"})
    ck = torch.load(path, weights_only=False)
    del ck["model_config"]["anchor_queries"]  # as written before the field existed
    assert "anchor_queries" not in ck["model_config"] and config_to_dict(model.cfg)["anchor_queries"] is False
    torch.save(ck, path)
    loaded, _, _ = load_network(path)
    assert loaded.anchored is False


def test_noprior_needs_only_the_sensor(batch):
    model = build_model(tiny("noprior")).eval()
    with torch.no_grad():
        out = model({"sensor": batch["sensor"]})
    assert out["pred_pts"].shape == (B, 50, 20, 2)


def test_training_mixes_the_raster_and_eval_does_not(batch):
    torch.manual_seed(1)
    model = build_model(tiny())
    model.train()
    used = model(batch)["prior_raster_used"]
    assert not torch.equal(used, batch["prior_raster"])
    model.eval()
    with torch.no_grad():
        assert torch.equal(model(batch)["prior_raster_used"], batch["prior_raster"])


def test_one_to_many_queries(batch):
    cfg = replace(tiny(), one_to_many=True, num_queries_one2many=30, k_one2many=3)
    model = build_model(cfg).train()
    out = model(batch)
    assert out["pred_logits"].shape == (B, 50, 3) and out["one2many"]["pred_pts"].shape == (B, 30, 20, 2)
    losses = compute_losses(out, batch, cfg)
    assert {"o2m.cls", "o2m.pts", "o2m.dir"} <= set(losses)
    losses["total"].backward()
    model.eval()
    with torch.no_grad():
        assert model(batch)["one2many"] is None


def test_postprocess_returns_ego_metres(batch):
    model = build_model(tiny()).eval()
    with torch.no_grad():
        out = model(batch)
    dets = postprocess(out, score_threshold=0.0)
    assert len(dets) == B and len(dets[0]) == 50
    scores = [s for _, _, s in dets[0]]
    assert scores == sorted(scores, reverse=True)
    cls, pts, _ = dets[0][0]
    assert cls in (0, 1, 2) and pts.shape == (20, 2)
    assert np.all(np.abs(pts[:, 0]) <= 30) and np.all(np.abs(pts[:, 1]) <= 15)
    i = int(out["pred_logits"][0].sigmoid().flatten().argmax()) // 3
    assert np.allclose(pts, DEFAULT_GRID.denormalize(out["pred_pts"][0, i].double().numpy()))
    assert postprocess(out, score_threshold=1.01) == [[], []]


def test_bad_input_shapes_raise(batch):
    model = build_model(tiny()).eval()
    with pytest.raises(ValueError, match="sensor"):
        model({**batch, "sensor": batch["sensor"][:, :2]})
    with pytest.raises(ValueError, match="prior_raster"):
        model({**batch, "prior_raster": batch["prior_raster"][:, :, :100]})
    with pytest.raises(ValueError, match="no 'gt'"):
        compute_losses({}, {}, tiny())


@pytest.mark.slow
def test_paper_config_builds_and_runs_one_forward(batch):
    cfg = paper()
    model = build_model(cfg).eval()
    n_params = sum(p.numel() for p in model.parameters())
    with torch.no_grad():
        out = model({k: v[:1] for k, v in batch.items() if k != "gt"})
    assert out["pred_pts"].shape == (1, 50, 20, 2) and len(out["aux"]) == 5
    assert n_params > 5e6
