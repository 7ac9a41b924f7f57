"""The decision preset for network frames (`changedet.decide.MODEL_DECISION`) and where it is chosen.

Fast: hand-made per-(tile, traversal) numbers at the network's measured noise level, no network run."""

from __future__ import annotations

import numpy as np
import pytest

from changedet import decide
from changedet.bench.changes import ChangeBenchConfig
from changedet.decide import MODEL_DECISION, DecisionConfig, tile_posteriors, traversal_votes
from changedet.frames.network import ModelFrameSource
from changedet.frames.sources import make_source
from changedet.night import NightConfig

# one unchanged tile seen whole by three traversals, at the shipped network's noise on the training worlds:
# erroneous mass <= 0.2 cell-equivalents and share <= 0.004 on every unchanged row (see MODEL_DECISION); the
# paper-recipe checkpoint's was share 0.10 and mass 8 (its 95th percentile)
NOISE_ERR, NOISE_REL = 0.5, 120.0
OLD_NOISE_ERR, OLD_NOISE_REL = 8.0, 72.0  # share 8 / 80 = 0.10
# a re-striped divider in a tile, as the shipped network sees it in a scenario (share ~0.1, mass ~20)
RESTRIPE_ERR, RESTRIPE_REL = 20.0, 180.0
CELLS = 8000  # cells of the tile each traversal observed (of 10,000)


def _tile_state(cfg: DecisionConfig, err: float, rel: float, n: int = 3) -> tuple[np.ndarray, str]:
    votes, valid = traversal_votes(np.full(n, CELLS), np.full(n, err), np.full(n, rel), cfg, coverage=np.ones(n))
    _, _, _, _, state = tile_posteriors(np.zeros(n, dtype=np.int64), votes, valid, np.zeros(n), cfg)
    return votes, str(state[0])


def test_preset_chosen_by_frame_source_name():
    assert DecisionConfig.for_source("oracle") == DecisionConfig()
    assert DecisionConfig.for_source("model") is MODEL_DECISION
    assert DecisionConfig.for_source("pgmapnet") is MODEL_DECISION  # PACE still from PriorMaskMap
    with pytest.raises(ValueError, match="camera"):
        DecisionConfig.for_source("camera")


@pytest.mark.parametrize("by_default", [True, False])
def test_night_config_takes_the_source_default(monkeypatch, by_default):
    monkeypatch.setattr(decide, "NETWORK_PRESET_BY_DEFAULT", by_default)
    model, oracle = ModelFrameSource(), make_source("oracle")  # the checkpoint loads only on first use
    cfg = NightConfig.for_source(model.name, auto_apply=True)
    assert cfg.auto_apply
    assert cfg.decision == (MODEL_DECISION if by_default else DecisionConfig())
    assert decide.default_decision("pgmapnet") == cfg.decision
    assert NightConfig.for_source(oracle.name) == NightConfig()  # the oracle path is exactly the old default
    assert ChangeBenchConfig().decision is None  # the bench takes the source's default unless told otherwise
    with pytest.raises(ValueError, match="camera"):
        NightConfig.for_source("camera")


def test_model_preset_rejects_the_networks_noise_and_finds_a_restriped_divider():
    votes, state = _tile_state(MODEL_DECISION, NOISE_ERR, NOISE_REL)
    assert not votes.any() and state == "unchanged"
    votes, state = _tile_state(MODEL_DECISION, RESTRIPE_ERR, RESTRIPE_REL)
    assert votes.all() and state == "changed"


def test_the_paper_recipes_noise_would_change_tiles_at_these_floors():
    """Why the floors belong to a checkpoint: the old network's noise passes them (it needed 0.10 / 20)."""
    votes, state = _tile_state(MODEL_DECISION, OLD_NOISE_ERR, OLD_NOISE_REL)
    assert votes.all() and state == "changed"


def test_a_faint_but_steady_change_is_found_where_the_oracle_floors_miss_it():
    """The realistic-sensor network reads a deleted crossing faintly (P(erroneous) ~0.5 on its cells): a tile
    share of 0.02 and a mass of 2.5 cell-equivalents on every traversal. Its noise on unchanged tiles is far below
    that (share <= 0.004, mass <= 0.5), so the calibrated floors find the change that the oracle's 0.04 / 4 miss,
    and the noise still moves nothing."""
    faint_err, faint_rel = 2.5, 120.0  # share 2.5 / 122.5 = 0.02
    votes, state = _tile_state(MODEL_DECISION, faint_err, faint_rel)
    assert votes.all() and state == "changed"
    votes, state = _tile_state(DecisionConfig(), faint_err, faint_rel)
    assert not votes.any() and state == "unchanged"
    votes, state = _tile_state(MODEL_DECISION, NOISE_ERR, NOISE_REL)
    assert not votes.any() and state == "unchanged"


def test_model_preset_still_votes_on_a_deleted_divider():
    votes, state = _tile_state(MODEL_DECISION, 30.0, 70.0)  # share 0.3, mass 30: a deleted divider
    assert votes.all() and state == "changed"
