"""Evidence in global coordinates: ego cells -> global cells, once per traversal, and the local map."""

from __future__ import annotations

import numpy as np
import pytest
from evidence_world import CROSSWALK, oracle_traversal, poses_along, road_elements

from changedet.decide import DecisionConfig
from changedet.evidence.traversal import EvidenceConfig, cell_evidence, local_map, traversal_evidence
from changedet.frames.oracle import OracleConfig, pace_labels
from changedet.frames.outputs import FrameOutputs
from mapstore import tiles
from mapstore.window import ego_to_region
from models.bev import DEFAULT_GRID

H, W = DEFAULT_GRID.shape


def _frame(pose, rel: float, err: float, observed=None, prior=None) -> FrameOutputs:
    p = np.empty((3, H, W), np.float32)
    p[0], p[1], p[2] = rel, err, 1.0 - rel - err
    return FrameOutputs(pose=pose, pace_probs=p,
                        observed=np.ones((H, W), bool) if observed is None else observed,
                        prior_occupied=np.zeros((H, W), bool) if prior is None else prior)


def test_cell_seen_in_five_frames_is_one_observation_with_mean_probs():
    pose = (1234.56, -789.1, 0.7)
    frames = [_frame(pose, rel=0.1 * k, err=0.05, prior=None) for k in range(5)]
    ev = cell_evidence(frames)
    keys = ev.tile_id * 10_000 + ev.cell
    assert len(np.unique(keys)) == ev.cells  # one row per global cell
    np.testing.assert_allclose(ev.mean_rel, 0.2, atol=1e-5)  # mean of 0, .1, .2, .3, .4
    np.testing.assert_allclose(ev.mean_err, 0.05, atol=1e-5)
    np.testing.assert_allclose(ev.mean_empty, 0.75, atol=1e-5)
    assert ev.samples.sum() == 5 * H * W


def test_global_cells_match_the_tile_grid_exactly():
    pose = (-73.3, 12.9, -2.1)  # negative coordinates, several tiles, rotated
    ev = cell_evidence([_frame(pose, 0.5, 0.1)])
    centres = DEFAULT_GRID.cell_centres().reshape(-1, 2)
    g = ego_to_region(centres, *pose)
    tid, cell = tiles.cell_of(g[:, 0], g[:, 1])
    want = np.unique(tid * 10_000 + cell)
    got = np.sort(ev.tile_id * 10_000 + ev.cell)
    np.testing.assert_array_equal(got, want)
    counts = np.unique(tid * 10_000 + cell, return_counts=True)[1]
    np.testing.assert_array_equal(ev.samples, counts)
    assert len(np.unique(ev.tile_id)) == len(ev.tile_ids) >= 2


def test_unobserved_cells_stay_absent_not_empty():
    pose = (10.0, 20.0, 0.0)
    observed = np.zeros((H, W), bool)
    observed[:, : W // 2] = True  # only the left half (y > 0) seen
    ev = cell_evidence([_frame(pose, 0.0, 0.0, observed=observed)])
    have = set((ev.tile_id * 10_000 + ev.cell).tolist())
    right = ego_to_region(np.array([[0.0, -10.0], [20.0, -5.0]]), *pose)  # points on the unseen side
    tid, cell = tiles.cell_of(right[:, 0], right[:, 1])
    assert not (set((tid * 10_000 + cell).tolist()) & have)
    left = ego_to_region(np.array([[0.0, 10.0]]), *pose)
    tid, cell = tiles.cell_of(left[:, 0], left[:, 1])
    assert int(tid[0] * 10_000 + cell[0]) in have
    assert np.all(ev.mean_empty == 1.0)  # what was seen was empty; what was not seen has no row
    assert ev.samples.sum() == observed.sum()


def test_chunk_splitting_gives_identical_sums():
    frames = oracle_traversal(road_elements(False), road_elements(True), seed=3,
                              poses=poses_along(60, 120, 2.0))
    a = cell_evidence(frames)
    b = cell_evidence(frames, EvidenceConfig(chunk_frames=7, max_dense_cells=20_000))
    np.testing.assert_array_equal(a.tile_id, b.tile_id)
    np.testing.assert_array_equal(a.cell, b.cell)
    np.testing.assert_allclose(a.mean_err, b.mean_err, atol=1e-5)
    np.testing.assert_allclose(a.tile_err_mass, b.tile_err_mass, rtol=1e-4)


def test_bad_frame_is_rejected_with_its_index():
    frames = [_frame((0.0, 0.0, 0.0), 0.2, 0.2), _frame((1.0, 0.0, 0.0), 0.2, 0.2)]
    frames[1].pace_probs[2] = 0.5  # probabilities of frame 1 now sum to 0.9
    with pytest.raises(ValueError, match="frame 1"):
        cell_evidence(frames)


def test_pace_labels_follow_eq2():
    t = np.zeros((3, 2, 3), np.uint8)
    p = np.zeros((3, 2, 3), np.uint8)
    t[0, 0, 0] = p[0, 0, 0] = 1  # both divider: reliable
    p[1, 0, 1] = 1  # prior crossing, truth nothing: erroneous
    t[2, 0, 2] = 1  # truth boundary the prior lacks: erroneous
    t[0, 1, 0], p[2, 1, 0] = 1, 1  # different classes: erroneous
    lab = pace_labels(t, p)
    np.testing.assert_array_equal(lab, [[0, 1, 1], [1, 2, 2]])


@pytest.fixture(scope="module")
def deleted_crosswalk_evidence():
    frames = oracle_traversal(road_elements(crosswalk=False), road_elements(crosswalk=True), seed=11)
    return traversal_evidence(frames)


def _share(ev, i):
    return ev.tile_err_mass[i] / (ev.tile_err_mass[i] + ev.tile_rel_mass[i])


def test_deleted_crosswalk_raises_the_erroneous_share_of_its_tiles_only(deleted_crosswalk_evidence):
    ev = deleted_crosswalk_evidence
    xw_tiles = set(tiles.tiles_for_bbox(*CROSSWALK.bounds).tolist())
    thr = DecisionConfig().vote_share
    for i, t in enumerate(ev.tile_ids):
        if int(t) in xw_tiles:
            assert _share(ev, i) > 1.5 * thr and ev.tile_err_mass[i] > DecisionConfig().min_err_mass
        else:
            assert _share(ev, i) < thr
    assert ev.tile_prior_occupied.sum() > 0


def test_local_map_merges_frames_into_one_line_per_element(deleted_crosswalk_evidence):
    obs = deleted_crosswalk_evidence.observations
    assert sorted(o.cls for o in obs) == [0, 0, 2, 2]  # no crossing in the true world, no spurious tracks
    for o in obs:
        xs, ys = np.asarray(o.geom.coords).T
        assert xs.min() < 35 and xs.max() > 215  # driven 60..190, seen +-30 m
        true_y = min((1.75, -1.75, 5.25, -5.25), key=lambda v: abs(v - ys.mean()))
        assert np.abs(ys - true_y).max() < 0.3
        assert np.abs(ys - true_y).mean() < 0.08


def test_local_map_keeps_a_crossing_as_one_polygon():
    frames = oracle_traversal(road_elements(True), road_elements(True), seed=5)
    obs = local_map(frames)
    xw = [o for o in obs if o.cls == 1]
    assert len(xw) == 1
    g = xw[0].geom
    assert g.intersection(CROSSWALK).area / g.union(CROSSWALK).area > 0.85
    assert xw[0].tile_id in set(tiles.tiles_for_bbox(*CROSSWALK.bounds).tolist())


def test_oracle_is_deterministic_and_noise_is_configurable():
    a = oracle_traversal(road_elements(False), road_elements(True), seed=2, poses=poses_along(60, 66, 2.0))
    b = oracle_traversal(road_elements(False), road_elements(True), seed=2, poses=poses_along(60, 66, 2.0))
    np.testing.assert_array_equal(a[0].pace_probs, b[0].pace_probs)
    clean = oracle_traversal(road_elements(True), road_elements(True), seed=2, poses=poses_along(110, 116, 2.0),
                             config=OracleConfig(flip_rate=0.0, logit_noise_sigma=0.0, drop_rate=0.0,
                                                 false_positive_rate=0.0, vector_jitter_sigma=0.0,
                                                 vector_offset_sigma=0.0))
    assert clean[0].pace_probs[1].max() < 0.05  # prior == truth: nothing erroneous
    assert len(clean[0].vectors) == 5
    with pytest.raises(ValueError, match="flip_rate"):
        OracleConfig(flip_rate=1.5)
