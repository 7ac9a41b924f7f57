"""The nightly training recipe (issue 15): mostly correct priors with local changes, tolerant PACE labels,
the PACE-first stage, and OSM extracts of other towns as training worlds."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from changedet.synth import dataset as D
from changedet.synth.bias import local_prior
from models.pace import EMPTY, ERRONEOUS, IGNORE, RELIABLE, pace_labels, tolerant_pace_labels
from models.train import TrainConfig


def _raster(rows: list[int], cols: tuple[int, int] = (10, 40), h: int = 50, w: int = 50) -> torch.Tensor:
    r = torch.zeros(1, 3, h, w)
    for row in rows:
        r[0, 0, row, cols[0]:cols[1]] = 1.0
    return r


def test_tolerant_labels_forgive_one_cell_and_ignore_the_next_two():
    gt = _raster([20])
    for shift, want in ((0, RELIABLE), (1, RELIABLE), (2, IGNORE), (3, IGNORE), (4, ERRONEOUS)):
        lab = tolerant_pace_labels(gt, _raster([20 + shift]), 1, 2)[0]
        assert int(lab[20 + shift, 25]) == want, shift
    strict = pace_labels(gt, _raster([21]))[0]
    assert int(strict[21, 25]) == ERRONEOUS and int(strict[20, 25]) == ERRONEOUS  # Eq. 2: one cell off is wrong
    assert torch.equal(tolerant_pace_labels(gt, _raster([21]), 0, 0), pace_labels(gt, _raster([21])))
    lab = tolerant_pace_labels(gt, _raster([]), 1, 2)[0]  # a true line the prior lacks
    assert int(lab[20, 25]) == ERRONEOUS and int(lab[0, 0]) == EMPTY


def test_the_pace_loss_skips_ignored_cells():
    from models.config import tiny
    from models.losses import pace_loss

    cfg = replace(tiny(), pace_tolerance_cells=1, pace_ignore_cells=2)
    gt, prior = _raster([20]), _raster([22])  # 2 cells off: IGNORE on the prior line
    logits = torch.zeros(1, 3, 50, 50, requires_grad=True)
    pace_loss(logits, gt, prior, cfg).backward()
    assert logits.grad[0, :, 22, 25].abs().sum() == 0  # no gradient from an ignored cell (the prior line) ...
    assert logits.grad[0, :, 20, 25].abs().sum() == 0  # ... nor from the true line 2 cells from it
    assert logits.grad[0, :, 0, 0].abs().sum() > 0  # an empty cell is labelled


@pytest.fixture(scope="module")
def frames(data_dir):
    return D.build_split("train", 128, 0, "train", D.DatasetConfig(train_worlds=("osm:kotka",),
                                                                  train_world_weights=(1.0,)))


def test_local_priors_change_a_few_places_not_the_whole_frame(frames):
    rng = np.random.default_rng(0)
    changed_share, n_changed = [], 0
    for i in range(0, 60, 2):
        truth = frames.frames.true_vectors(i)
        _, recs = local_prior(truth, rng)
        if not recs:
            continue
        n_changed += 1
        ids = set().union(*[r.changed_ids for r in recs])
        changed_share.append(len(ids) / len(truth))
        assert 1 <= len(recs) <= 2
    assert n_changed >= 20  # most frames have a site for a local change
    assert np.median(changed_share) < 0.3  # local: a few vectors, not 60 % of the lane groups


def test_the_nightly_mix_gives_true_priors_local_changes_and_topology_biases(frames):
    cfg = D.DatasetConfig(prior_mix="nightly")
    rng = np.random.default_rng(1)
    same = 0
    n = 60
    for k in range(n):
        truth = frames.frames.true_vectors(k % len(frames))
        prior = D.make_prior(truth, "train", rng, cfg)
        same += len(prior) == len(truth) and all(np.allclose(a[1], b[1]) for a, b in zip(prior, truth))
    assert 0.25 * n <= same <= 0.7 * n  # 40 % clean, plus frames no change could be placed in
    paper = [D.make_prior(frames.frames.true_vectors(k), "train", rng, D.DatasetConfig()) for k in range(20)]
    assert sum(len(p) == len(frames.frames.true_vectors(k)) and all(np.allclose(a[1], b[1]) for a, b in
               zip(p, frames.frames.true_vectors(k))) for k, p in enumerate(paper)) < 10
    with pytest.raises(ValueError, match="prior_mix"):
        D.DatasetConfig(prior_mix="tuesday")


def test_osm_extracts_of_other_towns_are_training_worlds(data_dir):
    w = D.load_world("osm:osm/bautzen.osm")
    assert len(w.lanes) > 100 and sum(e.cls == 0 for e in w.elements) > 20
    with pytest.raises(ValueError, match="no such OSM extract"):
        D.load_world("osm:osm/atlantis.osm")


def test_the_pace_stage_trains_encoder_and_pace_only(tmp_path, monkeypatch, data_dir):
    from changedet.frames.model_zoo import load_network
    from changedet.training import RunConfig, run_training
    from models.config import tiny

    monkeypatch.setenv("CHANGEDET_HOME", str(tmp_path))
    small = replace(tiny(), embed_dim=32, ffn_dim=64, num_decoder_layers=1)
    run = RunConfig(train_frames=8, val_frames=4)
    first = tmp_path / "a.pt"
    run_training("tiny", "priormaskmap", first, run=run, train_cfg=TrainConfig(max_steps=1, batch_size=2,
                 warmup_steps=1, lr=0.0), do_validate=False, progress=False, model_cfg=small)
    meta = run_training("tiny", "priormaskmap", tmp_path / "p.pt", run=run,
                        train_cfg=TrainConfig(max_steps=2, batch_size=2, warmup_steps=1), do_validate=False,
                        progress=False, init=first, stage="pace", pace_labels=(1, 2, 4.0))
    assert meta["stage"] == "pace" and meta["model_config"]["pace_tolerance_cells"] == 1
    assert meta["model_config"]["pace_err_weight"] == 4.0
    a, _, _ = load_network(first)
    b, _, _ = load_network(tmp_path / "p.pt")
    moved = {k.split(".")[0] for (k, va), vb in zip(a.state_dict().items(), b.state_dict().values())
             if va.is_floating_point() and not torch.equal(va, vb)}
    assert moved and moved <= {"encoder", "pace"}, moved
    with pytest.raises(ValueError, match="has none"):
        run_training("tiny", "noprior", tmp_path / "n.pt", run=run, train_cfg=TrainConfig(max_steps=1, batch_size=2),
                     do_validate=False, progress=False, stage="pace")


def test_erroneous_cells_weigh_more_when_the_config_says_so():
    from models.config import tiny
    from models.losses import pace_loss

    gt, prior = _raster([20]), _raster([30])  # a prior line 10 cells off: erroneous cells on both lines
    logits = torch.zeros(1, 3, 50, 50)
    logits[0, EMPTY] = 20.0 * ((gt + prior).sum(1)[0] == 0)  # empty cells predicted empty: no loss there
    one = pace_loss(logits, gt, prior, replace(tiny(), pace_tolerance_cells=1, pace_ignore_cells=1))
    four = pace_loss(logits, gt, prior, replace(tiny(), pace_tolerance_cells=1, pace_ignore_cells=1,
                                                pace_err_weight=4.0))
    assert float(four) == pytest.approx(4.0 * float(one), rel=1e-3)


def test_world_side_local_changes_repaint_the_sensor_and_keep_the_old_map_as_prior(frames):
    """At night the road changed and the map is old: the change is in what the sensor sees, the prior is clean."""
    cfg = D.DatasetConfig(prior_mix="nightly", nightly=D.NightlyPriorMix(world_side=1.0))
    fs = D.FrameSet(frames.frames, "train", 0, cfg)
    seen, with_err = 0, 0
    for i in range(40):
        prior, truth, sensor, _ = D.draw_inputs(fs.frames, i, "train", fs._rng(i, 0), cfg)
        if truth is None:
            continue
        seen += 1
        own = fs.frames.true_vectors(i)
        assert len(prior) == len(own) and all(np.array_equal(p, q) for (_, p), (_, q) in zip(prior, own))
        assert sensor.shape == fs.frames.sensor[i].shape
        s = fs.sample(i)  # the same draw: labels compare the changed world with the old map
        assert np.array_equal(s["sensor"], sensor.astype(np.float32))
        lab = tolerant_pace_labels(torch.from_numpy(s["gt_raster"])[None], torch.from_numpy(s["prior_raster"])[None],
                                   1, 1)
        with_err += int((lab == ERRONEOUS).sum()) > 0
    assert seen >= 8  # 40 % of draws are local, a few frames have no site
    # the changed world makes erroneous cells (a change of ~1 cell, e.g. a lane narrowed 0.35 m, may fall
    # inside the tolerance and ignore bands only)
    assert with_err >= 0.75 * seen, (with_err, seen)
    plain = D.FrameSet(frames.frames, "train", 0, D.DatasetConfig(prior_mix="nightly"))
    assert all(D.draw_inputs(plain.frames, i, "train", plain._rng(i, 0), plain.cfg)[1] is None for i in range(40))


def test_local_world_keeps_each_lines_dash_pattern():
    from changedet.synth.bias import local_world

    xs = np.linspace(-30, 30, 20)
    lines = [(0, np.stack([xs, np.full(20, y)], 1)) for y in (-5.25, -1.75, 1.75, 5.25)]
    lines += [(2, np.stack([xs, np.full(20, y)], 1)) for y in (-7.0, 7.0)]
    dashed = [False, True, True, False, False, False]
    for seed in range(6):
        world, flags, records = local_world(lines, dashed, np.random.default_rng(seed))
        assert len(flags) == len(world)
        for (c, p), f in zip(world, flags):
            if c == 2:
                assert not f
            elif any(np.allclose(p, q) for _, q in lines[:4]):  # an unchanged line: its own flag
                k = next(k for k, (_, q) in enumerate(lines[:4]) if np.allclose(p, q))
                assert f == dashed[k]
    with pytest.raises(ValueError, match="dashed flags"):
        local_world(lines, dashed[:2], np.random.default_rng(0))


def test_a_prior_divider_where_the_world_has_a_kerb_is_reliable_by_eq2_but_not_same_class():
    """bench_pace_changes scores the right cells of a change on the same-class ones: a lane reduction moves the
    kerb onto a divider's place, where Eq. 2 (on the union of the classes) calls the prior divider reliable."""
    from models.pace import same_class_cells

    prior = _raster([20, 30])  # two dividers
    gt = _raster([30])
    gt[0, 2, 20, 10:40] = 1.0  # the world: a kerb where the first divider was
    lab = tolerant_pace_labels(gt, prior, 1, 1)[0]
    same = same_class_cells(gt, prior, 2)[0]
    assert int(lab[20, 25]) == RELIABLE and int(lab[30, 25]) == RELIABLE
    assert not bool(same[20, 25]) and bool(same[30, 25])
    assert not bool(same[0, 0])  # no prior line: not a prior cell at all


@pytest.mark.parametrize("shape", [(2, 60, 30), (1, 1, 1), (3, 5, 2)])
def test_near_cells_is_the_square_max_pool_dilation(shape):
    """models.pace.near_cells (labels, frame contexts) dilates by shifted copies: the same cells as the stride-1 max
    pool it replaced, at the grid's edges too."""
    import torch.nn.functional as F

    from models.pace import near_cells

    g = torch.Generator().manual_seed(0)
    for cells in range(4):
        occ = torch.rand(shape, generator=g) > 0.95
        want = occ if cells == 0 else F.max_pool2d(occ[:, None].float(), 2 * cells + 1, stride=1, padding=cells)[:, 0] > 0
        assert torch.equal(near_cells(occ, cells), want), cells
