"""Benchmark: calibrate the decision floors for network frames on the TRAINING geography only.

`changedet.decide.MODEL_DECISION` says which (tile, traversal) rows vote "changed" for PriorMaskMap
frames: an erroneous share of at least `vote_share` and an erroneous mass of at least
`min_err_mass`. They are chosen here, on the OSM training worlds (the real maps in shared/data are
the test set and choose nothing):

1. change-benchmark runs with the shipped checkpoint, auto-apply off so no patch resets evidence:
   per world, a no-change run (3 nights x `--random-drives` drives) and an 8-change run;
2. every kept store re-decided for each pair of floors on the grid (`changedet.decide.decide_tiles`),
   scoring the `changed` tiles against the scenario's truth tiles (those the metrics grade);
   (stage 1, vector and element votes off), then stage 2: the vector floors (`vec_min_m`, `vec_share`,
   changedet.evidence.vectors) beside stage 1's pair and with the erroneous votes off; then stage 3: the
   element floors (`elem_vote_share`, `elem_min_mass`: a crossing's own cells) beside the best so far;
3. the recommended floors: no truly unchanged tile `changed` in any run, then the most true tiles
   found, then the fewest votes from unchanged tiles, then the lowest floors. Also printed: the
   share of unchanged rows that vote at each setting. `--reuse` re-decides the kept stores.

    .venv/bin/python -m bench.bench_decision_calibration [--worlds osm:helsinki,osm:kotka]
        [--checkpoint CKPT] [--random-drives 8] [--workdir D] [--json-out F] [--reuse] [--vec-match-tol M]
"""

from __future__ import annotations

import argparse
import itertools
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

import sql as sql_files
from changedet.bench.changes import REGION, ChangeBenchConfig, run_change_benchmark
from changedet.decide import MODEL_DECISION, decide_tiles, element_shares, tiles_in_state, traversal_votes
from changedet.evidence.traversal import EvidenceConfig
from changedet.night import NightConfig
from mapstore.store import MapStore

# grid around the oracle's 0.04 and the old preset's 0.12, and below them: a network whose unchanged rows never
# vote at the oracle's floors (the realistic-sensor checkpoints of issue 28) has room under them
VOTE_SHARES = (0.01, 0.02, 0.03, 0.04, 0.06, 0.08, 0.10, 0.12, 0.15, 0.20)
ERR_MASSES = (1.0, 2.0, 3.0, 4.0, 8.0, 12.0, 15.0, 20.0, 30.0)  # cell-equivalents (0.25 m^2 each)
VEC_METRES = (5.0, 10.0, 15.0, 20.0, 30.0, 45.0)  # metres of disagreement (a crossing's outline is ~28 m)
VEC_SHARES = (0.0, 0.1, 0.2, 0.3, 0.5)  # ... over the prior + new length the drive saw well in the tile
PACE_OFF = 1.0  # vote_share no row reaches: stage 2 also scores the vector votes alone
ELEM_SHARES = (0.4, 0.5, 0.6, 0.7, 0.8, 0.9)  # erroneous share of one crossing's own cells (a deleted one: 0.6-0.9)
ELEM_MASSES = (1.0, 2.0, 4.0, 8.0)  # its own mass (metres x mean probability: a deleted crossing gives 1.5-6 a tile)
N_CHANGES = 8  # changes in each world's change run (the test mix size on Lanelet2)
TRAVERSALS = 3  # traversals per change (issue 6: >= 3)
RUNS_FILE = "runs.json"  # the kept runs' truth / observed tiles, beside their stores


def scenario_runs(worlds: list[str], checkpoint: str | None, random_drives: int, workdir: Path,
                  evidence: EvidenceConfig = EvidenceConfig()) -> list[dict]:
    """The calibration runs: per world a no-change and a change run, stores kept under workdir; `evidence`:
    how the logs' evidence is made (e.g. the vector match tolerance of the vector votes)."""
    runs = []
    for world, n_changes in itertools.product(worlds, (0, N_CHANGES)):
        drives = random_drives if n_changes == 0 else ChangeBenchConfig().random_drives_per_night
        cfg = ChangeBenchConfig(random_drives_per_night=drives, night=NightConfig(auto_apply=False, evidence=evidence),
                                decision=MODEL_DECISION)
        d = workdir / f"{world.replace(':', '_')}-{n_changes}"
        t0 = time.perf_counter()
        res = run_change_benchmark(world, n_changes, TRAVERSALS, 0, "model", cfg, checkpoint=checkpoint, workdir=d)
        t = res["tiles"]
        runs.append({"world": world, "changes": n_changes, "store": str(d / "bench.duckdb"),
                     "truth": set(t["truth_ids"]), "ignored": set(t["ignored_ids"]),
                     "observed": set(t["observed_ids"]), "seconds": round(time.perf_counter() - t0, 1)})
        print(f"[calibration] {world}, {n_changes} changes: {len(t['truth_ids'])} truth tiles, "
              f"{len(t['observed_ids'])} observed, {runs[-1]['seconds']} s", flush=True)
    (workdir / RUNS_FILE).write_text(json.dumps([_jsonable(r) for r in runs], indent=2))
    return runs


def _jsonable(run: dict) -> dict:
    return {k: (sorted(v) if isinstance(v, set) else v) for k, v in run.items()}


def load_runs(workdir: Path) -> list[dict]:
    """The runs an earlier call kept under workdir (`--reuse`): re-decide them without re-driving."""
    path = workdir / RUNS_FILE
    if not path.exists():
        raise SystemExit(f"--reuse: {path} does not exist (run once without --reuse first)")
    runs = json.loads(path.read_text())
    for r in runs:
        for k in ("truth", "ignored", "observed"):
            r[k] = set(r[k])
    return runs


def unchanged_rows(store: MapStore, unchanged: set[int]) -> dict[str, np.ndarray]:
    """The unchanged tiles' (tile, traversal) rows: the columns `traversal_votes` reads, each (R,)."""
    tab = store.con.execute(sql_files.read_sql("queries/evidence_tile_traversals.sql"), {"region": REGION}).fetchnumpy()
    keep = np.isin(np.asarray(tab["tile_id"], dtype=np.int64), list(unchanged))
    return {k: np.asarray(tab[k])[keep] for k in ("tile_id", "log_id", "cells_observed", "err_mass", "rel_mass",
                                                    "vec_prior_m", "vec_missing_m", "vec_new_m")}


def noise_vote_share(rows: dict[str, np.ndarray], cfg, elem_share: np.ndarray | None = None) -> float:
    """Share of the valid rows that vote "changed" under `cfg`; elem_share (R,): the rows' `element_shares`."""
    votes, valid = traversal_votes(rows["cells_observed"], rows["err_mass"], rows["rel_mass"], cfg,
                                   vectors=(rows["vec_prior_m"], rows["vec_missing_m"], rows["vec_new_m"]),
                                   elem_share=elem_share)
    return float((votes & valid).sum() / max(1, valid.sum()))


def _floors(cfg) -> dict:
    return {"vote_share": cfg.vote_share, "min_err_mass": cfg.min_err_mass, "vec_min_m": cfg.vec_min_m,
            "vec_share": cfg.vec_share, "elem_vote_share": cfg.elem_vote_share, "elem_min_mass": cfg.elem_min_mass}


def sweep(runs: list[dict], configs: list) -> list[dict]:
    """Every DecisionConfig in `configs` scored over all runs (tp / fp / fn of `changed` tiles)."""
    noise_rows = []
    for r in runs:  # the evidence does not change with the floors: read it once per run
        with MapStore.open(r["store"]) as store:
            noise_rows.append(unchanged_rows(store, r["observed"] - r["truth"] - r["ignored"]))
    rows = []
    for cfg in configs:
        tp = fp = fn = 0
        noise = []
        for r, n in zip(runs, noise_rows):
            with MapStore.open(r["store"]) as store:
                decide_tiles(store, REGION, cfg)
                changed = tiles_in_state(store, REGION, "changed") - r["ignored"]
                noise.append(noise_vote_share(n, cfg, element_shares(store, REGION, n["tile_id"], n["log_id"], cfg)))
            tp += len(changed & r["truth"])
            fp += len(changed - r["truth"])
            fn += len(r["truth"] - changed)
        noise = np.mean(noise)
        rows.append(_floors(cfg) | {"tp": tp, "fp": fp, "fn": fn, "unchanged_rows_voting": round(float(noise), 4)})
    return rows


def recommend(rows: list[dict]) -> dict:
    """No false `changed` tile, then the most true ones, then the fewest noise votes on unchanged
    tiles (each one moves a tile toward `suspect`), then the lowest floors."""
    clean = [r for r in rows if r["fp"] == 0] or rows
    return min(clean, key=lambda r: (r["fp"], -r["tp"], r["unchanged_rows_voting"], r["vote_share"],
                                     r["min_err_mass"], r["vec_min_m"] or 0.0, r["vec_share"],
                                     -(r["elem_vote_share"] or 1.0), r["elem_min_mass"]))


def pace_grid() -> list:
    """Stage 1: the erroneous-share / mass floors alone (vector votes off)."""
    return [replace(MODEL_DECISION, vote_share=a, min_err_mass=b, vec_min_m=None, elem_vote_share=None)
            for a, b in itertools.product(VOTE_SHARES, ERR_MASSES)]


def vector_grid(pace: dict) -> list:
    """Stage 2: vector floors beside stage 1's PACE floors, and with PACE votes off (vote_share 1)."""
    out = []
    for share in (pace["vote_share"], PACE_OFF):
        out += [replace(MODEL_DECISION, vote_share=share, min_err_mass=pace["min_err_mass"], vec_min_m=m, vec_share=f,
                        elem_vote_share=None)
                for m, f in itertools.product(VEC_METRES, VEC_SHARES)]
    return out


def element_grid(best: dict) -> list:
    """Stage 3: element floors (a crossing's own cells) beside the best PACE / vector floors so far."""
    return [replace(MODEL_DECISION, vote_share=best["vote_share"], min_err_mass=best["min_err_mass"],
                    vec_min_m=best["vec_min_m"], vec_share=best["vec_share"], elem_vote_share=a, elem_min_mass=b)
            for a, b in itertools.product(ELEM_SHARES, ELEM_MASSES)]


def _floors_text(r: dict) -> str:
    vec = f", vec_min_m {r['vec_min_m']}, vec_share {r['vec_share']}" if r["vec_min_m"] else ", vector votes off"
    elem = (f", elem_vote_share {r['elem_vote_share']}, elem_min_mass {r['elem_min_mass']}" if r["elem_vote_share"]
            else ", element votes off")
    return f"vote_share {r['vote_share']}, min_err_mass {r['min_err_mass']}{vec}{elem}"


def _table(rows: list[dict], best: dict) -> str:
    lines = ["| vote_share | min_err_mass | vec_min_m | vec_share | elem_vote_share | elem_min_mass | tp | fp | fn | "
             "unchanged rows voting |", "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        mark = " **<-**" if r is best else ""
        lines.append(f"| {r['vote_share']} | {r['min_err_mass']} | {r['vec_min_m'] or '-'} | {r['vec_share']} | "
                     f"{r['elem_vote_share'] or '-'} | {r['elem_min_mass'] if r['elem_vote_share'] else '-'} | "
                     f"{r['tp']} | {r['fp']} | {r['fn']} | {100 * r['unchanged_rows_voting']:.1f} %{mark} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", default="osm:helsinki,osm:kotka")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--random-drives", type=int, default=8)
    ap.add_argument("--workdir", type=Path, default=Path("data/calibration"))
    ap.add_argument("--json-out", type=Path, default=None)
    ap.add_argument("--reuse", action="store_true", help="re-decide the stores an earlier run kept in --workdir")
    ap.add_argument("--vec-match-tol", type=float, default=EvidenceConfig.vec_match_tol_m,
                    help="metres: a line point with a same-class line of the other side this near is matched "
                         "(the vector votes' tolerance, EvidenceConfig.vec_match_tol_m)")
    args = ap.parse_args()
    evidence = EvidenceConfig(vec_match_tol_m=args.vec_match_tol)
    runs = (load_runs(args.workdir) if args.reuse else
            scenario_runs([w for w in args.worlds.split(",") if w], args.checkpoint, args.random_drives, args.workdir,
                          evidence))
    stage1 = sweep(runs, pace_grid())
    pace = recommend(stage1)
    print("\nstage 1 (erroneous share and mass, vector votes off):\n" + _table(stage1, pace), flush=True)
    stage2 = sweep(runs, vector_grid(pace))
    best2 = recommend(stage1 + stage2)
    print("\nstage 2 (vector votes):\n" + _table(stage2, best2), flush=True)
    stage3 = sweep(runs, element_grid(best2))
    rows = stage1 + stage2 + stage3
    best = recommend(rows)
    print("\nstage 3 (element votes):\n" + _table(stage3, best))
    print(f"\nrecommended: {_floors_text(best)} (tp {best['tp']}, fp {best['fp']}, fn {best['fn']}); "
          f"PACE alone: {_floors_text(pace)} (tp {pace['tp']}, fp {pace['fp']})")
    if args.json_out:
        args.json_out.write_text(json.dumps({"runs": [_jsonable(r) for r in runs], "grid": rows, "recommended": best,
                                             "pace_only": pace},
                                            indent=2))


if __name__ == "__main__":
    main()
