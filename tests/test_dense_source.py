"""The dense network as a frame source (changedet.frames.dense_source) and where it is selectable.

A tiny untrained DenseNet (saved through the model zoo into tmp, as tests/test_dense.py does) whose class head
is set to say "divider everywhere" (weights 0, divider bias DIVIDER_LOGIT): the vectorizer then traces the same
lines in every frame, so the plumbing has vectors to carry without a trained checkpoint. A small PriorMaskMap
(random weights) gives PACE. Checks:

* the frames: PACE, beta, observed and the prior raster identical to the PriorMaskMap source's; vectors and
  class_probs those of a direct dense forward (vectorize with the source's decoding; quantised sigmoid);
  pickling for workers; the description each stage reads (decisions, patch defaults, night config);
* make_source / specs: `dense`, `dense:PATH`, `dense:` (a SpecError), the oracle refusing it;
* a missing checkpoint fails in one line naming `changedet train --model dense` (make_source, `run`,
  `bench changes`, `bench bootstrap`, `demo --bootstrap`) before anything runs; a wrong spec is a usage error (exit 2);
* `bench changes --vectors dense:PATH` end to end: the result names the vector source;
* `bench bootstrap --vectors dense:PATH` end to end through the nightly flow: every night's report says the
  vectors were the dense network's.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import replace

import numpy as np
import pytest
import torch
from cli_run import run_cli

from changedet.decide import MODEL_DECISION, DecisionConfig
from changedet.frames.dense_source import (
    DEFAULT_DENSE_CHECKPOINT,
    DenseFrameSource,
    DenseSourceConfig,
    load_dense_checkpoint,
)
from changedet.frames.descriptions import DENSE, NETWORKS, SpecError, describe, parse_spec
from changedet.frames.logs import list_logs, read_log
from changedet.frames.network import FrameSourceError, InferConfig, ModelFrameSource, load_checkpoint
from changedet.frames.outputs import quantize_class_probs
from changedet.frames.snapshot import PriorSnapshot
from changedet.frames.sources import bootstrap_model, make_source
from changedet.night import NightConfig
from changedet.patches.build import patch_config_for_source
from changedet.synth.drives import DriveConfig
from changedet.synth.mix import ChangeMix
from changedet.synth.procedural import procedural_world
from changedet.synth.simulate import SimulateConfig, simulate
from mapstore.crs import tmerc_region
from mapstore.elements import DIVIDER
from mapstore.importers import ImportResult
from mapstore.store import MapStore
from models.bev import NUM_POINTS
from models.config import tiny as pmm_tiny
from models.dense import DenseNet
from models.dense_config import DenseConfig
from models.priormaskmap import build_model
from models.train import save_weights
from models.vectorize import vectorize

torch.set_num_threads(1)
REGION = "proc"
DENSE_SMALL = DenseConfig(embed_dim=16, stem_channels=8, encoder_blocks=1, head_channels=8, head_layers=1)
PMM_SMALL = replace(pmm_tiny(), embed_dim=32, ffn_dim=64, stem_channels=8, pace_head_channels=8,
                    num_decoder_layers=1, max_raster_tokens=64)
DIVIDER_LOGIT = 2.0  # sigmoid 0.88 > the vectorizer's 0.5: every cell a divider cell
SIM = SimulateConfig(n_changes=1, n_drives=2, nights=1, seed=5, changed_share=0.5,
                     mix=ChangeMix({"delete_crosswalk": 1.0}), drive=DriveConfig(duration_s=4.0))


def _divider_everywhere() -> DenseNet:
    torch.manual_seed(0)
    net = DenseNet(DENSE_SMALL)
    with torch.no_grad():
        net.cls_head.weight.zero_()
        net.cls_head.bias.fill_(-DIVIDER_LOGIT)
        net.cls_head.bias[DIVIDER] = DIVIDER_LOGIT
    return net


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("dense_source")
    dense, pmm = root / "dense.pt", root / "pmm.pt"
    save_weights(_divider_everywhere(), dense, {"model": "dense", "family": "dense"})
    torch.manual_seed(0)
    save_weights(build_model(PMM_SMALL), pmm, {"model": "priormaskmap", "family": "priormaskmap"})
    db, logs = root / "store.duckdb", root / "logs"
    w = procedural_world()
    with MapStore.open(db) as st:
        st.import_result(ImportResult(tmerc_region(REGION, 24.94, 60.17), w.elements, w.lanes, source="procedural"))
        simulate(st, REGION, logs, SIM)
        snap = PriorSnapshot.from_store(st, REGION, context=False)
    return {"root": root, "db": db, "logs": logs, "dense": dense, "pmm": pmm, "snap": snap,
            "log": read_log(list_logs(logs)[0])}


def test_frames_pace_from_priormaskmap_vectors_and_classes_from_the_dense_net(world):
    snap, log = world["snap"], world["log"]
    src = DenseFrameSource(world["dense"], world["pmm"])
    src.check()
    frames = src.frames(log, snap.index)
    base = ModelFrameSource(world["pmm"]).frames(log, snap.index)
    assert len(frames) == len(base) == len(log)
    net, name = load_dense_checkpoint(world["dense"])
    assert name == "dense" and net.vectorize_cfg is None
    decoding = DenseSourceConfig().vectorize
    for k in (0, len(log) - 1):
        f, b = frames[k], base[k]
        f.validate(f"frame {k}")
        assert np.array_equal(f.pace_probs, b.pace_probs) and np.array_equal(f.beta, b.beta)  # decisions: PMM
        assert np.array_equal(f.observed, b.observed) and np.array_equal(f.prior_occupied, b.prior_occupied)
        with torch.inference_mode():
            res = net({"sensor": torch.from_numpy(log.frame(k)[None])})
        probs = res["seg_logits"].sigmoid().numpy()[0]  # (3, H, W)
        assert np.array_equal(f.class_probs, quantize_class_probs(probs))
        assert not np.array_equal(f.class_probs, b.class_probs)  # not PriorMaskMap's seg head
        assert f.class_probs[DIVIDER].min() > 0.5 * 255 and f.class_probs[1:].max() < 0.5 * 255
        want = [d for d in vectorize(probs, res["dir"].numpy()[0], decoding)
                if d[2] >= InferConfig().score_threshold]
        assert len(f.vectors) == len(want) > 0
        for v, (c, p, s) in zip(f.vectors, want):
            assert v.cls == c == DIVIDER and v.pts.shape == (NUM_POINTS, 2) and np.allclose(v.pts, p)
            assert v.score == pytest.approx(s)
    back = pickle.loads(pickle.dumps(src))  # workers get paths, not networks
    assert isinstance(back, DenseFrameSource) and back.dense_checkpoint == world["dense"]
    assert back.checkpoint == world["pmm"] and back.dense_config == src.dense_config


def test_the_description_is_what_every_stage_reads():
    d = describe("dense")
    assert d is DENSE and d.reads == ("sensor",) and "class_probs" in d.outputs and not d.needs_context
    assert DenseFrameSource.name == d.name and DenseFrameSource.vectors == d.vectors == "dense"
    assert DecisionConfig.for_source("dense") is MODEL_DECISION  # PACE from PriorMaskMap
    assert not patch_config_for_source("dense").retire_by_vectors  # as PGMapNet's: vectors build, PACE decides
    assert patch_config_for_source("model").retire_by_vectors and patch_config_for_source("oracle").retire_by_vectors
    assert NightConfig.for_source("dense").decision is MODEL_DECISION
    assert {n: (x.spec, x.maps_without_prior) for n, x in NETWORKS.items()} == {
        "model": ("priormaskmap", False), "pgmapnet": ("pgmapnet", True), "dense": ("dense", True)}
    with pytest.raises(ValueError, match="camera"):
        describe("camera")


def test_specs_and_a_missing_checkpoint(world, tmp_path, capsys):
    assert parse_spec("dense") == (DENSE, DEFAULT_DENSE_CHECKPOINT) and parse_spec("x.pt") is None
    assert isinstance(make_source("model", f"dense:{world['dense']}"), DenseFrameSource)
    assert make_source("model", "dense").dense_checkpoint == DEFAULT_DENSE_CHECKPOINT
    with pytest.raises(SpecError, match="give the checkpoint after 'dense:'"):
        make_source("model", "dense:")
    with pytest.raises(ValueError, match="--frames model"):
        make_source("oracle", "dense")
    assert bootstrap_model(None) == "pgmapnet" and bootstrap_model("dense:x.pt") == "dense:x.pt"
    with pytest.raises(SpecError, match=r"pgmapnet\[:PATH\], dense\[:PATH\]"):
        bootstrap_model("priormaskmap")
    missing = tmp_path / "none.pt"
    with pytest.raises(FrameSourceError, match=r"no dense checkpoint at .*none\.pt; train one with "
                                               r"`changedet train --model dense"):
        make_source("model", f"dense:{missing}").check()
    with pytest.raises(FrameSourceError, match="not the dense one"):
        load_dense_checkpoint(world["pmm"])
    # the dense checkpoint where PACE's network belongs: said so, with where it goes instead
    with pytest.raises(FrameSourceError, match=r"holds a dense network .*--vectors dense:"):
        load_checkpoint(world["dense"])
    if not DEFAULT_DENSE_CHECKPOINT.exists():  # `--model dense`: the default checkpoint, named in the error
        with pytest.raises(FrameSourceError, match=f"no dense checkpoint at {DEFAULT_DENSE_CHECKPOINT}"):
            make_source("model", "dense").check()
    before = sorted(p.name for p in (world["root"]).iterdir())
    cases = [(["run", "--db", world["db"], "--logs", world["logs"], "--model", f"dense:{missing}"]),
             (["bench", "changes", "--map", "procedural", "--changes", "1", "--frames", "model",
               "--vectors", f"dense:{missing}"]),
             (["bench", "bootstrap", "--map", "procedural", "--nights", "1", "--out", tmp_path / "boot",
               "--vectors", f"dense:{missing}"]),
             (["demo", "--bootstrap", "--out", tmp_path / "boot", "--vectors", f"dense:{missing}"])]
    for args in cases:
        code, out, err = run_cli(args, capsys)
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        assert code == 1 and len(lines) == 1, (args, out, err)
        assert "no dense checkpoint at" in lines[0] and "changedet train --model dense" in lines[0], (args, err)
    assert not (tmp_path / "boot").exists()  # nothing simulated or written
    assert sorted(p.name for p in (world["root"]).iterdir()) == before
    with MapStore.open(world["db"], read_only=True) as st:
        assert st.con.execute("SELECT count(*) FROM logs").fetchone()[0] == 0  # no log touched


@pytest.mark.parametrize("args", [
    ["bench", "changes", "--map", "procedural", "--changes", "1", "--frames", "model", "--vectors", "densely"],
    ["bench", "changes", "--map", "procedural", "--changes", "1", "--frames", "model", "--vectors", "dense:"],
    ["bench", "bootstrap", "--map", "procedural", "--vectors", "priormaskmap"],
    ["bench", "bootstrap", "--map", "procedural", "--vectors", "dense:x.pt", "--model", "pgmapnet"],
    ["demo", "--vectors", "dense"],
])
def test_a_wrong_spec_is_a_usage_error(args, capsys):
    code, out, err = run_cli(args, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "--vectors" in err + out, (out, err)


def test_bench_changes_with_dense_vectors_end_to_end(world, tmp_path, capsys):
    keep = tmp_path / "bench"
    code, out, err = run_cli(["bench", "changes", "--map", "procedural", "--changes", "1", "--traversals", "1",
                              "--seed", "2", "--random-drives", "0", "--duration", "4", "--frames", "model",
                              "--checkpoint", world["pmm"], "--vectors", f"dense:{world['dense']}", "--keep", keep,
                              "--json"], capsys)
    assert code == 0, err
    res = json.loads(out)
    assert res["vectors"] == "dense" and res["frames"] == "model" and res["logs"] >= 1
    assert set(res["patch_geometry_error_dense"]) == {"median_m", "p90_m", "n", "unmatched"}
    assert "patch_geometry_error_pgmapnet" not in res and "patch_geometry_error_priormaskmap" not in res
    with MapStore.open(keep / "bench.duckdb", read_only=True) as st:  # the traversal's local map: dense dividers
        classes = [r[0] for r in st.con.execute("SELECT cls FROM observations").fetchall()]
        pooled = st.con.execute("SELECT max(class_traversals) FROM cell_evidence").fetchone()[0]
    assert classes and set(classes) == {DIVIDER} and pooled == 1  # and the what-is-there layer pooled


def test_bench_bootstrap_with_dense_vectors_end_to_end(world, prefect_harness, tmp_path, capsys):
    out = tmp_path / "boot"
    code, stdout, err = run_cli(["bench", "bootstrap", "--map", "procedural", "--nights", "1", "--drives", "3",
                                 "--duration", "3", "--out", out, "--vectors", f"dense:{world['dense']}", "--json"],
                                capsys)
    assert code == 0, err
    res = json.loads(stdout)
    assert res["vectors"] == "dense" and len(res["nights"]) == 1 and res["nights"][0]["logs"] == 3
    report = json.loads((out / "runs" / "night-1" / "report.json").read_text())
    assert report["run"]["vectors"] == "dense" and report["logs"]["ingested"] == 3
    with MapStore.open(out / "bootstrap.duckdb", read_only=True) as st:  # what the drives saw: dense dividers
        classes = {r[0] for r in st.con.execute("SELECT cls FROM observations").fetchall()}
    assert classes == {DIVIDER}
