"""The training loop: schedule, parameter groups, a few steps, resume after an interruption gives the
same state as an uninterrupted run, the minutes budget, and the shipped checkpoint loads."""

from __future__ import annotations

from dataclasses import replace

import pytest
import torch

from models.config import tiny
from models.priormaskmap import build_model
from models.synthetic import SynthConfig, synthetic_batch
from models.train import TrainConfig, load_weights, lr_factor, param_groups, plot_losses, save_weights, train

# a small network so that each step takes a fraction of a second
SMALL = replace(tiny(), embed_dim=32, ffn_dim=64, stem_channels=8, pace_head_channels=8, num_queries=12,
                num_decoder_layers=1, max_raster_tokens=64)


def _stream(start: int):
    step = start
    while True:
        yield synthetic_batch(2, seed=step, cfg=SynthConfig(crossing_prob=0.3))
        step += 1


@pytest.fixture(autouse=True)
def _one_thread():
    torch.set_num_threads(1)


def _model(seed: int = 0):
    torch.manual_seed(seed)
    return build_model(SMALL)


def test_lr_schedule():
    cfg = TrainConfig(max_steps=1000, warmup_steps=100)
    assert lr_factor(0, 1000, cfg) == pytest.approx(1 / 3)
    assert lr_factor(100, 1000, cfg) == pytest.approx(1.0)
    assert lr_factor(550, 1000, cfg) == pytest.approx(0.5 * (1 + cfg.min_lr_ratio), rel=1e-3)
    assert lr_factor(1000, 1000, cfg) == pytest.approx(cfg.min_lr_ratio)
    vals = [lr_factor(s, 1000, cfg) for s in range(100, 1001, 50)]
    assert all(a >= b for a, b in zip(vals, vals[1:]))
    with pytest.raises(ValueError):
        TrainConfig()


def test_pace_gets_twice_the_rate():
    model = _model()
    groups = param_groups(model, TrainConfig(max_steps=1))
    assert [g["lr_mult"] for g in groups] == [1.0, 2.0]
    n_pace = sum(p.numel() for n, p in model.named_parameters() if n.startswith("pace."))
    assert sum(p.numel() for p in groups[1]["params"]) == n_pace > 0
    assert sum(p.numel() for g in groups for p in g["params"]) == sum(p.numel() for p in model.parameters())
    assert len(param_groups(build_model(replace(SMALL, variant="noprior")), TrainConfig(max_steps=1))) == 1


def test_resume_gives_the_same_state(tmp_path):
    cfg = TrainConfig(max_steps=4, warmup_steps=1, checkpoint_every=2, seed=3)
    a = _model()
    res_a = train(a, _stream, cfg, tmp_path / "a.pt", tmp_path / "a.csv", progress=False)
    assert res_a.steps == 4 and torch.isfinite(torch.tensor(res_a.last_loss))

    b = _model()
    first = train(b, _stream, cfg, tmp_path / "b.pt", tmp_path / "b.csv", stop_after=2, progress=False)
    assert first.steps == 2
    b2 = _model(seed=99)  # a fresh process: weights come from the resume file
    res_b = train(b2, _stream, cfg, tmp_path / "b.pt", tmp_path / "b.csv", progress=False)
    assert res_b.steps == 4
    for (n, pa), (_, pb) in zip(a.state_dict().items(), b2.state_dict().items()):
        assert torch.allclose(pa, pb, atol=1e-6), n
    rows_a = (tmp_path / "a.csv").read_text().splitlines()
    rows_b = (tmp_path / "b.csv").read_text().splitlines()
    assert len(rows_a) == len(rows_b) == 5  # header + 4 steps, the resumed run appends
    plot_losses(tmp_path / "a.csv", tmp_path / "a.png")
    assert (tmp_path / "a.png").stat().st_size > 1000


def test_a_resume_file_of_another_run_is_refused(tmp_path):
    """Resuming a 2-step run's file with a 5-step budget would train past its schedule: a clear error."""
    cfg = TrainConfig(max_steps=4, warmup_steps=1, checkpoint_every=1, seed=3)
    train(_model(), _stream, cfg, tmp_path / "r.pt", tmp_path / "r.csv", stop_after=2, progress=False)
    before = (tmp_path / "r.pt").read_bytes()
    with pytest.raises(ValueError, match="max_steps=4, not 5"):
        train(_model(), _stream, replace(cfg, max_steps=5), tmp_path / "r.pt", tmp_path / "r.csv", progress=False)
    assert (tmp_path / "r.pt").read_bytes() == before  # the interrupted run can still be resumed as it was


def test_minutes_budget_sets_a_horizon(tmp_path):
    cfg = TrainConfig(max_minutes=0.05, calib_steps=2, warmup_steps=1, checkpoint_every=1000)
    res = train(_model(), _stream, cfg, tmp_path / "m.pt", tmp_path / "m.csv", progress=False)
    assert 2 <= res.steps <= res.horizon + 1
    assert res.elapsed_s < 0.05 * 60 + 5


def test_checkpoint_loads_and_predicts_the_same(tmp_path):
    from changedet.bench.model import load_model

    model = _model().eval()
    save_weights(model, tmp_path / "w.pt", {"steps": 0})
    _, cfg, meta = load_weights(tmp_path / "w.pt")
    assert cfg == SMALL and meta == {"steps": 0}
    again = load_model(tmp_path / "w.pt", expect_variant="priormaskmap")
    batch = synthetic_batch(1, seed=7)
    with torch.no_grad():
        o1, o2 = model(batch), again(batch)
    assert torch.allclose(o1["pred_pts"], o2["pred_pts"]) and torch.allclose(o1["pred_logits"], o2["pred_logits"])
    with pytest.raises(ValueError, match="not 'noprior'"):
        load_model(tmp_path / "w.pt", expect_variant="noprior")
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="not a readable checkpoint"):
        load_weights(tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="no such checkpoint"):
        load_weights(tmp_path / "missing.pt")


def test_cuda_is_refused_with_a_clear_error_where_there_is_none():
    if torch.cuda.is_available():
        pytest.skip("this machine has a CUDA device")
    with pytest.raises(ValueError, match="no CUDA device"):
        TrainConfig(max_steps=1, device="cuda")
    with pytest.raises(ValueError, match="cpu or cuda"):
        TrainConfig(max_steps=1, device="tpu")
