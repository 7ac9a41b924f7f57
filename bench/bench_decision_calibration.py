"""Benchmark: calibrate the decision floors for network frames on the TRAINING geography only.

`changedet.decide.MODEL_DECISION` says which (tile, traversal) rows vote "changed" for PriorMaskMap
frames: an erroneous share of at least `vote_share` and an erroneous mass of at least
`min_err_mass`. They are chosen here, on the OSM training worlds (the real maps in shared/data are
the test set and choose nothing):

1. change-benchmark runs with the shipped checkpoint, auto-apply off so no patch resets evidence:
   per world, a no-change run (3 nights x `--random-drives` drives) and an 8-change run;
2. every kept store re-decided for each pair of floors on the grid (`changedet.decide.decide_tiles`),
   scoring the `changed` tiles against the scenario's truth tiles (those the metrics grade);
3. the recommended pair: no truly unchanged tile `changed` in any run, then the most true tiles
   found, then the fewest votes from unchanged tiles, then the lowest floors. Also printed: the
   share of unchanged rows that vote at each pair.

    .venv/bin/python -m bench.bench_decision_calibration [--worlds osm:helsinki,osm:kotka]
        [--checkpoint CKPT] [--random-drives 8] [--workdir D] [--json-out F]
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
from changedet.bench_changes import REGION, ChangeBenchConfig, run_change_benchmark
from changedet.decide import MODEL_DECISION, decide_tiles, tiles_in_state, traversal_votes
from changedet.night import NightConfig
from mapstore.store import MapStore

VOTE_SHARES = (0.04, 0.06, 0.08, 0.10, 0.12, 0.15, 0.20)  # grid around the oracle's 0.04 and the old preset's 0.12
ERR_MASSES = (4.0, 8.0, 12.0, 15.0, 20.0, 30.0)  # cell-equivalents (0.25 m^2 each)
N_CHANGES = 8  # changes in each world's change run (the test mix size on Lanelet2)
TRAVERSALS = 3  # traversals per change (issue 6: >= 3)


def scenario_runs(worlds: list[str], checkpoint: str | None, random_drives: int, workdir: Path) -> list[dict]:
    """The calibration runs: per world a no-change and a change run, stores kept under workdir."""
    runs = []
    for world, n_changes in itertools.product(worlds, (0, N_CHANGES)):
        drives = random_drives if n_changes == 0 else ChangeBenchConfig().random_drives_per_night
        cfg = ChangeBenchConfig(random_drives_per_night=drives, night=NightConfig(auto_apply=False),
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
    return runs


def unchanged_rows(store: MapStore, unchanged: set[int]) -> dict[str, np.ndarray]:
    """The unchanged tiles' (tile, traversal) rows: cells_observed, err_mass, rel_mass, each (R,)."""
    tab = store.con.execute(sql_files.read_sql("queries/evidence_tile_traversals.sql"), {"region": REGION}).fetchnumpy()
    keep = np.isin(np.asarray(tab["tile_id"], dtype=np.int64), list(unchanged))
    return {k: np.asarray(tab[k])[keep] for k in ("cells_observed", "err_mass", "rel_mass")}


def vote_share_of(rows: dict[str, np.ndarray], vote_share: float, err_mass: float) -> float:
    """Share of the valid rows that vote "changed" at these floors."""
    cfg = replace(MODEL_DECISION, vote_share=vote_share, min_err_mass=err_mass)
    votes, valid = traversal_votes(rows["cells_observed"], rows["err_mass"], rows["rel_mass"], cfg)
    return float((votes & valid).sum() / max(1, valid.sum()))


def sweep(runs: list[dict]) -> list[dict]:
    """Every (vote_share, min_err_mass) pair on the grid, scored over all runs."""
    noise_rows = []
    for r in runs:  # the evidence does not change with the floors: read it once per run
        with MapStore.open(r["store"]) as store:
            noise_rows.append(unchanged_rows(store, r["observed"] - r["truth"] - r["ignored"]))
    rows = []
    for share, mass in itertools.product(VOTE_SHARES, ERR_MASSES):
        cfg = replace(MODEL_DECISION, vote_share=share, min_err_mass=mass)
        tp = fp = fn = 0
        for r in runs:
            with MapStore.open(r["store"]) as store:
                decide_tiles(store, REGION, cfg)
                changed = tiles_in_state(store, REGION, "changed") - r["ignored"]
            tp += len(changed & r["truth"])
            fp += len(changed - r["truth"])
            fn += len(r["truth"] - changed)
        noise = np.mean([vote_share_of(n, share, mass) for n in noise_rows])
        rows.append({"vote_share": share, "min_err_mass": mass, "tp": tp, "fp": fp, "fn": fn,
                     "unchanged_rows_voting": round(float(noise), 4)})
    return rows


def recommend(rows: list[dict]) -> dict:
    """No false `changed` tile, then the most true ones, then the fewest noise votes on unchanged
    tiles (each one moves a tile toward `suspect`), then the lowest floors."""
    clean = [r for r in rows if r["fp"] == 0] or rows
    return min(clean, key=lambda r: (r["fp"], -r["tp"], r["unchanged_rows_voting"], r["vote_share"],
                                     r["min_err_mass"]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--worlds", default="osm:helsinki,osm:kotka")
    ap.add_argument("--checkpoint", default=None)
    ap.add_argument("--random-drives", type=int, default=8)
    ap.add_argument("--workdir", type=Path, default=Path("data/calibration"))
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args()
    runs = scenario_runs([w for w in args.worlds.split(",") if w], args.checkpoint, args.random_drives, args.workdir)
    rows = sweep(runs)
    best = recommend(rows)
    print("\n| vote_share | min_err_mass | tp | fp | fn | unchanged rows voting |\n| --- | --- | --- | --- | --- | --- |")
    for r in rows:
        mark = " **<-**" if r is best else ""
        print(f"| {r['vote_share']} | {r['min_err_mass']} | {r['tp']} | {r['fp']} | {r['fn']} | "
              f"{100 * r['unchanged_rows_voting']:.1f} %{mark} |")
    print(f"\nrecommended: vote_share {best['vote_share']}, min_err_mass {best['min_err_mass']} "
          f"(tp {best['tp']}, fp {best['fp']}, fn {best['fn']})")
    if args.json_out:
        args.json_out.write_text(json.dumps({"runs": [{k: (sorted(v) if isinstance(v, set) else v) for k, v in r.items()}
                                                       for r in runs], "grid": rows, "recommended": best}, indent=2))


if __name__ == "__main__":
    main()
