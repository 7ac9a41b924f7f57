"""Review pictures and their HTML index (`changedet.patches.review`, `changedet review`), checked in headless Chromium."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import matplotlib.image as mpimg
import numpy as np
import pytest
import review_scenario as S
from cli_run import run

from changedet.patches.lifecycle import PatchError, load_patch
from changedet.patches.review import ReviewError, error_raster, patch_frame, render_review
from mapstore.store import MapStore

CHROMIUM = Path("/usr/bin/chromium")
MIN_PNG_BYTES = 20_000  # a blank 1000 x 1000 figure with axes only is ~15 KB; these pictures ~100 KB
CHROMIUM_TIMEOUT_S = 60


@pytest.fixture(scope="module")
def db(tmp_path_factory) -> Path:
    return S.make_store(tmp_path_factory.mktemp("review") / "review.db")


@pytest.fixture(scope="module")
def rendered(db, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("pictures")
    with MapStore.open(db, read_only=True) as store:
        return render_review(store, S.REGION, None, out)


def _rgb(path: Path) -> np.ndarray:
    img = mpimg.imread(path)  # (H, W, 4) float in [0, 1]
    return img[..., :3]


def _share_near(rgb: np.ndarray, colour: str, tol: float = 0.12) -> float:
    """Share of pixels within `tol` (per channel) of a hex colour. rgb: (H, W, 3)."""
    c = np.array([int(colour[i:i + 2], 16) / 255 for i in (1, 3, 5)])
    return float(np.all(np.abs(rgb - c) <= tol, axis=-1).mean())


def test_one_nontrivial_picture_per_patch(rendered):
    out = rendered.parent
    assert rendered.name == "index.html" and sorted(p.name for p in out.glob("*.png")) == ["P1.png", "P2.png"]
    for name in ("P1.png", "P2.png"):
        path = out / name
        assert path.stat().st_size > MIN_PNG_BYTES
        rgb = _rgb(path)
        assert rgb.shape[0] > 600 and rgb.shape[1] > 600
        assert rgb.var() > 0.01, f"{name} looks blank"


def test_panels_show_the_evidence_and_the_operations(rendered):
    out = rendered.parent
    p1, p2 = _rgb(out / "P1.png"), _rgb(out / "P2.png")
    h, w = p1.shape[:2]
    top_middle = p1[: h // 2, w // 3: 2 * w // 3]  # panels 2 x 3: prior | heat map | what is there above
    bottom_right_1, bottom_right_2 = p1[h // 2:, w // 3: 2 * w // 3], p2[h // 2:, w // 3: 2 * w // 3]  # patched
    # heat map: strongly erroneous cells on d2 (0.8) are dark red in YlOrRd; unobserved cells grey
    assert _share_near(top_middle, "#c8c8c8", 0.03) > 0.2
    assert _share_near(top_middle, "#bd0026", 0.15) > 0.002
    # patched map: P1 retires (red) and replaces (blue new geometry); P2 only adds (green)
    assert _share_near(bottom_right_1, "#e53e3e", 0.1) > 0.0005
    assert _share_near(bottom_right_1, "#1c7ed6", 0.1) > 0.0005
    assert _share_near(bottom_right_1, "#2f9e44", 0.1) < 0.0005  # only the legend swatch
    assert _share_near(bottom_right_2, "#2f9e44", 0.1) > 0.0005


def test_error_raster_is_on_the_cell_grid(db):
    with MapStore.open(db, read_only=True) as store:
        patch = load_patch(store, "P1")
        frame = patch_frame(patch, 10.0)
        grid, extent = error_raster(store, S.REGION, frame)
    assert extent == (-10.0, 60.0, -10.0, 60.0) and grid.shape == (140, 140)  # (H, W) at 0.5 m
    def at(x: float, y: float) -> float:
        return grid[int((y - extent[2]) / 0.5), int((x - extent[0]) / 0.5)]

    assert at(20.2, 13.6) == pytest.approx(0.8)  # on d2: sum_err / traversals
    assert at(30.2, 20.2) == pytest.approx(0.03)  # observed, fine
    assert np.isnan(at(30.0, 40.0))  # off the road: unobserved


def test_index_lists_every_patch_and_escapes_text(rendered):
    doc = rendered.read_text(encoding="utf-8")
    for pid, status in (("P1", "needs_review"), ("P2", "approved")):
        assert f'id="{pid}"' in doc and f'src="{pid}.png"' in doc and f'href="{pid}.png"' in doc
        assert f"status-{status}" in doc
    assert "&lt;script&gt;alert(&#x27;x&#x27;)&lt;/script&gt; &amp; &quot;quoted&quot; reason" in doc
    assert "<script>alert" not in doc and doc.count("<script>") == 1  # only the page's own image counter
    assert "traversals disagree by 0.42 m" in doc and "all rules passed" in doc
    for kind in ("retire", "replace", "add"):
        assert f'class="op op-{kind}"' in doc
    assert "support 1 &lt; 2 logs" in doc  # the dropped op and its reason


def test_selection_errors_write_nothing(db, tmp_path):
    with MapStore.open(db, read_only=True) as store:
        with pytest.raises(PatchError, match="unknown patch 'nope'"):
            render_review(store, None, ["P1", "nope"], tmp_path / "a")
        with pytest.raises(ReviewError, match="not in region 'other'"):
            render_review(store, "other", ["P1"], tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
    empty = tmp_path / "empty.db"
    MapStore.open(empty).close()
    with MapStore.open(empty, read_only=True) as store, pytest.raises(ReviewError, match="no patches"):
        render_review(store, None, None, tmp_path / "c")


def test_cli_review_one_patch_and_errors(monkeypatch, capsys, db, tmp_path):
    code, out, err = run(monkeypatch, capsys, "review", "--db", db, "P2", "--out", tmp_path / "r", "--json")
    assert code == 0, err
    info = json.loads(out)
    assert info["patches"] == ["P2"] and Path(info["index"]).is_file() and Path(info["pictures"][0]).is_file()
    code, _, err = run(monkeypatch, capsys, "review", "--db", db, "P9", "--out", tmp_path / "x")
    assert code == 1 and err.startswith("error: ") and err.count("\n") == 1 and "unknown patch 'P9'" in err
    empty = tmp_path / "empty.db"
    MapStore.open(empty).close()
    code, _, err = run(monkeypatch, capsys, "review", "--db", empty, "--out", tmp_path / "y")
    assert code == 1 and err.count("\n") == 1 and "no patches" in err
    code, _, err = run(monkeypatch, capsys, "review", "--db", tmp_path / "missing.db", "--out", tmp_path / "z")
    assert code == 1 and "no store at" in err
    assert not any((tmp_path / d).exists() for d in ("x", "y", "z"))


def _chromium_counts(index: Path, tmp: Path) -> tuple[int, int, str]:
    """(images loaded, images total, title) as the page's own script recorded them in headless Chromium."""
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-dev-shm-usage", f"--user-data-dir={tmp / 'chromium-profile'}", "--virtual-time-budget=5000",
           "--dump-dom", index.resolve().as_uri()]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=CHROMIUM_TIMEOUT_S, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    body = re.search(r"<body[^>]*>", res.stdout)
    assert body, res.stdout[:500]
    loaded = re.search(r'data-images-loaded="(\d+)"', body.group(0))
    total = re.search(r'data-images-total="(\d+)"', body.group(0))
    assert loaded and total, f"the page's load script did not run: {body.group(0)}"
    title = re.search(r"<title>(.*?)</title>", res.stdout, re.DOTALL)
    return int(loaded.group(1)), int(total.group(1)), title.group(1) if title else ""


@pytest.mark.skipif(not CHROMIUM.is_file(), reason="headless Chromium not installed at /usr/bin/chromium "
                    "(`apt-get install -y chromium`; `make test` tries that first)")
def test_pictures_load_in_headless_chromium(rendered, tmp_path):
    loaded, total, title = _chromium_counts(rendered, tmp_path)
    assert (loaded, total) == (2, 2) and "(2/2 pictures)" in title
    # the check can fail: a copy of the page with one picture missing reports it
    broken = tmp_path / "broken"
    shutil.copytree(rendered.parent, broken)
    (broken / "P2.png").unlink()
    loaded, total, _ = _chromium_counts(broken / "index.html", tmp_path)
    assert (loaded, total) == (1, 2)
