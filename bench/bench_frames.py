"""Benchmark: how fast the scenario engine makes sensor frames, and how map-like they are.

    .venv/bin/python -m bench.bench_frames [--frames 200] [--repeats 5] [--json]

Measures, median over repeats (CPU time of this process, so one core; wall time beside it):
  * render_frame alone on the true vectors of windows along drives (procedural junction world and,
    when the shared data is present, the AV2 maps along their real ego poses): frames/s;
  * window query + render_frame together (what `simulate` does per frame);
  * the AV2 lidar adapter: real sweeps -> BEV frames per second.
Target (issue 3): well above the model's inference rate (>= 200 frames/s on one core).
It also prints the divider enrichment of the frames (the brightest 1% of observed ground cells:
fraction within 0.5 m of a true divider over the fraction of all observed ground cells), the number
the AV2 adapter test compares with the raw lidar (real AV2 adcf7d18: 9.8).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import shapely

from changedet.paths import shared_data_dir
from changedet.synth.drives import DriveConfig, av2_poses, plan_traversals
from changedet.sensor.synthetic import (
    CH_HEIGHT,
    CH_INTENSITY,
    SensorConfig,
    dashed_flags,
    observed_mask,
    render_frame,
)
from mapstore.elements import DIVIDER
from mapstore.window import WindowIndex
from models.bev import DEFAULT_GRID as G

TOP_FRAC, NEAR_M, GROUND_M = 0.01, 0.5, 0.3  # same definition as tests/test_av2_lidar.py


def _windows(elements, poses: list[tuple[float, float, float]]):
    idx = WindowIndex(elements, G.x_max, G.y_max)
    out = []
    for p in poses:
        v = idx.query(*p)
        out.append((p, v, dashed_flags(v, elements)))
    return idx, out


def _time(fn, n: int, repeats: int) -> tuple[float, float]:
    """(median frames/s by CPU time, median frames/s by wall time) of fn(i) for i < n."""
    cpu, wall = [], []
    for _ in range(repeats):
        c0, w0 = time.process_time(), time.perf_counter()
        for i in range(n):
            fn(i)
        cpu.append(n / max(time.process_time() - c0, 1e-9))
        wall.append(n / max(time.perf_counter() - w0, 1e-9))
    return statistics.median(cpu), statistics.median(wall)


def _enrichment(frames, windows) -> float:
    vals = []
    cells = shapely.points(G.cell_centres().reshape(-1, 2))
    for f, (_, vecs, _) in zip(frames, windows):
        divs = [v.pts for v in vecs if v.cls == DIVIDER]
        if not divs:
            continue
        near = (shapely.distance(cells, shapely.MultiLineString(divs)) < NEAR_M).reshape(G.shape)
        ground = observed_mask(f) & (np.abs(f[CH_HEIGHT]) < GROUND_M)
        ci = f[CH_INTENSITY][ground]
        top = ground & (f[CH_INTENSITY] >= np.quantile(ci, 1 - TOP_FRAC))
        if near[ground].mean() > 0:
            vals.append(near[top].mean() / near[ground].mean())
    return float(np.median(vals)) if vals else float("nan")


def bench_world(name: str, elements, poses, frames: int, repeats: int, cfg: SensorConfig) -> dict:
    poses = poses[:frames]
    idx, wins = _windows(elements, poses)
    rng = np.random.default_rng(0)
    render = lambda i: render_frame(wins[i][1], rng, cfg, pose=wins[i][0], dashed=wins[i][2])

    def both(i):
        p = poses[i]
        v = idx.query(*p)
        render_frame(v, rng, cfg, pose=p, dashed=dashed_flags(v, elements))

    n = len(wins)
    cpu, wall = _time(render, n, repeats)
    cpu2, wall2 = _time(both, n, repeats)
    sample = [render_frame(v, np.random.default_rng(k), cfg, pose=p, dashed=d) for k, (p, v, d) in enumerate(wins[:40])]
    return {"world": name, "frames": n, "vectors_per_frame": float(np.mean([len(w[1]) for w in wins])),
            "render_fps_cpu": cpu, "render_fps_wall": wall, "window_render_fps_cpu": cpu2,
            "window_render_fps_wall": wall2, "observed_frac": float(np.mean([observed_mask(f).mean() for f in sample])),
            "divider_enrichment": _enrichment(sample, wins[:40])}


def bench_av2_adapter(repeats: int) -> dict | None:
    from changedet.sensor.av2 import GroundRaster, av2_frame, sweep_timestamps

    root = shared_data_dir() / "av2"
    sweeps = [(log, ts, GroundRaster.from_log(log)) for log in sorted(root.glob("*/")) for ts in sweep_timestamps(log)]
    if not sweeps:
        return None
    cpu, wall = _time(lambda i: av2_frame(sweeps[i][0], sweeps[i][1], ground=sweeps[i][2]), len(sweeps), repeats)
    return {"sweeps": len(sweeps), "adapter_fps_cpu": cpu, "adapter_fps_wall": wall}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cfg = SensorConfig()
    rows = []

    from changedet.synth.procedural import procedural_world

    world = procedural_world()
    drives = plan_traversals(world.lanes, np.random.default_rng(0), 8, cfg=DriveConfig(duration_s=30.0))
    poses = [d.true_poses.pose(k) for d in drives for k in range(len(d))]
    rows.append(bench_world("procedural junction", world.elements, poses, args.frames, args.repeats, cfg))

    av2_root = shared_data_dir() / "av2"
    if av2_root.is_dir():
        from mapstore.importers.av2 import read_av2

        for log in sorted(p for p in av2_root.iterdir() if p.is_dir()):
            res = read_av2(log)
            p = av2_poses(log, rate_hz=10.0)  # 10 Hz to get enough frames out of ~16 s of driving
            poses = [p.pose(k) for k in range(len(p))]
            rows.append(bench_world(f"AV2 {log.name[:8]} (real poses)", res.elements, poses, args.frames,
                                    args.repeats, cfg))
    adapter = bench_av2_adapter(args.repeats) if av2_root.is_dir() else None
    if args.json:
        print(json.dumps({"worlds": rows, "av2_adapter": adapter}, indent=2))
        return
    print(f"render_frame, median of {args.repeats} repeats (CPU-time frames/s = one core; wall in brackets)")
    print(f"{'world':32s} {'frames':>6s} {'vec/fr':>6s} {'render fps':>18s} {'window+render fps':>20s} {'observed':>8s} {'enrich':>7s}")
    for r in rows:
        print(f"{r['world']:32s} {r['frames']:6d} {r['vectors_per_frame']:6.1f} "
              f"{r['render_fps_cpu']:8.0f} ({r['render_fps_wall']:6.0f}) "
              f"{r['window_render_fps_cpu']:9.0f} ({r['window_render_fps_wall']:6.0f}) "
              f"{r['observed_frac']:8.2f} {r['divider_enrichment']:7.1f}")
    if adapter:
        print(f"AV2 lidar adapter: {adapter['sweeps']} real sweeps, {adapter['adapter_fps_cpu']:.1f} frames/s CPU "
              f"({adapter['adapter_fps_wall']:.1f} wall), incl. reading the feather, pose and ground raster lookup")


if __name__ == "__main__":
    main()
