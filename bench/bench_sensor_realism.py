"""Benchmark `sensor-realism` (issue 28): real lidar sweeps next to the synthetic frame at the same pose.

For every real sweep of the AV2 logs in the shared data (any AV2 / TbV sensor log folder works: pass
--logs), per range band: observed share, above-ground share, ground-intensity quantiles, paint/asphalt
contrast and points per observed cell, real / synthetic and their ratio; then PACE's erroneous share of
the observed prior cells with the log's own (correct) map as prior and with it moved 0.6 / 1.2 / 2.0 m
sideways, on the real frame and on the synthetic one. Pictures (real above synthetic: intensity, height,
density, prior, P(erroneous) correct and moved 1.2 m) go to --pictures.

Which log is which: 7fab2350 is the log the sensor's world and the recipe were chosen on; adcf7d18 is held
out (`CHOICE_LOGS`).

    .venv/bin/python -m bench.bench_sensor_realism [--checkpoint models/weights/priormaskmap_tiny.pt]
        [--logs DIR] [--pictures docs/validation/sensor_realism] [--json-out F]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from changedet.bench.sensor_realism import (
    RealismConfig,
    av2_sensor_logs,
    log_pairs,
    pace_class_shares,
    picture,
)
from changedet.paths import shared_data_dir

CHOICE_LOGS = ("7fab2350",)  # parameters and recipe chosen on these; every other log is held out
SHOWN = ("observed", "above_ground", "contrast", "points_per_cell", "int_q50", "int_q90", "int_q99")
RATIO_TARGET = (0.75, 1.33)  # issue 28: synthetic / real within this for observed, above-ground, contrast


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=Path("models/weights/priormaskmap_tiny.pt"))
    ap.add_argument("--logs", type=Path, default=None, help="folder of AV2 log folders (default: shared data av2/)")
    ap.add_argument("--pictures", type=Path, default=None, help="write one PNG per sweep here")
    ap.add_argument("--json-out", type=Path, default=None)
    args = ap.parse_args()
    from changedet.frames.network import load_checkpoint

    root = args.logs or shared_data_dir() / "av2"
    logs = av2_sensor_logs(root)
    if not logs:
        raise SystemExit(f"no AV2 logs with lidar sweeps under {root}")
    model, _ = load_checkpoint(args.checkpoint)
    cfg = RealismConfig()
    rows = []
    for log in logs:
        role = "choice" if log.name.startswith(CHOICE_LOGS) else "held out"
        for pair in log_pairs(log, cfg):
            print(f"\n{log.name[:8]} ({role}) sweep {pair.timestamp_ns}: {pair.sweeps} sweep(s) accumulated")
            model_r = np.asarray(cfg.sensor.ring_radii_m)
            real_r = pair.ring_radii[pair.ring_radii <= model_r.max() * 1.05]
            near = [float(np.min(np.abs(model_r - r)) / r) for r in real_r]
            print(f"  ground rings within the window: real {np.round(real_r, 1).tolist()}; relative gap to the "
                  f"nearest modelled ring: median {np.median(near):.3f}, max {np.max(near):.3f}")
            print(f"  {'band':9s} " + " ".join(f"{k:>22s}" for k in SHOWN) + "   (real / synthetic = ratio)")
            for band, r in pair.real_stats.items():
                s = pair.synthetic_stats[band]
                cells = [f"{r[k]:.3f}/{s[k]:.3f}={s[k] / r[k] if r[k] else float('nan'):.2f}" for k in SHOWN]
                print(f"  {band:9s} " + " ".join(f"{c:>22s}" for c in cells))
            real_by = pace_class_shares(model, pair.real, pair.vectors, cfg)
            syn_by = pace_class_shares(model, pair.synthetic[0], pair.vectors, cfg)
            real, syn = ({d: v["all"] for d, v in by.items()} for by in (real_by, syn_by))
            r0 = real[0.0]
            print("  PACE erroneous share of observed prior cells, prior moved " +
                  ", ".join(f"{d:g} m: real {real[d]:.3f} / synthetic {syn[d]:.3f}" for d in cfg.shifts_m))
            print(f"  real: moved 1.2 m / correct = {real.get(1.2, np.nan) / max(r0, 1e-9):.1f}x")
            print("  by class, real (correct -> moved 1.2 m): " + ", ".join(
                f"{k} {real_by[0.0][k]:.3f} -> {real_by.get(1.2, real_by[0.0])[k]:.3f}" for k in real_by[0.0] if k != "all"))
            if args.pictures:
                print(f"  picture: {picture(pair, model, args.pictures / f'{log.name[:8]}_{pair.timestamp_ns}.png', cfg)}")
            rows.append({"log": log.name, "role": role, "timestamp_ns": pair.timestamp_ns, "sweeps": pair.sweeps,
                         "real": pair.real_stats, "synthetic": pair.synthetic_stats,
                         "pace_real": {str(k): v for k, v in real.items()},
                         "pace_synthetic": {str(k): v for k, v in syn.items()},
                         "pace_real_by_class": {str(k): v for k, v in real_by.items()},
                         "pace_synthetic_by_class": {str(k): v for k, v in syn_by.items()}})
    print("\nsummary (band 'all'): synthetic / real ratio, target "
          f"{RATIO_TARGET[0]}-{RATIO_TARGET[1]}; PACE erroneous share real, correct -> moved 1.2 m")
    for r in rows:
        a, b = r["real"]["all"], r["synthetic"]["all"]
        ratio = " ".join(f"{k} {b[k] / a[k] if a[k] else float('nan'):.2f}" for k in ("observed", "above_ground", "contrast"))
        print(f"  {r['log'][:8]} {r['role']:8s} {r['timestamp_ns']}: {ratio}; PACE {r['pace_real']['0.0']:.3f} -> "
              f"{r['pace_real'].get('1.2', float('nan')):.3f}")
    if args.json_out:
        args.json_out.write_text(json.dumps({"checkpoint": str(args.checkpoint), "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
