"""The BEV grid of the ego frame and rasterisation of ego-frame polylines onto it.

Ego frame: x forward, y left, metres. Perception range x in [-30, 30], y in [-15, 15].
Grid: 200 rows x 100 columns at 0.3 m; row 0 is the front (x = +30), column 0 is the
left (y = +15), so a picture looks like the road from above with the car driving up
(DESIGN.md, "Conventions"). Cell (r, c) has its centre at
  x = X_MAX - (r + 0.5) * RES,   y = Y_MAX - (c + 0.5) * RES.

Rasterising uses OpenCV ``polylines``/``fillPoly`` with ``shift`` for sub-pixel accuracy;
OpenCV treats integer coordinates as pixel centres, hence the -0.5 below.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

NUM_CLASSES = 3  # divider, ped_crossing, boundary (MapTR order)
NUM_POINTS = 20  # points per vector fed to the network


@dataclass(frozen=True)
class BEVGrid:
    x_max: float = 30.0  # metres ahead covered (seeds: 60 m x 30 m range)
    y_max: float = 15.0  # metres to each side
    res: float = 0.3  # metres per cell
    shift_bits: int = 4  # OpenCV sub-pixel bits: 1/16 pixel = 1.9 cm

    @property
    def rows(self) -> int:  # along x
        return int(round(2 * self.x_max / self.res))

    @property
    def cols(self) -> int:  # along y
        return int(round(2 * self.y_max / self.res))

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    def ego_to_pixel(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) ego x, y in metres -> (..., 2) continuous (col, row), pixel centre at integer + 0.5."""
        xy = np.asarray(xy, dtype=np.float64)
        col = (self.y_max - xy[..., 1]) / self.res
        row = (self.x_max - xy[..., 0]) / self.res
        return np.stack([col, row], axis=-1)

    def pixel_to_ego(self, colrow: np.ndarray) -> np.ndarray:
        """(..., 2) continuous (col, row) -> (..., 2) ego x, y in metres (inverse of ego_to_pixel)."""
        colrow = np.asarray(colrow, dtype=np.float64)
        x = self.x_max - colrow[..., 1] * self.res
        y = self.y_max - colrow[..., 0] * self.res
        return np.stack([x, y], axis=-1)

    def cell_centres(self) -> np.ndarray:
        """(H, W, 2) ego x, y of every cell centre."""
        r, c = np.meshgrid(np.arange(self.rows) + 0.5, np.arange(self.cols) + 0.5, indexing="ij")
        return self.pixel_to_ego(np.stack([c, r], axis=-1))

    def normalize(self, xy: np.ndarray) -> np.ndarray:
        """(..., 2) ego metres -> (..., 2) in [0, 1]: (x + x_max) / 2x_max, (y + y_max) / 2y_max."""
        xy = np.asarray(xy, dtype=np.float64)
        return np.stack([(xy[..., 0] + self.x_max) / (2 * self.x_max), (xy[..., 1] + self.y_max) / (2 * self.y_max)], -1)

    def denormalize(self, uv: np.ndarray) -> np.ndarray:
        uv = np.asarray(uv, dtype=np.float64)
        return np.stack([uv[..., 0] * 2 * self.x_max - self.x_max, uv[..., 1] * 2 * self.y_max - self.y_max], -1)


DEFAULT_GRID = BEVGrid()


def _cv_points(grid: BEVGrid, pts: np.ndarray) -> np.ndarray:
    """(P, 2) ego metres -> (P, 1, 2) int32 fixed-point pixel coordinates for OpenCV with shift."""
    cr = grid.ego_to_pixel(pts) - 0.5  # OpenCV: integer = pixel centre
    scale = 1 << grid.shift_bits
    return np.round(cr * scale).astype(np.int32).reshape(-1, 1, 2)


def rasterize(
    vectors: list[tuple[int, np.ndarray]],
    grid: BEVGrid = DEFAULT_GRID,
    thickness: int = 1,
    fill_crossings: bool = False,
) -> np.ndarray:
    """Draw ego-frame vectors as a (NUM_CLASSES, H, W) uint8 {0, 1} raster.

    vectors: list of (cls, pts) with pts (P, 2) ego metres; a ped_crossing is its closed outline.
    thickness: line width in pixels. fill_crossings: fill ped_crossing polygons instead of outlining.
    """
    out = np.zeros((NUM_CLASSES, grid.rows, grid.cols), dtype=np.uint8)
    for cls, pts in vectors:
        pts = np.asarray(pts, dtype=np.float64)
        if len(pts) < 2:
            continue
        p = _cv_points(grid, pts)
        if cls == 1 and fill_crossings:
            cv2.fillPoly(out[cls], [p], 1, lineType=cv2.LINE_8, shift=grid.shift_bits)
        else:
            closed = cls == 1
            cv2.polylines(out[cls], [p], closed, 1, thickness=thickness, lineType=cv2.LINE_8, shift=grid.shift_bits)
    return out


def resample_polyline(pts: np.ndarray, n: int = NUM_POINTS) -> np.ndarray:
    """(P, 2) polyline -> (n, 2) points equally spaced by arc length (end points kept)."""
    pts = np.asarray(pts, dtype=np.float64)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(pts[:1], n, axis=0)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=-1)


def nearest_first(prior: list, n_network: int, capacity: int) -> list:
    """A frame's prior instances for the network: when there are more than the network's N
    (n_network), nearest to the ego vehicle first (so the first chunk is the N nearest, as in
    training); at most `capacity` of them. Items are (cls, (P, 2) ego metres)."""
    if len(prior) <= n_network:
        return prior
    d = [float(np.min(np.hypot(p[:, 0], p[:, 1]))) for _, p in prior]
    return [prior[k] for k in np.argsort(d, kind="stable")[:capacity]]
