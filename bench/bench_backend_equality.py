"""Benchmark `backend-equality` (issue 31): the fast path decides as the reference on every validation run.

For each validation map and seed, `changedet bench changes --frames model` runs on the reference (torch) and
on a fast backend (onnx by default), in the same process one after the other, each in its own store. Then:

- tiles: every tile's final state (unchanged / suspect / changed / patched) is the same;
- patches: the same patches (their tiles, status and op kinds);
- geometry: the final maps hold the same elements (per class, matched nearest first), the largest Hausdorff
  distance between matched elements (target <= 2 cm);
- speed: the two runs' `process` time and the ratio (the first fast run also builds the export, cached
  after by checkpoint hash: the median is the figure);
- the reference run's own change figures (tile F1 with tp / fp / fn, false-update share, events found,
  changed-area AP gain), so one pass also gives the change benchmark over the seeds.

    .venv/bin/python -m bench.bench_backend_equality [--backend onnx] [--seeds 0,1,2] [--maps val]
        [--changes 4] [--traversals 3] [--json-out F]

The Lanelet2 map runs with --changes 8 as in docs/results.md's change benchmark; the AV2 maps with --changes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
from pathlib import Path

from changedet.bench.changes import REGION, run_change_benchmark
from changedet.night import tile_states
from changedet.patches.lifecycle import list_patches
from changedet.synth.dataset import validation_maps
from mapstore.store import MapStore

GEOMETRY_ATOL_M = 0.02  # issue 31: applied patches' geometry within 2 cm of the reference's
LANELET2_CHANGES = 8  # the change benchmark's Lanelet2 scenario (docs/results.md)


def final_state(workdir: Path) -> dict:
    """What a finished change-benchmark run left in its store: tile states, patches, current elements."""
    with MapStore.open(workdir / "bench.duckdb") as store:
        tiles = {s["tile_id"]: s["state"] for s in tile_states(store, REGION)}
        patches = sorted((tuple(sorted(p.tiles)), p.status, tuple(sorted(op.kind for op in p.ops)))
                         for p in list_patches(store, REGION))
        elements = [(e.cls, e.geom) for e in store.elements(REGION)]
    return {"tiles": tiles, "patches": patches, "elements": elements}


def geometry_gap(ref: list, fast: list) -> tuple[float, int]:
    """(largest Hausdorff distance between matched elements in m, elements left unmatched): each reference
    element takes the nearest unmatched fast element of its class."""
    free = list(range(len(fast)))
    worst, unmatched = 0.0, 0
    for cls, g in ref:
        cand = [j for j in free if fast[j][0] == cls]
        if not cand:
            unmatched += 1
            continue
        j = min(cand, key=lambda k: g.hausdorff_distance(fast[k][1]))
        worst = max(worst, g.hausdorff_distance(fast[j][1]))
        free.remove(j)
    return worst, unmatched + len(free)


def change_figures(res: dict) -> dict:
    """One `run_change_benchmark` result -> the change benchmark's headline figures."""
    t, ev = res["tiles"], res["events"]
    return {"tile_f1": round(t["f1"], 3), "tp": t["tp"], "fp": t["fp"], "fn": t["fn"],
            "false_update_share": round(res["false_updates"]["share"], 4),
            "events_found": f"{ev['detected']}/{ev['events']}",
            "change_area_ap_gain": res["change_area_quality"].get("gain_points_present")}


def compare(ref: dict, fast: dict) -> dict:
    """Two `final_state`s -> the equality figures of one run."""
    diff_tiles = sorted(t for t in set(ref["tiles"]) | set(fast["tiles"]) if ref["tiles"].get(t) != fast["tiles"].get(t))
    gap, unmatched = geometry_gap(ref["elements"], fast["elements"])
    return {"tiles": len(ref["tiles"]), "tiles_differing": len(diff_tiles), "same_patches": ref["patches"] == fast["patches"],
            "patches": len(ref["patches"]), "elements": len(ref["elements"]), "elements_unmatched": unmatched,
            "max_geometry_gap_m": round(gap, 4)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", default="onnx", help="the fast backend: onnx | onnx-int8")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--maps", default="val", help="'val' (the validation maps) or comma-separated map sources")
    ap.add_argument("--changes", type=int, default=4)
    ap.add_argument("--traversals", type=int, default=3)
    ap.add_argument("--checkpoint", type=Path, default=None)
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args()
    maps = [str(p) for p in validation_maps()] if args.maps == "val" else args.maps.split(",")
    if not maps:
        raise SystemExit("no validation maps: is the shared data there (../shared/data or $CHANGEDET_DATA)?")
    rows = []
    for m in maps:
        n = LANELET2_CHANGES if m.endswith(".osm") else args.changes
        for seed in (int(s) for s in args.seeds.split(",")):
            with tempfile.TemporaryDirectory(prefix="changedet-eq-") as tmp:
                runs, secs, figures = {}, {}, {}
                for b in ("torch", args.backend):
                    res = run_change_benchmark(m, n, args.traversals, seed, "model", checkpoint=args.checkpoint,
                                               workdir=Path(tmp) / b, backend=b)
                    runs[b], secs[b] = final_state(Path(tmp) / b), res["timings_s"]["process"]
                    figures[b] = change_figures(res)
            row = {"map": Path(m).name, "seed": seed, **compare(runs["torch"], runs[args.backend]),
                   "process_s": secs, "speedup": round(secs["torch"] / max(secs[args.backend], 1e-9), 3),
                   "change_figures": figures}
            rows.append(row)
            ok = row["tiles_differing"] == 0 and row["same_patches"] and row["elements_unmatched"] == 0 \
                and row["max_geometry_gap_m"] <= GEOMETRY_ATOL_M
            print(f"{row['map'][:24]:24s} seed {seed}: tiles differing {row['tiles_differing']}/{row['tiles']}, "
                  f"patches same {row['same_patches']} ({row['patches']}), elements unmatched "
                  f"{row['elements_unmatched']}/{row['elements']}, max gap {row['max_geometry_gap_m'] * 100:.1f} cm, "
                  f"process {secs['torch']:.1f} s -> {secs[args.backend]:.1f} s ({row['speedup']:.2f}x)  "
                  f"{'IDENTICAL' if ok else 'DIFFERENT'}", flush=True)
            f = figures["torch"]
            print(f"    reference: tile F1 {f['tile_f1']:.2f} ({f['tp']} / {f['fp']} / {f['fn']}), false updates "
                  f"{f['false_update_share'] * 100:.1f} %, events {f['events_found']}, changed-area AP gain "
                  f"{f['change_area_ap_gain']}", flush=True)
    same = sum(r["tiles_differing"] == 0 and r["same_patches"] and r["elements_unmatched"] == 0
               and r["max_geometry_gap_m"] <= GEOMETRY_ATOL_M for r in rows)
    print(f"\n{same} of {len(rows)} runs identical (tiles, patches, geometry within {GEOMETRY_ATOL_M * 100:.0f} cm); "
          f"process speed-up median {statistics.median(r['speedup'] for r in rows):.2f}x ({args.backend} vs torch)")
    if args.json_out:
        args.json_out.parent.mkdir(parents=True, exist_ok=True)
        args.json_out.write_text(json.dumps({"backend": args.backend, "runs": rows, "identical": same}, indent=2))


if __name__ == "__main__":
    main()
