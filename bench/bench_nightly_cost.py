"""Benchmark: the cost of the nightly `process` step, PriorMaskMap on the torch reference against the ONNX
fast paths (`InferConfig.backend` "onnx" and "onnx-int8"), all in the same run (issue 31).

    .venv/bin/python -m bench.bench_nightly_cost [--map PATH] [--drives 6] [--seconds 30] [--changes 2]
        [--threads 1,2] [--repeats 3] [--batch 16] [--net-batches 4] [--seed 0]
        [--backends torch,onnx,onnx-int8] [--json OUT] [--smoke]

A scenario like `changedet bench changes` (the map imported into a temporary store, `--changes` real-world
changes, `--drives` simulated drive logs of `--seconds` at 2 Hz; the map defaults to the Lanelet2
mapping_example of the shared data, else the procedural world). Then, per backend (`--backends`, the
reference first):

  * end to end: `changedet.evidence.process.process_log` over every log (read, prior windows, network, cells,
    local map, vector evidence), with the network on the first `--threads` value. Reported as frames per
    core-second = frames / CPU seconds of the process (all its threads), and frames per wall second;
  * network only: `--net-batches` batches of `--batch` frames from the logs (sensor and prior inputs built
    once), one forward pass each, for every thread count of `--threads`: frames/s and frames/s per thread.

Backends alternate inside every repeat (their order rotates from one repeat to the next), so load changes hit
all alike; it prints medians over repeats and each backend's speed-up over the reference (the median of the
per-repeat ratios). The ONNX exports are built (or read from the cache) before any timing, and their build
times are reported. As an equality check on the bench's own frames it reports each backend's PACE argmax
agreement and largest beta difference with the reference, and whether every log's evidence covers the same
tiles.
`--smoke` is a 2-frame run that only checks that the harness works (its numbers mean nothing).
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from changedet.bench.changes import import_sources
from changedet.evidence.process import process_log
from changedet.frames.logs import list_logs, read_log
from changedet.frames.network import INFER_BACKENDS, InferConfig, ModelFrameSource, prior_inputs
from changedet.frames.snapshot import PriorSnapshot
from changedet.paths import shared_data_dir
from changedet.synth.drives import DriveConfig
from changedet.synth.simulate import SimulateConfig, simulate
from mapstore.store import MapStore

BACKENDS = ("torch", "onnx", "onnx-int8")  # the first is the reference the others are compared with
REGION = "bench"
LANELET2_MAP = Path("lanelet2") / "mapping_example.osm"  # the scenario map, under the shared data
FALLBACK_MAP = "procedural"


@dataclass(frozen=True)
class CostConfig:
    map: str | None = None  # None: the shared Lanelet2 map where present, else FALLBACK_MAP
    drives: int = 6  # simulated drive logs
    seconds: float = 30.0  # per drive (2 Hz: 60 frames, as SimulateConfig's default)
    changes: int = 2  # real-world changes in the scenario (some drives pass them)
    threads: tuple[int, ...] = (1, 2)  # network threads; the first also for the end-to-end runs
    repeats: int = 3
    batch: int = 16  # = InferConfig.batch_size
    net_batches: int = 4  # batches of the network-only measurement
    seed: int = 0
    backends: tuple[str, ...] = BACKENDS


SMOKE = CostConfig(drives=1, seconds=1.0, changes=1, threads=(1,), repeats=1, batch=2, net_batches=1)


def _map(cfg: CostConfig) -> str:
    if cfg.map is not None:
        return cfg.map
    p = shared_data_dir() / LANELET2_MAP
    return str(p) if p.is_file() else FALLBACK_MAP


def scenario(cfg: CostConfig, work: Path) -> tuple[PriorSnapshot, list[Path], str]:
    """The store, the simulated logs and the region's prior snapshot; returns (snapshot, log dirs, map)."""
    source = _map(cfg)
    sim = SimulateConfig(n_changes=cfg.changes, n_drives=cfg.drives, nights=1, seed=cfg.seed,
                         changed_share=0.5, drive=DriveConfig(duration_s=cfg.seconds))
    with MapStore.open(work / "bench.duckdb") as store:
        import_sources(store, [source], REGION)
        simulate(store, REGION, work / "logs", sim)
        snap = PriorSnapshot.from_store(store, REGION, context=False)
    return snap, list_logs(work / "logs"), source


def _source(backend: str, threads: int, batch: int) -> ModelFrameSource:
    return ModelFrameSource(config=InferConfig(backend=backend, torch_threads=threads, batch_size=batch))


def _timed(fn) -> tuple[float, float]:
    """(wall s, CPU s of the whole process) of one call."""
    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def _orders(backends: tuple[str, ...], repeats: int) -> list[tuple[str, ...]]:
    """The backends' order per repeat: rotated by one each repeat, so none always runs first."""
    return [backends[r % len(backends):] + backends[: r % len(backends)] for r in range(repeats)]


def end_to_end(snap: PriorSnapshot, logs: list[Path], cfg: CostConfig) -> dict:
    """process_log over every log per backend, interleaved; frames per core-second and per wall second."""
    t = cfg.threads[0]
    sources = {b: _source(b, t, cfg.batch) for b in cfg.backends}
    frames = sum(len(read_log(p)) for p in logs)
    runs: dict[str, list[tuple[float, float]]] = {b: [] for b in cfg.backends}
    evidence: dict[str, list] = {}
    for order in _orders(cfg.backends, cfg.repeats):
        for b in order:
            out: list = []
            runs[b].append(_timed(lambda b=b, out=out: out.extend(process_log(snap, p, sources[b]) for p in logs)))
            evidence[b] = out
    res: dict = {"frames": frames, "threads": t}
    ref = cfg.backends[0]
    for b in cfg.backends:
        res[b] = {"frames_per_core_s": statistics.median(frames / c for _, c in runs[b]),
                  "frames_per_wall_s": statistics.median(frames / w for w, _ in runs[b]),
                  "wall_s": [round(w, 3) for w, _ in runs[b]], "cpu_s": [round(c, 3) for _, c in runs[b]]}
        if b != ref:  # speed-up in core-seconds: the median of the per-repeat ratios
            res[b]["ratio_core_s"] = statistics.median(rc / bc for (_, rc), (_, bc) in zip(runs[ref], runs[b]))
            res[b]["same_tiles_every_log"] = all(np.array_equal(a.tile_ids, o.tile_ids)
                                                 for a, o in zip(evidence[ref], evidence[b]))
    return res


def _batches(snap: PriorSnapshot, logs: list[Path], cfg: CostConfig) -> list[dict]:
    """cfg.net_batches batches of cfg.batch frames from the logs, inputs as the frame source builds them."""
    icfg = InferConfig()
    frames = [(log, i) for log in (read_log(p) for p in logs) for i in range(len(log))]
    out = []
    for a in range(0, min(len(frames), cfg.batch * cfg.net_batches), cfg.batch):
        part = frames[a : a + cfg.batch]
        priors = [prior_inputs(snap.index.query(*log.poses.pose(i)), icfg) for log, i in part]
        batch = {"sensor": torch.from_numpy(np.stack([log.frame(i) for log, i in part]))}  # (B, 3, H, W)
        for k in ("prior_pts", "prior_cls", "prior_valid", "prior_raster"):
            batch[k] = torch.from_numpy(np.stack([p[k] for p in priors]))
        out.append(batch)
    return out


def network_only(snap: PriorSnapshot, logs: list[Path], cfg: CostConfig) -> dict:
    """Forward passes alone per backend and thread count, interleaved; plus the two backends' agreement."""
    batches = _batches(snap, logs, cfg)
    n = sum(len(b["sensor"]) for b in batches)
    res: dict = {"frames": n, "batch": cfg.batch}
    for t in cfg.threads:
        torch.set_num_threads(t)
        nets = {b: _source(b, t, cfg.batch).network() for b in cfg.backends}
        outs = {}

        def run(b: str, nets=nets, outs=outs) -> None:
            with torch.inference_mode():
                outs[b] = [nets[b](x) for x in batches]

        for b in cfg.backends:  # warm-up: first-call allocations, ORT's first-run optimisation
            run(b)
        times: dict[str, list[float]] = {b: [] for b in cfg.backends}
        for order in _orders(cfg.backends, cfg.repeats):
            for b in order:
                times[b].append(_timed(lambda b=b: run(b))[0])
        row = {b: {"frames_per_s": n / statistics.median(times[b]),
                   "frames_per_s_per_thread": n / statistics.median(times[b]) / t} for b in cfg.backends}
        ref = cfg.backends[0]
        for b in cfg.backends[1:]:
            row[b]["ratio"] = statistics.median(r / o for r, o in zip(times[ref], times[b]))
            pairs = list(zip(outs[ref], outs[b]))
            row[b]["pace_argmax_agreement"] = float(np.mean([(r["pace_logits"].argmax(1) == f["pace_logits"].argmax(1))
                                                             .float().mean().item() for r, f in pairs]))
            row[b]["beta_max_abs_diff"] = max(float((r["beta"] - f["beta"]).abs().max()) for r, f in pairs)
        res[f"threads_{t}"] = row
    return res


def bench(cfg: CostConfig) -> dict:
    with tempfile.TemporaryDirectory(prefix="changedet-cost-") as tmp:
        t = time.perf_counter()
        snap, logs, source = scenario(cfg, Path(tmp))
        res: dict = {"map": source, "logs": len(logs), "scenario_s": round(time.perf_counter() - t, 2),
                     "config": {k: v for k, v in vars(cfg).items()}}
        torch.set_num_threads(cfg.threads[0])
        for b in cfg.backends[1:]:  # the exports (built at first use or read from the cache), before any timing
            for t_ in cfg.threads:
                t = time.perf_counter()
                _source(b, t_, cfg.batch).network()
                res.setdefault("export_or_cache_s", {})[f"{b}, {t_} thread(s)"] = round(time.perf_counter() - t, 2)
        res["end_to_end"] = end_to_end(snap, logs, cfg)
        res["network"] = network_only(snap, logs, cfg)
    return res


def _print(res: dict) -> None:
    e = res["end_to_end"]
    print(f"map {res['map']}: {res['logs']} logs, {e['frames']} frames; network threads {e['threads']} end to end")
    print(f"export / cache load: {res['export_or_cache_s']} s")
    backends = res["config"]["backends"]
    ref = backends[0]
    print("end to end (process_log), medians:")
    for b in backends:
        extra = (f"  speed-up over {ref} {e[b]['ratio_core_s']:.2f}x, same tiles in every log: "
                 f"{e[b]['same_tiles_every_log']}" if b != ref else "")
        print(f"  {b:9s} {e[b]['frames_per_core_s']:7.2f} frames/core-s  {e[b]['frames_per_wall_s']:7.2f} frames/wall-s"
              + extra)
    n = res["network"]
    print(f"network only, {n['frames']} frames in batches of {n['batch']}, medians:")
    for key, row in n.items():
        if not key.startswith("threads_"):
            continue
        t = key.removeprefix("threads_")
        for b in backends:
            extra = (f"  speed-up {row[b]['ratio']:.2f}x, PACE argmax agreement {row[b]['pace_argmax_agreement']:.5f}, "
                     f"beta max |diff| {row[b]['beta_max_abs_diff']:.1e}" if b != ref else "")
            print(f"  {t} thread(s) {b:9s} {row[b]['frames_per_s']:7.2f} frames/s  "
                  f"{row[b]['frames_per_s_per_thread']:7.2f} frames/s per thread" + extra)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    d = CostConfig()
    ap.add_argument("--map", default=None, help="a map source (as `changedet bench changes --map`)")
    ap.add_argument("--drives", type=int, default=d.drives)
    ap.add_argument("--seconds", type=float, default=d.seconds)
    ap.add_argument("--changes", type=int, default=d.changes)
    ap.add_argument("--threads", default=",".join(map(str, d.threads)), help="comma-separated thread counts")
    ap.add_argument("--repeats", type=int, default=d.repeats)
    ap.add_argument("--batch", type=int, default=d.batch)
    ap.add_argument("--net-batches", type=int, default=d.net_batches)
    ap.add_argument("--seed", type=int, default=d.seed)
    ap.add_argument("--backends", default=",".join(d.backends),
                    help="comma-separated InferConfig backends, the reference first")
    ap.add_argument("--json", type=Path, default=None, help="also write the results to this file")
    ap.add_argument("--smoke", action="store_true", help="2 frames, 1 repeat: checks the harness only")
    args = ap.parse_args()
    try:
        threads = tuple(int(t) for t in args.threads.split(","))
    except ValueError:
        ap.error(f"--threads must be comma-separated integers, got {args.threads!r}")
    backends = tuple(args.backends.split(","))
    if len(backends) < 2 or any(b not in INFER_BACKENDS for b in backends):
        ap.error(f"--backends must name two or more of {', '.join(INFER_BACKENDS)}, got {args.backends!r}")
    cfg = CostConfig(map=args.map, drives=args.drives, seconds=args.seconds, changes=args.changes, threads=threads,
                     repeats=args.repeats, batch=args.batch, net_batches=args.net_batches, seed=args.seed,
                     backends=backends)
    if args.smoke:
        cfg = replace(SMOKE, map=args.map, seed=args.seed, backends=backends)
    res = bench(cfg)
    _print(res)
    if args.json is not None:
        args.json.write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
