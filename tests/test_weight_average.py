"""`changedet average` (models.weight_average): a weight-space interpolation of two checkpoints of one network."""

from __future__ import annotations

from dataclasses import replace

import torch

from changedet.frames.model_zoo import load_network
from models.config import tiny
from models.priormaskmap import build_model
from models.train import read_checkpoint, save_weights
from tests.cli_run import run_cli

SMALL = dict(embed_dim=32, ffn_dim=64, stem_channels=8, pace_head_channels=8, num_decoder_layers=1)


def _ckpt(path, seed):
    torch.manual_seed(seed)
    save_weights(build_model(replace(tiny(), **SMALL)), path, {"steps": seed})
    return path


def test_the_average_lies_between_its_checkpoints_and_loads(tmp_path, capsys):
    a, b, out = _ckpt(tmp_path / "a.pt", 1), _ckpt(tmp_path / "b.pt", 2), tmp_path / "w.pt"
    code, stdout, err = run_cli(["average", a, b, "--alpha", "0.25", "--out", out], capsys)
    assert code == 0, err
    wa, wb, wo = (read_checkpoint(p)["model"] for p in (a, b, out))
    for k, t in wo.items():
        if t.is_floating_point():
            assert torch.allclose(t, 0.75 * wa[k] + 0.25 * wb[k], atol=1e-6), k
    net, _, meta = load_network(out)
    assert meta["weight_average"]["alpha"] == 0.25 and meta["weight_average"]["base"] == str(a)
    for alpha, same in ((0.0, wa), (1.0, wb)):
        assert run_cli(["average", a, b, "--alpha", str(alpha), "--out", out], capsys)[0] == 0
        assert all(torch.equal(read_checkpoint(out)["model"][k], same[k]) for k in same)


def test_checkpoints_of_different_networks_are_refused(tmp_path, capsys):
    a = _ckpt(tmp_path / "a.pt", 1)
    torch.manual_seed(3)
    other = tmp_path / "o.pt"
    save_weights(build_model(replace(tiny(), **{**SMALL, "num_decoder_layers": 2})), other, {})
    code, _, err = run_cli(["average", a, other, "--out", tmp_path / "w.pt"], capsys)
    assert code == 1 and "different model configs" in err and not (tmp_path / "w.pt").exists()
    code, _, err = run_cli(["average", a, a, "--alpha", "1.5", "--out", tmp_path / "w.pt"], capsys)
    assert code == 2 and "--alpha" in err
    code, _, err = run_cli(["average", a, other, "--out", a], capsys)
    assert code == 2 and "overwrite" in err
