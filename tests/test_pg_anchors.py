"""Anchored PGMapNet queries (issue 18): SD roads and the map memory as the queries' starting vectors.

* SD anchors lie on the SD centreline offset sideways, in the right class: boundaries at +/- half the road
  width (lanes x 3.5 m, or the OSM width tag), dividers at the lane lines; a one-lane road has none, a
  side road's lane line stops at the main road, no crossing anchors;
* a frame's slots: the memory first, then SD, nearest first, normalised and clipped like prior_pts; in
  training the SD anchors move with the SD raster's jitter, and the memory anchors are the memory raster's
  vectors; the PG batches stack the anchor keys;
* an untrained anchored PGMapNet outputs its anchors (anchors = truth: chamfer AP near 1, the unanchored
  one near 0); no valid anchor = free queries; training reaches the anchor parameters;
* checkpoints written before use_anchors load as the unanchored network (the shipped one included);
* the night path (RegionContext) gives anchors: observations first, then the SD candidates.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from shapely.geometry import LineString

torch.set_num_threads(1)

from changedet.frames import model_zoo as Z
from changedet.frames.pg_source import RegionContext
from changedet.synth.dataset import FrameSet, cached_frames, load_world
from changedet.synth.pg_inputs import (
    PGInputConfig,
    SDLayer,
    sd_shift_px,
    simulated_memory_vectors,
    with_pg_inputs,
)
from changedet.synth.sd_anchors import (
    ANCHOR_KEYS,
    AnchorConfig,
    anchor_arrays,
    road_width,
    sd_anchor_elements,
    window_vectors,
)
from mapstore.elements import BOUNDARY, DIVIDER, PED_CROSSING, MapElement, SDRoad
from mapstore.window import WindowIndex
from models.bev import DEFAULT_GRID
from models.evaluator import EvalConfig, evaluate
from models.pgmapnet_config import PGMapNetConfig
from models.pgmapnet_config import tiny as pg_tiny
from models.priormaskmap import postprocess
from models.sd_fusion import jitter_sd_raster
from models.train import save_weights

SMALL = replace(pg_tiny(), embed_dim=32, stem_channels=8, num_queries=24, num_anchors=20, ffn_dim=64, ssm_headdim=16)
POSE = (0.0, 0.0, 0.0)
DEFAULT_CLASS_NAMES = EvalConfig().class_names


def _road(y: float = 0.0, lanes: int = 2, **attrs) -> SDRoad:
    return SDRoad(id=f"r{y}", geom=LineString([(-200.0, y), (200.0, y)]), lanes=lanes, attrs=attrs)


def _sd(roads: list[SDRoad], cfg: AnchorConfig | None = None) -> list[tuple[int, np.ndarray]]:
    els = sd_anchor_elements(roads, cfg or AnchorConfig())
    return window_vectors(WindowIndex(els) if els else None, POSE, 20)


def _lateral(vecs, cls: int) -> list[float]:
    """Sorted mean ego y of the anchors of one class whose points all share one y (straight, along x)."""
    out = []
    for c, p in vecs:
        if c == cls:
            assert np.ptp(p[:, 1]) < 1e-6 and np.ptp(p[:, 0]) > 50.0, "a straight anchor along the road, across the window"
            out.append(round(float(p[:, 1].mean()), 3))
    return sorted(out)


def test_sd_anchors_on_the_offset_centreline_in_the_right_class():
    two_way = _sd([_road(lanes=2, oneway=False)])
    assert _lateral(two_way, BOUNDARY) == [-3.5, 3.5]  # +/- lanes x 3.5 m / 2
    assert _lateral(two_way, DIVIDER) == [0.0]  # the centreline: the line between the two directions
    three = _sd([_road(y=2.0, lanes=3, oneway=True)])
    assert _lateral(three, BOUNDARY) == [2.0 - 5.25, 2.0 + 5.25]
    assert _lateral(three, DIVIDER) == [2.0 - 1.75, 2.0 + 1.75]  # the two lane lines
    tagged = _sd([_road(lanes=2, width="7.5")])  # the OSM width tag wins over lanes x lane width
    assert _lateral(tagged, BOUNDARY) == [-3.75, 3.75] and _lateral(tagged, DIVIDER) == [0.0]
    single = _sd([_road(lanes=1, oneway=False)])  # two-way single track: 4.5 m, no lane line
    assert _lateral(single, BOUNDARY) == [-2.25, 2.25] and _lateral(single, DIVIDER) == []
    assert road_width(_road(lanes=1)) == AnchorConfig().lane_width_m  # derived / one-way: one lane wide
    assert all(c != PED_CROSSING for c, _ in two_way + three + tagged + single)  # the SD layer has no crossings
    wide = _sd([_road(lanes=2)], AnchorConfig(lane_width_m=3.0))
    assert _lateral(wide, BOUNDARY) == [-3.0, 3.0]


def test_side_road_divider_stops_at_the_main_road_and_boundaries_go_around():
    main = _road(lanes=2, oneway=False)
    side = SDRoad(id="side", geom=LineString([(10.0, 0.0), (10.0, -100.0)]), lanes=2, attrs={"oneway": False})
    vecs = _sd([main, side])
    side_div = [p for c, p in vecs if c == DIVIDER and np.ptp(p[:, 0]) < 1e-6]  # along y at x = 10
    assert len(side_div) == 1 and side_div[0][:, 1].max() == pytest.approx(-3.5, abs=1e-6)  # ends at the main road's edge
    # the main road's near boundary (y = -3.5) turns into the side road's edges (x = 6.5, 13.5): around the mouth
    bnd = np.concatenate([p for c, p in vecs if c == BOUNDARY])
    on_near = np.isclose(bnd[:, 1], -3.5, atol=1e-3)
    assert on_near.any() and not np.any(on_near & (bnd[:, 0] > 6.6) & (bnd[:, 0] < 13.4))
    for x in (6.5, 13.5):
        assert np.any(np.isclose(bnd[:, 0], x, atol=1e-3) & (bnd[:, 1] < -10.0)), x


def test_slots_memory_first_then_sd_nearest_first_normalised():
    mem = [(DIVIDER, np.array([[0.0, 1.0], [10.0, 1.0]]))]
    sd = [(BOUNDARY, np.array([[0.0, y], [10.0, y]])) for y in (14.0, -5.0, 8.0, 3.0)]
    a = anchor_arrays(mem, sd, 3, DEFAULT_GRID, 20)
    assert a["anchor_pts"].shape == (3, 20, 2) and a["anchor_pts"].dtype == np.float32
    assert a["anchor_cls"].tolist() == [DIVIDER, BOUNDARY, BOUNDARY] and a["anchor_valid"].all()
    ys = DEFAULT_GRID.denormalize(a["anchor_pts"])[:, 0, 1]
    assert np.allclose(ys, [1.0, 3.0, -5.0], atol=1e-4)  # memory, then the two nearest SD lines
    far = anchor_arrays([(BOUNDARY, np.array([[0.0, 0.0], [80.0, 0.0]]))], [], 4, DEFAULT_GRID, 20)
    assert far["anchor_valid"].tolist() == [True, False, False, False]
    assert far["anchor_pts"].min() >= 0.0 and far["anchor_pts"].max() <= 1.0  # clipped like prior_pts


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    mp.setenv("CHANGEDET_HOME", str(tmp_path_factory.mktemp("home")))
    world = load_world("procedural:0")
    yield world, cached_frames("procedural:0", 4, 3, world=world)
    mp.undo()


def test_training_samples_sd_anchors_move_with_the_raster_and_memory_anchors_come_first(frames):
    world, fr = frames
    train = with_pg_inputs(FrameSet(fr, "train", 3), [world], training=True)
    plain = with_pg_inputs(FrameSet(fr, "train", 3), [world], training=False)  # same seed: same memory
    pg, grid = PGInputConfig(), DEFAULT_GRID
    px = round(pg.sd_jitter_m / grid.res)
    moved = 0
    for i in range(len(fr)):
        t, p = train.sample(i), plain.sample(i)
        # the shift of the raster is the one sd_shift_px reports
        seed = int(np.random.default_rng([3, 0, i, 1001]).integers(2**62))
        g = torch.Generator().manual_seed(seed)
        assert np.array_equal(t["sd_raster"], jitter_sd_raster(torch.from_numpy(p["sd_raster"])[None], px, g)[0].numpy())
        dr, dc = sd_shift_px(seed, px)
        mem = simulated_memory_vectors(fr.true_vectors(i), np.random.default_rng([3, 0, i, 1002]), pg)
        n_mem = min(len(mem), pg.anchors.slots)
        assert np.array_equal(t["anchor_pts"][:n_mem], p["anchor_pts"][:n_mem])  # memory: not jittered
        assert t["anchor_valid"].sum() >= n_mem
        sd_t, sd_p = t["anchor_pts"][n_mem:][t["anchor_valid"][n_mem:]], p["anchor_pts"][n_mem:][p["anchor_valid"][n_mem:]]
        if len(sd_t) == len(sd_p) and 0 < t["anchor_valid"].sum() < pg.anchors.slots:  # all fit: one order
            delta = grid.denormalize(sd_t) - grid.denormalize(sd_p)  # ego metres (away from the window's clip)
            inside = (sd_p > 0.02).all(-1) & (sd_p < 0.98).all(-1) & (sd_t > 0.02).all(-1) & (sd_t < 0.98).all(-1)
            assert np.allclose(delta[inside], [-dr * grid.res, -dc * grid.res], atol=1e-3)
            moved += bool(inside.any() and (dr, dc) != (0, 0))
        assert t["anchor_pts"].shape == (pg.anchors.slots, 20, 2)
    assert moved > 0
    batch = next(train.batches(2, shuffle=False))
    assert batch["anchor_pts"].shape == (2, pg.anchors.slots, 20, 2)
    assert batch["anchor_cls"].dtype == torch.int64 and batch["anchor_valid"].dtype == torch.bool
    assert set(ANCHOR_KEYS) <= set(next(train.forever(2)))


def _truth_batch(frames, n: int):
    world, fr = frames
    fs = with_pg_inputs(FrameSet(fr, "clean", 0), [world], training=False, pg=PGInputConfig(eval_memory="none"))
    batch = next(fs.batches(n, shuffle=False))
    per = [anchor_arrays(fr.true_vectors(i), [], SMALL.num_anchors, DEFAULT_GRID, 20) for i in range(n)]
    for k in ANCHOR_KEYS:  # anchors = the true vectors
        batch[k] = torch.from_numpy(np.stack([a[k] for a in per]))
    return batch, [fr.full_vectors(i) for i in range(n)]


def test_untrained_anchored_model_starts_at_its_anchors(frames):
    batch, gts = _truth_batch(frames, 3)
    assert batch["anchor_valid"].any()
    torch.manual_seed(0)
    anchored = Z.build_network(SMALL).eval()
    torch.manual_seed(0)
    free = Z.build_network(replace(SMALL, use_anchors=False)).eval()
    with torch.no_grad():
        out_a, out_f = anchored(batch), free(batch)
    valid = batch["anchor_valid"][:, :SMALL.num_anchors]
    pts = out_a["pred_pts"][:, :SMALL.num_anchors][valid]
    assert torch.allclose(pts, batch["anchor_pts"][valid].clamp(1e-5, 1 - 1e-5), atol=1e-4)
    scores = out_a["pred_logits"][:, :SMALL.num_anchors][valid].sigmoid()
    assert torch.equal(scores.argmax(1), batch["anchor_cls"][valid])  # the anchor's class at ~0.5
    present = sorted({DEFAULT_CLASS_NAMES[c] for g in gts for c, _ in g})  # (these frames have no crossing)
    ap_a = evaluate(postprocess(out_a, 0.0, DEFAULT_GRID), gts)["AP"]
    ap_f = evaluate(postprocess(out_f, 0.0, DEFAULT_GRID), gts)["AP"]
    assert len(present) >= 2
    for name in present:  # chamfer AP (mean over 0.5 / 1.0 / 1.5 m): anchored near 1, free near 0
        assert ap_a[name]["mean"] > 0.9 and ap_f[name]["mean"] < 0.1, (name, ap_a[name], ap_f[name])
    # no valid anchor (or no anchor keys at all): every query is free
    empty = dict(batch, anchor_valid=torch.zeros_like(batch["anchor_valid"]))
    none = {k: v for k, v in batch.items() if k not in ANCHOR_KEYS}
    with torch.no_grad():
        a, b = anchored(empty), anchored(none)
    assert torch.allclose(a["pred_pts"], b["pred_pts"]) and torch.allclose(a["pred_logits"], b["pred_logits"])
    assert a["pred_logits"].sigmoid().max() < 0.1


def test_an_ablated_input_gives_no_anchors(frames):
    """-nomem reads no memory anchor and -nosd no SD anchor: as if the slots were empty."""
    from models.pgmapnet import ANCHOR_MEMORY, ANCHOR_SD

    batch, _ = _truth_batch(frames, 2)
    empty = dict(batch, anchor_valid=torch.zeros_like(batch["anchor_valid"]))
    for flag, src in (("use_global_memory", ANCHOR_MEMORY), ("use_sd", ANCHOR_SD)):
        torch.manual_seed(0)
        model = Z.build_network(replace(SMALL, **{flag: False})).eval()
        tagged = dict(batch, anchor_src=torch.full_like(batch["anchor_cls"], src))
        other = dict(batch, anchor_src=torch.full_like(batch["anchor_cls"], ANCHOR_SD + ANCHOR_MEMORY - src))
        with torch.no_grad():
            a, e, o = model(tagged), model(empty), model(other)
        assert torch.allclose(a["pred_pts"], e["pred_pts"]) and torch.allclose(a["pred_logits"], e["pred_logits"])
        assert not torch.allclose(o["pred_pts"], e["pred_pts"])  # the input it has still anchors its queries


def test_training_reaches_the_anchor_parameters(frames):
    batch, _ = _truth_batch(frames, 2)
    torch.manual_seed(0)
    model = Z.build_network(SMALL).train()
    losses = Z.loss_function(model)(model(batch), batch)
    losses["total"].backward()
    for name in ("anchor_proj.weight", "anchor_cls_emb.weight", "anchor_cls_gain"):
        grad = dict(model.named_parameters())[name].grad
        assert grad is not None and float(grad.abs().sum()) > 0, name


def test_checkpoints_before_anchors_load_unanchored(tmp_path):
    assert PGMapNetConfig().use_anchors is False and pg_tiny().use_anchors is True
    old = Z.build_network(replace(SMALL, use_anchors=False))
    path = tmp_path / "old.pt"
    save_weights(old, path, {"model": "pgmapnet", "family": "pgmapnet"})
    ck = torch.load(path, weights_only=False)
    del ck["model_config"]["use_anchors"], ck["model_config"]["num_anchors"], ck["model_config"]["anchor_cls_logit"]
    torch.save(ck, path)  # as written before the fields existed
    model, spec, _ = Z.load_network(path, expect="pgmapnet-noanchor")  # the paper's free queries: the ablation row
    assert spec.cfg.use_anchors is False and model.anchor_proj is None and spec.name == "pgmapnet-noanchor"
    assert not any(k.startswith("anchor_") for k in model.state_dict())
    with pytest.raises(ValueError, match="pgmapnet-noanchor"):
        Z.load_network(path, expect="pgmapnet")


def test_night_context_gives_anchors_observations_first():
    road = _road(lanes=2, oneway=False)
    obs = [MapElement(id="o1", cls=DIVIDER, geom=LineString([(-20.0, 0.4), (20.0, 0.4)]), attrs={"score": 0.9})]
    ctx = RegionContext("r", [road], [], obs)
    a = ctx.anchors(POSE, DEFAULT_GRID, 10, 20)
    assert a["anchor_pts"].shape == (10, 20, 2) and a["anchor_valid"].sum() == 4  # 1 observation + 3 SD lines
    ys = DEFAULT_GRID.denormalize(a["anchor_pts"][:4])[:, :, 1].mean(1)
    assert a["anchor_cls"][0] == DIVIDER and ys[0] == pytest.approx(0.4, abs=1e-4)  # the observation first
    assert sorted(zip(a["anchor_cls"][1:4].tolist(), np.round(ys[1:], 3).tolist())) == [
        (DIVIDER, 0.0), (BOUNDARY, -3.5), (BOUNDARY, 3.5)]
    far = ctx.anchors((5000.0, 0.0, 0.0), DEFAULT_GRID, 10, 20)
    assert not far["anchor_valid"].any()
    # an HD-only region: the SD layer derived from the lanes gives the anchors
    world = load_world("procedural:0")
    derived = RegionContext("p", [], world.lanes, [])
    x, y = np.asarray(world.lanes[0].centerline.coords)[0][:2]
    assert derived.sd_source == "derived" and derived.anchors((x, y, 0.0), DEFAULT_GRID, 40, 20)["anchor_valid"].any()
    assert SDLayer.from_worlds([world]).anchors(world.name, (x, y, 0.0), 20)  # the training side: the same layer
