"""The review map: one static HTML page per region, next to the review pictures, to pan and click the patches on.

`write_review_map(store, region, patches, out_dir)` writes `map.html` (`map-<region>.html` when the review spans
regions) and copies the vendored Leaflet (`changedet/review_assets`: leaflet.js, leaflet.css, its BSD-2 licence)
into `out_dir/leaflet/`: the page needs no network and no tile server. Coordinates are the region frame's metres
on Leaflet's `L.CRS.Simple` (x east, y north; no basemap). Layers, each in its own pane (bottom to top):

  * evidence - a choropleth of the tiles that have cell evidence: the share of a tile's observed 0.5 m cells whose
               mean P(erroneous) per traversal exceeds `err_cell_floor`, coloured relative to the page's largest
               share (legend in numbers); hovering a tile shows its share, its observed cells and its decision;
  * prior    - the live elements at the patches' base version, coloured by class;
  * drives   - every observation of the patches' logs in their frames, one colour per log (the store keeps no
               poses: what a drive saw is its trajectory here, as in the pictures' drives panel);
  * patched  - the prior with the patches' operations applied: retired red dashed, added green, replaced old
               orange dashed -> new blue; the patches' tiles dotted. Clicking an operation opens its patch: ops,
               vetting reasons (and the rule findings), dropped ops, its picture and a link to its index section.

URL parameters (for links and for the headless-browser test): `layers=prior,patched` shows only those (`none`:
none); `patch=ID` zooms to a patch and opens it; `click=ID` clicks the middle of the patch's first operation
as a user would; `controls=0` hides the buttons, layer switch, title and legend; `size=WxH` fixes the map's size
in pixels. When drawn, <body> carries `data-map-ready`, per layer `data-drawn-<layer>` (features drawn) and
`data-bbox-<layer>` (their box in page pixels), and `data-popup` the open patch. All text is `html.escape`d.
"""

from __future__ import annotations

import html
import json
import shutil
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon, mapping
from shapely.geometry.base import BaseGeometry

import sql as sql_files
from changedet.patches.model import Patch
from changedet.patches.review import (
    ReviewConfig,
    ReviewStyle,
    base_version,
    frame_observations,
    patch_frame,
    patch_logs,
    picture_name,
    render_review,
    select_patches,
)
from mapstore import tiles
from mapstore.elements import CLASS_NAMES
from mapstore.store import MapStore

MAP_NAME = "map.html"
ASSETS_DIR = "leaflet"  # next to the page
ASSET_FILES = ("leaflet.js", "leaflet.css", "LICENSE-leaflet", "images/layers.png", "images/layers-2x.png")
PAGE_SCRIPT = "review_map.js"  # the page's own script (ours), inlined into the page
LAYERS = ("evidence", "prior", "drives", "patched")  # bottom to top


@dataclass(frozen=True)
class ReviewMapConfig:
    err_cell_floor: float = 0.5  # a cell is erroneous where a traversal's mean P(erroneous) is more likely than not
    choropleth: tuple[str, ...] = ("#ffffb2", "#fecc5c", "#fd8d3c", "#f03b20", "#bd0026")  # YlOrRd, 5 classes
    #                                                         (the colour map of the pictures' evidence panel)
    choropleth_opacity: float = 0.55
    drive_colours: tuple[str, ...] = ("#1f77b4", "#ff7f0e", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                                      "#bcbd22", "#17becf")  # tab10 without red (red is a retired element)
    drive_opacity: float = 0.6
    drive_weight_px: float = 1.5
    prior_weight_px: float = 2.0
    op_weight_px: float = 4.0  # wide enough to click
    context_opacity: float = 0.45  # untouched prior in the patched layer (= ReviewConfig.context_alpha)
    crossing_fill_opacity: float = 0.15
    coord_decimals: int = 2  # centimetres: the map's geometry is no finer
    picture_px: int = 360  # width of the picture in a patch's popup
    popup_max_px: int = 520
    popup_max_height_px: int = 420  # taller popups scroll (CSS on the content: the picture loads after the popup
    #                                 is laid out, so Leaflet's own maxHeight misses it); the picture is ~360 px
    review: ReviewConfig = field(default_factory=ReviewConfig)  # frames (margin) and colours of the pictures


def map_name(region: str, several_regions: bool) -> str:
    """The page's file name: map.html, or map-<region>.html when a review spans regions."""
    return picture_name(f"map-{region}").replace(".png", ".html") if several_regions else MAP_NAME


# ---------------------------------------------------------------- features


def _rounded(geom: BaseGeometry, decimals: int) -> dict:
    return mapping(shapely.set_precision(geom, 10.0 ** -decimals))


def _feature(geom: BaseGeometry | None, props: dict[str, Any], cfg: ReviewMapConfig) -> dict | None:
    if geom is None or geom.is_empty:
        return None
    return {"type": "Feature", "geometry": _rounded(geom, cfg.coord_decimals), "properties": props}


def _collection(feats: Sequence[dict | None]) -> dict:
    return {"type": "FeatureCollection", "features": [f for f in feats if f is not None]}


def _tile_errors(store: MapStore, region: str, tile_ids: Sequence[int], cfg: ReviewMapConfig) -> list[dict]:
    """Per tile with evidence: {tile_id, observed, erroneous, share, err_mean, state, posterior}."""
    if not tile_ids:
        return []
    rows = store.con.execute(sql_files.query("review_tile_errors"),
                             [cfg.err_cell_floor, region, [int(t) for t in tile_ids]]).fetchall()
    return [{"tile_id": int(t), "observed": int(n), "erroneous": int(e), "share": float(e) / max(int(n), 1),
             "err_mean": float(m), "state": s, "posterior": None if p is None else float(p)}
            for t, n, e, m, s, p in rows]


def _choropleth(rows: list[dict], cfg: ReviewMapConfig) -> tuple[list[dict | None], list[tuple[str, float]]]:
    """Tile features coloured by share relative to the largest, and the legend [(colour, upper share)]."""
    top = max((r["share"] for r in rows), default=0.0)
    k = len(cfg.choropleth)
    feats = []
    for r in rows:
        b = tiles.tile_bounds(np.array([r["tile_id"]], dtype=np.int64))
        box = shapely.box(*(float(v[0]) for v in b))
        cls = 0 if top <= 0 else min(int(r["share"] / top * k), k - 1)
        tip = (f"tile {r['tile_id']}: {r['share']:.1%} of {r['observed']} observed cells erroneous (mean "
               f"P(erroneous) {r['err_mean']:.3f})" + (f"; decision {r['state']}" if r["state"] else "")
               + (f", posterior {r['posterior']:.2f}" if r["posterior"] is not None else ""))
        feats.append(_feature(box, {"colour": cfg.choropleth[cls], "tip": html.escape(tip)}, cfg))
    legend = [(c, top * (i + 1) / k) for i, c in enumerate(cfg.choropleth)]
    return feats, legend


def _facts(ev: dict[str, Any]) -> str:
    out = []
    for k, v in ev.items():
        if k == "logs":
            out.append(f"logs {len(v)}")
        elif isinstance(v, float):
            out.append(f"{k} {v:.3g}")
        elif isinstance(v, (dict, list)):
            out.append(f"{k} {json.dumps(v, sort_keys=True, default=str)[:80]}")
        else:
            out.append(f"{k} {v}")
    return "; ".join(out)


def _popup(p: Patch, picture: str, cfg: ReviewMapConfig) -> str:
    """The patch's popup: facts, operations, reasons, dropped ops, picture (every text escaped)."""
    e = html.escape
    counts = ", ".join(f"{n} {k}" for k, n in p.op_counts().items() if n)
    ops = "".join(f'<tr class="op op-{e(op.kind)}"><td>{e(op.kind)}</td><td><code>{e(op.element_id)}</code></td>'
                  f"<td>{e(CLASS_NAMES[op.cls])}</td><td>{e(_facts(op.evidence))}</td></tr>" for op in p.ops)
    dropped = "".join(f'<tr class="dropped"><td>{e(str(d.get("op")))} (dropped)</td>'
                      f"<td><code>{e(str(d.get('element_id')))}</code></td><td>{e(str(d.get('class', '')))}</td>"
                      f"<td>{e('; '.join(str(r) for r in d.get('reasons') or []))}</td></tr>"
                      for d in p.provenance.get("dropped_ops") or [])
    reasons = "".join(f"<li>{e(str(r))}</li>" for r in p.reasons) or "<li><em>not vetted yet</em></li>"
    rules = (p.provenance.get("vet") or {}).get("rule_set")
    href = e(quote(picture))
    return (f'<div class="patch-popup" data-patch="{e(p.patch_id)}" '
            f'style="max-height: {cfg.popup_max_height_px}px; overflow-y: auto"><b>patch <code>{e(p.patch_id)}</code></b> '
            f'<span class="status status-{e(p.status)}">{e(p.status)}</span><br>'
            f"confidence {p.confidence:.3f}, support {e(str(p.provenance.get('support')))}, {e(counts)}, "
            f"{len(p.tiles)} tile(s)" + (f", vetted with {e(str(rules))}" if rules else "")
            + f"<table><tr><th>op</th><th>element</th><th>class</th><th>evidence</th></tr>{ops}{dropped}</table>"
            f"<b>vetting reasons</b><ul>{reasons}</ul>"
            f'<a href="{href}" target="_blank"><img src="{href}" width="{cfg.picture_px}" '
            f'alt="{e("review picture of patch " + p.patch_id)}"></a><br>'
            f'<a href="index.html#{e(quote(p.patch_id))}">in the review index</a></div>')


def _click_point(geom: BaseGeometry) -> list[float]:
    """A point ON the geometry a click hits: a line's middle, a polygon's outline middle."""
    part = shapely.get_parts(geom)[0]
    line = part.exterior if isinstance(part, Polygon) else part
    pt = line.interpolate(0.5, normalized=True) if isinstance(line, LineString) else part.representative_point()
    return [round(pt.x, 3), round(pt.y, 3)]


def _patched_features(p: Patch, st: ReviewStyle, cfg: ReviewMapConfig) -> list[dict | None]:
    out = []
    for op in p.ops:
        if op.kind == "retire":
            styles = [(op.old_geom, st.retired, True, "retired")]
        elif op.kind == "add":
            styles = [(op.geom, st.added, False, "added")]
        else:
            styles = [(op.old_geom, st.replaced_old, True, "replaced: old"), (op.geom, st.replaced_new, False,
                                                                               "replaced: new")]
        for g, colour, dashed, what in styles:
            out.append(_feature(g, {"patch": p.patch_id, "colour": colour, "dashed": dashed,
                                    "tip": html.escape(f"{p.patch_id}: {what} {op.element_id}")}, cfg))
    return out


# ---------------------------------------------------------------- page


def map_data(store: MapStore, region: str, patches: Sequence[Patch], pictures: Sequence[str],
             cfg: ReviewMapConfig = ReviewMapConfig()) -> dict[str, Any]:
    """Everything the page draws (GeoJSON in region-frame metres), for the patches of one region."""
    st, rc = cfg.review.style, cfg.review
    frames = [patch_frame(p, rc.margin_m) for p in patches]
    base = min(base_version(store, p) for p in patches)
    prior: dict[str, Any] = {}
    obs: dict[str, Any] = {}
    tile_ids: set[int] = set()
    for p, fr in zip(patches, frames):
        prior.update({el.id: el for el in store.elements(region, base, bbox=fr)})
        obs.update({o.obs_id: o for o in frame_observations(store, region, fr, patch_logs(p))})
        tile_ids.update(int(t) for t in tiles.tiles_for_bbox(*fr))
    touched = {op.element_id for p in patches for op in p.ops if op.kind in ("retire", "replace")}
    logs = sorted({o.log_id for o in obs.values()})
    log_colour = {lg: cfg.drive_colours[i % len(cfg.drive_colours)] for i, lg in enumerate(logs)}
    evidence, legend = _choropleth(_tile_errors(store, region, sorted(tile_ids), cfg), cfg)

    def el_feature(el, opacity: float):
        return _feature(el.geom, {"colour": st.class_colours[el.cls], "opacity": opacity,
                                  "tip": html.escape(f"{el.id} ({CLASS_NAMES[el.cls]})")}, cfg)

    patched = [el_feature(el, cfg.context_opacity) for el in prior.values() if el.id not in touched]
    patch_tiles, patch_info = [], []
    for p, pic in zip(patches, pictures):
        patched += _patched_features(p, st, cfg)
        for t in p.tiles:
            b = tiles.tile_bounds(np.array([t], dtype=np.int64))
            patch_tiles.append(_feature(shapely.box(*(float(v[0]) for v in b)), {"patch": p.patch_id}, cfg))
        first = next((g for op in p.ops for g in (op.geom, op.old_geom) if g is not None), None)
        fr = patch_frame(p, rc.margin_m)
        patch_info.append({"id": p.patch_id, "status": p.status, "popup": _popup(p, pic, cfg),
                           "click": None if first is None else _click_point(first),
                           "bounds": [[fr[1], fr[0]], [fr[3], fr[2]]]})
    xs = [f[0] for f in frames] + [f[2] for f in frames]
    ys = [f[1] for f in frames] + [f[3] for f in frames]
    return {
        "region": region, "base_version": base,
        "bounds": [[min(ys), min(xs)], [max(ys), max(xs)]],  # Leaflet [lat, lng] = [y, x]
        "layers": {
            "evidence": _collection(evidence),
            "prior": _collection([el_feature(el, 1.0) for el in prior.values()]),
            "drives": _collection([_feature(o.geom, {"colour": log_colour[o.log_id],
                                                     "tip": html.escape(f"{o.log_id}: {CLASS_NAMES[o.cls]}")}, cfg)
                                   for o in obs.values()]),
            "patched": _collection(patched),
        },
        "patch_tiles": _collection(patch_tiles),
        "patches": patch_info,
        "legend": {"evidence": [[c, round(v, 4)] for c, v in legend],
                   "classes": [[n, c] for n, c in zip(CLASS_NAMES, st.class_colours)],
                   "ops": [["retired", st.retired], ["added", st.added], ["replaced: old", st.replaced_old],
                           ["replaced: new", st.replaced_new]],
                   "drives": [[lg, c] for lg, c in log_colour.items()]},
        "style": {"prior_weight": cfg.prior_weight_px, "op_weight": cfg.op_weight_px,
                  "drive_weight": cfg.drive_weight_px, "drive_opacity": cfg.drive_opacity,
                  "fill_opacity": cfg.crossing_fill_opacity, "choropleth_opacity": cfg.choropleth_opacity,
                  "tile_edge": st.tile_edge, "popup_max": cfg.popup_max_px},
    }


def _script_json(obj: Any) -> str:
    """JSON safe inside <script>: no '<', '>' or '&' (so no '</script>' or '<!--' can end or bend it)."""
    return (json.dumps(obj, separators=(",", ":"), default=str)
            .replace("<", "\\u003c").replace(">", "\\u003e").replace("&", "\\u0026"))


def _page_script() -> str:
    return (resources.files("changedet") / "review_assets" / PAGE_SCRIPT).read_text(encoding="utf-8")


def copy_assets(out_dir: Path) -> Path:
    """Copy the vendored Leaflet into out_dir/leaflet (once per folder); returns that folder."""
    src = resources.files("changedet") / "review_assets"
    dst = out_dir / ASSETS_DIR
    for name in ASSET_FILES:
        target = dst / name
        target.parent.mkdir(parents=True, exist_ok=True)
        with resources.as_file(src / name) as f:
            shutil.copyfile(f, target)
    return dst


def write_review_map(store: MapStore, region: str, patches: Sequence[Patch], out_dir: str | Path,
                     name: str = MAP_NAME, cfg: ReviewMapConfig = ReviewMapConfig()) -> Path:
    """Write the review map of `patches` (all of `region`) to out_dir/name with its Leaflet copy; returns the path.
    The pictures are expected next to it under `picture_name(patch_id)`."""
    if not patches:
        raise ValueError(f"no patches of region {region!r} to put on a review map")
    other = [p.patch_id for p in patches if p.region != region]
    if other:
        raise ValueError(f"patch {other[0]} is not in region {region!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    copy_assets(out)
    data = map_data(store, region, patches, [picture_name(p.patch_id) for p in patches], cfg)
    e = html.escape
    title = f"changedet review map: {region}"
    doc = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{e(title)}</title>\n'
           f'<meta name="viewport" content="width=device-width, initial-scale=1">\n'
           f'<link rel="stylesheet" href="{ASSETS_DIR}/leaflet.css">\n'
           f'<script src="{ASSETS_DIR}/leaflet.js"></script>\n<style>{_CSS}</style>\n</head><body>\n'
           f'<div id="map"></div>\n<script id="review-data" type="application/json">{_script_json(data)}</script>\n'
           f"<script>\n{_page_script()}\n</script>\n</body></html>\n")
    path = out / name
    path.write_text(doc, encoding="utf-8")
    return path


_CSS = """
html, body { margin: 0; padding: 0; height: 100%; font-family: sans-serif; }
#map { position: absolute; top: 0; bottom: 0; left: 0; right: 0; background: #ffffff; }
.map-title, .map-legend { background: rgba(255, 255, 255, 0.92); padding: 4px 8px; border-radius: 4px;
  box-shadow: 0 1px 4px rgba(0, 0, 0, 0.3); font-size: 12px; }
.map-title { font-size: 14px; }
.map-legend i { display: inline-block; width: 14px; height: 10px; margin-right: 4px; vertical-align: middle; }
.patch-popup table { border-collapse: collapse; margin: 4px 0; }
.patch-popup td, .patch-popup th { border: 1px solid #ccc; padding: 2px 5px; font-size: 11px; text-align: left;
  vertical-align: top; }
.patch-popup tr.dropped { color: #888; }
.patch-popup img { border: 1px solid #ccc; }
.status { font-weight: bold; padding: 1px 6px; border-radius: 3px; background: #eee; }
.status-approved, .status-applied { background: #d3f9d8; }
.status-needs_review, .status-candidate, .status-conflict { background: #fff3bf; }
.status-rejected, .status-rolled_back, .status-superseded { background: #ffe3e3; }
"""


def render_review_map(store: MapStore, patches: Sequence[Patch], out_dir: str | Path,
                      cfg: ReviewMapConfig = ReviewMapConfig()) -> list[Path]:
    """One review map per region of `patches` in out_dir (map.html, or map-<region>.html each); returns them."""
    regions = sorted({p.region for p in patches})
    return [write_review_map(store, r, [p for p in patches if p.region == r], out_dir,
                             map_name(r, len(regions) > 1), cfg) for r in regions]


def render_review_and_maps(store: MapStore, region: str | None, patch_ids: Sequence[str] | None,
                           out_dir: str | Path, cfg: ReviewMapConfig = ReviewMapConfig()) -> tuple[Path, list[Path]]:
    """The review pictures and index (`changedet.patches.review.render_review`, which links the maps) and the review
    map(s) beside them; returns (index, maps). Unknown ids / no patches: error, nothing written."""
    patches = select_patches(store, region, patch_ids)
    regions = sorted({p.region for p in patches})
    links = [(map_name(r, len(regions) > 1), f"review map of region {r} (layers, click a patch)") for r in regions]
    index = render_review(store, region, [p.patch_id for p in patches], out_dir, cfg.review, links)
    return index, render_review_map(store, patches, out_dir, cfg)


__all__ = ["LAYERS", "MAP_NAME", "ReviewMapConfig", "copy_assets", "map_data", "map_name", "render_review_and_maps", "render_review_map",
           "write_review_map"]
