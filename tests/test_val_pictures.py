"""Validation-frame pictures (changedet/bench/val_pictures.py): a small PriorMaskMap checkpoint draws its
four-panel PNGs and an index; checkpoints without PACE are refused before anything is written."""

from __future__ import annotations

import json
from dataclasses import replace

import pytest
import torch

from changedet.bench.val_pictures import ValPictureConfig, _frame_indices, save_val_pictures
from changedet.synth.dataset import FrameSet, cached_frames, load_world
from models.config import tiny
from models.priormaskmap import build_model
from models.train import save_weights

torch.set_num_threads(1)
SMALL = replace(tiny(), embed_dim=32, ffn_dim=64, stem_channels=8, pace_head_channels=8, num_queries=12,
                num_decoder_layers=1, max_raster_tokens=64)


def test_frame_indices_spread_over_the_set():
    assert _frame_indices(160, 4) == [20, 60, 100, 140]  # one per validation map (40 frames each)
    assert _frame_indices(3, 10) == [0, 1, 2]
    with pytest.raises(ValueError):
        _frame_indices(10, 0)


def test_pictures_from_a_checkpoint(tmp_path, monkeypatch):
    monkeypatch.setenv("CHANGEDET_HOME", str(tmp_path / "home"))
    torch.manual_seed(0)
    ckpt = tmp_path / "pmm.pt"
    save_weights(build_model(SMALL).eval(), ckpt, {"steps": 0})
    world = load_world("procedural:0")
    fs = FrameSet(cached_frames("procedural:0", 4, 2, world=world), "rotation", 2)
    index = save_val_pictures(ckpt, tmp_path / "pics", ValPictureConfig(frames=2, bias="rotation"), fs=fs)
    assert [p["frame"] for p in index] == [1, 3]
    for p in index:
        png = tmp_path / "pics" / p["png"]
        assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
        assert p["world"] == "procedural:0" and p["truth_vectors"] > 0
    meta = json.loads((tmp_path / "pics" / "index.json").read_text())
    assert meta["model"] == "priormaskmap" and meta["bias"] == "rotation" and len(meta["pictures"]) == 2

    save_weights(build_model(replace(SMALL, variant="noprior")), tmp_path / "np.pt", {})
    with pytest.raises(ValueError, match="no PACE output"):
        save_val_pictures(tmp_path / "np.pt", tmp_path / "none", ValPictureConfig(frames=1), fs=fs)
    assert not (tmp_path / "none").exists()
    with pytest.raises(ValueError, match="unknown bias"):
        save_val_pictures(ckpt, tmp_path / "none", ValPictureConfig(bias="sideways"), fs=fs)
