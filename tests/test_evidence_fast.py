"""The optimised evidence paths against straightforward references on random inputs.

`changedet.evidence.traversal.cell_evidence` (separable float32 cell index, one scatter per frame, tile
blocks instead of a sort) is compared with a per-sample float64 reference (every BEV cell centre
through `ego_to_region`, `tiles.cell_of`, `np.add.at`); its fast frame check with
`FrameOutputs.validate`; and the numpy pre-grouping of `changedet.evidence.ingest` with a dict.
"""

from __future__ import annotations

import dataclasses
from datetime import datetime, timedelta

import numpy as np
import pytest
import torch

from changedet.evidence import ingest
from changedet.evidence.ingest import IngestMeta
from changedet.evidence.traversal import EvidenceConfig, TraversalEvidence, cell_evidence
from changedet.frames.outputs import FrameOutputs, FrameVector
from mapstore import tiles
from mapstore.window import ego_to_region
from models.bev import DEFAULT_GRID

H, W = DEFAULT_GRID.shape
AMBIGUOUS_CELLS = 2e-4  # samples this close to a cell edge may fall either side in float32 (~6e-5 at 1,000 cells)


def _random_frames(rng: np.random.Generator, n: int) -> list[FrameOutputs]:
    """Frames scattered over ~300 m around negative and positive coordinates, any yaw."""
    frames = []
    base = np.array([-120.0, 37.0])
    for _ in range(n):
        xy = base + rng.uniform(-150.0, 150.0, 2)
        p = rng.dirichlet([0.6, 0.4, 2.0], size=(H, W)).astype(np.float32).transpose(2, 0, 1).copy()  # (3, H, W)
        p[2] = 1.0 - p[0] - p[1]
        observed = rng.random((H, W)) > 0.2 if rng.random() < 0.7 else np.ones((H, W), bool)
        frames.append(FrameOutputs(pose=(float(xy[0]), float(xy[1]), float(rng.uniform(-np.pi, np.pi))),
                                   pace_probs=p, observed=observed, prior_occupied=rng.random((H, W)) < 0.1))
    return frames


def _reference(frames: list[FrameOutputs]) -> tuple[dict, set]:
    """Per (tile_id, cell): [samples, sum rel, sum err, sum empty, prior samples]; and ambiguous cells."""
    centres = DEFAULT_GRID.cell_centres().reshape(-1, 2)  # (H*W, 2) ego metres
    tid_all, cell_all, vals = [], [], []
    ambiguous: set[tuple[int, int]] = set()
    for f in frames:
        g = ego_to_region(centres, *f.pose)[f.observed.ravel()]  # (N, 2) float64, observed samples
        obs = f.observed.ravel()
        tid, cell = tiles.cell_of(g[:, 0], g[:, 1])
        q = g / tiles.CELL_SIZE
        near = g[(np.abs(q - np.rint(q)) < AMBIGUOUS_CELLS).any(axis=1)]  # (A, 2) samples on a cell edge
        for dx, dy in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):  # the cells on both sides of the edge
            d = 2 * AMBIGUOUS_CELLS * tiles.CELL_SIZE
            t2, c2 = tiles.cell_of(near[:, 0] + dx * d, near[:, 1] + dy * d)
            ambiguous |= set(zip(t2.tolist(), c2.tolist()))
        tid_all.append(tid)
        cell_all.append(cell)
        p = f.pace_probs.reshape(3, -1)[:, obs].astype(np.float64)
        vals.append(np.vstack([np.ones(obs.sum()), p, f.prior_occupied.ravel()[obs]]))
    tid, cell = np.concatenate(tid_all), np.concatenate(cell_all)
    v = np.concatenate(vals, axis=1)
    keys, inv = np.unique(np.stack([tid, cell], axis=1), axis=0, return_inverse=True)
    sums = np.zeros((len(keys), 5))
    np.add.at(sums, inv.ravel(), v.T)
    return {(int(t), int(c)): s for (t, c), s in zip(keys, sums)}, ambiguous


@pytest.mark.parametrize("config", [EvidenceConfig(), EvidenceConfig(chunk_frames=5, max_dense_cells=30_000)])
def test_cell_sums_match_a_per_sample_reference(config):
    torch.set_num_threads(1)
    rng = np.random.default_rng(7)
    frames = _random_frames(rng, 12)
    ev = cell_evidence(frames, config)
    unchecked = cell_evidence(frames, dataclasses.replace(config, validate_frames=False))
    for name in ("tile_id", "cell", "mean_rel", "mean_err", "samples", "tile_err_mass"):  # same without validation
        np.testing.assert_array_equal(getattr(unchecked, name), getattr(ev, name))
    ref, ambiguous = _reference(frames)
    got = {(int(t), int(c)): i for i, (t, c) in enumerate(zip(ev.tile_id, ev.cell))}
    assert ev.samples.sum() == sum(int(f.observed.sum()) for f in frames)
    assert set(got) - ambiguous == set(ref) - ambiguous
    assert len(ambiguous) < 0.01 * len(ref)  # the comparison below covers nearly every cell
    keys = [k for k in ref if k not in ambiguous]
    assert len(keys) >= 0.98 * len(ref)
    i = np.array([got[k] for k in keys])
    s = np.array([ref[k] for k in keys])  # (K, 5) samples, sums of rel / err / empty, prior samples
    np.testing.assert_array_equal(ev.samples[i], s[:, 0])
    np.testing.assert_allclose(np.stack([ev.mean_rel[i], ev.mean_err[i], ev.mean_empty[i]], 1),
                               s[:, 1:4] / s[:, :1], atol=2e-6)
    np.testing.assert_array_equal(ev.prior_occupied[i], s[:, 4] / s[:, 0] >= config.prior_min_share)
    # rows sorted by (tile_id, cell), one per cell, and the tile summaries are per-tile sums of them
    order = np.lexsort((ev.cell, ev.tile_id))
    np.testing.assert_array_equal(order, np.arange(ev.cells))
    assert len(set(got)) == ev.cells
    np.testing.assert_array_equal(ev.tile_ids, np.unique(ev.tile_id))
    occupied = ((ev.prior_occupied | (ev.mean_rel.astype(np.float64) + ev.mean_err >= config.occupied_min_mass))
                & (ev.samples >= config.occupied_min_samples))
    err_dom = ev.mean_err.astype(np.float64) >= config.err_dominance * ev.mean_rel
    for j, t in enumerate(ev.tile_ids):
        m = ev.tile_id == t
        assert ev.tile_cells_observed[j] == m.sum()
        assert ev.tile_prior_occupied[j] == ev.prior_occupied[m].sum()
        np.testing.assert_allclose(ev.tile_err_mass[j], ev.mean_err[m & occupied & err_dom].sum(), rtol=1e-5, atol=1e-4)
        np.testing.assert_allclose(ev.tile_rel_mass[j], ev.mean_rel[m & occupied & ~err_dom].sum(), rtol=1e-5, atol=1e-4)


def _good_frame(x: float = 0.0) -> FrameOutputs:
    p = np.full((3, H, W), 1.0 / 3.0, np.float32)
    return FrameOutputs(pose=(x, 0.0, 0.0), pace_probs=p, observed=np.ones((H, W), bool),
                        prior_occupied=np.zeros((H, W), bool),
                        vectors=[FrameVector(0, np.array([[0.0, 1.0], [10.0, 1.0]]), 0.9)])


def _broken(kind: str) -> FrameOutputs:
    f = _good_frame()
    if kind == "nan_prob":
        f.pace_probs[0, 5, 5] = np.nan
    elif kind == "sum":
        f.pace_probs[2, 7, 3] = 0.1
    elif kind == "negative":
        f.pace_probs[1, 0, 0] = -0.5
    elif kind == "observed_dtype":
        f.observed = np.ones((H, W), np.uint8)
    elif kind == "prior_shape":
        f.prior_occupied = np.zeros((H, W + 1), bool)
    elif kind == "shape":
        f.pace_probs = np.full((3, H, W - 1), 1.0 / 3.0, np.float32)
    elif kind == "vector_nan":
        f.vectors = [FrameVector(0, np.array([[0.0, 1.0], [np.nan, 1.0]]), 0.9)]
    elif kind == "vector_class":
        f.vectors = [FrameVector(7, np.array([[0.0, 1.0], [3.0, 1.0]]), 0.9)]
    elif kind == "pose_nan":
        f.pose = (0.0, float("nan"), 0.0)
    elif kind == "pose_short":
        f.pose = (0.0, 1.0)
    return f


@pytest.mark.parametrize("kind", ["nan_prob", "sum", "negative", "observed_dtype", "prior_shape", "shape",
                                  "vector_nan", "vector_class", "pose_nan", "pose_short"])
def test_bad_frames_raise_the_validators_error_naming_the_first_bad_frame(kind):
    frames = [_good_frame(float(i)) for i in range(20)]
    frames[17] = _broken(kind)
    with pytest.raises(ValueError) as want:
        frames[17].validate("frame 17")
    with pytest.raises(ValueError) as got:
        cell_evidence(frames)
    assert str(got.value) == str(want.value)
    frames[18] = _broken("sum")  # a later bad frame in the same chunk does not mask the first
    with pytest.raises(ValueError, match="^frame 17: "):
        cell_evidence(frames)


def test_pace_probs_in_float64_are_accepted_like_float32():
    a = [_good_frame(float(i)) for i in range(3)]
    b = [_good_frame(float(i)) for i in range(3)]
    for f in b:
        f.pace_probs = f.pace_probs.astype(np.float64)
    ea, eb = cell_evidence(a), cell_evidence(b)
    np.testing.assert_array_equal(ea.cell, eb.cell)
    np.testing.assert_array_equal(ea.mean_rel, eb.mean_rel)


def _evidence(rng, tile_ids, n) -> TraversalEvidence:
    tid = rng.choice(tile_ids, n)
    cell = rng.integers(0, tiles.CELLS_IN_TILE, n).astype(np.int32)
    order = np.lexsort((cell, tid))
    f32 = lambda: rng.random(n).astype(np.float32)
    z = np.zeros(0)
    return TraversalEvidence(frames=1, tile_id=tid[order], cell=cell[order], mean_rel=f32(), mean_err=f32(),
                             mean_empty=f32(), prior_occupied=np.zeros(n, bool), samples=np.ones(n, np.int32),
                             tile_ids=np.unique(tid), tile_cells_observed=np.zeros(0, np.int32),
                             tile_prior_occupied=np.zeros(0, np.int32), tile_err_mass=z, tile_rel_mass=z)


def test_ingest_pregrouping_matches_a_dict_reference():
    rng = np.random.default_rng(3)
    ids = tiles.tile_id(np.array([-3, -3, 0, 5, 2**20]), np.array([7, -2, 0, 5, -(2**20)]))
    evs = [_evidence(rng, ids, n) for n in (1500, 2500, 1, 2000)]
    evs[1].tile_id[-1], evs[1].cell[-1] = evs[1].tile_id[0], evs[1].cell[0]  # a duplicate key inside one log
    t0 = datetime(2024, 5, 1)
    batch = [(f"log-{i}", e, IngestMeta(t0 - timedelta(hours=i))) for i, e in enumerate(evs)]  # later logs older
    table = ingest._cells_table(batch).to_pydict()
    ref: dict[tuple[int, int], list] = {}
    for _, e, m in batch:
        for t, c, r, er, em in zip(e.tile_id, e.cell, e.mean_rel, e.mean_err, e.mean_empty):
            row = ref.setdefault((int(t), int(c)), [0, 0.0, 0.0, 0.0, m.observed_at])
            row[0] += 1
            row[1] += float(r)
            row[2] += float(er)
            row[3] += float(em)
            row[4] = max(row[4], m.observed_at)
    keys = list(zip(table["tile_id"], table["cell"]))
    assert keys == sorted(ref)
    for i, k in enumerate(keys):
        want = ref[k]
        assert table["traversals"][i] == want[0]
        assert table["mean_rel"][i] == pytest.approx(want[1], abs=1e-12)
        assert table["mean_err"][i] == pytest.approx(want[2], abs=1e-12)
        assert table["mean_empty"][i] == pytest.approx(want[3], abs=1e-12)
        assert table["last_seen"][i] == want[4]


def test_sensor_coverage_fills_the_gaps_between_lidar_rings_not_the_shadows():
    from changedet.frames.network import sensor_coverage

    hits = np.zeros((60, 40), dtype=bool)
    hits[::2, :] = True  # a return on every other row, as far rings thin out
    hits[20:40, 10:30] = False  # a 20 x 20 cell shadow behind a vehicle
    cov = sensor_coverage(hits, 1)
    assert cov[1:19].all()  # a one-cell gap between returns is covered
    assert not cov[24:36, 14:26].any()  # the shadow stays unobserved
    assert (cov >= hits).all() and np.array_equal(sensor_coverage(hits, 0), hits)
    with pytest.raises(ValueError):
        sensor_coverage(hits, -1)
