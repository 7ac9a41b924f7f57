"""Review pictures of map patches: one PNG per patch and an HTML index that links them.

A map engineer decides on a patch by looking at six panels drawn on ONE common frame (the
patch's tiles plus a margin, region-frame metres, north up, with a scale bar), in two rows
(1 2 3 above, 4 5 6 below):

  1. the prior: live elements at the patch's base version, coloured by class;
  2. the erroneous evidence: per 0.5 m cell, sum_err / traversals of `cell_evidence` (the mean
     P(erroneous) a traversal gave the cell), on the cell grid with a colour bar; cells no
     traversal observed are grey;
  4. the drives: every observation of the patch's logs (`observations`) faint, and the fusion of
     those inside the patch's tiles (`changedet.patches.fuse`, the step `changedet.patches.build` ran) bold;
  3. what is there: the tile store's class layer (migration 011, view cell_classes), each observed cell
     in the colour of its strongest class by its mean probability over the traversals, white where no
     class is there, grey where no traversal with class probabilities saw it
     (`changedet.patches.review_classes`);
  5. the patched map: the prior with the patch's operations applied - retired elements red
     dashed, added ones green, replaced ones old (orange dashed) -> new (blue);
  6. how many traversals the class layer pooled per cell (few = pale, many = dark).

`render_review(store, region, patch_ids, out_dir)` writes `<patch_id>.png` per patch and
`index.html` (id, status, operations, support, confidence and vetting reasons of each patch, all
text escaped with `html.escape`; a small script records on <body> how many pictures loaded, which
the headless-browser test reads). Matplotlib with the Agg backend: no display needed. The store is
only read, so a read-only store works.
"""

from __future__ import annotations

import html
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any
from urllib.parse import quote

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import shapely  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Rectangle  # noqa: E402
from mpl_toolkits.axes_grid1.anchored_artists import AnchoredSizeBar  # noqa: E402
from shapely.geometry import LineString, Polygon  # noqa: E402
from shapely.geometry.base import BaseGeometry  # noqa: E402

from changedet.patches import kept_evidence  # noqa: E402
from changedet.patches.fuse import FuseConfig, ObservedVector, clip_to_area, fuse  # noqa: E402
from changedet.patches.lifecycle import list_patches, load_patch  # noqa: E402
from changedet.patches.model import Patch  # noqa: E402
from changedet.patches.review_classes import (  # noqa: E402
    ClassPanelConfig,
    class_raster,
    draw_class_panels,
    frame_grid,
    grid_index,
)
from mapstore import tiles  # noqa: E402
from mapstore.elements import CLASS_NAMES  # noqa: E402
from mapstore.store import MapStore  # noqa: E402

INDEX_NAME = "index.html"


class ReviewError(ValueError):
    """Nothing to review (no patches, or a patch of another region)."""


@dataclass(frozen=True)
class ReviewStyle:
    class_colours: tuple[str, str, str] = ("#d08c00", "#2b6cb0", "#222222")  # divider, ped_crossing, boundary
    #                                      (the same as changedet.synth.pictures)
    retired: str = "#e53e3e"  # red dashed
    added: str = "#2f9e44"  # green
    replaced_old: str = "#dd6b20"  # orange dashed
    replaced_new: str = "#1c7ed6"  # blue
    tile_edge: str = "#888888"  # the patch's tiles, dotted
    unobserved: str = "#c8c8c8"  # heat-map cells no traversal saw (grey, outside the colour map)
    heat_cmap: str = "YlOrRd"  # observed and fine = pale yellow, erroneous = dark red
    heat_overlay: str = "#1f3b57"  # the prior drawn thinly over the heat map


@dataclass(frozen=True)
class ReviewConfig:
    margin_m: float = 10.0  # context around the patch's tiles: two lane widths
    panel_inches: float = 4.6  # width of one panel; six panels 2 x 3 at dpi 100: ~1500 px wide
    max_panel_aspect: float = 2.0  # an elongated tile group is drawn at most twice as tall as wide
    dpi: int = 100
    prior_lw: float = 1.3
    obs_lw: float = 0.8
    obs_alpha: float = 0.3  # many traversals overlap: faint lines add up where they agree
    fused_lw: float = 2.6
    op_lw: float = 2.4
    context_alpha: float = 0.45  # untouched prior in the patched-map panel
    crossing_fill_alpha: float = 0.12
    heat_vmax: float = 1.0  # sum_err / traversals is a mean probability (changedet.evidence.traversal): in [0, 1]
    scale_bar_share: float = 0.25  # the scale bar is the largest 1-2-5 length below this share of the width
    thumb_px: int = 520  # width of the picture in the HTML index (the link opens the full size)
    fuse: FuseConfig = field(default_factory=FuseConfig)  # = changedet.patches.build.PatchConfig().fuse
    classes: ClassPanelConfig = field(default_factory=ClassPanelConfig)  # the "what is there" panels
    style: ReviewStyle = field(default_factory=ReviewStyle)


# ---------------------------------------------------------------- selecting patches


def select_patches(store: MapStore, region: str | None, patch_ids: Sequence[str] | None) -> list[Patch]:
    """The patches to review: the given ids (all must exist; PatchError names a missing one) or every patch
    of `region` (None: all regions). Raises ReviewError when there is nothing to review."""
    if patch_ids:
        ps = [load_patch(store, pid) for pid in patch_ids]
        if region is not None:
            other = [p.patch_id for p in ps if p.region != region]
            if other:
                raise ReviewError(f"patch {other[0]} is not in region {region!r} (store {store.path})")
        return ps
    if region is not None:
        store.get_region(region)
    ps = list_patches(store, region)
    if not ps:
        where = f"region {region!r} of " if region is not None else ""
        raise ReviewError(f"no patches in {where}store {store.path} (build them with the nightly flow)")
    return ps


# ---------------------------------------------------------------- store reads


def base_version(store: MapStore, patch: Patch) -> int:
    """The version the patch was built against (provenance), else the one before it was applied, else current."""
    if patch.base_version is not None:
        return patch.base_version
    if patch.applied_version is not None:
        return patch.applied_version - 1
    return store.current_version(patch.region)


def patch_frame(patch: Patch, margin_m: float) -> tuple[float, float, float, float]:
    """(xmin, ymin, xmax, ymax) of the picture: the patch's tiles (else its ops' geometry) plus a margin."""
    if patch.tiles:
        b = np.stack(tiles.tile_bounds(np.asarray(patch.tiles, dtype=np.int64)), axis=1)  # (T, 4)
        box = (b[:, 0].min(), b[:, 1].min(), b[:, 2].max(), b[:, 3].max())
    else:
        geoms = [g for op in patch.ops for g in (op.geom, op.old_geom) if g is not None]
        if not geoms:
            raise ReviewError(f"patch {patch.patch_id} has neither tiles nor geometry to draw")
        box = shapely.union_all(geoms).bounds
    return (float(box[0] - margin_m), float(box[1] - margin_m), float(box[2] + margin_m), float(box[3] + margin_m))


def error_raster(store: MapStore, region: str, frame: tuple[float, float, float, float], patch: Patch | None = None
                 ) -> tuple[np.ndarray, tuple[float, float, float, float]]:
    """Mean erroneous probability per traversal of every 0.5 m cell in the frame (with `patch`: where its apply
    reset the evidence, the evidence it kept, changedet.patches.kept_evidence).

    Returns (H, W) float64 with NaN for unobserved cells (row 0 = lowest y), and its extent
    (xmin, xmax, ymin, ymax) on cell edges, for imshow(origin='lower')."""
    gx0, gy0, shape, extent = frame_grid(frame)
    grid = np.full(shape, np.nan)  # (H, W)
    tids = [int(t) for t in tiles.tiles_for_bbox(*frame)]
    marks = ", ".join("?" * len(tids))
    rows = kept_evidence.error_cells(store, patch, tids) if patch is not None else store.con.execute(
        f"SELECT tile_id, cell, sum_err / traversals FROM cell_evidence WHERE region = ? AND traversals > 0 "
        f"AND tile_id IN ({marks})", [region, *tids]).fetchall()
    if not rows:
        return grid, extent
    arr = np.array(rows, dtype=np.float64)  # (R, 3)
    iy, ix, ok = grid_index(np.array([r[0] for r in rows], np.int64), arr[:, 1], gx0, gy0, shape)
    grid[iy[ok], ix[ok]] = arr[ok, 2]
    return grid, extent


def patch_logs(patch: Patch) -> list[str] | None:
    """Drive logs the patch was built from (provenance), None when it does not say."""
    logs = patch.provenance.get("observation_logs") or patch.provenance.get("logs")
    return None if not logs else [str(lg) for lg in logs]


def frame_observations(store: MapStore, region: str, frame: tuple[float, float, float, float],
                       logs: list[str] | None, patch: Patch | None = None) -> list[ObservedVector]:
    """Observations whose bbox overlaps the frame, of the given logs (None: all), sorted by id (with `patch`: where
    its apply reset the evidence, the observations it kept)."""
    xmin, ymin, xmax, ymax = frame
    sql = ("SELECT obs_id, log_id, cls, wkb, score FROM observations WHERE region = ? AND xmax >= ? AND xmin <= ? "
           "AND ymax >= ? AND ymin <= ?")
    params: list[Any] = [region, xmin, xmax, ymin, ymax]
    if logs is not None:
        sql += f" AND log_id IN ({', '.join('?' * len(logs))})"
        params += logs
    rows = store.con.execute(sql + " ORDER BY obs_id", params).fetchall() if patch is None else [
        r for r in kept_evidence.observations(store, patch, frame) if logs is None or r[1] in logs]
    return [ObservedVector(r[0], r[1], int(r[2]), shapely.from_wkb(r[3]), 1.0 if r[4] is None else float(r[4]))
            for r in rows]


def tiles_area(patch: Patch) -> BaseGeometry | None:
    if not patch.tiles:
        return None
    b = np.stack(tiles.tile_bounds(np.asarray(patch.tiles, dtype=np.int64)), axis=1)  # (T, 4)
    return shapely.union_all(shapely.box(b[:, 0], b[:, 1], b[:, 2], b[:, 3]))


# ---------------------------------------------------------------- drawing


def _draw(ax, geom: BaseGeometry | None, colour: str, lw: float, alpha: float = 1.0, ls: str = "-",
          fill_alpha: float = 0.0, zorder: float = 2.0) -> None:
    """Lines as polylines, polygons as their outline (optionally filled)."""
    if geom is None or geom.is_empty:
        return
    for part in shapely.get_parts(geom):
        if isinstance(part, Polygon):
            xy = np.asarray(part.exterior.coords)[:, :2]  # (P, 2)
            if fill_alpha > 0:
                ax.fill(xy[:, 0], xy[:, 1], color=colour, alpha=fill_alpha, lw=0, zorder=zorder - 0.1)
        elif isinstance(part, LineString):
            xy = np.asarray(part.coords)[:, :2]  # (P, 2)
        else:  # points or nested collections: nothing to draw for a map element
            continue
        ax.plot(xy[:, 0], xy[:, 1], color=colour, lw=lw, alpha=alpha, ls=ls, zorder=zorder,
                solid_capstyle="round")


def _nice_length(width_m: float, share: float) -> float:
    """Largest 1 / 2 / 5 x 10^k metres not above share x width."""
    target = max(width_m * share, 1e-3)
    k = math.floor(math.log10(target))
    for m in (5, 2, 1):
        if m * 10**k <= target:
            return float(m * 10**k)
    return float(10**k)


def _setup(ax, frame, patch: Patch, title: str, cfg: ReviewConfig) -> None:
    xmin, ymin, xmax, ymax = frame
    ax.set_xlim(xmin, xmax)
    ax.set_ylim(ymin, ymax)
    ax.set_aspect("equal")
    ax.set_title(title, fontsize=10)
    ax.tick_params(labelsize=7)
    for t in patch.tiles:
        x0, y0, x1, y1 = (float(v[0]) for v in tiles.tile_bounds(np.array([t], dtype=np.int64)))
        ax.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec=cfg.style.tile_edge, lw=0.8, ls=":",
                               zorder=1))
    length = _nice_length(xmax - xmin, cfg.scale_bar_share)
    ax.add_artist(AnchoredSizeBar(ax.transData, length, f"{length:g} m", "lower right", pad=0.4, borderpad=0.4,
                                  sep=3, size_vertical=(ymax - ymin) / 150, frameon=True,
                                  fontproperties={"size": 8}))


def _class_legend(ax, cfg: ReviewConfig, extra: Sequence[tuple[str, dict]] = ()) -> None:
    handles = [Line2D([], [], color=c, lw=2, label=n) for n, c in zip(CLASS_NAMES, cfg.style.class_colours)]
    handles += [Line2D([], [], label=label, **style) for label, style in extra]
    ax.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.85)


def _mpl_text(s: str) -> str:
    """Plain text for matplotlib (a '$' would start mathtext)."""
    return str(s).replace("$", r"\$")


def render_patch(store: MapStore, patch: Patch, path: Path, cfg: ReviewConfig = ReviewConfig()) -> Path:
    """Draw the six-panel picture of one patch to `path` (PNG); returns `path`."""
    st = cfg.style
    frame = patch_frame(patch, cfg.margin_m)
    base = base_version(store, patch)
    prior = store.elements(patch.region, base, bbox=frame)
    heat, extent = error_raster(store, patch.region, frame, patch)
    classes, class_counts, class_extent = class_raster(store, patch.region, frame, patch)
    obs = frame_observations(store, patch.region, frame, patch_logs(patch), patch)
    area = tiles_area(patch)
    fused = fuse(clip_to_area(obs, area, cfg.fuse), cfg.fuse) if area is not None else []

    w = frame[2] - frame[0]
    h = frame[3] - frame[1]
    aspect = min(max(h / w, 1.0 / cfg.max_panel_aspect), cfg.max_panel_aspect)
    fig, axes = plt.subplots(2, 3, figsize=(3 * cfg.panel_inches + 1.2, 2 * cfg.panel_inches * aspect + 1.0),
                             dpi=cfg.dpi, sharex=True, sharey=True, constrained_layout=True)
    ax_prior, ax_heat, ax_what, ax_drives, ax_patched, ax_pooled = axes.ravel()  # the module docstring's 1..6
    colour = st.class_colours

    # 1. prior
    _setup(ax_prior, frame, patch, f"prior (version {base}): {len(prior)} elements", cfg)
    for el in prior:
        _draw(ax_prior, el.geom, colour[el.cls], cfg.prior_lw, fill_alpha=cfg.crossing_fill_alpha)
    _class_legend(ax_prior, cfg)

    # 2. erroneous evidence
    seen = int(np.isfinite(heat).sum())
    _setup(ax_heat, frame, patch, f"erroneous evidence: {seen} cells observed", cfg)
    cmap = plt.get_cmap(st.heat_cmap).with_extremes(bad=st.unobserved)
    im = ax_heat.imshow(np.ma.masked_invalid(heat), origin="lower", extent=extent, cmap=cmap, vmin=0.0,
                        vmax=cfg.heat_vmax, interpolation="nearest", zorder=0)
    ax_heat.set_facecolor(st.unobserved)
    fig.colorbar(im, ax=ax_heat, shrink=0.8, label="sum_err / traversals")
    for el in prior:
        _draw(ax_heat, el.geom, st.heat_overlay, 0.6, alpha=0.6, zorder=1.5)

    # 3. what is there, and 6. the traversals it pooled per cell
    observed = int((class_counts > 0).sum())
    _setup(ax_what, frame, patch, f"what is there: {observed} cells observed", cfg)
    _setup(ax_pooled, frame, patch, f"what is there: up to {int(class_counts.max())} traversals a cell", cfg)
    draw_class_panels(fig, ax_what, ax_pooled, classes, class_counts, class_extent, colour, st.unobserved, cfg.classes)
    for el in prior:
        _draw(ax_what, el.geom, st.heat_overlay, 0.6, alpha=0.6, zorder=1.5)

    # 4. drives: observations faint, fused bold
    logs = sorted({o.log_id for o in obs})
    _setup(ax_drives, frame, patch, f"drives: {len(logs)} logs, {len(obs)} observations, {len(fused)} fused", cfg)
    for o in obs:
        _draw(ax_drives, o.geom, colour[o.cls], cfg.obs_lw, alpha=cfg.obs_alpha)
    for f in fused:
        _draw(ax_drives, f.geom, colour[f.cls], cfg.fused_lw, zorder=3)
    _class_legend(ax_drives, cfg, [("observation", {"color": "#555555", "lw": cfg.obs_lw, "alpha": cfg.obs_alpha}),
                                   ("fused", {"color": "#555555", "lw": cfg.fused_lw})])

    # 5. patched map
    touched = {op.element_id for op in patch.ops if op.kind in ("retire", "replace")}
    counts = patch.op_counts()
    _setup(ax_patched, frame, patch, "patched: " + ", ".join(f"{n} {k}" for k, n in counts.items()), cfg)
    for el in prior:
        if el.id not in touched:
            _draw(ax_patched, el.geom, colour[el.cls], cfg.prior_lw, alpha=cfg.context_alpha,
                  fill_alpha=cfg.crossing_fill_alpha)
    for op in patch.ops:
        if op.kind == "retire":
            _draw(ax_patched, op.old_geom, st.retired, cfg.op_lw, ls="--", zorder=3)
        elif op.kind == "add":
            _draw(ax_patched, op.geom, st.added, cfg.op_lw, zorder=4)
        else:
            _draw(ax_patched, op.old_geom, st.replaced_old, cfg.op_lw * 0.7, ls="--", zorder=3)
            _draw(ax_patched, op.geom, st.replaced_new, cfg.op_lw, zorder=4)
    ax_patched.legend(handles=[Line2D([], [], color=st.retired, lw=2, ls="--", label="retired"),
                               Line2D([], [], color=st.added, lw=2, label="added"),
                               Line2D([], [], color=st.replaced_old, lw=2, ls="--", label="replaced: old"),
                               Line2D([], [], color=st.replaced_new, lw=2, label="replaced: new"),
                               Line2D([], [], color="#999999", lw=2, alpha=cfg.context_alpha, label="unchanged")],
                      loc="upper left", fontsize=7, framealpha=0.85)
    for ax in (ax_drives, ax_patched, ax_pooled):
        ax.set_xlabel("x (m, region frame)", fontsize=8)
    for ax in (ax_prior, ax_drives):
        ax.set_ylabel("y (m, region frame)", fontsize=8)

    support = patch.provenance.get("support")
    fig.suptitle(_mpl_text(f"patch {patch.patch_id} ({patch.region}): {patch.status}, confidence "
                           f"{patch.confidence:.2f}, support {support}, {len(patch.tiles)} tile(s)"), fontsize=11)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    plt.close(fig)
    return path


# ---------------------------------------------------------------- HTML index


def picture_name(patch_id: str) -> str:
    """File name of a patch's picture (characters outside [A-Za-z0-9_.-] become '_')."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", patch_id) + ".png"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3g}"
    if isinstance(v, (list, tuple)):
        return f"{len(v)} item(s)"
    if isinstance(v, dict):
        return json.dumps(v, sort_keys=True, default=str)[:80]
    return str(v)


def _op_rows(ops: Sequence[dict[str, Any]], dropped: bool) -> str:
    e = html.escape
    out = []
    for d in ops:
        ev = d.get("evidence") or {}
        facts = "; ".join(f"{k} {_fmt(v)}" for k, v in ev.items() if k != "logs")
        if ev.get("logs"):
            facts += f"; logs {len(ev['logs'])}"
        note = ""
        if dropped:
            note = " <em>(dropped: " + e("; ".join(str(r) for r in d.get("reasons") or [])) + ")</em>"
        kind = str(d.get("op", "?"))
        out.append(f'<tr class="op op-{e(kind)}{" dropped" if dropped else ""}"><td>{e(kind)}{note}</td>'
                   f"<td><code>{e(str(d.get('element_id', '')))}</code></td><td>{e(str(d.get('class', '')))}</td>"
                   f"<td>{e(facts)}</td></tr>")
    return "\n".join(out)


_SCRIPT = """<script>
// Records on <body> how many pictures loaded (naturalWidth > 0): read by the headless-browser test.
window.addEventListener("load", function () {
  var imgs = Array.prototype.slice.call(document.images);
  var ok = imgs.filter(function (i) { return i.complete && i.naturalWidth > 0; }).length;
  document.body.setAttribute("data-images-total", String(imgs.length));
  document.body.setAttribute("data-images-loaded", String(ok));
  document.title = document.title + " (" + ok + "/" + imgs.length + " pictures)";
});
</script>"""

_CSS = """<style>
body { font-family: sans-serif; margin: 1.5em; color: #222; }
table { border-collapse: collapse; margin: 0.5em 0; }
td, th { border: 1px solid #ccc; padding: 3px 8px; font-size: 0.9em; text-align: left; vertical-align: top; }
.status { font-weight: bold; padding: 1px 6px; border-radius: 3px; background: #eee; }
.status-approved, .status-applied { background: #d3f9d8; }
.status-needs_review, .status-candidate, .status-conflict { background: #fff3bf; }
.status-rejected, .status-rolled_back, .status-superseded { background: #ffe3e3; }
tr.dropped { color: #888; }
section { border-top: 2px solid #ddd; margin-top: 1.5em; padding-top: 0.5em; }
img { max-width: 100%; border: 1px solid #ccc; }
</style>"""


def _patch_section(p: Patch, picture: str, cfg: ReviewConfig) -> str:
    e = html.escape
    prov = p.provenance
    facts = [("region", p.region), ("status", p.status), ("confidence", f"{p.confidence:.3f}"),
             ("support (logs)", prov.get("support")), ("logs", len(prov.get("logs") or [])),
             ("tiles", ", ".join(str(t) for t in p.tiles)), ("base version", p.base_version),
             ("applied version", p.applied_version), ("created", p.created_at)]
    dl = "".join(f"<tr><th>{e(k)}</th><td>{e(str(v))}</td></tr>" for k, v in facts)
    ops = _op_rows([op.to_json() for op in p.ops], dropped=False)
    dropped = _op_rows(prov.get("dropped_ops") or [], dropped=True)
    reasons = "".join(f"<li>{e(str(r))}</li>" for r in p.reasons) or "<li><em>not vetted yet</em></li>"
    href = e(quote(picture))
    anchor = e(p.patch_id)
    return (f'<section id="{anchor}"><h2>patch <code>{e(p.patch_id)}</code> '
            f'<span class="status status-{e(p.status)}">{e(p.status)}</span></h2>\n'
            f"<table>{dl}</table>\n<h3>operations</h3>\n"
            f"<table><tr><th>op</th><th>element</th><th>class</th><th>evidence</th></tr>\n{ops}\n{dropped}</table>\n"
            f"<h3>vetting reasons</h3><ul>{reasons}</ul>\n"
            f'<a href="{href}"><img src="{href}" width="{cfg.thumb_px}" '
            f'alt="{e("review picture of patch " + p.patch_id)}"></a></section>')


def write_index(patches: Sequence[Patch], pictures: Sequence[str], out_dir: Path, title: str,
                cfg: ReviewConfig = ReviewConfig(), links: Sequence[tuple[str, str]] = ()) -> Path:
    """Write `out_dir/index.html` linking the pictures (same order as `patches`) and the pages in `links`
    ((file name, text): the review maps, changedet.patches.review_map); returns its path."""
    e = html.escape
    more = "".join(f'<p class="links"><a href="{e(quote(href))}">{e(text)}</a></p>\n' for href, text in links)
    rows = []
    for p in patches:
        c = p.op_counts()
        rows.append(f'<tr><td><a href="#{e(p.patch_id)}"><code>{e(p.patch_id)}</code></a></td><td>{e(p.region)}</td>'
                    f'<td><span class="status status-{e(p.status)}">{e(p.status)}</span></td>'
                    f"<td>{p.confidence:.3f}</td><td>{e(str(p.provenance.get('support')))}</td>"
                    f"<td>{c['add']}</td><td>{c['retire']}</td><td>{c['replace']}</td><td>{len(p.tiles)}</td></tr>")
    sections = "\n".join(_patch_section(p, pic, cfg) for p, pic in zip(patches, pictures))
    made = datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC")
    doc = (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{e(title)}</title>\n{_CSS}\n'
           f"</head><body>\n<h1>{e(title)}</h1>\n{more}<p>{len(patches)} patch(es), made {e(made)}. Each picture: "
           "prior | erroneous evidence (sum_err / traversals per 0.5 m cell, grey = unobserved) | what is there "
           "(each cell in its strongest class's colour, white = background) above, drives "
           "(observations faint, fused bold) | patched map (retired red dashed, added green, replaced "
           "orange dashed &rarr; blue) | traversals pooled per cell below.</p>\n<table><tr><th>patch</th><th>region</th><th>status</th><th>confidence</th>"
           "<th>support</th><th>add</th><th>retire</th><th>replace</th><th>tiles</th></tr>\n"
           + "\n".join(rows) + f"\n</table>\n{sections}\n{_SCRIPT}\n</body></html>\n")
    path = out_dir / INDEX_NAME
    path.write_text(doc, encoding="utf-8")
    return path


def render_review(store: MapStore, region: str | None, patch_ids: Sequence[str] | None, out_dir: str | Path,
                  cfg: ReviewConfig = ReviewConfig(), links: Sequence[tuple[str, str]] = ()) -> Path:
    """One picture per patch (the given ids, else every patch of `region`, else of the store) and the HTML
    index, in `out_dir` (created); returns the index path. Unknown ids / no patches: error, nothing written."""
    patches = select_patches(store, region, patch_ids)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    pictures = []
    for p in patches:
        name = picture_name(p.patch_id)
        render_patch(store, p, out / name, cfg)
        pictures.append(name)
    title = f"changedet review: {region}" if region is not None else "changedet review"
    return write_index(patches, pictures, out, title, cfg, links)
