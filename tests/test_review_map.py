"""The review map page (changedet.patches.review_map, written by `changedet review`): a static Leaflet page next to
the pictures, checked in headless Chromium: every layer draws where its features are, and a click opens the
patch's popup with its ops, reasons and picture."""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest
import review_scenario as S
from cli_run import run
from PIL import Image

from changedet.patches.lifecycle import list_patches
from changedet.patches.review_map import LAYERS, map_data, render_review_and_maps, write_review_map
from mapstore import tiles
from mapstore.store import MapStore

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_TIMEOUT_S = 60
WINDOW = (1000, 700)  # px: the page's map fills the window
MIN_LAYER_PIXELS = 300  # a 2 px line across ~900 px of the window is ~1,800 px; a layer drawing nothing gives 0
STROKE_PAD_PX = 4  # a line's stroke reaches half its width (<= 4 px, ReviewMapConfig.op_weight_px) + 1 px of
#                    anti-aliasing beyond its geometry's box
PIXEL_TOL = 12  # per channel (0-255): anti-aliasing noise between two screenshots of one page is 0
needs_chromium = pytest.mark.skipif(not CHROMIUM.is_file(), reason="headless Chromium not installed at "
                                    "/usr/bin/chromium (`apt-get install -y chromium`; `make test` tries that first)")


@pytest.fixture(scope="module")
def page(tmp_path_factory) -> tuple[Path, Path]:
    """(store, output folder) with the pictures, index and map written by the command."""
    db = S.make_store(tmp_path_factory.mktemp("review-map") / "review.db")
    out = tmp_path_factory.mktemp("review-out")
    with MapStore.open(db, read_only=True) as store:
        render_review_and_maps(store, S.REGION, None, out)
    return db, out


def _chromium(url: str, tmp: Path, *what: str) -> subprocess.CompletedProcess:
    cmd = [str(CHROMIUM), "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
           "--disable-background-networking", "--disable-component-update", "--disable-sync",
           "--disable-dev-shm-usage", "--hide-scrollbars", "--force-device-scale-factor=1",
           f"--window-size={WINDOW[0]},{WINDOW[1]}", f"--user-data-dir={tmp / 'chromium-profile'}",
           "--virtual-time-budget=5000", *what, url]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=CHROMIUM_TIMEOUT_S, check=False)
    assert res.returncode == 0, res.stderr[-2000:]
    return res


def _sized(query: str) -> str:
    """The query with the map's size fixed: a --dump-dom window is smaller than a --screenshot one."""
    return "&".join([q for q in (query, f"size={WINDOW[0]}x{WINDOW[1]}") if q])


def _body(page_path: Path, query: str, tmp: Path) -> tuple[dict[str, str], str]:
    """(attributes of <body>, the DOM) after the page ran with ?query."""
    dom = _chromium(page_path.resolve().as_uri() + "?" + _sized(query), tmp, "--dump-dom").stdout
    body = re.search(r"<body([^>]*)>", dom)
    assert body, dom[:500]
    return dict(re.findall(r'([\w-]+)="([^"]*)"', body.group(1))), dom


def _shot(page_path: Path, query: str, tmp: Path, name: str) -> np.ndarray:
    png = tmp / f"{name}.png"
    _chromium(page_path.resolve().as_uri() + "?" + _sized(query), tmp, f"--screenshot={png}")
    return np.asarray(Image.open(png).convert("RGB"), dtype=np.int16)  # (H, W, 3)


def test_the_review_command_writes_the_map_next_to_the_pictures(monkeypatch, capsys, tmp_path):
    db = S.make_store(tmp_path / "review.db")
    code, out, err = run(monkeypatch, capsys, "review", "--db", db, "--out", tmp_path / "r", "--json")
    assert code == 0, err
    info = json.loads(out)
    (page,) = map(Path, info["maps"])
    assert page == tmp_path / "r" / "map.html" and page.is_file()
    assert all(Path(p).parent == page.parent for p in info["pictures"])
    for asset in ("leaflet.js", "leaflet.css", "LICENSE-leaflet"):
        assert (page.parent / "leaflet" / asset).is_file()
    assert "BSD 2-Clause" in (page.parent / "leaflet" / "LICENSE-leaflet").read_text()
    doc = page.read_text(encoding="utf-8")
    # nothing from the network: every src / href is a file beside the page
    refs = re.findall(r'(?:src|href)="([^"]+)"', doc)
    assert "leaflet/leaflet.js" in refs and "leaflet/leaflet.css" in refs
    assert not [r for r in refs if "://" in r or r.startswith("//")]
    assert "<script>alert" not in doc and "\\u0026lt;script\\u0026gt;alert" in doc  # escaped text, as data
    index = (page.parent / "index.html").read_text(encoding="utf-8")
    assert 'href="map.html"' in index


def test_the_page_data_has_every_layer(page):
    db, _ = page
    with MapStore.open(db, read_only=True) as store:
        patches = list_patches(store, S.REGION)
        data = map_data(store, S.REGION, patches, [f"{p.patch_id}.png" for p in patches])
    layers = data["layers"]
    assert len(layers["prior"]["features"]) == len(S.prior_elements())
    assert len(layers["drives"]["features"]) == len(S.LOGS) * len(S.truth())
    assert len({f["properties"]["colour"] for f in layers["drives"]["features"]}) == len(S.LOGS)
    by_patch = {}
    for f in layers["patched"]["features"]:
        by_patch.setdefault(f["properties"].get("patch"), []).append(f)
    assert len(by_patch["P1"]) == 3 and len(by_patch["P2"]) == 1  # retire d2; replace b2 (old, new); add
    assert len(by_patch[None]) == len(S.prior_elements()) - 2  # untouched prior as context
    # the choropleth: the tile with the painted-over divider reads most erroneous
    tips = {f["properties"]["tip"].split(":")[0]: f for f in layers["evidence"]["features"]}
    assert set(tips) >= {f"tile {S.T00}", f"tile {S.T10}"}
    assert tips[f"tile {S.T00}"]["properties"]["colour"] == "#bd0026"
    assert tips[f"tile {S.T10}"]["properties"]["colour"] == "#ffffb2"
    with pytest.raises(ValueError, match="not in region 'other'"), MapStore.open(db, read_only=True) as store:
        write_review_map(store, "other", patches, page[1] / "x")


@needs_chromium
def test_every_layer_draws_where_its_features_are(page, tmp_path):
    _, out = page
    html_page = out / "map.html"
    attrs, _ = _body(html_page, "controls=0", tmp_path)
    assert attrs.get("data-map-ready") == "1", attrs
    none = _shot(html_page, "controls=0&layers=none", tmp_path, "none")
    assert none.shape[:2] == (WINDOW[1], WINDOW[0])
    assert (np.abs(none - 255) <= PIXEL_TOL).all(), "with no layer the map is blank"
    for layer in LAYERS:
        assert int(attrs[f"data-drawn-{layer}"]) > 0, (layer, attrs)
        x0, y0, x1, y1 = (int(v) for v in attrs[f"data-bbox-{layer}"].split(","))
        assert x1 - x0 > 100 and y1 - y0 > 20, (layer, attrs[f"data-bbox-{layer}"])
        alone = _shot(html_page, f"controls=0&layers={layer}", tmp_path, layer)
        changed = (np.abs(alone - none) > PIXEL_TOL).any(axis=-1)  # (H, W)
        pad = STROKE_PAD_PX
        inside = int(changed[max(y0 - pad, 0):y1 + pad, max(x0 - pad, 0):x1 + pad].sum())
        assert inside > MIN_LAYER_PIXELS, f"layer {layer}: {inside} coloured pixels in its box"
        assert inside == int(changed.sum()), f"layer {layer} draws outside its features' box"


@needs_chromium
def test_a_click_on_a_patch_opens_its_ops_reasons_and_picture(page, tmp_path):
    _, out = page
    attrs, dom = _body(out / "map.html", "click=P1", tmp_path)
    assert attrs.get("data-clicked") == "path" and attrs.get("data-popup") == "P1", attrs
    popup = re.search(r'<div class="leaflet-popup-content"[^>]*>(.*?)</div>\s*</div>', dom, re.DOTALL)
    assert popup, "no popup in the page"
    text = popup.group(1)
    assert 'data-patch="P1"' in text and "needs_review" in text
    for op in ('class="op op-retire"', "<code>d2</code>", 'class="op op-replace"', "<code>b2</code>"):
        assert op in text
    assert "traversals disagree by 0.42 m" in text and "support 1 &lt; 2 logs" in text  # reasons, dropped op
    assert "&lt;script&gt;alert" in text and "<script>alert" not in dom
    assert 'src="P1.png"' in text and (out / "P1.png").is_file()
    attrs, dom = _body(out / "map.html", "click=P2", tmp_path)
    assert attrs.get("data-popup") == "P2" and 'class="op op-add"' in dom and 'src="P2.png"' in dom
    # no click, no popup
    attrs, dom = _body(out / "map.html", "", tmp_path)
    assert "data-popup" not in attrs and "leaflet-popup-content" not in dom


def test_tiles_of_the_choropleth_are_the_tile_grid(page):
    db, _ = page
    with MapStore.open(db, read_only=True) as store:
        data = map_data(store, S.REGION, list_patches(store, S.REGION), ["P1.png", "P2.png"])
    for f in data["layers"]["evidence"]["features"]:
        xs, ys = zip(*f["geometry"]["coordinates"][0])
        assert max(xs) - min(xs) == tiles.TILE_SIZE and max(ys) - min(ys) == tiles.TILE_SIZE
