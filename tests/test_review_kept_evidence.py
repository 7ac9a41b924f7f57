"""The review of an applied patch shows the evidence it was built from (issue 29), kept when the tile's evidence is
reset (`changedet.patches.kept_evidence`): after auto-apply the morning review's heat-map and drives panels were
empty, because applying a patch resets its tiles' cell evidence and observations."""

from __future__ import annotations

import shutil

import matplotlib.image as mpimg
import numpy as np
import pytest
import review_scenario as S

from changedet import decide
from changedet.patches.kept_evidence import kept_tiles
from changedet.patches.lifecycle import apply_patch, load_patch, rollback_patch
from changedet.patches.review import ReviewConfig, error_raster, frame_observations, patch_frame, render_patch
from mapstore.store import MapStore

PATCH = "P2"  # approved, tile (1, 0): adds the new divider (tests/review_scenario.py)
PANEL_TOL = 0.01  # mean absolute RGB difference between two drawings of the same panel (anti-aliasing only)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    return S.make_store(tmp_path_factory.mktemp("kept") / "review.db")


@pytest.fixture()
def db(scenario, tmp_path):
    p = tmp_path / "review.db"
    shutil.copy(scenario, p)
    return p


def _evidence(store: MapStore, patch_id: str):
    p = load_patch(store, patch_id)
    frame = patch_frame(p, ReviewConfig().margin_m)
    heat, _ = error_raster(store, p.region, frame, p)
    obs = frame_observations(store, p.region, frame, None, p)
    return p, frame, heat, sorted(o.obs_id for o in obs)


def _in_tile(store: MapStore, table: str) -> int:
    return store.con.execute(f"SELECT count(*) FROM {table} WHERE tile_id = ?", [S.T10]).fetchone()[0]


def _drives_panel(path) -> np.ndarray:
    img = mpimg.imread(path)[..., :3]  # (H, W, 3)
    h, w = img.shape[:2]
    return img[h // 2:, : w // 3]  # bottom left of 2 x 3: the drives' observations and their fusion


def test_applied_patch_review_keeps_its_heat_map_and_drives(db, tmp_path):
    with MapStore.open(db) as store:
        _, frame, heat0, obs0 = _evidence(store, PATCH)
        render_patch(store, load_patch(store, PATCH), tmp_path / "before.png")
        assert np.isfinite(heat0).sum() > 0 and obs0
        apply_patch(store, PATCH)
        # the live evidence of the patched tile is gone (the next nights start afresh) ...
        assert _in_tile(store, "cell_evidence") == 0 and _in_tile(store, "observations") == 0
        live, _ = error_raster(store, S.REGION, frame)
        assert np.isfinite(live).sum() < np.isfinite(heat0).sum()
        # ... but the review of the applied patch draws what it was built from
        p, _, heat1, obs1 = _evidence(store, PATCH)
        assert p.status == "applied" and kept_tiles(store, PATCH) == [S.T10]
        np.testing.assert_array_equal(heat1, heat0)
        assert obs1 == obs0
        render_patch(store, p, tmp_path / "after.png")
    diff = np.abs(_drives_panel(tmp_path / "before.png") - _drives_panel(tmp_path / "after.png")).mean()
    assert diff < PANEL_TOL, f"the drives panel changed after apply (mean |diff| {diff:.3f})"


def test_kept_evidence_survives_later_resets_and_new_nights(db):
    with MapStore.open(db) as store:
        _, _, heat0, obs0 = _evidence(store, PATCH)
        apply_patch(store, PATCH)
        decide.reset_tiles(store, S.REGION, [S.T10])  # a delivery that moves the tile's map resets it again
        store.con.execute("INSERT INTO observations SELECT region, obs_id || '-later', 'later-log', cls, wkb, xmin, "
                          "ymin, xmax, ymax, score, tile_id FROM patch_observations").fetchall()  # a later night
        rollback_patch(store, PATCH)  # resets the tile once more; the first copy stays
        _, _, heat1, obs1 = _evidence(store, PATCH)
        np.testing.assert_array_equal(heat1, heat0)
        assert obs1 == obs0  # the later night's observations on the patched map are not mixed in


def test_a_pending_patch_is_drawn_from_the_live_evidence(db):
    with MapStore.open(db) as store:
        _, frame, heat, obs = _evidence(store, "P1")  # needs review: nothing kept
        assert kept_tiles(store, "P1") == []
        live, _ = error_raster(store, S.REGION, frame)
        np.testing.assert_array_equal(heat, live)
        assert obs == sorted(o.obs_id for o in frame_observations(store, S.REGION, frame, None))
