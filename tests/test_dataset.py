"""The training/evaluation frames: base frames on a procedural world, priors per bias set, the cache,
deterministic batch streams, the geography split, and the copy-the-prior benchmark end to end."""

from __future__ import annotations

import numpy as np
import pytest

from changedet.synth import dataset as D
from models.bev import DEFAULT_GRID

CFG = D.DatasetConfig(shard_size=4)


@pytest.fixture()
def home(tmp_path, monkeypatch):
    monkeypatch.setenv("CHANGEDET_HOME", str(tmp_path))
    return tmp_path


@pytest.fixture(scope="module")
def frames() -> D.BaseFrames:
    world = D.load_world("procedural:0")
    return D.generate_frames(world, 6, np.random.default_rng(0), CFG)


def test_base_frames_shapes_and_window(frames):
    f = len(frames)
    assert f == 6
    assert frames.sensor.shape == (f, 3, 200, 100) and frames.sensor.dtype == np.float16
    assert frames.gt_pts.shape == (f, CFG.max_gt, CFG.num_points, 2)
    for i in range(f):
        truth, full = frames.true_vectors(i), frames.full_vectors(i)
        assert len(truth) == len(full) >= CFG.min_gt
        for (c, p), (c2, q) in zip(truth, full):
            assert c == c2 and p.shape == (20, 2)
            assert np.all(np.abs(q[:, 0]) <= 30 + 1e-6) and np.all(np.abs(q[:, 1]) <= 15 + 1e-6)
            np.testing.assert_allclose(p[[0, -1]], q[[0, -1]], atol=1e-4)  # same vector, end points kept
            if c == 1:  # crossings are closed outlines
                np.testing.assert_allclose(q[0], q[-1], atol=1e-6)
    assert frames.sensor[:, 2].max() > 0  # the density channel saw points


def test_priors_per_bias(frames):
    truth_raster = [D.make_sample(frames, i, frames.true_vectors(i), CFG)["prior_raster"] for i in range(len(frames))]
    none = D.FrameSet(frames, "none", 0, CFG).sample(0)
    assert not none["prior_valid"].any() and none["prior_raster"].sum() == 0
    clean = D.FrameSet(frames, "clean", 0, CFG)
    for i in range(len(frames)):
        np.testing.assert_array_equal(clean.sample(i)["prior_raster"], truth_raster[i])
    train = D.FrameSet(frames, "train", 0, CFG)
    changed = sum(not np.array_equal(train.sample(i)["prior_raster"], truth_raster[i]) for i in range(len(frames)))
    assert changed >= 1  # the topology biases change most frames (some have no lane group to change)
    s = train.sample(2, epoch=3)
    assert s["prior_pts"].shape == (35, 20, 2) and s["prior_pts"].min() >= 0 and s["prior_pts"].max() <= 1
    np.testing.assert_array_equal(s["prior_raster"], train.sample(2, epoch=3)["prior_raster"])  # seeded
    assert s["gt_pts"].shape[0] == len(s["gt_labels"])
    with pytest.raises(ValueError, match="unknown bias"):
        D.make_prior(frames.true_vectors(0), "sideways", np.random.default_rng(0), CFG)


def test_collate_and_resumable_stream(frames):
    fs = D.FrameSet(frames, "train", 5, CFG)
    stream = list(zip(range(5), fs.forever(2)))
    again = next(fs.forever(2, start_batch=4))
    b = stream[4][1]
    assert b["sensor"].shape == (2, 3, 200, 100) and b["prior_cls"].shape == (2, 35)
    assert b["prior_valid"].dtype.is_floating_point is False
    for k in ("sensor", "prior_pts", "prior_raster", "gt_raster"):
        assert (b[k] == again[k]).all(), k
    assert len(b["gt"]) == 2 and b["gt"][0]["pts"].shape[1:] == (20, 2)
    assert 0 <= float(b["gt"][0]["pts"].min()) and float(b["gt"][0]["pts"].max()) <= 1


def test_cache_reuses_shards(home):
    world = D.load_world("procedural:1")
    a = D.cached_frames("procedural:1", 6, 3, CFG, world)
    shards = sorted((home / "cache").rglob("*.npz"))
    assert len(shards) == 2  # 4 + 2 frames
    mtimes = [p.stat().st_mtime_ns for p in shards]
    b = D.cached_frames("procedural:1", 6, 3, CFG, None)  # no world needed: all cached
    assert [p.stat().st_mtime_ns for p in shards] == mtimes
    np.testing.assert_array_equal(a.sensor, b.sensor)
    np.testing.assert_array_equal(a.full_frame, b.full_frame)
    assert list(b.full_frame) == sorted(b.full_frame)


def test_geography_split_is_disjoint(data_dir):
    val = {p.resolve() for p in D.validation_maps(data_dir)}
    assert any(p.suffix == ".osm" for p in val) and any(p.is_dir() for p in val)
    assert all(not str(name).startswith(("osm:", "procedural")) for name in val)
    assert set(D.TRAIN_WORLDS) == {"osm:helsinki", "osm:kotka", "procedural"}


def test_real_map_frames(av2_dir):
    log = sorted(p for p in av2_dir.iterdir() if p.is_dir())[0]
    world = D.load_world(log)
    fr = D.generate_frames(world, 2, np.random.default_rng(1), CFG)
    assert len(fr) == 2 and all(len(fr.full_vectors(i)) >= CFG.min_gt for i in range(2))


def test_bad_sources(tmp_path):
    with pytest.raises(ValueError, match="no such map"):
        D.load_world(tmp_path / "missing.osm")
    (tmp_path / "x.txt").write_text("hi")
    with pytest.raises(ValueError, match="unknown map format"):
        D.load_world(tmp_path / "x.txt")
    with pytest.raises(ValueError, match="unknown split"):
        D.build_split("test", 4, 0)


def test_copy_prior_benchmark(home):
    from changedet.bench.model import bench_model

    clean = bench_model("procedural:0", "copy-prior", None, frames=4, bias="clean", seed=2, data_cfg=CFG)
    assert clean["frames"] == 4
    for name in ("divider", "boundary"):  # the true map scored against itself (20 points vs full res)
        assert clean["AP"][name]["mean"] > 0.9, clean["AP"]
    none = bench_model("procedural:0", "copy-prior", None, frames=4, bias="none", seed=2, data_cfg=CFG)
    assert none["mAP"] == 0.0
    with pytest.raises(ValueError, match="unknown bias"):
        bench_model("procedural:0", "copy-prior", None, frames=4, bias="sideways")
    with pytest.raises(ValueError, match="no checkpoint"):
        bench_model("procedural:0", "noprior", home / "nothing.pt", frames=4)


def test_grid_normalisation_matches_model_convention(frames):
    s = D.make_sample(frames, 0, frames.true_vectors(0), CFG)
    back = DEFAULT_GRID.denormalize(s["gt_pts"][0])
    np.testing.assert_allclose(back, frames.true_vectors(0)[0][1], atol=1e-4)


def test_training_opendrive_worlds_load_despite_missing_links(data_dir):
    """Training geography whose OpenDRIVE links name a junction the file lacks (Berlin's Grosser Stern) still
    gives a world to drive on: `changedet import` refuses such a file, training warns and drops the links."""
    path = data_dir / "opendrive" / "berlin-siegessaeule.xodr.gz"
    if not path.is_file():
        pytest.skip(f"{path} not in the shared data")
    with pytest.warns(UserWarning, match="dropped 1 link"):
        world = D.load_world(path)
    assert world.lanes
