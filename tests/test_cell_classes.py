"""The "what is there" layer (issue 30, item 3): per-cell class probabilities of the frames, pooled over a traversal
(changedet.evidence.traversal), summed over traversals and nights in cell_evidence (migration 011), shown by the
view cell_classes and the named query cell_classes_in_bbox, kept with a patch's evidence, drawn in the review."""

from __future__ import annotations

from datetime import datetime, timedelta

import matplotlib.image as mpimg
import numpy as np
import pytest
import review_scenario as RS
import torch
from cli_run import run_cli
from evidence_world import oracle_traversal, poses_along, road_elements, store_at_migration
from matplotlib.colors import to_rgb

import sql as sql_files
from changedet.decide import reset_tiles
from changedet.evidence.ingest import IngestMeta, ingest_traversal, ingest_traversals
from changedet.evidence.traversal import cell_evidence
from changedet.frames.logs import DriveLog, LogMeta, Poses
from changedet.frames.network import ModelFrameSource
from changedet.frames.oracle import OracleConfig
from changedet.frames.outputs import CLASS_PROB_SCALE, FrameOutputs, class_probs_from_logits, quantize_class_probs
from changedet.patches.lifecycle import apply_patch, load_patch
from changedet.patches.review import ReviewConfig, render_patch
from changedet.patches.review_classes import class_raster, class_summary
from mapstore import tiles
from mapstore.crs import tmerc_region
from mapstore.store import MapStore
from mapstore.window import WindowIndex
from models.bev import DEFAULT_GRID
from models.config import tiny
from models.priormaskmap import build_model
from models.train import save_weights

H, W = DEFAULT_GRID.shape
REGION = "road"  # the region of evidence_world.store_at_migration
T0 = datetime(2024, 5, 1, 22, 0)
QUANT = 0.51 / CLASS_PROB_SCALE  # rounding of a uint8 class probability: half a step (and float32 rounding)
NIGHT = timedelta(days=1)


def _frame(pose, div: float = 0.0, xw: float = 0.0, bnd: float = 0.0, classes: bool = True,
           observed: np.ndarray | None = None) -> FrameOutputs:
    """A frame with uniform PACE (reliable 0.2, erroneous 0.1) and uniform class probabilities."""
    p = np.empty((3, H, W), np.float32)
    p[0], p[1], p[2] = 0.2, 0.1, 0.7
    c = np.empty((3, H, W), np.float32)
    c[0], c[1], c[2] = div, xw, bnd
    return FrameOutputs(pose=pose, pace_probs=p, observed=np.ones((H, W), bool) if observed is None else observed,
                        prior_occupied=np.zeros((H, W), bool), class_probs=quantize_class_probs(c) if classes else None)


@pytest.fixture()
def store(tmp_path):
    st = MapStore.open(tmp_path / "store.duckdb")
    st.add_region(tmerc_region(REGION, 24.94, 60.17))
    yield st
    st.close()


def _rows(st, sql: str, params=None) -> list[dict]:
    cur = st.con.execute(sql, params or [])
    cols = [d[0] for d in cur.description]
    return [dict(zip(cols, r)) for r in cur.fetchall()]


# ---------------------------------------------------------------- frames and one traversal


def test_a_traversal_pools_its_frames_class_probabilities_like_pace():
    pose = (312.4, -77.9, 0.4)
    frames = [_frame(pose, div=d, xw=0.1) for d in (0.2, 0.4, 0.6)]
    half = np.zeros((H, W), bool)
    half[: H // 2] = True  # a fourth frame sees only the front half: its samples count there only
    frames.append(_frame(pose, div=1.0, xw=0.1, observed=half))
    ev = cell_evidence(frames)
    assert ev.class_means is not None and ev.class_means.shape == (3, ev.cells) and ev.class_means.dtype == np.float32
    # per cell the mean over its samples, as the PACE means: where all 4 frames saw it 0.55, else 0.4
    x, y = tiles.cell_center(ev.tile_id, ev.cell)
    ego = np.stack([np.cos(pose[2]) * (x - pose[0]) + np.sin(pose[2]) * (y - pose[1]),
                    -np.sin(pose[2]) * (x - pose[0]) + np.cos(pose[2]) * (y - pose[1])], axis=1)  # (N, 2)
    front, back = ego[:, 0] > 1.0, ego[:, 0] < -1.0  # clear of the half-frame's edge at ex = 0
    want = np.where(front, 0.55, 0.4)
    assert front.sum() > 1000 and back.sum() > 1000
    np.testing.assert_allclose(ev.class_means[0][front | back], want[front | back], atol=2 * QUANT)
    np.testing.assert_allclose(ev.class_means[1], 0.1, atol=QUANT)
    np.testing.assert_allclose(ev.class_means[2], 0.0, atol=QUANT)
    # the traversal's masses: the per-cell means summed over its cells, of the quantised 0.1 (26 / 255)
    xw = float(quantize_class_probs(np.float32(0.1))) / CLASS_PROB_SCALE
    assert float(ev.class_means[1].astype(np.float64).sum()) == pytest.approx(xw * ev.cells, rel=1e-5)


def test_a_traversal_without_class_probabilities_in_every_frame_has_none():
    pose = (10.0, 5.0, 0.0)
    assert cell_evidence([_frame(pose, classes=False)] * 2).class_means is None
    assert cell_evidence([_frame(pose, div=0.5), _frame(pose, classes=False)]).class_means is None  # all or none
    with pytest.raises(ValueError, match="class_probs must be"):
        bad = _frame(pose, div=0.5)
        bad.class_probs = bad.class_probs.astype(np.float32) / CLASS_PROB_SCALE  # not quantised
        cell_evidence([bad])


def test_class_probabilities_from_logits_are_the_quantised_sigmoid():
    logits = torch.tensor([[[[-30.0, 0.0, 30.0]]] * 3])  # (1, 3, 1, 3)
    q = class_probs_from_logits(logits)
    assert q.dtype == np.uint8 and q.shape == (1, 3, 1, 3)
    assert q[0, :, 0].tolist() == [[0, 128, 255]] * 3  # 0.5 x 255 = 127.5 rounds to even 128
    assert quantize_class_probs(np.array([np.nan, -1.0, 2.0])).tolist() == [0, 0, 255]


def test_the_oracle_draws_what_is_there_from_the_truth_without_changing_its_other_draws():
    with_cls = oracle_traversal(road_elements(True), road_elements(True), seed=3, poses=poses_along(60.0, 75.0, 3.0))
    without = oracle_traversal(road_elements(True), road_elements(True), seed=3, poses=poses_along(60.0, 75.0, 3.0),
                               config=OracleConfig(class_probs=False))
    for a, b in zip(with_cls, without):
        assert b.class_probs is None and a.class_probs.dtype == np.uint8 and a.class_probs.shape == (3, H, W)
        np.testing.assert_array_equal(a.pace_probs, b.pace_probs)
        assert [v.pts.tolist() for v in a.vectors] == [v.pts.tolist() for v in b.vectors]
    ev = cell_evidence(with_cls)
    x, y = tiles.cell_center(ev.tile_id, ev.cell)
    on_divider = np.abs(y - 1.75) < 0.1  # d_left at y = 1.75: cells whose centre lies on the line
    off_road = np.abs(y) > 7.0
    # the 0.3 m line covers about half of a 0.5 m cell's samples: ~0.5 x 0.98 on it, ~0.02 off the road
    assert ev.class_means[0][on_divider].mean() > 0.4 > 0.05 > ev.class_means[0][off_road].mean()


def test_the_model_source_gives_the_networks_seg_probabilities(tmp_path):
    torch.manual_seed(0)
    net = build_model(tiny()).eval()
    ckpt = tmp_path / "pmm.pt"
    save_weights(net, ckpt, {"model": "priormaskmap"})
    rng = np.random.default_rng(0)
    sensor = rng.random((2, 3, H, W)).astype(np.float16)
    poses = Poses(np.array([0, 100_000_000]), np.array([60.0, 61.5]), np.array([0.3, 0.3]), np.zeros(2))
    log = DriveLog(tmp_path, LogMeta("cls-log", REGION, frame_count=2), poses, sensor)
    prior = WindowIndex(road_elements(True))
    frames = ModelFrameSource(ckpt).frames(log, prior)
    assert len(frames) == 2
    for f in frames:
        f.validate()
        assert f.class_probs is not None and f.class_probs.dtype == np.uint8 and f.class_probs.shape == (3, H, W)
    from changedet.frames.network import prior_inputs

    p = prior_inputs(prior.query(*poses.pose(0)))
    batch = {k: torch.from_numpy(v[None]) for k, v in p.items()}
    batch["sensor"] = torch.from_numpy(sensor[:1].astype(np.float32))
    with torch.inference_mode():
        want = class_probs_from_logits(net(batch)["seg_logits"])[0]
    assert np.abs(want.astype(int) - frames[0].class_probs.astype(int)).max() <= 1


# ---------------------------------------------------------------- the store


def test_two_nights_add_their_class_means_and_a_log_without_them_adds_nothing(store):
    pose = (40.0, 10.0, 0.2)
    a = cell_evidence([_frame(pose, div=0.6, xw=0.2)] * 3)
    b = cell_evidence([_frame(pose, div=0.8, bnd=0.4)] * 2)
    c = cell_evidence([_frame(pose, classes=False)])  # e.g. the ONNX backend: PACE only
    ingest_traversal(store, REGION, "night1", a, IngestMeta(T0))
    ingest_traversals(store, REGION, [("night2", b, IngestMeta(T0 + NIGHT)), ("night3", c, IngestMeta(T0 + 2 * NIGHT))])
    rows = _rows(store, "SELECT traversals, class_traversals, sum_div, sum_xw, sum_bnd, sum_rel FROM cell_evidence")
    assert len(rows) == a.cells == b.cells == c.cells
    got = {k: np.array([r[k] for r in rows]) for k in rows[0]}
    assert (got["traversals"] == 3).all() and (got["class_traversals"] == 2).all()
    np.testing.assert_allclose(got["sum_div"], 1.4, atol=4 * QUANT)
    np.testing.assert_allclose(got["sum_xw"], 0.2, atol=4 * QUANT)
    np.testing.assert_allclose(got["sum_bnd"], 0.4, atol=4 * QUANT)
    np.testing.assert_allclose(got["sum_rel"], 0.6, atol=1e-5)  # PACE summed as before


def test_the_view_says_what_many_weak_traversals_agree_on(store):
    """Five nights of five frames at P(divider) = 0.6 make a cell of mean 0.6 seen 5 times (mass 3.0); one frame at
    P(ped_crossing) = 0.9 elsewhere stays one observation (mass 0.9); classes below 0.25 read background."""
    weak, strong, faint = (100.0, 20.0, 0.0), (400.0, 20.0, 0.0), (700.0, 20.0, 0.0)
    items = [(f"n{k}", cell_evidence([_frame(weak, div=0.6, bnd=0.3)] * 5), IngestMeta(T0 + k * NIGHT))
             for k in range(5)]
    items.append(("one", cell_evidence([_frame(strong, xw=0.9)]), IngestMeta(T0)))
    items.append(("faint", cell_evidence([_frame(faint, div=0.2, xw=0.15, bnd=0.1)]), IngestMeta(T0)))
    ingest_traversals(store, REGION, items)
    sql_files.install_views(store.con)
    rows = _rows(store, "SELECT * FROM cell_classes")
    x = np.array([r["x"] for r in rows])
    by_area = {name: [r for r, xi in zip(rows, x) if abs(xi - pose[0]) <= DEFAULT_GRID.x_max + 1.0]
               for name, pose in (("weak", weak), ("strong", strong), ("faint", faint))}
    assert all(by_area.values()) and sum(map(len, by_area.values())) == len(rows)
    for r in by_area["weak"]:
        assert (r["observed"], r["cls"], r["class_name"]) == (5, 0, "divider")
        assert r["p_divider"] == pytest.approx(0.6, abs=QUANT) and r["div_mass"] == pytest.approx(3.0, abs=5 * QUANT)
        assert r["p_boundary"] == pytest.approx(0.3, abs=QUANT) and r["p_max"] == r["p_divider"]
    for r in by_area["strong"]:
        assert (r["observed"], r["cls"], r["class_name"]) == (1, 1, "ped_crossing")
        assert r["p_crossing"] == pytest.approx(0.9, abs=QUANT) and r["xw_mass"] == pytest.approx(0.9, abs=QUANT)
    assert {(r["cls"], r["class_name"]) for r in by_area["faint"]} == {(None, "background")}
    # the view's cell centres are mapstore.tiles' own
    cx, cy = tiles.cell_center(np.array([r["tile_id"] for r in rows]), np.array([r["cell"] for r in rows]))
    np.testing.assert_allclose(x, cx)
    np.testing.assert_allclose([r["y"] for r in rows], cy)
    # the named query: cells with a class seen by >= 3 traversals in a box
    named = store.con.execute(sql_files.query("cell_classes_in_bbox"), [0.0, -100.0, 1000.0, 100.0, 3]).fetchall()
    assert len(named) == len(by_area["weak"]) and {r[5] for r in named} == {"divider"}


def test_the_named_query_runs_from_the_command_line(store, capsys):
    ingest_traversal(store, REGION, "n0", cell_evidence([_frame((100.0, 20.0, 0.0), div=0.7)]), IngestMeta(T0))
    path = store.path
    store.close()
    code, out, err = run_cli(["sql", "--db", path, "--named", "cell_classes_in_bbox", "--json", "--param", "90",
                              "--param", "10", "--param", "91", "--param", "11", "--param", "1"], capsys)
    assert code == 0, err
    assert '"class_name": "divider"' in out


def test_an_old_store_migrates_and_its_rows_say_nothing_is_known(tmp_path, capsys):
    path = tmp_path / "old.duckdb"
    con = store_at_migration(path, 10)
    con.execute("INSERT INTO cell_evidence VALUES ('road', 7, 42, 2, 1.0, 0.5, 0.5, ?)", [T0])  # the 001 columns
    con.execute("INSERT INTO patch_cell_evidence VALUES ('P0', 'road', 7, 42, 2, 0.5)")  # the 010 columns
    con.close()
    code, out, err = run_cli(["init", "--db", path, "--json"], capsys)
    assert code == 0, err
    with MapStore.open(path) as st:
        assert st.schema_version() == sql_files.latest_version() >= 11
        assert st.con.execute("SELECT traversals, class_traversals, sum_div, sum_xw, sum_bnd FROM cell_evidence"
                              ).fetchall() == [(2, 0, 0.0, 0.0, 0.0)]
        assert st.con.execute("SELECT class_traversals, sum_div FROM patch_cell_evidence").fetchall() == [(0, 0.0)]
        assert st.con.execute("SELECT count(*) FROM cell_classes").fetchall() == [(0,)]
        ingest_traversal(st, REGION, "new", cell_evidence([_frame((30.0, 0.0, 0.0), div=0.9)]), IngestMeta(T0))
        assert st.con.execute("SELECT count(*) FROM cell_classes WHERE class_name = 'divider'").fetchone()[0] > 0


# ---------------------------------------------------------------- reset, kept evidence and the review


@pytest.fixture()
def review_db(tmp_path):
    return RS.make_store(tmp_path / "review.db")


def test_applying_a_patch_resets_the_layer_and_keeps_a_copy_for_its_review(review_db):
    with MapStore.open(review_db) as st:
        patch = load_patch(st, "P2")  # tile (1, 0)
        frame = (50.0, 0.0, 100.0, 50.0)
        before, n_before, _ = class_raster(st, RS.REGION, frame, patch)
        assert (n_before == len(RS.LOGS)).sum() > 0 and class_summary(before)["divider"] > 0
        apply_patch(st, "P2")
        live, n_live, _ = class_raster(st, RS.REGION, frame)
        assert n_live.sum() == 0 and np.isnan(live).all()  # reset with the PACE sums
        kept, n_kept, _ = class_raster(st, RS.REGION, frame, load_patch(st, "P2"))
        np.testing.assert_array_equal(n_kept, n_before)
        np.testing.assert_array_equal(kept, before)
        reset_tiles(st, RS.REGION, [RS.T00])  # a reset of another tile takes its class sums too
        assert st.con.execute("SELECT count(*) FROM cell_evidence WHERE class_traversals > 0 AND tile_id IN (?, ?)",
                              [RS.T00, RS.T10]).fetchone()[0] == 0


def _share_near(rgb: np.ndarray, colour, tol: float = 0.04) -> float:
    return float(np.all(np.abs(rgb - np.asarray(colour)) <= tol, axis=-1).mean())


def test_the_review_draws_what_is_there_beside_the_heat_map(review_db, tmp_path):
    cfg = ReviewConfig()
    st_ = cfg.style
    with MapStore.open(review_db) as st:
        render_patch(st, load_patch(st, "P1"), tmp_path / "P1.png", cfg)
        st.con.execute("UPDATE cell_evidence SET class_traversals = 0, sum_div = 0, sum_xw = 0, sum_bnd = 0")
        render_patch(st, load_patch(st, "P1"), tmp_path / "P1_none.png", cfg)
    img = mpimg.imread(tmp_path / "P1.png")[..., :3]
    h, w = img.shape[:2]
    panel = img[: h // 2, 2 * w // 3:]  # top right of 2 x 3: what is there
    white = np.ones(3)
    for k in range(3):  # the scenario's cells on true elements read 0.85: the class colour blended from white
        blend = 0.15 * white + 0.85 * np.array(to_rgb(st_.class_colours[k]))
        assert _share_near(panel, blend) > 0.002, f"class {k} not drawn"
    pooled = img[h // 2:, 2 * w // 3:]  # bottom right: traversals pooled per cell (4 everywhere: dark blue)
    assert _share_near(pooled, (0.031, 0.188, 0.42), 0.05) > 0.1
    none = mpimg.imread(tmp_path / "P1_none.png")[..., :3][: h // 2, 2 * w // 3:]
    assert _share_near(none, to_rgb(st_.unobserved), 0.03) > 0.5  # no class evidence: grey
    # observed background is white on the road band (beside the figure's white margins, in both)
    assert _share_near(panel, white, 0.01) > _share_near(none, white, 0.01) + 0.1


def test_the_dense_networks_seg_logits_give_the_same_layer():
    """The dense path (models/dense.py) reads the road into seg_logits (B, 3, H, W) as PriorMaskMap's seg head does:
    the same conversion gives its frames' class_probs."""
    from models.dense import build_dense
    from models.dense_config import dense_config_by_name

    torch.manual_seed(0)
    net = build_dense(dense_config_by_name("tiny")).train()  # train mode: the dense outputs only, no vectorizer
    with torch.no_grad():
        seg = net({"sensor": torch.rand((1, 3, H, W))})["seg_logits"]
    q = class_probs_from_logits(seg)
    assert q.shape == (1, 3, H, W) and q.dtype == np.uint8
    FrameOutputs(pose=(0.0, 0.0, 0.0), pace_probs=np.full((3, H, W), 1 / 3, np.float32),
                 observed=np.ones((H, W), bool), prior_occupied=np.zeros((H, W), bool), class_probs=q[0]).validate()
