"""Fuzzing (hypothesis) of the geometry operators and of the drive-log reader.

  world changes   `apply_world_changes` with random seeds and counts: only ChangeNotApplicable, and
                  every element of the changed world passes `validate_element` with finite coordinates
  fusion          `fuse` on random noisy traversals of random lines and crossings (bow-ties included):
                  no exception, outputs of the right type with finite coordinates and honest support
  apply/rollback  random add / retire / replace ops (valid, degenerate, self-intersecting, unknown ids):
                  either a documented error with the store unchanged (checksum), or a new version
                  whose every live geometry is valid and whose rollback restores the live set exactly
  log reader      random byte flips, truncations and zeroed ranges in a valid log's files: `read_log`
                  and frame access raise LogError or return finite poses, nothing else

max_examples are modest so the file runs in well under a minute on a shared machine.
"""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

import numpy as np
import pytest
import shapely
from hypothesis import HealthCheck, example, given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Polygon

from changedet.frames.logs import (
    FRAMES_FILE,
    META_FILE,
    OBSERVED_FILE,
    SENSOR_FILE,
    LogError,
    LogMeta,
    Poses,
    read_log,
    write_log,
)
from changedet.patches.fuse import ObservedVector, fuse
from changedet.synth.changes import ChangeNotApplicable, apply_world_changes
from changedet.synth.procedural import procedural_world
from mapstore.checksum import store_checksum
from mapstore.crs import tmerc_region
from mapstore.elements import MapElement, validate_element
from mapstore.importers import ImportResult
from mapstore.store import MapStore, StoreError
from mapstore.versioning import Op, PatchConflict, apply_ops, live_snapshot, rollback

REGION = "fuzz"
SETTINGS = {"deadline": None, "suppress_health_check": [HealthCheck.function_scoped_fixture, HealthCheck.too_slow]}
LOG_FRAMES, LOG_H, LOG_W = 3, 20, 10  # a tiny log: corruption hits headers and data alike


def _finite(g) -> bool:
    return bool(np.isfinite(shapely.get_coordinates(g)).all())


def _assert_valid(el: MapElement) -> None:
    validate_element(el)
    assert _finite(el.geom), el.id
    if isinstance(el.geom, Polygon):
        assert el.geom.is_valid, (el.id, shapely.is_valid_reason(el.geom))


# ---------------------------------------------------------------- world changes


@pytest.fixture(scope="module")
def world():
    return procedural_world()


@settings(max_examples=8, **SETTINGS)
@given(seed=st.integers(0, 2**31 - 1), n=st.integers(1, 3))
def test_world_changes_keep_every_element_valid(world, seed, n):
    try:
        changed, records = apply_world_changes(world.elements, n, np.random.default_rng(seed))
    except ChangeNotApplicable:
        return
    assert len(records) == n
    ids = [e.id for e in changed]
    assert len(ids) == len(set(ids))
    for el in changed:
        _assert_valid(el)


# ---------------------------------------------------------------- fusion

coord = st.floats(-40.0, 40.0, allow_nan=False)
point = st.tuples(coord, coord)


@st.composite
def traversals(draw):
    """Observations of 1-5 traversals: noisy, partly clipped copies of random lines and quadrilaterals."""
    rng = np.random.default_rng(draw(st.integers(0, 2**31 - 1)))
    lines = draw(st.lists(st.lists(point, min_size=2, max_size=6), min_size=0, max_size=3))
    quads = draw(st.lists(st.lists(point, min_size=4, max_size=4), min_size=0, max_size=2))
    n_logs = draw(st.integers(1, 5))
    sigma = draw(st.sampled_from([0.0, 0.05, 0.5, 3.0]))
    obs = []
    for k in range(n_logs):
        for j, pts in enumerate(lines):
            p = np.asarray(pts, dtype=np.float64)
            p = p + rng.normal(0.0, sigma, p.shape)
            lo = int(rng.integers(0, max(1, len(p) - 1)))
            piece = p[lo:]
            if len(piece) >= 2 and LineString(piece).length > 0:
                obs.append(ObservedVector(f"o{k}-l{j}", f"log{k}", int(rng.integers(0, 2)) * 2, LineString(piece)))
        for j, q in enumerate(quads):
            ring = np.asarray(q, dtype=np.float64) + rng.normal(0.0, sigma, (4, 2))
            poly = Polygon(ring)  # may be a bow-tie or degenerate: fusion must cope
            if not poly.is_empty:
                obs.append(ObservedVector(f"o{k}-q{j}", f"log{k}", 1, poly))
    return obs


@settings(max_examples=30, **SETTINGS)
@given(obs=traversals())
@example(obs=[ObservedVector("o0-q0", "log0", 1, Polygon([(0, 0), (0, 0), (0, 0), (0, 0)]))])  # a crossing with no area
def test_fusion_never_crashes_and_outputs_sane_geometry(obs):
    fused = fuse(obs)
    logs = {o.log_id for o in obs}
    for f in fused:
        want = Polygon if f.cls == 1 else LineString
        assert isinstance(f.geom, want) and not f.geom.is_empty and _finite(f.geom)
        assert 1 <= f.support <= len(logs) and set(f.logs) <= logs and f.support == len(set(f.logs))
        assert np.isfinite(f.spread_m) and f.spread_m >= 0


# ---------------------------------------------------------------- patch apply + rollback


@pytest.fixture(scope="module")
def store(tmp_path_factory, world):
    s = MapStore.open(tmp_path_factory.mktemp("fuzz") / "fuzz.db")
    s.import_result(ImportResult(tmerc_region(REGION, 24.94, 60.17), world.elements, world.lanes, source="proc"))
    yield s
    s.close()


geoms = st.one_of(
    st.lists(point, min_size=2, max_size=5).map(LineString),  # lines, possibly of length 0
    st.lists(point, min_size=3, max_size=6).map(lambda p: Polygon(p)),  # possibly self-intersecting / flat
    st.just(Polygon([(0, 0), (4, 4), (4, 0), (0, 4)])),  # a bow-tie
)


@st.composite
def op_lists(draw, live_ids):
    ops = []
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["add", "retire", "replace"]))
        eid = draw(st.sampled_from(live_ids + ["nope-1", "new-a", "new-b"]))
        cls = draw(st.integers(0, 2))
        ops.append((kind, eid, cls, None if kind == "retire" else draw(geoms)))
    return ops


@settings(max_examples=25, **SETTINGS)
@given(data=st.data())
def test_patch_apply_and_rollback_never_store_invalid_geometry(store, data):
    live = [r[0] for r in live_snapshot(store, REGION)]
    raw = data.draw(op_lists(sorted(live)[:12]))
    before, digest = live_snapshot(store, REGION), store_checksum(store.con).digest
    try:
        ops = [Op(kind, eid, cls, geom) for kind, eid, cls, geom in raw]
        v = apply_ops(store, REGION, ops, note="fuzz")
    except (PatchConflict, StoreError, ValueError):
        assert store_checksum(store.con).digest == digest  # refused: nothing written
        return
    assert store.current_version(REGION) == v
    for el in store.elements(REGION):
        _assert_valid(el)
    rollback(store, REGION)
    assert live_snapshot(store, REGION) == before


# ---------------------------------------------------------------- the log reader


@pytest.fixture(scope="module")
def good_log(tmp_path_factory) -> Path:
    rng = np.random.default_rng(0)
    t = 1_700_000_000_000_000_000 + np.arange(LOG_FRAMES, dtype=np.int64) * 500_000_000
    poses = Poses(t, np.arange(LOG_FRAMES) * 3.0, np.zeros(LOG_FRAMES), np.full(LOG_FRAMES, 0.2))
    frames = rng.random((LOG_FRAMES, 3, LOG_H, LOG_W)).astype(np.float32)
    d = tmp_path_factory.mktemp("fuzzlog") / "log-f"
    return write_log(d, LogMeta(log_id="log-f", region="r"), poses, frames, frames[:, 2] > 0.5)


LOG_FILES = (META_FILE, FRAMES_FILE, SENSOR_FILE, OBSERVED_FILE)


@settings(max_examples=60, **SETTINGS)
@given(name=st.sampled_from(LOG_FILES), mode=st.sampled_from(["flip", "truncate", "zero", "splice"]),
       where=st.floats(0.0, 1.0), n=st.integers(1, 64), seed=st.integers(0, 2**31 - 1))
def test_log_reader_survives_byte_corruption(good_log, name, mode, where, n, seed):
    rng = np.random.default_rng(seed)
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp) / good_log.name
        shutil.copytree(good_log, d)
        f = d / name
        b = bytearray(f.read_bytes())
        at = min(int(where * len(b)), len(b) - 1)
        if mode == "flip":
            for i in rng.integers(0, len(b), n):
                b[i] ^= int(rng.integers(1, 256))
        elif mode == "truncate":
            b = b[:at]
        elif mode == "zero":
            b[at:at + n] = bytes(len(b[at:at + n]))
        else:
            b[at:at] = rng.integers(0, 256, n, dtype=np.uint8).tobytes()
        f.write_bytes(bytes(b))
        try:
            log = read_log(d)
        except LogError as e:
            assert "log" in str(e)
            return
        assert np.isfinite(log.poses.xy()).all() and (np.diff(log.poses.timestamp_ns) > 0).all()
        for i in range(len(log)):
            try:
                frame = log.frame(i)
                assert frame.shape == (3, LOG_H, LOG_W) and np.isfinite(frame).all()
                assert log.observed_mask(i).shape == (LOG_H, LOG_W)
            except LogError as e:
                assert f"frame {i}" in str(e)
        del log
