"""Change decisions per tile (Bayesian votes, min traversals, decay, states, reset) and tile metrics."""

from __future__ import annotations

from datetime import datetime, timedelta

import numpy as np
import pytest
from evidence_world import CROSSWALK, oracle_traversal, poses_along, road_elements
from shapely.geometry import LineString, box

from changedet.bench.metrics import (
    MetricsConfig,
    event_detection,
    event_tiles,
    false_update_share,
    tile_scores,
    truth_tiles,
)
from changedet.decide import (
    DecisionConfig,
    decide_tiles,
    reset_tiles,
    tile_coverage,
    tile_posteriors,
    tiles_in_state,
    traversal_votes,
)
from changedet.evidence.ingest import IngestMeta, ingest_traversal
from changedet.evidence.traversal import traversal_evidence
from changedet.frames.oracle import OracleConfig
from mapstore import tiles
from mapstore.crs import tmerc_region
from mapstore.store import MapStore

REGION = "testroad"
T0 = datetime(2024, 5, 1, 8, 0)
XW_TILES = set(tiles.tiles_for_bbox(*CROSSWALK.bounds).tolist())
NOISY = OracleConfig(flip_rate=0.05, temperature=1.5, logit_noise_sigma=0.8, drop_rate=0.15,
                     false_positive_rate=0.5, vector_jitter_sigma=0.1)


@pytest.fixture()
def store(tmp_path):
    st = MapStore.open(tmp_path / "store.duckdb")
    st.add_region(tmerc_region(REGION, 24.94, 60.17))
    yield st
    st.close()


@pytest.fixture(scope="module")
def deleted_crosswalk_drives():
    """Three oracle traversals over a road whose crosswalk was removed (the prior still has it)."""
    return [traversal_evidence(oracle_traversal(road_elements(False), road_elements(True), seed=100 + k,
                                                poses=poses_along(70 + 3 * k, 180, 2.0)))
            for k in range(3)]


def _states(decisions):
    return {d.tile_id: d.state for d in decisions}


# ---- the vote model on hand-made numbers ----

def test_votes_need_enough_view_and_erroneous_share():
    cfg = DecisionConfig()
    votes, valid = traversal_votes(np.array([5000, 5000, 100, 5000]), np.array([20.0, 1.0, 20.0, 20.0]),
                                   np.array([100.0, 100.0, 100.0, 0.0]), cfg)
    np.testing.assert_array_equal(valid, [True, True, False, True])  # 100 cells seen: abstains
    np.testing.assert_array_equal(votes, [True, False, False, True])  # 1/101 is no vote; all-erroneous is
    # a partial view that found nothing abstains; a partial view that found the change still votes
    cov = tile_coverage(np.array([1, 1, 1]), np.array([3000, 1000, 1000]))
    np.testing.assert_allclose(cov, [1.0, 1 / 3, 1 / 3])
    votes, valid = traversal_votes(np.array([3000, 1000, 1000]), np.array([0.0, 0.0, 20.0]),
                                   np.array([100.0, 30.0, 30.0]), cfg, coverage=cov)
    np.testing.assert_array_equal(valid, [True, False, True])
    np.testing.assert_array_equal(votes, [False, False, True])


def test_three_votes_change_a_tile_two_only_make_it_suspect():
    cfg = DecisionConfig()
    tid = np.array([7, 7, 7, 8, 8])
    votes = np.array([True, True, True, True, True])
    valid = np.ones(5, bool)
    tiles_u, post, support, _, state = tile_posteriors(tid, votes, valid, np.zeros(5), cfg)
    assert list(tiles_u) == [7, 8] and list(support) == [3, 2]
    assert list(state) == ["changed", "suspect"]
    # the minimum of independent traversals binds even when the posterior alone would suffice
    lax = DecisionConfig(changed_posterior=0.8)
    _, post, _, _, state = tile_posteriors(tid, votes, valid, np.zeros(5), lax)
    assert post[1] > lax.changed_posterior and state[1] == "suspect"
    _, _, _, _, state = tile_posteriors(tid, votes, valid, np.zeros(5), DecisionConfig(changed_posterior=0.8,
                                                                                      min_traversals=2))
    assert state[1] == "changed"
    # one dissenting traversal out of four still leaves the tile changed; two make it doubtful
    _, post4, _, _, st4 = tile_posteriors(np.full(4, 1), np.array([1, 1, 1, 0], bool), np.ones(4, bool),
                                          np.zeros(4), cfg)
    assert st4[0] == "changed"
    _, post5, _, _, st5 = tile_posteriors(np.full(5, 1), np.array([1, 1, 1, 0, 0], bool), np.ones(5, bool),
                                          np.zeros(5), cfg)
    assert post5[0] < post4[0] and st5[0] != "changed"


def test_old_evidence_weighs_less():
    cfg = DecisionConfig(half_life_days=10.0)
    args = (np.full(3, 1), np.ones(3, bool), np.ones(3, bool))
    _, fresh, _, _, _ = tile_posteriors(*args, np.zeros(3), cfg)
    _, old, _, _, old_state = tile_posteriors(*args, np.full(3, 40.0), cfg)  # four half-lives
    assert old[0] < fresh[0]
    assert old_state[0] != "changed"
    # old positive votes are outweighed by fresh negative ones
    tid = np.full(6, 1)
    votes = np.array([1, 1, 1, 0, 0, 0], bool)
    _, p_old_pos, _, _, _ = tile_posteriors(tid, votes, np.ones(6, bool), np.array([40, 40, 40, 0, 0, 0.0]), cfg)
    _, p_new_pos, _, _, _ = tile_posteriors(tid, votes, np.ones(6, bool), np.array([0, 0, 0, 40, 40, 40.0]), cfg)
    assert p_old_pos[0] < 0.05 < p_new_pos[0]


# ---- end to end on the store with the oracle ----

def test_deleted_crosswalk_suspect_after_two_changed_after_three(store, deleted_crosswalk_drives):
    for k, ev in enumerate(deleted_crosswalk_drives[:2]):
        ingest_traversal(store, REGION, f"drive-{k}", ev, IngestMeta(T0 + timedelta(hours=k)))
    st = _states(decide_tiles(store, REGION))
    assert {st[t] for t in XW_TILES} == {"suspect"}
    ingest_traversal(store, REGION, "drive-2", deleted_crosswalk_drives[2], IngestMeta(T0 + timedelta(hours=2)))
    decisions = decide_tiles(store, REGION)
    st = _states(decisions)
    assert {st[t] for t in XW_TILES} == {"changed"}
    assert all(s == "unchanged" for t, s in st.items() if t not in XW_TILES)
    assert tiles_in_state(store, REGION, "changed") == XW_TILES
    d = next(d for d in decisions if d.tile_id in XW_TILES)
    assert d.support == 3 and d.posterior > 0.9 and d.last_seen == T0 + timedelta(hours=2)


def test_unchanged_road_stays_unchanged_under_oracle_noise(store):
    for k in range(3):  # enough to reach min_traversals
        frames = oracle_traversal(road_elements(True), road_elements(True), seed=200 + k, config=NOISY,
                                  poses=poses_along(60 + 5 * k, 190, 2.0))
        ingest_traversal(store, REGION, f"clean-{k}", traversal_evidence(frames), IngestMeta(T0 + timedelta(days=k)))
    decisions = decide_tiles(store, REGION)
    assert decisions and all(d.state == "unchanged" for d in decisions)
    assert all(d.support == 0 for d in decisions)


def test_reset_clears_evidence_and_marks_patched(store, deleted_crosswalk_drives):
    for k, ev in enumerate(deleted_crosswalk_drives):
        ingest_traversal(store, REGION, f"drive-{k}", ev, IngestMeta(T0 + timedelta(hours=k)))
    decide_tiles(store, REGION)
    assert reset_tiles(store, REGION, XW_TILES) == len(XW_TILES)
    ids = sorted(XW_TILES)
    left = store.con.execute(
        "SELECT (SELECT count(*) FROM cell_evidence WHERE tile_id IN (SELECT unnest(?::BIGINT[]))), "
        "(SELECT count(*) FROM tile_traversals WHERE tile_id IN (SELECT unnest(?::BIGINT[])))", [ids, ids]).fetchall()
    assert left == [(0, 0)]
    assert tiles_in_state(store, REGION, "patched") == XW_TILES
    assert store.con.execute("SELECT count(*) FROM cell_evidence").fetchall()[0][0] > 0  # other tiles kept
    # a clean drive after the patch (the prior now matches the world) keeps the tiles patched
    frames = oracle_traversal(road_elements(False), road_elements(False), seed=300, poses=poses_along(70, 180, 2.0))
    ingest_traversal(store, REGION, "after", traversal_evidence(frames), IngestMeta(T0 + timedelta(days=1)))
    st = _states(decide_tiles(store, REGION))
    assert {st[t] for t in XW_TILES} == {"patched"}


# ---- tile metrics on hand-made cases ----

def test_truth_tiles_from_affected_areas_ignore_buffer_slivers():
    block = box(10, 10, 60, 20).buffer(1.0)  # a changed patch over tiles (0,0) and (1,0)
    line = LineString([(95, 30), (99.5, 30)]).buffer(1.0)  # its 1 m buffer reaches 0.5 m into tile (2,0)
    truth, ignore = truth_tiles([block, line], MetricsConfig())
    t00, t10, t20 = (int(tiles.tile_id(x, 0)) for x in (0, 1, 2))
    assert truth == {t00, t10} and ignore == {t20}
    assert event_tiles([block, line]) == [{t00, t10}, {t10}]


def test_tile_scores_hand_made():
    s = tile_scores(predicted={1, 2, 3, 9}, truth={1, 2, 4}, ignore={9})
    assert (s.tp, s.fp, s.fn) == (2, 1, 1)
    assert s.precision == pytest.approx(2 / 3) and s.recall == pytest.approx(2 / 3) and s.f1 == pytest.approx(2 / 3)
    assert tile_scores(set(), set()).f1 == 1.0
    assert tile_scores(set(), {1}).f1 == 0.0
    assert tile_scores({1}, set()).precision == 0.0


def test_event_recall_and_detection_delay():
    events = [{1}, {2, 3}, {4}]
    traversals = [{1, 2}, {1, 2, 3}, {2, 3}, {1, 3}]
    changed = [set(), {1}, {1, 3}, {1, 3}]
    e = event_detection(events, traversals, changed)
    assert e.delays == [2, 3, None]  # event 1: 2nd traversal over it; event 2: 3rd traversal over {2, 3}
    assert e.recall == pytest.approx(2 / 3) and e.mean_delay == 2.5 and e.median_delay == 2.5
    with pytest.raises(ValueError, match="one entry per traversal"):
        event_detection(events, traversals, changed[:2])


def test_false_update_share():
    assert false_update_share(modified={1, 5, 6}, truth={1, 2}, all_tiles=range(1, 11)) == pytest.approx(2 / 8)
    assert false_update_share(modified=set(), truth={1}, all_tiles={1}) == 0.0
