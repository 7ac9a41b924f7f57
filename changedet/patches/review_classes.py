"""The review pictures' "what is there" panels: the tile store's class layer (migration 011) on the cell grid.

`class_raster(store, region, frame, patch)` reads, per 0.5 m cell of the frame, how many traversals with class
probabilities observed it and their mean P(divider), P(ped_crossing), P(boundary) (the kept evidence where the
patch's apply reset the tiles, `changedet.patches.kept_evidence.class_cells`); `class_picture` turns them into an
RGB picture: each cell in the colour of its strongest class (the review's class colours, blended from white by
that class's mean probability), white where no class reaches `ClassPanelConfig.present_prob` (background, as the
view cell_classes says), grey where no such traversal saw it. `draw_class_panels` draws that picture and the
number of traversals pooled per cell, the two panels beside the PACE heat map in `changedet.patches.review`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import to_rgb  # noqa: E402
from matplotlib.patches import Patch as LegendPatch  # noqa: E402

from changedet.patches import kept_evidence  # noqa: E402
from changedet.patches.model import Patch  # noqa: E402
from mapstore import tiles  # noqa: E402
from mapstore.elements import CLASS_NAMES  # noqa: E402
from mapstore.store import MapStore  # noqa: E402
from models.bev import NUM_CLASSES  # noqa: E402

Frame = tuple[float, float, float, float]  # xmin, ymin, xmax, ymax (region metres)
Extent = tuple[float, float, float, float]  # xmin, xmax, ymin, ymax on cell edges, for imshow(origin="lower")


@dataclass(frozen=True)
class ClassPanelConfig:
    present_prob: float = 0.25  # a class is there when its mean probability reaches this: a 0.3 m line crossing a
    #                             0.5 m cell covers ~0.6 of its samples, a corner ~0.25 (EvidenceConfig.occupied_min_mass;
    #                             the view cell_classes uses the same)
    background: str = "#ffffff"  # observed, and no class is there
    count_cmap: str = "Blues"  # traversals pooled per cell: few = pale, many = dark blue
    count_vmin: float = 1.0  # the colour bar of the counts starts at one traversal


def frame_grid(frame: Frame) -> tuple[int, int, tuple[int, int], Extent]:
    """The 0.5 m cells covering `frame`: the global cell (gx0, gy0) of grid[0, 0], the grid's (H, W) (row 0 = lowest
    y) and its extent on cell edges."""
    xmin, ymin, xmax, ymax = frame
    gx0, gy0 = math.floor(xmin / tiles.CELL_SIZE), math.floor(ymin / tiles.CELL_SIZE)
    gx1, gy1 = math.ceil(xmax / tiles.CELL_SIZE), math.ceil(ymax / tiles.CELL_SIZE)
    extent = (gx0 * tiles.CELL_SIZE, gx1 * tiles.CELL_SIZE, gy0 * tiles.CELL_SIZE, gy1 * tiles.CELL_SIZE)
    return gx0, gy0, (gy1 - gy0, gx1 - gx0), extent


def grid_index(tile_id: np.ndarray, cell: np.ndarray, gx0: int, gy0: int, shape: tuple[int, int]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows (R,) of cells (tile_id, cell) -> their (iy, ix) in a frame_grid and a (R,) bool mask of those inside."""
    x, y = tiles.cell_center(tile_id.astype(np.int64), cell.astype(np.int64))  # (R,), (R,)
    ix = np.floor(x / tiles.CELL_SIZE).astype(np.int64) - gx0
    iy = np.floor(y / tiles.CELL_SIZE).astype(np.int64) - gy0
    ok = (ix >= 0) & (ix < shape[1]) & (iy >= 0) & (iy < shape[0])
    return iy, ix, ok


def class_raster(store: MapStore, region: str, frame: Frame, patch: Patch | None = None
                 ) -> tuple[np.ndarray, np.ndarray, Extent]:
    """The class layer on the frame's cells: probs (3, H, W) float64 mean P(divider, ped_crossing, boundary), NaN
    where no traversal with class probabilities observed the cell; counts (H, W) int64 of those traversals (0 there);
    the extent (xmin, xmax, ymin, ymax)."""
    gx0, gy0, shape, extent = frame_grid(frame)
    probs = np.full((NUM_CLASSES, *shape), np.nan)  # (3, H, W)
    counts = np.zeros(shape, np.int64)  # (H, W)
    tids = [int(t) for t in tiles.tiles_for_bbox(*frame)]
    rows = kept_evidence.class_cells(store, region, patch, tids)
    if not rows:
        return probs, counts, extent
    arr = np.array(rows, dtype=np.float64)  # (R, 6): tile_id, cell, class_traversals, three means
    iy, ix, ok = grid_index(np.array([r[0] for r in rows], np.int64), arr[:, 1], gx0, gy0, shape)
    counts[iy[ok], ix[ok]] = arr[ok, 2].astype(np.int64)
    probs[:, iy[ok], ix[ok]] = arr[ok, 3:].T
    return probs, counts, extent


def classify(probs: np.ndarray, cfg: ClassPanelConfig = ClassPanelConfig()) -> tuple[np.ndarray, np.ndarray]:
    """probs (3, H, W) (NaN = unobserved) -> the class per cell (H, W) int8: 0..2 the strongest class where its mean
    probability reaches `present_prob` (ties to the first, MapTR order, as the view cell_classes), -1 background,
    -2 unobserved; and that strongest probability (H, W) float64 (0 where unobserved)."""
    seen = np.isfinite(probs).all(axis=0)  # (H, W)
    p = np.where(seen[None], probs, 0.0)
    best = p.argmax(axis=0)  # (H, W)
    p_max = np.take_along_axis(p, best[None], axis=0)[0]  # (H, W)
    present = seen & (p_max >= cfg.present_prob)
    return np.where(present, best, np.where(seen, -1, -2)).astype(np.int8), p_max


def class_picture(probs: np.ndarray, colours: tuple[str, ...], unobserved: str,
                  cfg: ClassPanelConfig = ClassPanelConfig()) -> np.ndarray:
    """probs (3, H, W) (NaN = unobserved) -> RGB (H, W, 3) float in [0, 1]: the drawn class's colour (`classify`)
    blended from the background by its mean probability, the background colour, or `unobserved`."""
    drawn, p_max = classify(probs, cfg)
    present = drawn >= 0
    palette = np.array([to_rgb(c) for c in colours[:NUM_CLASSES]])  # (3, 3)
    bg = np.array(to_rgb(cfg.background))
    rgb = np.empty((*drawn.shape, 3))
    rgb[:] = to_rgb(unobserved)
    rgb[drawn == -1] = bg
    a = p_max[present][:, None]  # (P, 1)
    rgb[present] = (1.0 - a) * bg + a * palette[drawn[present]]
    return rgb


def draw_class_panels(fig, ax_classes, ax_counts, probs: np.ndarray, counts: np.ndarray, extent: Extent,
                      colours: tuple[str, ...], unobserved: str, cfg: ClassPanelConfig = ClassPanelConfig()) -> None:
    """Draw the "what is there" picture on ax_classes (with a class legend) and the traversals pooled per cell on
    ax_counts (with a colour bar); the axes' frames, titles and tiles are the caller's."""
    rgb = class_picture(probs, colours, unobserved, cfg)
    ax_classes.imshow(rgb, origin="lower", extent=extent, interpolation="nearest", zorder=0)
    ax_classes.set_facecolor(unobserved)
    handles = [LegendPatch(color=c, label=n) for n, c in zip(CLASS_NAMES, colours)]
    handles += [LegendPatch(facecolor=cfg.background, edgecolor="#999999", label="background"),
                LegendPatch(color=unobserved, label="unobserved")]
    ax_classes.legend(handles=handles, loc="upper left", fontsize=7, framealpha=0.85)
    cmap = plt.get_cmap(cfg.count_cmap).with_extremes(bad=unobserved)
    shown = np.ma.masked_where(counts <= 0, counts.astype(np.float64))
    vmax = max(cfg.count_vmin + 1.0, float(counts.max()))
    im = ax_counts.imshow(shown, origin="lower", extent=extent, cmap=cmap, vmin=cfg.count_vmin, vmax=vmax,
                          interpolation="nearest", zorder=0)
    ax_counts.set_facecolor(unobserved)
    fig.colorbar(im, ax=ax_counts, shrink=0.8, label="traversals with class probabilities")


def class_summary(probs: np.ndarray, cfg: ClassPanelConfig = ClassPanelConfig()) -> dict[str, int]:
    """Observed cells of probs (3, H, W) per drawn class name, and 'background' (`classify`)."""
    drawn, _ = classify(probs, cfg)
    out = {n: int((drawn == k).sum()) for k, n in enumerate(CLASS_NAMES)}
    out["background"] = int((drawn == -1).sum())
    return out


__all__ = ["ClassPanelConfig", "class_picture", "class_raster", "class_summary", "classify", "draw_class_panels",
           "frame_grid", "grid_index"]
