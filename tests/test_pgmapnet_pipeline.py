"""PGMapNet in the data pipeline and the commands: batches with sd_raster / memory_raster drive a tiny
PGMapNet forward and backward, the memory simulation, the cache key of the default grid is unchanged,
`run_training` for pgmapnet writes a checkpoint that `bench_model` loads by what it records, and the
ablation names and flags reach the model configs (PriorMaskMap Table 4, PGMapNet Table 2)."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
import torch

torch.set_num_threads(1)

from changedet.frames import model_zoo as Z
from changedet.synth.dataset import FrameSet, cached_frames, collate, load_world
from changedet.synth.pg_inputs import (
    PGInputConfig,
    simulated_memory,
    simulated_memory_vectors,
    with_pg_inputs,
)
from models.bev import DEFAULT_GRID
from models.pgmapnet_config import tiny as pg_tiny
from models.train import TrainConfig

# smaller than tiny so that every step is a fraction of a second on a shared 2-core CPU
PG_SMALL = replace(pg_tiny(), embed_dim=32, stem_channels=8, num_queries=12, ffn_dim=64, ssm_headdim=16)


@pytest.fixture(scope="module")
def home(tmp_path_factory):
    mp = pytest.MonkeyPatch()
    d = tmp_path_factory.mktemp("home")
    mp.setenv("CHANGEDET_HOME", str(d))
    yield d
    mp.undo()


@pytest.fixture(scope="module")
def world():
    return load_world("procedural:0")


@pytest.fixture(scope="module")
def frames(home, world):
    return cached_frames("procedural:0", 4, 3, world=world)


def test_batch_drives_pgmapnet_forward_backward(frames, world):
    fs = with_pg_inputs(FrameSet(frames, "train", 3), [world], training=True)
    batch = next(fs.batches(2, shuffle=False))
    assert batch["sd_raster"].shape == (2, 1, 200, 100) and batch["memory_raster"].shape == (2, 3, 200, 100)
    assert batch["sd_raster"].sum() > 0
    torch.manual_seed(0)
    model = Z.build_network(PG_SMALL)
    out = model(batch)
    losses = Z.loss_function(model)(out, batch)
    assert torch.isfinite(losses["total"])
    losses["total"].backward()
    for prefix in ("sd_fusion.", "memory.mem_cnn.", "decoder."):
        g = sum(float(p.grad.abs().sum()) for n, p in model.named_parameters() if n.startswith(prefix) and p.grad is not None)
        assert g > 0, prefix
    # without the keys PGMapNet says which one is missing
    with pytest.raises(ValueError, match="sd_raster"):
        model(collate([FrameSet(frames, "train", 3).sample(0)]))


def test_sd_jitter_and_memory_are_seeded(frames, world):
    train = with_pg_inputs(FrameSet(frames, "train", 3), [world], training=True)
    ev = with_pg_inputs(FrameSet(frames, "mixed", 3), [world], training=False)
    a, b = train.sample(1, epoch=0), train.sample(1, epoch=0)
    assert np.array_equal(a["sd_raster"], b["sd_raster"]) and np.array_equal(a["memory_raster"], b["memory_raster"])
    differs = [not np.array_equal(train.sample(1, epoch=e)["sd_raster"], ev.sample(1)["sd_raster"]) for e in range(4)]
    assert any(differs)  # training shifts the SD raster, evaluation does not
    assert np.array_equal(ev.sample(2)["sd_raster"], ev.sample(2)["sd_raster"])
    exact = with_pg_inputs(FrameSet(frames, "train", 3), [world], training=True, pg=PGInputConfig(sd_p_exact=1.0))
    assert all(np.array_equal(exact.sample(1, epoch=e)["sd_raster"], ev.sample(1)["sd_raster"]) for e in range(4))
    none = with_pg_inputs(FrameSet(frames, "mixed", 3), [world], training=False, pg=PGInputConfig(eval_memory="none"))
    assert none.sample(0)["memory_raster"].sum() == 0
    with pytest.raises(ValueError, match="no such world"):
        with_pg_inputs(FrameSet(frames, "mixed", 3), [load_world("procedural:1")], training=False)


def test_simulated_memory(frames):
    truth = frames.true_vectors(0)
    gt = collate([FrameSet(frames, "clean", 0).sample(0)])["gt_raster"][0].numpy()
    rng = np.random.default_rng(0)
    exact = PGInputConfig(mem_p_empty=0.0, mem_p_drop=0.0, mem_shift_m=0.0, mem_rot_deg=0.0, mem_vector_sigma_m=0.0)
    assert np.array_equal(simulated_memory(truth, rng, exact), gt)
    assert simulated_memory(truth, rng, replace(exact, mem_p_empty=1.0)).sum() == 0
    assert simulated_memory(truth, rng, replace(exact, mem_p_drop=1.0)).sum() == 0
    degraded = [simulated_memory(truth, np.random.default_rng(s), PGInputConfig(mem_p_empty=0.0)) for s in range(5)]
    overlap = [float((d * gt).sum() / gt.sum()) for d in degraded]
    assert all(o < 0.95 for o in overlap) and max(overlap) > 0.2  # shifted and thinned, still the same map
    with pytest.raises(ValueError, match="eval_memory"):
        PGInputConfig(eval_memory="sometimes")


def test_simulated_memory_has_the_stores_errors(frames):
    """Part-seen lines are shorter, spurious lines lie beside a true one, and only training has empty memories."""
    truth = frames.true_vectors(0)
    exact = PGInputConfig(mem_p_empty=0.0, mem_p_drop=0.0, mem_shift_m=0.0, mem_rot_deg=0.0, mem_vector_sigma_m=0.0)
    length = lambda p: float(np.hypot(*np.diff(p, axis=0).T).sum())  # noqa: E731
    cut = simulated_memory_vectors(truth, np.random.default_rng(1), replace(exact, mem_p_cut=1.0, mem_cut_keep=0.5))
    assert len(cut) == len(truth)
    for (_, p), (_, q) in zip(truth, cut):
        assert 0.5 * length(p) - 1e-6 <= length(q) <= length(p) + 1e-6
    assert any(length(q) < 0.95 * length(p) for (_, p), (_, q) in zip(truth, cut))
    spur = simulated_memory_vectors(truth, np.random.default_rng(2), replace(exact, mem_p_spurious=1.0))
    assert len(spur) == 2 * len(truth)
    for (c, p), (c2, q), (c3, r) in zip(truth, spur[0::2], spur[1::2]):
        assert c == c2 == c3 and np.allclose(p, q)
        off = np.linalg.norm(r - q, axis=1)
        assert np.all(off >= 1.0 - 1e-6) and np.all(off <= 3.5 + 1e-6)  # a copy 1-3.5 m sideways
    always_empty = replace(exact, mem_p_empty=1.0)
    assert simulated_memory_vectors(truth, np.random.default_rng(3), always_empty, training=True) == []
    assert len(simulated_memory_vectors(truth, np.random.default_rng(3), always_empty, training=False)) == len(truth)


def test_default_grid_keeps_the_cache_key(home, world):
    from changedet.synth.dataset import cache_dir
    from models.pgmapnet_config import tiny

    before = {p.name for p in cache_dir().iterdir()}
    cached_frames("procedural:0", 4, 3, world=world, grid=DEFAULT_GRID)
    assert {p.name for p in cache_dir().iterdir()} == before  # the shards of the same key are reused
    long = cached_frames("procedural:0", 2, 3, world=world, grid=tiny("100x50").grid())
    assert len({p.name for p in cache_dir().iterdir()} - before) == 1  # 100x50 frames: their own key
    assert long.sensor.shape[-2:] == (200, 100)
    assert np.abs(long.full_pts).max(axis=0)[0] > 30.0  # vectors beyond the 30 m of the default range


def test_model_names_and_ablation_flags():
    assert Z.parse_model("priormaskmap-novec").cfg.use_vector_prior is False
    cfg = Z.parse_model("priormaskmap-nocrm-noscp").cfg
    assert (cfg.use_vector_prior, cfg.use_scp, cfg.use_crm) == (True, False, False)
    assert Z.with_ablations("priormaskmap", no_vector_prior=True, no_crm=True) == "priormaskmap-novec-nocrm"
    assert Z.with_ablations("priormaskmap-nocrm", no_scp=True) == "priormaskmap-noscp-nocrm"
    pg = Z.parse_model("pgmapnet-nossm-nosd", range_name="100x50")
    assert pg.name == "pgmapnet-nosd-nossm" and pg.family == "pgmapnet"
    assert (pg.cfg.use_sd, pg.cfg.use_global_memory, pg.cfg.use_ssm_decoder, pg.cfg.range_name) == (False, True, False, "100x50")
    for name in Z.PMM_TABLE4 + Z.PG_TABLE2 + ("hrmapnet", "noprior"):
        assert Z.name_of(Z.parse_model(name).cfg) == name
    assert Z.parse_model("pgmapnet-nosd-nomem-nossm").cfg.use_global_memory is False
    for bad, msg in (("pgmapnet-novec", "no ablation of pgmapnet"), ("hrmapnet-noscp", "it has none"),
                     ("maptr", "unknown model"), ("priormaskmap-novec-novec", "twice")):
        with pytest.raises(ValueError, match=msg):
            Z.parse_model(bad)
    with pytest.raises(ValueError, match="only PGMapNet"):
        Z.parse_model("priormaskmap", range_name="100x50")
    with pytest.raises(ValueError, match="PriorMaskMap ablations"):
        Z.with_ablations("pgmapnet", no_scp=True)


def test_cli_rejects_bad_model_flags(home):
    from typer.testing import CliRunner

    from changedet.cli import CLIError, app

    runner = CliRunner()
    for args in (["--model", "hrmapnet", "--no-scp"], ["--model", "priormaskmap", "--range", "100x50"],
                 ["--model", "pgmapnet-novec"]):
        res = runner.invoke(app, ["train", "--out", str(home / "x.pt"), "--steps", "1", *args])
        assert isinstance(res.exception, CLIError), (args, res.output)
    assert not (home / "x.pt").exists()


def test_train_pgmapnet_then_bench_loads_it(home, data_dir):  # validates on the real maps
    from changedet.bench.model import bench_model
    from changedet.training import RunConfig, run_training

    out = home / "pg.pt"
    meta = run_training("tiny", "pgmapnet", out, run=RunConfig(train_frames=12, val_frames=4),
                        train_cfg=TrainConfig(max_steps=2, batch_size=2, warmup_steps=1), do_validate=False,
                        progress=False, model_cfg=PG_SMALL)
    assert meta["steps"] == 2 and meta["model"] == "pgmapnet" and meta["family"] == "pgmapnet"
    on_disk = json.loads(out.with_suffix(".json").read_text())
    assert on_disk["model"] == "pgmapnet" and on_disk["range"] == "60x30" and "pg_inputs" in on_disk
    res = bench_model("procedural:1", None, out, frames=3, bias="mixed", seed=1)  # the model from the checkpoint
    assert res["model"] == "pgmapnet" and res["frames"] == 3 and 0.0 <= res["mAP"] <= 1.0
    assert set(res["AP"]["divider"]) == {"0.5", "1.0", "1.5", "mean"}
    with pytest.raises(ValueError, match="not 'pgmapnet-nosd'"):
        bench_model("procedural:1", "pgmapnet-nosd", out, frames=3)
    model, spec, _ = Z.load_network(out, expect="pgmapnet")
    assert spec.cfg == PG_SMALL and Z.reads_sd_inputs(model)


def test_train_priormaskmap_ablation_records_it(home, data_dir):  # validates on the real maps
    from changedet.training import RunConfig, run_training
    from models.config import tiny

    small = replace(tiny(), embed_dim=32, ffn_dim=64, stem_channels=8, pace_head_channels=8, num_queries=12,
                    num_decoder_layers=1, max_raster_tokens=64, use_scp=False)
    out = home / "priormaskmap-noscp_tiny.pt"
    meta = run_training("tiny", "priormaskmap-noscp", out, run=RunConfig(train_frames=12, val_frames=4),
                        train_cfg=TrainConfig(max_steps=1, batch_size=2, warmup_steps=1), do_validate=False,
                        progress=False, model_cfg=small)
    assert meta["model"] == "priormaskmap-noscp" and meta["model_config"]["use_scp"] is False
    model, _, _ = Z.load_network(out, expect="priormaskmap-noscp")  # as bench_train_eval loads it by name
    assert model.scp is None and model.crm is not None
    with pytest.raises(ValueError, match="not 'priormaskmap'"):
        Z.load_network(out, expect="priormaskmap")
