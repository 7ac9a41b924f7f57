"""Change decisions per tile: a Bayesian posterior from per-traversal votes, and tile states.

The model (one tile, traversals k = 1..K that observed it well enough to vote):

* hypothesis C = "the tile's prior is wrong (the world changed)", prior P(C) = `prior_change`;
* each traversal casts a vote v_k = [erroneous share >= `vote_share` and err_mass >= `min_err_mass`],
  where the erroneous share is err_mass / (err_mass + rel_mass) over the tile's occupied
  (prior-or-predicted) cells (`changedet.evidence.traversal`); a traversal that saw fewer than
  `min_cells_observed` cells of the tile, or less than `min_occupied_mass` occupied mass, abstains;
  so does a traversal that found nothing wrong but saw less than `min_coverage` of the cells the
  tile's best-covering traversal saw (it may have missed the changed part: its "no" is no evidence);
  and where some traversals found cells erroneous, at most (traversals that observed those cells -
  "changed" votes) "no" votes count (`cap_no_votes`): a drive that saw most of the tile but not the
  part that changed (another lane, a turn before the new crossing) has no say about it;
* with `vec_min_m` set (the network preset), a traversal also votes "changed" when its local map and the
  prior disagree over at least `vec_min_m` metres (prior lines it looked at and did not see, plus vectors
  the prior lacks; `changedet.evidence.vectors`) that are at least `vec_share` of what it saw there;
* with `elem_vote_share` set (the network preset), a traversal also votes "changed" when PACE found the own cells
  of one prior crossing (its outline away from other prior elements) at least `elem_vote_share` erroneous over at
  least `elem_min_mass` of mass (`changedet.evidence.vectors`, table `element_traversals`): a deleted crossing is
  ~8 % of a tile with four long lines, below `vote_share`, and 60-80 % of its own cells;
* votes are conditionally independent given C with hit rate h = P(v = 1 | C) and false-alarm
  rate f = P(v = 1 | not C), so the log-odds of C are
      L = logit(prior_change) + sum_k w_k * (v_k log(h / f) + (1 - v_k) log((1 - h) / (1 - f)));
* older evidence weighs less: w_k = 0.5 ** (age_k / half_life_days), the age counted from the
  newest traversal of the region (or an explicit `now`), so a tile that changed back, or a
  change that was fixed on the ground, fades out instead of being outvoted forever.

States: `changed` when P(C | votes) >= `changed_posterior` and at least `min_traversals`
independent traversals (distinct logs) voted "changed"; `suspect` when P(C | votes) >=
`suspect_posterior` (or the posterior is high but too few traversals agree); `unchanged`
otherwise. `patched` is set by `reset_tiles` when a patch changed the tile's prior (its
evidence is cleared); it stays until new evidence makes the tile suspect or changed again.
`support` in `tile_state` is the number of traversals that voted "changed".

Both writers of `tile_state` (`decide_tiles`, `reset_tiles`) rewrite the region's rows of the small
table `changed_tile_state` (the 'changed' and 'patched' tiles with their bounds, WGS84 included) in
the same transaction (`sync_changed_tiles`), so the changed-tiles views never read the 1 M-row tables
(issue 9; sql/migrations/003_changed_tile_state.sql).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from datetime import datetime

import numpy as np
import pyarrow as pa

import sql as sql_files
from changedet.frames.descriptions import NETWORKS, PACE_NETWORK
from mapstore import tiles
from mapstore.elements import PED_CROSSING

STATES = ("unchanged", "suspect", "changed", "patched")
CHANGED_STATES = ("changed", "patched")  # the states changed_tile_state holds (its CHECK, sql/migrations/003)
SECONDS_PER_DAY = 86400.0


@dataclass(frozen=True)
class DecisionConfig:
    # --- the Bayesian vote model ---
    prior_change: float = 0.02  # P(a tile changed since the map was made): a few % of tiles per year
    #                              (TbV reports changes in a small share of its city logs); skeptical prior
    hit_rate: float = 0.85  # P(vote | changed): a traversal that sees a changed tile flags it; partial views,
    #                         occlusion and network misses lose some
    false_alarm_rate: float = 0.05  # P(vote | unchanged): network noise, wet roads, parked cars on lines
    # --- what counts as a vote (erroneous share over a tile's occupied cells) ---
    vote_share: float = 0.04  # oracle, unchanged tile: share ~0 (<= 0.03 at view edges); a deleted crosswalk
    #                           in a tile with four 50 m lines: ~0.08; a deleted divider: ~0.3
    min_err_mass: float = 4.0  # also >= 4 cell-equivalents (~1 m^2) of erroneous mass: a few noisy cells of a
    #                            sparsely occupied tile do not vote
    min_cells_observed: int = 500  # a traversal must see >= 5% of a tile's 10,000 cells to vote at all
    min_occupied_mass: float = 4.0  # ... and >= 4 cell-equivalents of occupied mass (else nothing to judge)
    min_coverage: float = 0.6  # a "no" vote needs >= 60% of the cells the tile's best traversal saw: a drive that
    #                            ends or turns inside a tile sees ~20-40% of it, a full pass 100%
    err_cell_level: float = 0.5  # a cell is "found erroneous" when its mean erroneous probability over the
    #                              traversals that saw it is >= 0.5 (most of them saw the prior wrong there)
    # --- vector votes (changedet.evidence.vectors): a traversal also votes "changed" when its local map and the
    #     prior disagree over >= vec_min_m metres (prior unseen + vectors the prior lacks) and that is >= vec_share
    #     of (prior length seen + new length); None = off (the oracle's vectors are the truth plus noise: its
    #     cells alone reach the targets, DecisionConfig's defaults are left as they were measured)
    vec_min_m: float | None = None
    vec_share: float = 0.0
    # --- element votes: a traversal also votes "changed" when the own cells of one prior element of
    #     `elem_classes` (sql/migrations/005) read >= elem_vote_share erroneous over >= elem_min_mass (metres x mean
    #     probability along its outline); None = off (the oracle's cells carry a deleted crossing in the tile share)
    elem_vote_share: float | None = None
    elem_min_mass: float = 1.0  # metres x mean P: a deleted crossing gives 1.5-6 per tile it lies in (its ~28 m
    #                             outline, ~10-20 m of it away from other lines, at P(err) ~0.2-0.4 per 0.5 m cell)
    elem_classes: tuple[int, ...] = (PED_CROSSING,)  # deleted dividers / boundaries already carry the tile share
    # --- decisions ---
    min_traversals: int = 3  # independent traversals voting "changed" before a tile can be changed (issue 6)
    changed_posterior: float = 0.9  # P(C | votes) for `changed`
    suspect_posterior: float = 0.2  # P(C | votes) for `suspect` (one vote: 0.26 with the defaults)
    half_life_days: float = 30.0  # evidence a month old counts half (maps are re-driven weekly to monthly)

    def __post_init__(self) -> None:
        for name in ("prior_change", "hit_rate", "false_alarm_rate", "changed_posterior", "suspect_posterior"):
            v = getattr(self, name)
            if not 0.0 < v < 1.0:
                raise ValueError(f"DecisionConfig.{name} must be in (0, 1), got {v}")
        if self.hit_rate <= self.false_alarm_rate:
            raise ValueError("DecisionConfig.hit_rate must exceed false_alarm_rate (else a vote is no evidence)")
        if self.half_life_days <= 0:
            raise ValueError(f"DecisionConfig.half_life_days must be > 0, got {self.half_life_days}")
        if self.min_traversals < 1:
            raise ValueError(f"DecisionConfig.min_traversals must be >= 1, got {self.min_traversals}")
        if self.vec_min_m is not None and not self.vec_min_m > 0:
            raise ValueError(f"DecisionConfig.vec_min_m must be > 0 or None (off), got {self.vec_min_m}")
        if not 0.0 <= self.vec_share <= 1.0:
            raise ValueError(f"DecisionConfig.vec_share must be in [0, 1], got {self.vec_share}")
        if self.elem_vote_share is not None and not 0.0 < self.elem_vote_share <= 1.0:
            raise ValueError(f"DecisionConfig.elem_vote_share must be in (0, 1] or None (off), got {self.elem_vote_share}")
        if self.elem_min_mass < 0:
            raise ValueError(f"DecisionConfig.elem_min_mass must be >= 0, got {self.elem_min_mass}")

    @classmethod
    def for_source(cls, name: str) -> DecisionConfig:
        """The preset for a frame source's `.name`: "oracle" -> the defaults above (set for the oracle's noise
        floor); a network source ("model" / "pgmapnet" / "dense", changedet.frames.descriptions) -> the preset of
        the network whose PACE decides (`PACE_DECISIONS`; PriorMaskMap's for all three: `MODEL_DECISION`)."""
        if name == "oracle":
            return cls()
        if name in NETWORK_SOURCES:
            return PACE_DECISIONS[NETWORKS[name].pace]
        raise ValueError(f"no decision preset for frame source {name!r}; expected oracle or "
                         f"{' / '.join(NETWORK_SOURCES)}")


NETWORK_SOURCES = tuple(NETWORKS)  # frame sources whose PACE comes from a network (changedet.frames.descriptions)

# Decisions for network frames (PriorMaskMap PACE), calibrated on the TRAINING geography only (the validation
# maps in shared/data are the test set and were not used), for the shipped checkpoint (the nightly recipe,
# models/weights/priormaskmap_tiny.json):
#   .venv/bin/python -m bench.bench_decision_calibration \
#       --worlds osm:kotka,osm:<shared data>/osm/krems.osm.gz,osm:<shared data>/osm/monaco.osm.gz
# (three training towns; per world a no-change run with 3 nights x 8 random drives and an 8-change run, seed 0,
# auto-apply off so no patch resets evidence; the kept stores re-decided over a grid of floors). Over the 37
# changed tiles, for the first realistic-sensor checkpoint (2026-12-22): the tile share at 0.01 / 1 finds 26
# with no false tile, 0.02 / 2 finds 24, the oracle's 0.04 / 4 finds 21 (this network's unchanged rows vote 0.1 %
# at 0.01 / 1, 0.0 % at 0.04 / 4: its noise lies below both); element votes (a crossing's own cells) at 0.4-0.9
# and mass 1-8 add no tile; vector votes (`vec_min_m`, stage 2) add noise votes and no true tile: they stay off.
# The rule (no false tile, then the most true tiles, then the fewest noise votes, then the lowest tile floors
# and the strictest element share) gives 0.01 / 1; the element votes stay 0.8 / 1 (what the previous checkpoint
# was calibrated to, where they found a deleted crossing the tile share missed; here they change nothing).
# The shipped paint + kerb context checkpoint (2026-12-22, same command): the same floors, 26 of 37, none false.
MODEL_DECISION = DecisionConfig(
    vote_share=0.01,  # erroneous share of the tile's occupied mass; 0.02 finds one changed tile fewer
    min_err_mass=1.0,  # erroneous mass (cell-equivalents, 1 m^2); 2 finds one fewer (0.04 / 4: five fewer)
    err_cell_level=0.5,  # the cell level of the no-vote cap: unchanged from the oracle's
    elem_vote_share=0.8,  # erroneous share of one crossing's own cells (0.4-0.9 find the same tiles here)
    elem_min_mass=1.0,  # its own mass (metres x mean P)
    # hit / false-alarm rates stay the oracle's: with these floors the measured false-alarm rate per vote is
    # ~0.001 (< the 0.05 assumed), so each vote is weighed conservatively
)
# the preset of each network whose PACE decides (`NetworkDescription.pace`): the floors are calibrated for its noise
PACE_DECISIONS: dict[str, DecisionConfig] = {PACE_NETWORK: MODEL_DECISION}
# Whether runs on network frames decide with MODEL_DECISION by default (`default_decision`). On, as a product
# rule: a missed change leaves the prior as it was (later nights add evidence), a false update corrupts it. The
# real maps' figures with this preset are in docs/results.md "Nightly recipe (issue 15)". The thresholds were
# chosen on the training worlds only; this switch is policy.
NETWORK_PRESET_BY_DEFAULT = True


def default_decision(source_name: str) -> DecisionConfig:
    """The decisions a nightly run / benchmark with frame source `source_name` uses unless told otherwise:
    `DecisionConfig.for_source(source_name)` when NETWORK_PRESET_BY_DEFAULT, else the oracle defaults (an
    unknown source name is a ValueError either way)."""
    preset = DecisionConfig.for_source(source_name)
    return preset if NETWORK_PRESET_BY_DEFAULT else DecisionConfig()


@dataclass(frozen=True)
class TileDecision:
    tile_id: int
    state: str
    posterior: float
    support: int  # traversals that voted "changed"
    votes: int  # traversals that voted at all
    last_seen: datetime | None


def traversal_votes(cells_observed: np.ndarray, err_mass: np.ndarray, rel_mass: np.ndarray,
                    config: DecisionConfig = DecisionConfig(), coverage: np.ndarray | None = None,
                    vectors: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                    elem_share: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per (tile, traversal) row: (votes (N,) bool "changed", valid (N,) bool "cast a vote at all").

    coverage: (N,) cells observed relative to the tile's best-covering traversal (`tile_coverage`);
    None = every traversal saw the whole tile.
    vectors: (prior_m, missing_m, new_m), each (N,) metres (`changedet.evidence.vectors`); used when
    `config.vec_min_m` is set: a row also votes when missing + new >= vec_min_m and >= vec_share of
    prior + new, and a tile whose prior is empty but where vectors were seen can vote at all.
    elem_share: (N,) the highest erroneous share of one prior element's own cells (`element_shares`, 0 where
    none); used when `config.elem_vote_share` is set: a valid row also votes when it reaches that share.
    """
    cfg = config
    cells_observed = np.asarray(cells_observed, dtype=np.float64)
    err = np.asarray(err_mass, dtype=np.float64)
    rel = np.asarray(rel_mass, dtype=np.float64)
    occ = err + rel
    seen_enough = cells_observed >= cfg.min_cells_observed
    valid = seen_enough & (occ >= cfg.min_occupied_mass)
    share = np.divide(err, occ, out=np.zeros_like(err), where=occ > 0)
    votes = valid & (share >= cfg.vote_share) & (err >= cfg.min_err_mass)
    if cfg.elem_vote_share is not None and elem_share is not None:
        votes |= valid & (np.asarray(elem_share, dtype=np.float64) >= cfg.elem_vote_share)
    if cfg.vec_min_m is not None and vectors is not None:
        vec_votes = vector_votes(*vectors, config=cfg) & seen_enough
        valid |= vec_votes
        votes |= vec_votes
    if coverage is not None:
        valid &= votes | (np.asarray(coverage, dtype=np.float64) >= cfg.min_coverage)
    return votes, valid


def vector_votes(prior_m: np.ndarray, missing_m: np.ndarray, new_m: np.ndarray,
                 config: DecisionConfig = DecisionConfig()) -> np.ndarray:
    """(N,) bool: the row's vectors disagree with the prior over >= vec_min_m metres and >= vec_share of what it
    saw (prior_m + new_m); all False when `config.vec_min_m` is None. Inputs (N,) metres."""
    prior_m, missing_m, new_m = (np.asarray(a, dtype=np.float64) for a in (prior_m, missing_m, new_m))
    if config.vec_min_m is None:
        return np.zeros(len(prior_m), dtype=bool)
    dis, seen = missing_m + new_m, prior_m + new_m
    share = np.divide(dis, seen, out=np.zeros_like(dis), where=seen > 0)
    return (dis >= config.vec_min_m) & (share >= config.vec_share)


def element_shares(store, region: str, tile_id: np.ndarray, log_id: np.ndarray,
                   config: DecisionConfig = DecisionConfig()) -> np.ndarray:
    """(N,) for each (tile, log) row (tile_id (N,), log_id (N,)): the highest erroneous share of the own cells of
    one prior element of `config.elem_classes` with >= `elem_min_mass` own mass; 0 where none (or votes off)."""
    out = np.zeros(len(tile_id))
    if config.elem_vote_share is None or len(tile_id) == 0:
        return out
    rows = store.con.execute(sql_files.query("evidence_element_vote_shares"),
                             {"region": region, "classes": list(config.elem_classes),
                              "min_m": config.elem_min_mass}).fetchall()
    share = {(int(t), str(lg)): float(v) for t, lg, v in rows}
    for i, key in enumerate(zip(np.asarray(tile_id, dtype=np.int64).tolist(), map(str, log_id))):
        out[i] = share.get(key, 0.0)
    return out


def tile_coverage(tile_id: np.ndarray, cells_observed: np.ndarray) -> np.ndarray:
    """(N,) cells observed of each (tile, traversal) row over the most any traversal saw of that tile."""
    _, inv = np.unique(np.asarray(tile_id, dtype=np.int64), return_inverse=True)
    obs = np.asarray(cells_observed, dtype=np.float64)
    best = np.zeros(inv.max() + 1 if len(inv) else 0)
    np.maximum.at(best, inv, obs)
    return obs / np.maximum(best[inv], 1.0)


def cap_no_votes(tile_id: np.ndarray, votes: np.ndarray, valid: np.ndarray, cells_observed: np.ndarray,
                 err_tiles: np.ndarray, err_traversals: np.ndarray) -> np.ndarray:
    """`valid` with the "no" votes beyond what the erroneous cells' observers allow made invalid.

    Per tile with erroneous cells (err_tiles (E,), err_traversals (E,): how many traversals observed them),
    at most max(0, err_traversals - yes votes) "no" votes stay valid, those of the traversals that saw the
    most of the tile (the likeliest to have seen the changed part). Rows: (N,) per (tile, traversal)."""
    valid = np.asarray(valid, dtype=bool).copy()
    tid = np.asarray(tile_id, dtype=np.int64)
    yes = votes & valid
    for t, n_obs in zip(np.asarray(err_tiles, dtype=np.int64), np.asarray(err_traversals, dtype=np.float64)):
        rows = np.flatnonzero(tid == t)
        if not yes[rows].any():
            continue
        no = rows[valid[rows] & ~votes[rows]]
        keep = max(0, int(np.floor(n_obs)) - int(yes[rows].sum()))
        if len(no) > keep:
            order = no[np.argsort(-np.asarray(cells_observed)[no], kind="stable")]
            valid[order[keep:]] = False
    return valid


def tile_posteriors(tile_id: np.ndarray, votes: np.ndarray, valid: np.ndarray, age_days: np.ndarray,
                    config: DecisionConfig = DecisionConfig()):
    """Posterior per tile from its traversals' votes.

    tile_id, votes, valid, age_days: (N,) one row per (tile, traversal).
    Returns tiles (T,) int64, posterior (T,), support (T,) int, n_votes (T,) int, state (T,) str.
    """
    cfg = config
    tiles_u, inv = np.unique(np.asarray(tile_id, dtype=np.int64), return_inverse=True)
    w = np.power(0.5, np.maximum(np.asarray(age_days, dtype=np.float64), 0.0) / cfg.half_life_days)
    h, f = cfg.hit_rate, cfg.false_alarm_rate
    llr = np.where(votes, np.log(h / f), np.log((1 - h) / (1 - f)))
    llr = np.where(valid, llr * w, 0.0)
    logit = np.log(cfg.prior_change / (1 - cfg.prior_change)) + np.bincount(inv, weights=llr,
                                                                          minlength=len(tiles_u))
    posterior = 1.0 / (1.0 + np.exp(-logit))
    support = np.bincount(inv, weights=(votes & valid).astype(np.float64), minlength=len(tiles_u)).astype(int)
    n_votes = np.bincount(inv, weights=valid.astype(np.float64), minlength=len(tiles_u)).astype(int)
    state = np.full(len(tiles_u), "unchanged", dtype=object)
    state[posterior >= cfg.suspect_posterior] = "suspect"
    state[(posterior >= cfg.changed_posterior) & (support >= cfg.min_traversals)] = "changed"
    return tiles_u, posterior, support, n_votes, state


def decide_tiles(store, region: str, config: DecisionConfig = DecisionConfig(), now: datetime | None = None
                 ) -> list[TileDecision]:
    """Recompute every observed tile's posterior and state from `tile_traversals`; write `tile_state`.

    `now` is the reference time for the decay; default: the newest traversal of the region.
    """
    store.get_region(region)
    tab = store.con.execute(sql_files.read_sql("queries/evidence_tile_traversals.sql"),
                            {"region": region}).fetchnumpy()  # column -> (N,) array
    tid = np.asarray(tab["tile_id"], dtype=np.int64)
    if len(tid) == 0:
        return []
    seen = np.asarray(tab["observed_at"]).astype("datetime64[us]")  # (N,)
    ref = np.datetime64(now, "us") if now is not None else seen.max()
    age_days = (ref - seen).astype("timedelta64[us]").astype(np.float64) / 1e6 / SECONDS_PER_DAY
    cells = np.asarray(tab["cells_observed"])
    votes, valid = traversal_votes(cells, np.asarray(tab["err_mass"]), np.asarray(tab["rel_mass"]), config,
                                   coverage=tile_coverage(tid, cells),
                                   vectors=tuple(np.asarray(tab[f"vec_{k}_m"]) for k in ("prior", "missing", "new")),
                                   elem_share=element_shares(store, region, tid, np.asarray(tab["log_id"]), config))
    err = store.con.execute(sql_files.query("evidence_err_cell_traversals"),
                            {"region": region, "min_err": config.err_cell_level}).fetchnumpy()
    valid = cap_no_votes(tid, votes, valid, cells, np.asarray(err["tile_id"]), np.asarray(err["traversals"]))
    tiles_u, post, support, n_votes, state = tile_posteriors(tid, votes, valid, age_days, config)
    _, inv = np.unique(tid, return_inverse=True)
    last = np.full(len(tiles_u), np.datetime64("NaT", "us"))
    np.maximum.at(last.view(np.int64), inv, seen.view(np.int64))  # NaT is the smallest int64
    delta = pa.table({"tile_id": tiles_u, "state": pa.array(list(state), type=pa.string()), "posterior": post,
                      "support": support.astype(np.int32), "last_seen": pa.array(last, type=pa.timestamp("us"))})
    with store.transaction():
        store.con.register("delta_state", delta)
        try:
            store.con.execute(sql_files.read_sql("queries/evidence_upsert_tile_state.sql"),
                              {"region": region}).fetchall()
        finally:
            store.con.unregister("delta_state")
        sync_changed_tiles(store, region)
    stored = {t: s for t, s, *_ in _tile_states(store, region)}
    return [TileDecision(int(t), stored.get(int(t), s), float(p), int(k), int(n), last[i].astype(datetime))
            for i, (t, s, p, k, n) in enumerate(zip(tiles_u, state, post, support, n_votes))]


def reset_tiles(store, region: str, tile_ids: Iterable[int], drop_observations: bool = True) -> int:
    """Clear the evidence of tiles whose prior a patch changed and mark them `patched`.

    Deletes their cell evidence and per-traversal summaries (and, by default, their observations,
    which the patch consumed) in one transaction. Returns the number of tiles reset.
    """
    ids = np.unique(np.asarray(list(tile_ids), dtype=np.int64))
    if len(ids) == 0:
        return 0
    store.get_region(region)
    rel = pa.table({"tile_id": ids})
    queries = ["evidence_reset_cells.sql", "evidence_reset_tile_traversals.sql", "evidence_reset_element_traversals.sql"]
    if drop_observations:
        queries.append("evidence_reset_observations.sql")
    queries.append("evidence_mark_patched.sql")
    with store.transaction():
        store.con.register("reset_ids", rel)
        try:
            for q in queries:
                store.con.execute(sql_files.read_sql(f"queries/{q}"), {"region": region}).fetchall()
        finally:
            store.con.unregister("reset_ids")
        sync_changed_tiles(store, region)
    return len(ids)


def sync_changed_tiles(store, region: str) -> int:
    """Rewrite the region's rows of `changed_tile_state` from `tile_state`; returns the rows written.

    Runs in one transaction (joins the caller's: call it inside the transaction that wrote `tile_state`).
    'changed' / 'patched' tiles without WGS84 bounds get them first (pyproj, `mapstore.tiles.wgs84_bounds`,
    also stored in `tile_wgs84`), so the table's lon/lat are filled; ~1,000 tiles a night, milliseconds.
    """

    with store.transaction():
        missing = np.asarray([r[0] for r in store.con.execute(
            sql_files.query("changed_tiles_missing_wgs84"), {"region": region}).fetchall()], dtype=np.int64)  # (M,)
        if len(missing):
            b = tiles.wgs84_bounds(store.get_region(region), list(missing))  # (M, 4)
            store.con.register("new_wgs84", pa.table({"tile_id": missing, "lon_min": b[:, 0], "lat_min": b[:, 1],
                                                      "lon_max": b[:, 2], "lat_max": b[:, 3]}))
            try:
                store.con.execute(sql_files.query("tile_wgs84_insert"), {"region": region}).fetchall()
            finally:
                store.con.unregister("new_wgs84")
        store.con.execute(sql_files.query("changed_tiles_delete"), {"region": region}).fetchall()
        return int(store.con.execute(sql_files.query("changed_tiles_insert"), {"region": region}).fetchall()[0][0])


def tiles_in_state(store, region: str, state: str) -> set[int]:
    """Tile ids of a region currently in `state`."""
    if state not in STATES:
        raise ValueError(f"unknown tile state {state!r}; expected one of {', '.join(STATES)}")
    return {int(t) for t, s, *_ in _tile_states(store, region) if s == state}


def _tile_states(store, region: str) -> list[tuple]:
    """(tile_id, state, posterior, support, last_seen) of every tile of the region with a state."""
    return store.con.execute(sql_files.read_sql("queries/evidence_tile_states.sql"), {"region": region}).fetchall()
