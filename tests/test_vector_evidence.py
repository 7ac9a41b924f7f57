"""Vector evidence (changedet.evidence.vectors): a traversal's local map diffed against the prior per tile,
stored beside the PACE masses, and the vector votes of the network preset (changedet.decide)."""

from __future__ import annotations

from dataclasses import replace
from datetime import datetime, timedelta

import numpy as np
import pytest
import shapely
from evidence_world import CROSSWALK, oracle_traversal, road_elements, store_at_migration
from shapely.geometry import LineString, Polygon

import sql as sql_files
from changedet.decide import DecisionConfig, decide_tiles, tiles_in_state, traversal_votes, vector_votes
from changedet.evidence.ingest import IngestMeta, ingest_traversal
from changedet.evidence.traversal import EvidenceConfig, traversal_evidence
from changedet.evidence.vectors import outlines, sample_points, vector_disagreement
from mapstore import tiles
from mapstore.crs import tmerc_region
from mapstore.elements import MapElement
from mapstore.store import MapStore

VEC = replace(DecisionConfig(), vec_min_m=10.0, vec_share=0.1)  # vector votes on (the oracle's floors are off)
NEW_XWALK = Polygon([(160.0, -5.0), (164.0, -5.0), (164.0, 5.0), (160.0, 5.0)])  # painted since the map was made


def _tile_rows(ev, geom):
    """Rows of ev's tiles that the geometry touches."""
    ids = set(tiles.tiles_for_bbox(*geom.bounds).tolist())
    return np.array([int(t) in ids for t in ev.tile_ids])


@pytest.fixture(scope="module")
def same_world():
    """Prior = world: the oracle drives the unchanged road."""
    prior = road_elements(True)
    frames = oracle_traversal(prior, prior, seed=3)
    ev = traversal_evidence(frames)
    return vector_disagreement(ev, prior, ev.observations), prior


def test_sample_points_cover_lines_and_outlines_with_their_length():
    pts, w, owner = sample_points([LineString([(0, 0), (10, 0)]), CROSSWALK], 0.5)
    assert np.isclose(w[owner == 0].sum(), 10.0) and np.isclose(w[owner == 1].sum(), 28.0)  # 4 m x 10 m outline
    assert np.abs(pts[owner == 0, 1]).max() == 0 and pts[owner == 0, 0].min() == 0 and pts[owner == 0, 0].max() == 10


def test_sample_points_of_a_clipped_line_stay_on_its_parts():
    from shapely.geometry import MultiLineString

    two = MultiLineString([[(0, 0), (4, 0), (4, 3)], [(100, 50), (100, 60)]])  # a bend, and a part far away
    pts, w, owner = sample_points([two], 0.5)
    assert np.isclose(w.sum(), 17.0) and set(owner) == {0}
    assert shapely.distance(shapely.points(pts), two).max() < 1e-9  # nothing on the 100 m between the parts
    outline = outlines([CROSSWALK], (122.0, -10.0, 200.0, 10.0))[0]  # the crossing's outline cut by a box
    assert np.isclose(outline.length, 2 + 10 + 2)


def test_unchanged_road_disagrees_nowhere(same_world):
    ev, _ = same_world
    assert ev.tile_vec_prior_m.sum() > 300  # four lines along the ~85 m the whole window swept (not its ends)
    assert ev.tile_vec_missing_m.sum() < 0.01 * ev.tile_vec_prior_m.sum()
    assert ev.tile_vec_new_m.sum() < 0.01 * ev.tile_vec_prior_m.sum()
    assert not vector_votes(ev.vec("prior"), ev.vec("missing"), ev.vec("new"), VEC).any()


def test_deleted_crosswalk_is_missing_in_its_tiles_only():
    prior = road_elements(True)
    frames = oracle_traversal(road_elements(False), prior, seed=11)
    ev = traversal_evidence(frames)
    vector_disagreement(ev, prior, ev.observations)
    at = _tile_rows(ev, CROSSWALK)
    assert 0.8 * 28.0 <= ev.tile_vec_missing_m[at].sum() <= 28.0 + 1e-6  # the whole outline went unseen
    assert ev.tile_vec_missing_m[~at].sum() < 2.0
    assert ev.tile_vec_new_m.sum() < 2.0
    votes = vector_votes(ev.vec("prior"), ev.vec("missing"), ev.vec("new"), VEC)
    assert votes[at].any() and not votes[~at].any()


def test_inserted_crosswalk_is_new_in_its_tiles_only():
    world = road_elements(True) + [MapElement("new", 1, NEW_XWALK)]
    prior = road_elements(True)
    frames = oracle_traversal(world, prior, seed=12)
    ev = traversal_evidence(frames)
    vector_disagreement(ev, prior, ev.observations)
    at = _tile_rows(ev, NEW_XWALK)
    assert ev.tile_vec_new_m[at].sum() >= 0.8 * 28.0
    assert ev.tile_vec_new_m[~at].sum() < 2.0 and ev.tile_vec_missing_m.sum() < 2.0


def test_unseen_prior_is_not_missing(same_world):
    """A prior line far outside the drive's view, or one in cells seen only at a window's edge, is no evidence."""
    ev, prior = same_world
    far = MapElement("far", 0, LineString([(100.0, 40.0), (150.0, 40.0)]))  # 40 m to the side: never in view
    ev2 = vector_disagreement(ev, prior + [far], ev.observations)
    assert ev2.tile_vec_missing_m.sum() < 0.01 * ev2.tile_vec_prior_m.sum()
    strict = vector_disagreement(ev, prior, ev.observations, EvidenceConfig(vec_seen_share=10.0))
    assert strict.tile_vec_prior_m.sum() == 0 and strict.tile_vec_missing_m.sum() == 0


def test_vector_votes_are_off_unless_the_preset_sets_a_floor():
    prior_m, missing_m, new_m = np.array([100.0, 100.0, 0.0]), np.array([28.0, 2.0, 0.0]), np.array([0.0, 0.0, 28.0])
    assert not vector_votes(prior_m, missing_m, new_m, DecisionConfig()).any()  # oracle defaults: off
    cfg = replace(DecisionConfig(), vec_min_m=10.0, vec_share=0.1)
    np.testing.assert_array_equal(vector_votes(prior_m, missing_m, new_m, cfg), [True, False, True])
    # a tile with no occupied PACE mass (empty prior, a crossing painted there) votes through its vectors
    cells, err, rel = np.full(3, 5000), np.zeros(3), np.zeros(3)
    votes, valid = traversal_votes(cells, err, rel, cfg, vectors=(prior_m, missing_m, new_m))
    np.testing.assert_array_equal(votes, [True, False, True])
    np.testing.assert_array_equal(valid, [True, False, True])
    votes, valid = traversal_votes(cells, err, rel, DecisionConfig(), vectors=(prior_m, missing_m, new_m))
    assert not votes.any() and not valid.any()
    with pytest.raises(ValueError, match="vec_min_m"):
        DecisionConfig(vec_min_m=0.0)


def test_vector_evidence_is_stored_summarised_and_votes_in_the_network_preset(tmp_path):
    """Three drives past a deleted crosswalk: the vector columns reach tile_traversals and the summary view,
    and with vector votes on the crosswalk's tiles become `changed` although their PACE floors are not met."""
    prior = road_elements(True)
    t0 = datetime(2024, 5, 1, 8, 0)
    with MapStore.open(tmp_path / "s.duckdb") as store:
        store.add_region(tmerc_region("road", 24.94, 60.17))
        for k in range(3):
            ev = traversal_evidence(oracle_traversal(road_elements(False), prior, seed=20 + k))
            vector_disagreement(ev, prior, ev.observations)
            ingest_traversal(store, "road", f"log-{k}", ev, IngestMeta(t0 + timedelta(days=k)))
        missing = store.con.execute("SELECT sum(vec_missing_m) FROM tile_traversals").fetchone()[0]
        assert missing >= 3 * 0.8 * 28.0
        view = store.con.execute("SELECT sum(vec_missing_m), sum(vec_prior_m) FROM tile_evidence_summary").fetchone()
        assert view[0] == pytest.approx(missing) and view[1] > missing
        xw = set(tiles.tiles_for_bbox(*CROSSWALK.bounds).tolist())
        pace_off = replace(VEC, vote_share=1.0)  # no PACE vote can pass: the vectors decide alone
        decide_tiles(store, "road", pace_off)
        assert tiles_in_state(store, "road", "changed") == xw
        decide_tiles(store, "road", replace(pace_off, vec_min_m=None))
        assert not tiles_in_state(store, "road", "changed")


def test_stores_made_before_vector_evidence_upgrade_with_zeros(tmp_path):
    path = tmp_path / "old.duckdb"
    con = store_at_migration(path, 3)
    con.execute("INSERT INTO tile_traversals VALUES ('road', 7, 'old-log', 4000, 600, 30.0, 300.0, ?)",
                [datetime(2024, 5, 1)])
    con.close()
    with MapStore.open(path) as store:
        assert store.schema_version() == sql_files.latest_version() >= 4
        row = store.con.execute("SELECT err_mass, vec_prior_m, vec_missing_m, vec_new_m FROM tile_traversals").fetchone()
        assert row == (30.0, 0.0, 0.0, 0.0)
        decide_tiles(store, "road", VEC)  # old rows decide as before: no vector vote
