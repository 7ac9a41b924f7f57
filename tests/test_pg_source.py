"""PGMapNet as the vector source (changedet.frames.pg_source): PACE from PriorMaskMap, vectors from PGMapNet.

Tiny networks with random weights (saved with models.train.save_weights into tmp) on a small simulated
procedural scenario (no SD layer in the store: the SD map is derived from the lane graph), one log's
oracle evidence ingested first so the store holds observations for the map memory. Checks:

* the frames: PACE and beta identical to the PriorMaskMap source's, vectors identical to a direct PGMapNet
  forward on the same sensor, SD and memory rasters (ego metres inside the range, classes 0..2, 20 points);
* the region context: derived SD roads under the drive, the memory raster from the observations around
  the pose (zeros with no observations), pickling of source and snapshot (workers), temporal fusion;
* make_source / CLI: `--model pgmapnet[:PATH]`, a clear error for a missing checkpoint;
* `bench changes --vectors pgmapnet`: the JSON key naming the source, and the CLI's errors.
"""

from __future__ import annotations

import json
import math
import pickle
from dataclasses import replace
from datetime import UTC, datetime

import numpy as np
import pytest
import torch
from cli_run import run_cli

from changedet.evidence.ingest import IngestMeta, ingest_traversal
from changedet.frames.logs import list_logs, read_log
from changedet.frames.network import FrameSourceError, InferConfig, ModelFrameSource, OracleFrameSource
from changedet.frames.outputs import FrameOutputs
from changedet.frames.pg_source import (
    DEFAULT_PG_CHECKPOINT,
    PGFrameSource,
    RegionContext,
    ego_motion,
    load_pg_checkpoint,
    parse_pg_spec,
)
from changedet.frames.snapshot import PriorSnapshot
from changedet.frames.sources import make_source
from changedet.synth.drives import DriveConfig
from changedet.synth.mix import ChangeMix
from changedet.synth.procedural import procedural_world
from changedet.synth.simulate import SimulateConfig, simulate
from mapstore.crs import tmerc_region
from mapstore.importers import ImportResult
from mapstore.store import MapStore
from models.bev import DEFAULT_GRID, NUM_POINTS
from models.config import tiny as pmm_tiny
from models.pgmapnet import build_pgmapnet
from models.pgmapnet_config import tiny as pg_tiny
from models.priormaskmap import build_model, postprocess
from models.train import save_weights

torch.set_num_threads(1)
REGION = "proc"
# smaller than tiny so that every forward pass is a fraction of a second on a shared 2-core CPU
PG_SMALL = replace(pg_tiny(), embed_dim=32, stem_channels=8, num_queries=12, ffn_dim=64, ssm_headdim=16)
PMM_SMALL = replace(pmm_tiny(), embed_dim=32, ffn_dim=64, stem_channels=8, pace_head_channels=8,
                    num_decoder_layers=1, max_raster_tokens=64)
SIM = SimulateConfig(n_changes=1, n_drives=2, nights=1, seed=5, changed_share=0.5,
                     mix=ChangeMix({"delete_crosswalk": 1.0}), drive=DriveConfig(duration_s=8.0))
ALL = InferConfig(score_threshold=0.0)  # random weights score ~0.01: keep every decoded vector


def _save(model, path, name: str, family: str):
    torch.manual_seed(0)
    save_weights(model, path, {"model": name, "family": family})
    return path


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("pg_source")
    torch.manual_seed(0)
    pmm = _save(build_model(PMM_SMALL), root / "pmm.pt", "priormaskmap", "priormaskmap")
    pg = _save(build_pgmapnet(PG_SMALL), root / "pg.pt", "pgmapnet", "pgmapnet")
    temporal = _save(build_pgmapnet(replace(PG_SMALL, use_temporal=True)), root / "pg_t.pt", "pgmapnet", "pgmapnet")
    db, logs = root / "store.duckdb", root / "logs"
    w = procedural_world()
    with MapStore.open(db) as st:
        st.import_result(ImportResult(tmerc_region(REGION, 24.94, 60.17), w.elements, w.lanes, source="procedural"))
        simulate(st, REGION, logs, SIM)
        first = list_logs(logs)[0]
        from changedet.evidence.process import process_log

        ev = process_log(PriorSnapshot.from_store(st, REGION, context=False), first, OracleFrameSource())
        ingest_traversal(st, REGION, first.name, ev, IngestMeta(observed_at=datetime(2024, 1, 1, tzinfo=UTC)))
        snap = PriorSnapshot.from_store(st, REGION)
    return {"root": root, "db": db, "logs": logs, "pmm": pmm, "pg": pg, "pg_t": temporal, "snap": snap,
            "log": read_log(list_logs(logs)[1]), "first_obs": len(ev.observations)}


def test_frames_pace_from_priormaskmap_vectors_from_pgmapnet(world):
    snap, log = world["snap"], world["log"]
    src = PGFrameSource(world["pg"], world["pmm"], config=ALL)
    src.check()
    frames = src.frames(log, snap.index, snap.context)
    base = ModelFrameSource(world["pmm"], config=ALL).frames(log, snap.index)
    assert len(frames) == len(base) == len(log)
    pg, grid, name = load_pg_checkpoint(world["pg"])
    assert name == "pgmapnet" and grid == DEFAULT_GRID
    for k in (0, len(log) - 1):
        f, b = frames[k], base[k]
        assert isinstance(f, FrameOutputs)
        f.validate(f"frame {k}")
        assert np.array_equal(f.pace_probs, b.pace_probs) and np.array_equal(f.beta, b.beta)  # decisions: PMM
        assert np.array_equal(f.observed, b.observed) and np.array_equal(f.prior_occupied, b.prior_occupied)
        # vectors: PGMapNet on the same sensor frame and the context's rasters and anchors
        pose = log.poses.pose(k)
        batch = {"sensor": torch.from_numpy(log.frame(k)[None]),
                 "sd_raster": torch.from_numpy(snap.context.sd_raster(pose, grid)[None]),
                 "memory_raster": torch.from_numpy(snap.context.memory_raster(pose, grid)[None])}
        anchors = snap.context.anchors(pose, grid, pg.cfg.num_anchors, pg.cfg.num_points)
        batch.update({key: torch.from_numpy(v[None]) for key, v in anchors.items()})
        with torch.inference_mode():
            want = postprocess(pg(batch), 0.0, grid)[0]
        assert len(f.vectors) == len(want) == PG_SMALL.num_queries  # top-Q (query, class) pairs
        assert len(b.vectors) == PMM_SMALL.num_queries
        for v, (c, p, s) in zip(f.vectors, want):
            assert v.cls == c and v.score == pytest.approx(s, abs=1e-5) and np.allclose(v.pts, p, atol=1e-4)  # batch of 16 vs 1: float32 rounding
            assert v.pts.shape == (NUM_POINTS, 2) and 0 <= v.cls <= 2
            assert np.all(np.abs(v.pts[:, 0]) <= grid.x_max) and np.all(np.abs(v.pts[:, 1]) <= grid.y_max)
        assert not all(np.allclose(v.pts, w.pts) for v, w in zip(f.vectors, b.vectors))  # not PMM's vectors


def test_region_context_sd_and_memory(world):
    ctx, log = world["snap"].context, world["log"]
    assert ctx.sd_source == "derived" and ctx.roads()  # procedural import: no SD layer, lanes only
    assert len(ctx.observations) == world["first_obs"] > 0
    pose = log.poses.pose(len(log) // 2)
    sd = ctx.sd_raster(pose, DEFAULT_GRID)
    mem = ctx.memory_raster(pose, DEFAULT_GRID)
    assert sd.shape == (1, 200, 100) and sd.dtype == np.float32 and set(np.unique(sd)) <= {0.0, 1.0}
    assert sd[0, 90:110, 35:65].any(), "the car drives on a road: an SD centreline near the ego position"
    assert mem.shape == (3, 200, 100) and mem.dtype == np.float32
    first = read_log(list_logs(world["logs"])[0])
    assert ctx.memory_raster(first.poses.pose(len(first) // 2), DEFAULT_GRID).any(), "memory where it was observed"
    far = (pose[0] + 5000.0, pose[1], pose[2])
    assert not ctx.memory_raster(far, DEFAULT_GRID).any() and not ctx.sd_raster(far, DEFAULT_GRID).any()
    empty = RegionContext(REGION, [], [], [])
    assert empty.sd_source == "none" and not empty.memory_raster(pose, DEFAULT_GRID).any()
    with MapStore.open(world["db"], read_only=True) as st:  # the store's SD layer wins over derivation
        roads = ctx.roads()[:3]
        assert RegionContext(REGION, roads, st.lanes(REGION), []).sd_source == "store"


def test_source_and_snapshot_pickle_for_workers(world):
    snap, log = world["snap"], world["log"]
    src = make_source("model", f"pgmapnet:{world['pg']}")
    assert isinstance(src, PGFrameSource) and src.pg_checkpoint == world["pg"]
    src = PGFrameSource(world["pg"], world["pmm"], config=ALL)
    src2, snap2 = pickle.loads(pickle.dumps(src)), pickle.loads(pickle.dumps(snap))
    assert snap2.context is not None and len(snap2.context.observations) == len(snap.context.observations)
    short = replace(log, sensor=log.sensor[:2], poses=replace(log.poses, timestamp_ns=log.poses.timestamp_ns[:2],
                    x=log.poses.x[:2], y=log.poses.y[:2], yaw=log.poses.yaw[:2]))
    a = src.frames(short, snap.index, snap.context)
    b = src2.frames(short, snap2.index, snap2.context)
    assert [len(f.vectors) for f in a] == [len(f.vectors) for f in b]
    assert all(np.allclose(u.pts, v.pts) for fa, fb in zip(a, b) for u, v in zip(fa.vectors, fb.vectors))
    with pytest.raises(FrameSourceError, match="SD layer and map memory"):
        src.frames(short, snap.index, None)


def test_temporal_fusion_runs_in_log_order(world):
    snap, log = world["snap"], world["log"]
    src = PGFrameSource(world["pg_t"], world["pmm"], config=replace(ALL, batch_size=3))
    frames = src.frames(log, snap.index, snap.context)
    assert len(frames) == len(log) and all(len(f.vectors) == PG_SMALL.num_queries for f in frames)
    # ego motion: the current pose in the previous ego frame
    m = ego_motion((10.0, 5.0, math.pi / 2), (10.0, 7.0, math.pi / 2 + 0.1))
    assert np.allclose(m, [2.0, 0.0, 0.1], atol=1e-6)


def test_missing_checkpoint_and_cli_error(world, capsys, tmp_path):
    assert parse_pg_spec("pgmapnet") == DEFAULT_PG_CHECKPOINT and parse_pg_spec("x.pt") is None
    missing = tmp_path / "none.pt"
    with pytest.raises(FrameSourceError, match=r"no PGMapNet checkpoint at .*none\.pt; train one with "
                                               r"`changedet train --model pgmapnet"):
        make_source("model", f"pgmapnet:{missing}").check()
    with pytest.raises(FrameSourceError, match="not PGMapNet"):
        load_pg_checkpoint(world["pmm"])
    with pytest.raises(ValueError, match="--frames model"):
        make_source("oracle", "pgmapnet")
    code, out, err = run_cli(["run", "--db", world["db"], "--logs", world["logs"], "--model", f"pgmapnet:{missing}"],
                             capsys)
    assert code == 1 and "no PGMapNet checkpoint at" in err + out and "changedet train --model pgmapnet" in err + out
    if not DEFAULT_PG_CHECKPOINT.exists():  # `--model pgmapnet`: the default checkpoint, named in the error
        with pytest.raises(FrameSourceError, match=f"no PGMapNet checkpoint at {DEFAULT_PG_CHECKPOINT}"):
            make_source("model", "pgmapnet").check()


def test_bench_changes_reports_the_vector_source(world, capsys):
    from changedet.bench.changes import ChangeBenchConfig, run_change_benchmark

    cfg = ChangeBenchConfig(random_drives_per_night=0, duration_s=5.0)
    res = run_change_benchmark("procedural", 1, 1, seed=2, frames="model", cfg=cfg, checkpoint=world["pmm"],
                               vectors=f"pgmapnet:{world['pg']}")
    assert res["vectors"] == "pgmapnet" and res["frames"] == "model" and res["logs"] == 1
    g = res["patch_geometry_error_pgmapnet"]
    assert set(g) == {"median_m", "p90_m", "n", "unmatched"} and g["n"] == res["patch_geometry_error"]["n"]
    assert "patch_geometry_error_priormaskmap" not in res
    json.dumps(res)
    for args, msg, exit_code in ((["--frames", "oracle", "--vectors", "pgmapnet"], "need --frames model", 1),
                                 (["--frames", "model", "--vectors", "bogus"], "--vectors must be one of", 2)):
        code, out, err = run_cli(["bench", "changes", "--map", "procedural", "--changes", "1", *args], capsys)
        assert code == exit_code and msg in err + out, (args, out, err)  # an unknown --vectors: usage (2)
