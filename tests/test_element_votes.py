"""Element votes (changedet.decide, `elem_vote_share`): what PACE says on a prior crossing's own cells, per
traversal (changedet.evidence.vectors -> element_traversals), and the tiles it turns `changed` when the tile's
erroneous share is diluted by the lines around the crossing."""

from __future__ import annotations

from dataclasses import replace
from datetime import datetime, timedelta

import numpy as np
import pytest
from evidence_world import CROSSWALK, oracle_traversal, road_elements, store_at_migration
from shapely.geometry import LineString

import sql as sql_files
from changedet.decide import (
    MODEL_DECISION,
    DecisionConfig,
    decide_tiles,
    element_shares,
    tiles_in_state,
    traversal_votes,
)
from changedet.evidence.ingest import IngestMeta, ingest_traversal
from changedet.evidence.traversal import traversal_evidence
from changedet.evidence.vectors import own_points, vector_disagreement
from mapstore import tiles
from mapstore.crs import tmerc_region
from mapstore.elements import MapElement
from mapstore.store import MapStore

T0 = datetime(2024, 5, 1, 8, 0)
ELEM_ONLY = replace(DecisionConfig(), vote_share=1.0, elem_vote_share=0.6)  # no tile share can vote: elements alone


def _crossing_share(ev) -> float:
    e = ev.elements
    at = e.element_id == "xwalk"
    err, rel = e.err_m[at].sum(), e.rel_m[at].sum()
    return float(err / (err + rel))


def test_own_points_leave_out_where_another_element_is_near():
    line = np.column_stack([np.arange(0.0, 10.5, 0.5), np.zeros(21)])  # (21, 2) along y = 0
    other = np.array([[5.0, 0.5]])  # another element 0.5 m beside x = 5
    own = own_points(np.vstack([line, other]), np.array([0] * 21 + [1]), margin=0.75)
    near = np.hypot(line[:, 0] - 5.0, line[:, 1] - 0.5) <= 0.75
    np.testing.assert_array_equal(own[:21], ~near)
    assert not own[21] and near.sum() == 3


def test_deleted_crossing_reads_erroneous_on_its_own_cells_and_a_painted_one_reliable():
    prior = road_elements(True)
    gone = traversal_evidence(oracle_traversal(road_elements(False), prior, seed=31))
    vector_disagreement(gone, prior, gone.observations)
    kept = traversal_evidence(oracle_traversal(prior, prior, seed=32))
    vector_disagreement(kept, prior, kept.observations)
    assert _crossing_share(gone) >= 0.8 and _crossing_share(kept) <= 0.1
    # the crossing's own length leaves out where it meets the dividers and runs beside the kerbs (~12 of 28 m)
    xw = gone.elements.element_id == "xwalk"
    assert 0 < (gone.elements.err_m[xw] + gone.elements.rel_m[xw]).sum() < gone.elements.seen_m[xw].sum()
    assert set(gone.elements.cls[xw].tolist()) == {1}


def _drive(store, world, prior, seeds):
    for k, seed in enumerate(seeds):
        ev = traversal_evidence(oracle_traversal(world, prior, seed=seed))
        vector_disagreement(ev, prior, ev.observations)
        ingest_traversal(store, "road", f"log-{seed}", ev, IngestMeta(T0 + timedelta(days=k)))


@pytest.mark.parametrize("deleted", [True, False])
def test_crossing_element_votes_turn_its_tiles_changed_and_nothing_else(tmp_path, deleted):
    """Three drives: with the tile share unable to vote, the deleted crossing's tiles become `changed` through
    its own cells alone; off (the oracle preset), or where the crossing is still painted, nothing does."""
    prior = road_elements(True)
    with MapStore.open(tmp_path / "s.duckdb") as store:
        store.add_region(tmerc_region("road", 24.94, 60.17))
        _drive(store, road_elements(not deleted), prior, (40, 41, 42))
        stored = store.con.execute("SELECT count(*), min(cls), max(cls) FROM element_traversals "
                                   "WHERE element_id = 'xwalk'").fetchone()
        assert stored[0] >= 3 and stored[1] == stored[2] == 1
        decide_tiles(store, "road", ELEM_ONLY)
        changed = tiles_in_state(store, "road", "changed")
        xw = set(tiles.tiles_for_bbox(*CROSSWALK.bounds).tolist())
        assert (changed == xw) if deleted else not changed
        decide_tiles(store, "road", replace(ELEM_ONLY, elem_vote_share=None))
        assert not tiles_in_state(store, "road", "changed")
        # what a map-ops engineer reads: the crossing's pooled own-cell share per tile (sql/views/06)
        rows = store.con.execute("SELECT traversals, cls, err_share, max_traversal_err_share FROM element_evidence "
                                 "WHERE element_id = 'xwalk'").fetchall()
        assert rows and all(t == 3 and c == 1 for t, c, _, _ in rows)
        assert all((share >= 0.8) if deleted else (share <= 0.1) for _, _, share, _ in rows)


def test_element_vote_floors():
    cells, err, rel = np.full(4, 5000), np.full(4, 0.5), np.full(4, 99.5)  # tile share 0.005, mass 0.5: no tile vote
    share = np.array([0.0, 0.59, 0.6, 0.9])
    cfg = replace(MODEL_DECISION, elem_vote_share=0.6)
    votes, valid = traversal_votes(cells, err, rel, cfg, elem_share=share)
    np.testing.assert_array_equal(votes, [False, False, True, True])
    assert valid.all()
    votes, _ = traversal_votes(cells, err, rel, replace(cfg, elem_vote_share=None), elem_share=share)
    assert not votes.any()
    votes, valid = traversal_votes(np.full(4, 100), err, rel, cfg, elem_share=share)  # too little seen to vote
    assert not votes.any() and not valid.any()
    for bad in (0.0, 1.5):
        with pytest.raises(ValueError, match="elem_vote_share"):
            DecisionConfig(elem_vote_share=bad)
    with pytest.raises(ValueError, match="elem_min_mass"):
        DecisionConfig(elem_min_mass=-1.0)


def test_stores_made_before_element_pace_upgrade_and_vote_nothing(tmp_path):
    path = tmp_path / "old.duckdb"
    con = store_at_migration(path, 4)
    con.execute("INSERT INTO tile_traversals (region, tile_id, log_id, cells_observed, prior_occupied, err_mass, "
                "rel_mass, observed_at) VALUES ('road', 7, 'old-log', 4000, 600, 3.0, 300.0, ?)", [datetime(2024, 5, 1)])
    con.execute("INSERT INTO element_traversals VALUES ('road', 7, 'xw', 'old-log', 20.0, 0.0)")
    con.close()
    with MapStore.open(path) as store:
        assert store.schema_version() == sql_files.latest_version() >= 5
        row = store.con.execute("SELECT cls, err_m, rel_m FROM element_traversals").fetchone()
        assert row == (None, 0.0, 0.0)
        np.testing.assert_array_equal(element_shares(store, "road", np.array([7]), np.array(["old-log"]), ELEM_ONLY),
                                      [0.0])
        decide_tiles(store, "road", ELEM_ONLY)
        assert not tiles_in_state(store, "road", "changed")


def test_a_line_element_is_not_voted_on_unless_its_class_is_named(tmp_path):
    """Only crossings vote by default: a divider whose own cells read erroneous is left to the tile share."""
    prior = road_elements(False) + [MapElement("gone_line", 0, LineString([(110.0, 3.4), (140.0, 3.4)]))]
    with MapStore.open(tmp_path / "s.duckdb") as store:
        store.add_region(tmerc_region("road", 24.94, 60.17))
        _drive(store, road_elements(False), prior, (50, 51, 52))
        tid, logs = zip(*store.con.execute("SELECT tile_id, log_id FROM tile_traversals").fetchall())
        tid, logs = np.array(tid), np.array(logs)
        assert element_shares(store, "road", tid, logs, ELEM_ONLY).max() == 0.0
        lines = element_shares(store, "road", tid, logs, replace(ELEM_ONLY, elem_classes=(0,)))
        assert lines.max() >= 0.8
