"""Benchmark: scenarios succeed for every seed on every real map (issue 16).

For each map of the shared data and each seed, the scenario of `changedet simulate` (world changes +
the drive plan; no rendering, which cannot fail for lack of a lane) and the scenario of
`changedet bench changes` (its change count and nights) are made. Prints the failures per map (none
expected) and the time per scenario.

    .venv/bin/python -m bench.bench_scenario_seeds [--seeds 30] [--simulate-changes 4] [--simulate-drives 4]
"""

from __future__ import annotations

import argparse
import time

from changedet.bench.changes import ChangeBenchConfig, _scenario
from changedet.paths import shared_data_dir
from changedet.synth.dataset import load_world, validation_maps
from changedet.synth.simulate import SimulateConfig, make_scenario
from mapstore.crs import utm_region

BENCH_CHANGES = {"mapping_example.osm": 8}  # `bench changes --changes` used for each map (docs/results.md)
DEFAULT_BENCH_CHANGES = 4
TRAVERSALS = 3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--simulate-changes", type=int, default=4)
    ap.add_argument("--simulate-drives", type=int, default=4)
    args = ap.parse_args()
    region = utm_region("seeds", 17)  # the frame does not matter for planning
    print(f"maps from {shared_data_dir()}; seeds 0..{args.seeds - 1}")
    for path in validation_maps():
        world = load_world(path)
        n_bench = BENCH_CHANGES.get(path.name, DEFAULT_BENCH_CHANGES)
        for what, n in (("simulate", args.simulate_changes), ("bench changes", n_bench)):
            fails, t0 = [], time.perf_counter()
            for seed in range(args.seeds):
                try:
                    if what == "simulate":
                        make_scenario(world.elements, world.lanes, region, 1,
                                      SimulateConfig(n_changes=n, n_drives=args.simulate_drives, seed=seed))
                    else:
                        _scenario(world.elements, world.lanes, region, 1, n, TRAVERSALS, seed, ChangeBenchConfig())
                except ValueError as e:
                    fails.append(f"seed {seed}: {e}")
            per = (time.perf_counter() - t0) / args.seeds
            print(f"{path.name[:20]:20s} {what:14s} --changes {n}: {len(fails)} of {args.seeds} seeds fail "
                  f"({per:.1f} s per scenario)" + "".join(f"\n    {f}" for f in fails[:5]), flush=True)


if __name__ == "__main__":
    main()
