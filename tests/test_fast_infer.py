"""The ONNX inference path of PriorMaskMap (changedet.frames.fast_infer, models.onnx_export) against the torch
reference (issue 31).

On the shipped checkpoint: the staged torch forward is the model's forward exactly; the ONNX path on the same
batch (synthetic frames, and a simulated log through the frame source) agrees on the PACE argmax, beta, the
class logits and points, and the decoded vectors within the tolerances below; the int8 path within looser ones. The cache: a corrupt or edited
export is rebuilt (with a warning), a changed checkpoint gets an export of its own, a missing onnxruntime runs
the torch path with one warning. Every export goes into a temporary CHANGEDET_HOME.
"""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
import torch

from changedet.frames import fast_infer
from changedet.frames.logs import list_logs, read_log
from changedet.frames.network import DEFAULT_CHECKPOINT, InferConfig, ModelFrameSource, load_checkpoint
from changedet.frames.snapshot import PriorSnapshot
from changedet.synth.drives import DriveConfig
from changedet.synth.mix import ChangeMix
from changedet.synth.procedural import procedural_world
from changedet.synth.simulate import SimulateConfig, simulate
from mapstore.crs import tmerc_region
from mapstore.importers import ImportResult
from mapstore.store import MapStore
from models.config import tiny
from models.onnx_export import DENSE_INPUTS, Int8Config, probe_batch, torch_staged
from models.priormaskmap import build_model, postprocess
from models.synthetic import synthetic_batch
from models.train import save_weights

pytest.importorskip("onnxruntime", reason="onnxruntime is a dependency (pyproject.toml); install the project")
torch.set_num_threads(1)

PACE_ARGMAX_AGREEMENT = 0.995  # issue 31: the PACE argmax agrees on >= 99.5 % of cells
PACE_LOGIT_ATOL = 1e-3  # float32 graph rewrites (fused convs, GroupNorm as InstanceNorm) give ~3e-5 here
BETA_ATOL = 1e-4  # beta is a probability times a gate, in [0, 1]
CLS_LOGIT_ATOL = 1e-3  # decoder class logits
PTS_ATOL = 1e-4  # normalised points (1e-4 of 60 m = 6 mm)
VECTOR_ATOL_M = 0.02  # decoded vectors, ego metres: the 2 cm for patch geometry
SCORE_ATOL = 1e-3
# onnx-int8 (measured on the shipped checkpoint: 99.97 % of a simulated log's cells and 99.85 % of 32 validation
# frames' agree; beta differs by 0.0014 on average; 90 % of the vectors within 5 cm of their reference)
INT8_PACE_ARGMAX_AGREEMENT = 0.995  # the target holds for int8 too
INT8_BETA_MEAN_ATOL = 0.01
INT8_VECTOR_COUNT_SHARE = 0.1  # decoded vectors: counts within 10 %
INT8_VECTOR_P90_M = 0.2  # ... and 90 % of the reference vectors have an int8 one of their class within 0.2 m
INT8_CALIBRATION_FRAMES = 16  # fewer than Int8Config's 64: a fast test
STAGED_ATOL = 1e-6  # the torch stages are the model's own modules in the model's order
FRAMES = 4  # frames of the synthetic batch
PRIOR_SLOTS = 70  # = InferConfig.prior_capacity: two chunks of the network's N = 35
SHORT_CAPACITY = 50  # a capacity that is not a multiple of N: a last chunk of 15
REGION = "proc"
SIM = SimulateConfig(n_changes=1, n_drives=1, nights=1, seed=3, changed_share=0.5,
                     mix=ChangeMix({"delete_crosswalk": 1.0}), drive=DriveConfig(duration_s=3.0))


@pytest.fixture(autouse=True)
def _own_cache(tmp_path, monkeypatch):
    """Exports go into a fresh project folder; the per-process caches start empty."""
    monkeypatch.setenv("CHANGEDET_HOME", str(tmp_path / "home"))
    monkeypatch.setattr(fast_infer, "_NETWORKS", {})
    monkeypatch.setattr(fast_infer, "_WARNED", set())


@pytest.fixture(scope="module")
def shipped():
    if not DEFAULT_CHECKPOINT.is_file():
        pytest.skip(f"no shipped checkpoint at {DEFAULT_CHECKPOINT}")
    net, _ = load_checkpoint(DEFAULT_CHECKPOINT)
    return net


def _batch(net, frames: int = FRAMES) -> dict:
    """Synthetic frames with their prior in PRIOR_SLOTS slots: the first N as drawn, then the first ones again
    (valid), so that the second chunk's anchored decoder pass runs."""
    raw = synthetic_batch(frames, seed=0)
    n = net.cfg.num_prior_instances
    b = {k: raw[k] for k in ("sensor", "prior_raster")}
    for k in ("prior_pts", "prior_cls", "prior_valid"):
        b[k] = torch.cat([raw[k], raw[k][:, : PRIOR_SLOTS - n]], dim=1)  # (B, 70, ...)
    assert b["prior_valid"][:, n:].any()
    return b


def _onnx(net, checkpoint=DEFAULT_CHECKPOINT):
    return fast_infer.network_for("onnx", net, checkpoint, fast_infer.file_sha256(checkpoint), 1)


def test_the_staged_torch_forward_is_the_models_forward(shipped):
    batch = _batch(shipped)
    with torch.inference_mode():
        ref, staged = shipped(batch), torch_staged(shipped)(batch)
    for k in ("pace_logits", "beta", "pred_logits", "pred_pts"):
        assert ref[k].shape == staged[k].shape, k
        assert torch.allclose(ref[k], staged[k], atol=STAGED_ATOL, rtol=0), k
    assert ref["pred_logits"].shape[1] > shipped.cfg.num_queries  # the later chunk was decoded


def test_onnx_matches_torch_on_the_shipped_checkpoint(shipped):
    batch = _batch(shipped)
    fast = _onnx(shipped)
    assert fast is not shipped  # the export was built, not the fallback
    with torch.inference_mode():
        ref, out = shipped(batch), fast(batch)
    agree = (ref["pace_logits"].argmax(1) == out["pace_logits"].argmax(1)).float().mean().item()
    assert agree >= PACE_ARGMAX_AGREEMENT
    assert (ref["pace_logits"] - out["pace_logits"]).abs().max() <= PACE_LOGIT_ATOL
    assert (ref["beta"] - out["beta"]).abs().max() <= BETA_ATOL
    assert ref["pred_logits"].shape == out["pred_logits"].shape
    assert (ref["pred_logits"] - out["pred_logits"]).abs().max() <= CLS_LOGIT_ATOL
    assert (ref["pred_pts"] - out["pred_pts"]).abs().max() <= PTS_ATOL
    for a, b in zip(postprocess(ref, InferConfig().score_threshold), postprocess(out, InferConfig().score_threshold)):
        _same_vectors(a, b)


def _same_vectors(a: list, b: list) -> None:
    assert len(a) == len(b)
    for (ca, pa, sa), (cb, pb, sb) in zip(a, b):
        assert ca == cb and abs(sa - sb) <= SCORE_ATOL
        assert np.abs(pa - pb).max() <= VECTOR_ATOL_M


@pytest.fixture(scope="module")
def sim_log(tmp_path_factory, shipped):
    """A short simulated drive over the procedural world: (log, prior index, the torch reference frames)."""
    root = tmp_path_factory.mktemp("fast_infer")
    w = procedural_world()
    with MapStore.open(root / "store.duckdb") as st:
        st.import_result(ImportResult(tmerc_region(REGION, 24.94, 60.17), w.elements, w.lanes, source="procedural"))
        simulate(st, REGION, root / "logs", SIM)
        snap = PriorSnapshot.from_store(st, REGION, context=False)
    log = read_log(list_logs(root / "logs")[0])
    return log, snap.index, ModelFrameSource(config=InferConfig(torch_threads=1)).frames(log, snap.index)


def test_the_frame_source_on_onnx_gives_the_reference_frames(sim_log):
    """A simulated log through ModelFrameSource, backend "torch" and "onnx": the same PACE, beta and vectors."""
    log, index, ref = sim_log
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no fallback warning: the export builds
        fast = ModelFrameSource(config=InferConfig(torch_threads=1, backend="onnx")).frames(log, index)
    assert len(ref) == len(fast) == len(log)
    cells = agree = 0
    for r, f in zip(ref, fast):
        agree += int((r.pace_probs.argmax(0) == f.pace_probs.argmax(0)).sum())
        cells += r.pace_probs[0].size
        assert np.abs(r.beta - f.beta).max() <= BETA_ATOL
        assert np.array_equal(r.observed, f.observed) and np.array_equal(r.prior_occupied, f.prior_occupied)
        _same_vectors([(v.cls, v.pts, v.score) for v in r.vectors], [(v.cls, v.pts, v.score) for v in f.vectors])
    assert agree / cells >= PACE_ARGMAX_AGREEMENT
    assert sum(len(r.vectors) for r in ref) > 0  # the vectors compared are not none at all
    # what is there: torch gives the seg head's probabilities, the ONNX stages do not export it (none, not wrong)
    assert all(r.class_probs is not None and r.class_probs.shape == (3, *r.observed.shape) for r in ref)
    assert all(f.class_probs is None for f in fast)


def test_int8_agrees_with_torch_within_its_looser_tolerances(shipped, sim_log, monkeypatch):
    """Backend "onnx-int8" (the dense graph's convolutions in int8, calibrated on training-town frames) on the
    same log: the PACE argmax on the issue's share of cells, beta and the vectors within looser tolerances."""
    monkeypatch.setattr(fast_infer, "INT8_CONFIG", Int8Config(calibration_frames=INT8_CALIBRATION_FRAMES))
    log, index, ref = sim_log
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # no fallback: the int8 graph builds and passes its check
        fast = ModelFrameSource(config=InferConfig(torch_threads=1, backend="onnx-int8")).frames(log, index)
    agree = np.mean([(r.pace_probs.argmax(0) == f.pace_probs.argmax(0)).mean() for r, f in zip(ref, fast)])
    assert agree >= INT8_PACE_ARGMAX_AGREEMENT
    assert np.mean([np.abs(r.beta - f.beta).mean() for r, f in zip(ref, fast)]) <= INT8_BETA_MEAN_ATOL
    n_ref, n_fast = sum(len(r.vectors) for r in ref), sum(len(f.vectors) for f in fast)
    assert abs(n_ref - n_fast) <= INT8_VECTOR_COUNT_SHARE * n_ref
    dist = [min((np.abs(v.pts - u.pts).max() for u in f.vectors if u.cls == v.cls), default=np.inf)
            for r, f in zip(ref, fast) for v in r.vectors]  # each reference vector to its nearest int8 one, metres
    assert np.quantile(dist, 0.9) <= INT8_VECTOR_P90_M
    folder = next(fast_infer.cache_root().iterdir())
    man = fast_infer.read_manifest(folder, fast_infer.export_key(fast_infer.file_sha256(DEFAULT_CHECKPOINT)))
    assert man["int8"]["split"] == "train" and fast_infer.DENSE_INT8_FILE in man["files"]
    other = Int8Config(calibration_frames=INT8_CALIBRATION_FRAMES, method="minmax")  # another calibration:
    with pytest.warns(RuntimeWarning, match="calibrated otherwise"):  # the cached int8 graph is not used
        fast_infer.load_export(shipped, DEFAULT_CHECKPOINT, man["checkpoint_sha256"], 1, int8=other)
    key = fast_infer.export_key(man["checkpoint_sha256"])
    assert fast_infer.read_manifest(folder, key)["int8"] == other.record()


def test_a_short_last_chunk_gets_its_own_decode_graph(shipped):
    """prior_capacity 50 = 35 + 15: the second chunk's decoder pass runs on a graph for 15 instances."""
    batch = {k: (v[:, :SHORT_CAPACITY] if k.startswith("prior_") and k != "prior_raster" else v)
             for k, v in _batch(shipped, 2).items()}
    fast = _onnx(shipped)
    with torch.inference_mode():
        ref, out = shipped(batch), fast(batch)
    assert ref["pred_logits"].shape == out["pred_logits"].shape
    assert (ref["pred_pts"] - out["pred_pts"]).abs().max() <= PTS_ATOL
    folder = fast_infer.cache_root() / fast_infer.export_key(fast_infer.file_sha256(DEFAULT_CHECKPOINT)).dirname
    n_last = SHORT_CAPACITY - shipped.cfg.num_prior_instances
    assert fast_infer.decode_file(n_last) in fast_infer.read_manifest(
        folder, fast_infer.export_key(fast_infer.file_sha256(DEFAULT_CHECKPOINT)))["files"]


def test_a_corrupt_cached_export_is_rebuilt(shipped):
    _onnx(shipped)
    key = fast_infer.export_key(fast_infer.file_sha256(DEFAULT_CHECKPOINT))
    folder = fast_infer.cache_root() / key.dirname
    dense = folder / fast_infer.DENSE_FILE
    good = dense.read_bytes()
    dense.write_bytes(good[: len(good) // 2])  # truncated: its sha256 no longer matches the manifest
    with pytest.warns(RuntimeWarning, match="unusable"):
        fast_infer.load_export(shipped, DEFAULT_CHECKPOINT, key.checkpoint_sha256, 1)
    assert dense.read_bytes() == good  # the export is deterministic: rebuilt to the same bytes
    fast_infer.read_manifest(folder, key)  # and its manifest checks again

    dense.write_bytes(b"not an onnx graph")  # a file that hashes right but does not load:
    fast_infer._write_manifest(folder, key, DEFAULT_CHECKPOINT)  # the manifest now vouches for the garbage
    with pytest.warns(RuntimeWarning, match="unusable"):
        net = fast_infer.load_export(shipped, DEFAULT_CHECKPOINT, key.checkpoint_sha256, 1)
    assert dense.read_bytes() == good
    with torch.inference_mode():
        out = net(probe_batch(shipped))
    assert torch.isfinite(out["pace_logits"]).all()


def test_an_export_of_another_version_is_not_used(shipped):
    _onnx(shipped)
    key = fast_infer.export_key(fast_infer.file_sha256(DEFAULT_CHECKPOINT))
    folder = fast_infer.cache_root() / key.dirname
    old = replace(key, export_version=key.export_version + 1)
    with pytest.raises(fast_infer.StaleExport):
        fast_infer.read_manifest(folder, old)
    other = replace(key, checkpoint_sha256="0" * 64)
    with pytest.raises(fast_infer.StaleExport):
        fast_infer.read_manifest(folder, other)


def test_a_changed_checkpoint_gets_a_new_export(tmp_path):
    """Two checkpoints of one small random config at one path in turn: each export follows its own weights."""
    cfg = replace(tiny(), embed_dim=32, ffn_dim=64, stem_channels=8, pace_head_channels=8, num_decoder_layers=1,
                  max_raster_tokens=64)
    path = tmp_path / "pmm.pt"
    outs, folders = [], []
    for seed in (0, 1):
        torch.manual_seed(seed)
        net = build_model(cfg).eval()
        save_weights(net, path, {"model": "priormaskmap", "family": "priormaskmap"})
        digest = fast_infer.file_sha256(path)
        fast = fast_infer.network_for("onnx", net, path, digest, 1)
        assert fast is not net
        batch = probe_batch(net)
        with torch.inference_mode():
            ref, out = net(batch), fast(batch)
        assert (ref["pace_logits"] - out["pace_logits"]).abs().max() <= PACE_LOGIT_ATOL
        assert (ref["pred_pts"] - out["pred_pts"]).abs().max() <= PTS_ATOL
        outs.append(out["pace_logits"])
        folders.append(fast_infer.cache_root() / fast_infer.export_key(digest).dirname)
    assert folders[0] != folders[1] and all(f.is_dir() for f in folders)
    assert not torch.allclose(outs[0], outs[1])


def test_without_onnxruntime_the_torch_path_runs_and_says_so_once(shipped, monkeypatch):
    monkeypatch.setattr(fast_infer, "onnxruntime_available", lambda: False)
    digest = fast_infer.file_sha256(DEFAULT_CHECKPOINT)
    with pytest.warns(RuntimeWarning, match="onnxruntime is not installed"):
        assert fast_infer.network_for("onnx", shipped, DEFAULT_CHECKPOINT, digest, 1) is shipped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert fast_infer.network_for("onnx", shipped, DEFAULT_CHECKPOINT, digest, 1) is shipped


def test_a_failed_export_runs_the_torch_path_with_a_warning(shipped, monkeypatch):
    def broken(*a, **k):
        raise RuntimeError("no exporter here")

    monkeypatch.setattr(fast_infer, "load_export", broken)
    digest = fast_infer.file_sha256(DEFAULT_CHECKPOINT)
    with pytest.warns(RuntimeWarning, match="ONNX export .* failed"):
        assert fast_infer.network_for("onnx", shipped, DEFAULT_CHECKPOINT, digest, 1) is shipped


def test_the_backend_is_checked():
    with pytest.raises(ValueError, match="backend"):
        InferConfig(backend="tensorrt")
    assert InferConfig().backend == "torch" and {"onnx", "onnx-int8"} <= set(fast_infer.BACKENDS)
    assert DENSE_INPUTS == ("sensor", "prior_raster")
