"""PGMapNet (models/pgmapnet*.py, sd_fusion, map_memory): config and ranges, the SD jitter, shapes of
every module, the prior instance pooling and the SSM decoder's sampling on hand-made inputs, the
ego-motion warp, the matcher and losses, every ablation forward + backward, and a tiny model
overfitting two synthetic samples."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from models.bev import BEVGrid
from models.map_memory import MapMemoryFusion
from models.matcher import gt_permutations
from models.pgmapnet import (
    ConvGRU,
    PriorInstanceEmbedding,
    SSMDecoderLayer,
    SSMMapDecoder,
    build_pgmapnet,
    ego_motion_theta,
    warp_bev,
)
from models.pgmapnet_config import PGMapNetConfig, paper, pgmapnet_config_by_name, tiny
from models.pgmapnet_losses import (
    PGMapNetMatcher,
    compute_pgmapnet_losses,
    dice_loss,
    instance_masks,
    smooth_l1_points_cost,
)
from models.priormaskmap import postprocess
from models.sd_fusion import SDFusion, jitter_sd_raster
from models.synthetic import synthetic_batch

torch.set_num_threads(1)
B = 2
# a smaller-than-tiny config so that every test stays fast on a shared 2-core CPU
SMALL = replace(tiny(), embed_dim=32, stem_channels=8, num_queries=12, ffn_dim=64, ssm_headdim=16)


def pg_batch(batch_size: int, seed: int) -> dict:
    """Synthetic PriorMaskMap batch plus the PGMapNet keys: SD centrelines (the GT lines, one channel,
    jittered as the data pipeline does) and a memory raster (the biased prior)."""
    batch = synthetic_batch(batch_size, seed=seed)
    sd = batch["gt_raster"][:, [0, 2]].amax(1, keepdim=True)  # (B, 1, H, W)
    batch["sd_raster"] = jitter_sd_raster(sd, 5, torch.Generator().manual_seed(seed))
    batch["memory_raster"] = batch["prior_raster"].clone()
    return batch


@pytest.fixture(scope="module")
def batch():
    return pg_batch(B, seed=3)


# --------------------------------------------------------------------------- config
def test_config_ranges_and_constructors():
    t, p = tiny(), paper()
    assert t.embed_dim == 64 and p.embed_dim == 256 and p.num_decoder_layers == 6
    assert t.ssm_d_state == 64 and t.ssm_expand == 2 and t.beta3 == 2.0 and t.beta4 == 15.0
    assert t.eval_config().thresholds == (0.5, 1.0, 1.5)
    long = tiny("100x50")
    assert long.eval_config().thresholds == (1.0, 1.5, 2.0)
    assert long.grid().shape == (200, 100) and long.grid().res == 0.5 and long.grid().x_max == 50.0
    assert long.base().x_range_m == 100.0 and t.base().y_range_m == 30.0
    assert pgmapnet_config_by_name("paper", "100x50").range_name == "100x50"
    with pytest.raises(ValueError, match="range_name"):
        PGMapNetConfig(range_name="80x40")
    with pytest.raises(ValueError, match="headdim"):
        PGMapNetConfig(ssm_headdim=48)
    with pytest.raises(ValueError, match="unknown PGMapNet config"):
        pgmapnet_config_by_name("huge")


# --------------------------------------------------------------------------- SD fusion
def test_jitter_sd_raster_shifts_each_sample():
    sd = torch.zeros(4, 1, 200, 100)
    sd[:, 0, 100, 50] = 1.0
    out = jitter_sd_raster(sd, 6, torch.Generator().manual_seed(1))
    again = jitter_sd_raster(sd, 6, torch.Generator().manual_seed(1))
    assert torch.equal(out, again)
    for i in range(4):
        (r, c) = out[i, 0].nonzero().tolist()[0]
        assert abs(r - 100) <= 6 and abs(c - 50) <= 6 and out[i].sum() == 1.0
    assert len({tuple(out[i, 0].nonzero()[0].tolist()) for i in range(4)}) > 1
    edge = torch.zeros(1, 1, 10, 10)
    edge[0, 0, 0, :] = 1.0  # the front row: a shift down keeps it, a shift up drops it
    shifted = jitter_sd_raster(edge, 3, torch.Generator().manual_seed(0))
    assert shifted.sum() <= 10.0
    assert torch.equal(jitter_sd_raster(sd, 0), sd)
    with pytest.raises(ValueError):
        jitter_sd_raster(sd[0], 2)


def test_sd_fusion_shapes_and_depends_on_sd():
    torch.manual_seed(0)
    mod = SDFusion(SMALL)
    f = torch.randn(B, 32, 50, 25)
    sd = (torch.rand(B, 1, 200, 100) > 0.9).float().requires_grad_(True)
    out = mod(f, sd)
    assert out.shape == (B, 32, 50, 25)
    (out * torch.randn_like(out)).sum().backward()
    assert sd.grad.abs().sum() > 0
    big = SDFusion(replace(SMALL, bev_stride=2, sd_attn_down=2))
    assert big(torch.randn(1, 32, 100, 50), torch.zeros(1, 1, 200, 100)).shape == (1, 32, 100, 50)


# --------------------------------------------------------------------------- memory, prior instances
def test_map_memory_fusion_shapes_and_errors():
    f = torch.randn(B, 32, 50, 25)
    mem = torch.zeros(B, 3, 200, 100)
    assert MapMemoryFusion(SMALL, use_memory=True)(f, mem).shape == (B, 32, 50, 25)
    assert MapMemoryFusion(SMALL, use_memory=False)(f, None).shape == (B, 32, 50, 25)
    with pytest.raises(ValueError, match="memory_raster"):
        MapMemoryFusion(SMALL, use_memory=True)(f, None)


def test_prior_instance_embedding_is_masked_average():
    mod = PriorInstanceEmbedding(SMALL)
    with torch.no_grad():
        mod.mask_conv.weight.zero_()
        mod.mask_conv.bias.fill_(-30.0)  # every map empty ...
        mod.mask_conv.bias[3] = 30.0  # ... but query 3's, which covers everything
        mod.proj.weight.copy_(torch.eye(32))
        mod.proj.bias.zero_()
    f = torch.randn(1, 32, 50, 25)
    logits, emb = mod(torch.randn(1, 32, 50, 25), f)
    assert logits.shape == (1, 12, 50, 25) and emb.shape == (1, 12, 32)
    assert torch.allclose(emb[0, 3], f[0].mean(dim=(1, 2)), atol=1e-5)
    assert emb[0, 0].abs().max() < 1e-3 * f.abs().max()  # ~zero map -> ~zero embedding (eps floor)


# --------------------------------------------------------------------------- SSM decoder
def test_ssm_decoder_layer_samples_the_reference_cell():
    cfg = replace(SMALL, sample_points=1)
    layer = SSMDecoderLayer(cfg)
    with torch.no_grad():
        layer.offsets.bias.zero_()  # Eq. 1 offsets = 0 -> sample exactly at the reference
        layer.value.weight.copy_(torch.eye(32)[:, :, None, None])
        layer.value.bias.zero_()
        layer.gather.weight.copy_(torch.eye(32))
        layer.gather.bias.zero_()
    value = torch.randn(1, 32, 50, 25)
    r, c = 10, 7
    ref = torch.tensor([1.0 - (r + 0.5) / 50, 1.0 - (c + 0.5) / 25]).expand(1, 1, 1, 2)
    seen = {}
    layer.n1.register_forward_hook(lambda m, i, o: seen.setdefault("in", i[0]))
    layer(torch.zeros(1, 1, 1, 32), torch.zeros(1, 1, 1, 32), ref, value, None)
    assert torch.allclose(seen["in"][0, 0, 0], value[0, :, r, c], atol=1e-5)  # Eq. 2 bilinear sample


def test_ssm_decoder_points_interact_and_scans_agree():
    torch.manual_seed(0)
    layer = SSMDecoderLayer(SMALL)
    x = torch.randn(1, 12, 20, 32, requires_grad=True)
    pos = torch.randn(1, 12, 20, 32)
    ref = torch.rand(1, 12, 20, 2)
    value = torch.randn(1, 32, 50, 25)
    out = layer(x, pos, ref, value, None)
    assert out.shape == (1, 12, 20, 32)
    probe = torch.randn(32)  # (a plain sum of a LayerNorm output is constant)
    (g,) = torch.autograd.grad(out[0, 0, 0] @ probe, x)
    assert g[0, 0, 5:].abs().sum() > 0, "later points of the same instance reach point 0"
    assert g[0, 7].abs().sum() > 0, "other instances reach it (point-major / instance-major sequences)"
    layer.scan = "naive"
    assert torch.allclose(layer(x, pos, ref, value, None), out, atol=1e-5)
    layer.scan, layer.bidirectional = "chunked", False  # causal scans only: point 0 of instance 0 reads its
    (g,) = torch.autograd.grad(layer(x, pos, ref, value, None)[0, 0, 0] @ probe, x)  # 2 conv neighbours, which
    assert g[0, :, 3:].abs().sum() == 0 and g[0, 7, :2].abs().sum() > 0  # see points 0-2 of every instance only
    with pytest.raises(ValueError, match="one-to-many"):
        layer(x, pos, ref, value, torch.zeros(12, 12, dtype=torch.bool))


def test_ssm_map_decoder_shapes():
    dec = SSMMapDecoder(SMALL)
    layers = dec(torch.randn(B, 12, 32), torch.randn(B, 32, 50, 25), None)
    assert len(layers) == SMALL.num_decoder_layers
    for logits, pts in layers:
        assert logits.shape == (B, 12, 3) and pts.shape == (B, 12, 20, 2)
        assert pts.min() >= 0 and pts.max() <= 1


# --------------------------------------------------------------------------- temporal
def test_warp_bev_follows_ego_motion():
    grid = BEVGrid()  # 60 m x 30 m; a 50 x 25 feature map has 1.2 m cells
    prev = torch.zeros(1, 1, 50, 25)
    prev[0, 0, 16, 12] = 1.0  # cell centre x = 30 - 16.5 * 1.2 = 10.2 m, y = 0
    assert torch.allclose(warp_bev(prev, torch.zeros(1, 3), grid.x_max, grid.y_max), prev, atol=1e-6)
    moved = warp_bev(prev, torch.tensor([[3.6, 0.0, 0.0]]), grid.x_max, grid.y_max)  # 3 cells forward
    assert moved[0, 0].argmax().item() == (16 + 3) * 25 + 12  # the cell is now 3.6 m closer: 3 rows back
    assert torch.allclose(moved.max(), torch.tensor(1.0), atol=1e-5)
    left = warp_bev(prev, torch.tensor([[0.0, 2.4, 0.0]]), grid.x_max, grid.y_max)  # 2 cells to the left
    assert left[0, 0].argmax().item() == 16 * 25 + 12 + 2  # it appears 2 columns to the right
    theta = ego_motion_theta(torch.tensor([[0.0, 0.0, np.pi / 2]]), grid.x_max, grid.y_max)
    # a 90 degree left turn: a point ahead of the old pose (x = 10, y = 0) lies to the right now (y = -10)
    g_cur = torch.tensor([10.0 / grid.y_max, 0.0, 1.0])  # current (gx, gy) of ego (0, -10)
    g_prev = theta[0] @ g_cur
    assert torch.allclose(g_prev, torch.tensor([0.0, -10.0 / grid.x_max]), atol=1e-6)  # ego (10, 0) before
    with pytest.raises(ValueError):
        ego_motion_theta(torch.zeros(1, 2), grid.x_max, grid.y_max)


def test_conv_gru_shapes():
    gru = ConvGRU(8, 3)
    assert gru(torch.randn(2, 8, 10, 5), torch.randn(2, 8, 10, 5)).shape == (2, 8, 10, 5)


# --------------------------------------------------------------------------- losses
def test_matcher_smooth_l1_cost_and_permutations():
    cfg = SMALL
    gt_pts = torch.rand(2, 20, 2)
    labels = torch.tensor([0, 2])
    perms = gt_permutations(gt_pts, labels, cfg.closed_classes)
    pred = torch.stack([gt_pts[1].flip(0), gt_pts[0], gt_pts[0] + 0.3])  # reversed GT 1, GT 0, far one
    cost, _ = smooth_l1_points_cost(pred, perms, beta=0.02)
    assert cost[0, 1] < 1e-6 and cost[1, 0] < 1e-6  # a reversed line costs nothing (both directions)
    assert torch.allclose(cost[2, 0], torch.tensor(40 * (0.3 - 0.01)), atol=1e-4)  # L1 branch: |d| - beta/2
    logits = torch.full((3, 3), -4.0)
    matches = PGMapNetMatcher(cfg)(logits[None], pred[None], [{"labels": labels, "pts": gt_pts}], [perms])
    qi, gi, best = matches[0]
    assert dict(zip(qi.tolist(), gi.tolist())) == {0: 1, 1: 0}
    assert torch.allclose(best[qi.tolist().index(0)], pred[0])  # GT 1 returned in the predicted order


def test_dice_and_instance_masks():
    t = torch.zeros(1, 4, 4)
    t[0, :2] = 1.0
    perfect = torch.where(t > 0, 20.0, -20.0)
    assert dice_loss(perfect, t, 1.0).item() < 1e-6
    assert abs(dice_loss(-perfect, t, 1.0).item() - (1 - 1 / 17)) < 1e-4  # 1 - (2 * 0 + 1) / (8 + 8 + 1)
    grid = BEVGrid()
    line = np.stack([np.full(20, 10.2), np.linspace(-9, 9, 20)], -1)  # across the road at x = 10.2 m
    target = {"labels": torch.tensor([0]), "pts": torch.tensor(grid.normalize(line)[None], dtype=torch.float32)}
    m = instance_masks(target, grid, (50, 25), line_px=1)
    assert m.shape == (1, 50, 25)
    assert set(m[0].nonzero()[:, 0].tolist()) == {16}  # 1.2 m cells: row 16 holds x = 10.2


def test_losses_have_every_term_and_backprop(batch):
    torch.manual_seed(0)
    model = build_pgmapnet(SMALL)
    out = model(batch)
    losses = compute_pgmapnet_losses(out, batch, SMALL)
    assert {"cls", "pts", "inst_mask", "sem_mask", "total", "d0.cls", "d0.pts"} <= set(losses)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["total"].backward()
    assert model.prior_inst.mask_conv.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="gt_raster"):
        compute_pgmapnet_losses(out, {"gt": batch["gt"]}, SMALL)


# --------------------------------------------------------------------------- whole model
def test_model_output_shapes(batch):
    torch.manual_seed(0)
    out = build_pgmapnet(SMALL)(batch)
    assert out["pred_logits"].shape == (B, 12, 3) and out["pred_pts"].shape == (B, 12, 20, 2)
    assert out["mask_logits"].shape == (B, 12, 50, 25) and out["seg_logits"].shape == (B, 3, 200, 100)
    assert out["m_sd"].shape == out["bev"].shape == (B, 32, 50, 25)
    assert len(out["aux"]) == SMALL.num_decoder_layers - 1 and out["one2many"] is None


@pytest.mark.parametrize(
    "flags",
    [
        {"use_sd": False},
        {"use_global_memory": False},
        {"use_ssm_decoder": False},
        {"use_sd": False, "use_global_memory": False, "use_ssm_decoder": False},  # the no-prior baseline
        {"use_temporal": True},
    ],
)
def test_ablations_forward_backward(batch, flags):
    torch.manual_seed(0)
    cfg = replace(SMALL, **flags)
    model = build_pgmapnet(cfg)
    b = dict(batch)
    if not cfg.use_sd:
        b.pop("sd_raster")  # not needed
    if not cfg.use_global_memory:
        b.pop("memory_raster")
    if cfg.use_temporal:
        b["prev_bev"] = torch.randn(B, 32, 50, 25)
        b["ego_motion"] = torch.tensor([[1.0, 0.2, 0.05], [0.0, 0.0, 0.0]])
    out = model(b)
    assert (out["m_sd"] is None) != cfg.use_sd
    compute_pgmapnet_losses(out, b, cfg)["total"].backward()
    grads = [p.grad for p in model.parameters() if p.requires_grad]
    assert sum(g is not None and bool(g.abs().sum() > 0) for g in grads) > 0.8 * len(grads)
    if cfg.use_temporal:
        assert model.temporal.cand.weight.grad.abs().sum() > 0


def test_long_range_and_postprocess(batch):
    cfg = replace(SMALL, range_name="100x50")
    out = build_pgmapnet(cfg).eval()(batch)
    dets = postprocess(out, 0.0, cfg.grid())
    pts = np.stack([p for _, p, _ in dets[0]])
    assert pts.shape == (12, 20, 2) and np.abs(pts[..., 0]).max() <= 50.0 and np.abs(pts[..., 1]).max() <= 25.0
    compute_pgmapnet_losses(out, batch, cfg)  # instance masks on the 100 m grid


def test_bad_inputs_raise(batch):
    model = build_pgmapnet(SMALL)
    with pytest.raises(ValueError, match="sd_raster"):
        model({k: v for k, v in batch.items() if k != "sd_raster"})
    with pytest.raises(ValueError, match="memory_raster"):
        model(dict(batch, memory_raster=torch.zeros(B, 3, 100, 100)))
    with pytest.raises(ValueError, match="sensor"):
        model(dict(batch, sensor=torch.zeros(B, 3, 100, 100)))
    temporal = build_pgmapnet(replace(SMALL, use_temporal=True))
    with pytest.raises(ValueError, match="ego_motion"):
        temporal(dict(batch, prev_bev=torch.zeros(B, 32, 50, 25)))


def test_tiny_overfits_two_samples():
    torch.manual_seed(0)
    batch = pg_batch(2, seed=1)
    model = build_pgmapnet(SMALL)
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    first = None
    for _ in range(45):
        losses = compute_pgmapnet_losses(model(batch), batch, SMALL)
        opt.zero_grad()
        losses["total"].backward()
        opt.step()
        if first is None:
            first = {k: v.item() for k, v in losses.items()}
    last = {k: v.item() for k, v in losses.items()}
    assert last["total"] < first["total"] / 3, (first, last)
    assert last["pts"] < first["pts"] / 5, (first, last)
    assert last["inst_mask"] < first["inst_mask"] and last["sem_mask"] < first["sem_mask"]
