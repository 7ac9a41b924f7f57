"""The tile grid of a region frame: 50 m tiles, 0.5 m cells (DESIGN.md, "Tiles").

A tile is the unit of change decisions and patches; a cell is the unit of evidence. All
functions are vectorised over numpy arrays (scalars work too and come back as 0-d arrays).

Indexing, in region-frame metres:
  * global cell column ``gx = floor(x / CELL_SIZE)`` and row ``gy = floor(y / CELL_SIZE)``
    (exact: dividing by 0.5 is a multiplication by 2 in floating point);
  * tile ``tx = gx // CELLS_PER_TILE`` (floor division), which equals ``floor(x / TILE_SIZE)``
    but never disagrees with the cell index at a tile edge;
  * cell inside the tile, row-major with rows along +y and columns along +x:
    ``cell = (gy - ty * 100) * 100 + (gx - tx * 100)``, in [0, 10000).

Tile id packing (one signed int64 key per tile, negative tx / ty supported):
    ``tile_id = tx * 2**32 + (ty + 2**31)``  with tx, ty in [-2**31, 2**31)
so ``tx = tile_id // 2**32`` (floor division) and ``ty = tile_id % 2**32 - 2**31``. Ids sort by
(tx, ty). The range covers +-1e11 m, far beyond any metric CRS.
"""

from __future__ import annotations

import numpy as np

TILE_SIZE = 50.0  # metres (DESIGN.md, "Tiles")
CELL_SIZE = 0.5  # metres (DESIGN.md, "Tiles")
CELLS_PER_TILE = 100  # cells along one tile edge: TILE_SIZE / CELL_SIZE
CELLS_IN_TILE = CELLS_PER_TILE * CELLS_PER_TILE  # 10,000 cells per tile

_TY_BIAS = np.int64(2**31)  # makes ty non-negative in the low 32 bits
_TX_SCALE = np.int64(2**32)  # tx lives in the high 32 bits


def _global_cells(x, y) -> tuple[np.ndarray, np.ndarray]:
    """Global cell column and row of region-frame points. x, y: (N,) metres -> (N,), (N,) int64."""
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("tile index of a non-finite coordinate")
    return np.floor(x / CELL_SIZE).astype(np.int64), np.floor(y / CELL_SIZE).astype(np.int64)


def tile_of(x, y) -> tuple[np.ndarray, np.ndarray]:
    """Tile column and row of points. x, y: (N,) metres -> tx, ty: (N,) int64 (= floor(x / 50))."""
    gx, gy = _global_cells(x, y)
    return np.floor_divide(gx, CELLS_PER_TILE), np.floor_divide(gy, CELLS_PER_TILE)


def tile_id(tx, ty) -> np.ndarray:
    """Pack tile columns and rows into int64 ids. tx, ty: (N,) ints -> (N,) int64."""
    tx = np.asarray(tx, dtype=np.int64)
    ty = np.asarray(ty, dtype=np.int64)
    lim = np.int64(2**31)
    if np.any(tx < -lim) or np.any(tx >= lim) or np.any(ty < -lim) or np.any(ty >= lim):
        raise ValueError("tile index outside the int32 range that tile ids can pack")
    return tx * _TX_SCALE + (ty + _TY_BIAS)


def tile_xy(tid) -> tuple[np.ndarray, np.ndarray]:
    """Unpack tile ids. tid: (N,) int64 -> tx, ty: (N,) int64."""
    tid = np.asarray(tid, dtype=np.int64)
    return np.floor_divide(tid, _TX_SCALE), np.mod(tid, _TX_SCALE) - _TY_BIAS


def cell_of(x, y) -> tuple[np.ndarray, np.ndarray]:
    """Tile id and in-tile cell of points. x, y: (N,) metres -> tile_id (N,) int64, cell (N,) int64 in [0, 10000)."""
    gx, gy = _global_cells(x, y)
    tx = np.floor_divide(gx, CELLS_PER_TILE)
    ty = np.floor_divide(gy, CELLS_PER_TILE)
    col = gx - tx * CELLS_PER_TILE
    row = gy - ty * CELLS_PER_TILE
    return tile_id(tx, ty), row * CELLS_PER_TILE + col


def cell_center(tid, cell) -> tuple[np.ndarray, np.ndarray]:
    """Region-frame centre of cells. tid, cell: (N,) int64 -> x, y: (N,) float64 metres."""
    cell = np.asarray(cell, dtype=np.int64)
    if np.any(cell < 0) or np.any(cell >= CELLS_IN_TILE):
        raise ValueError(f"cell index outside [0, {CELLS_IN_TILE})")
    tx, ty = tile_xy(tid)
    row, col = np.divmod(cell, CELLS_PER_TILE)
    x = (tx * CELLS_PER_TILE + col + 0.5) * CELL_SIZE
    y = (ty * CELLS_PER_TILE + row + 0.5) * CELL_SIZE
    return x.astype(np.float64), y.astype(np.float64)


def tile_bounds(tid) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Region-frame bounds of tiles. tid: (N,) int64 -> xmin, ymin, xmax, ymax: (N,) float64 metres."""
    tx, ty = tile_xy(tid)
    xmin = tx.astype(np.float64) * TILE_SIZE
    ymin = ty.astype(np.float64) * TILE_SIZE
    return xmin, ymin, xmin + TILE_SIZE, ymin + TILE_SIZE


def tiles_for_bbox(xmin: float, ymin: float, xmax: float, ymax: float) -> np.ndarray:
    """Ids of every tile that overlaps the closed box [xmin, xmax] x [ymin, ymax] -> (K,) int64, sorted."""
    if not (xmin <= xmax and ymin <= ymax):
        raise ValueError(f"empty bbox ({xmin}, {ymin}, {xmax}, {ymax}): need xmin <= xmax and ymin <= ymax")
    tx0, ty0 = tile_of(xmin, ymin)
    tx1, ty1 = tile_of(xmax, ymax)
    txs = np.arange(int(tx0), int(tx1) + 1, dtype=np.int64)
    tys = np.arange(int(ty0), int(ty1) + 1, dtype=np.int64)
    gx, gy = np.meshgrid(txs, tys, indexing="ij")
    return np.sort(tile_id(gx.ravel(), gy.ravel()))


WGS84_EDGE_SAMPLES = 5  # points per tile edge: a 50 m edge bends by far less than 1e-9 deg in UTM


def wgs84_bounds(region, tile_ids: list[int]) -> np.ndarray:
    """(T, 4) lon_min, lat_min, lon_max, lat_max of tiles, from points along their edges."""
    xmin, ymin, xmax, ymax = tile_bounds(np.asarray(tile_ids, dtype=np.int64))  # (T,) each
    t = np.linspace(0.0, 1.0, WGS84_EDGE_SAMPLES)  # (S,)
    xs = np.concatenate([xmin[:, None] + (xmax - xmin)[:, None] * t, np.repeat(xmax[:, None], len(t), 1),
                         xmin[:, None] + (xmax - xmin)[:, None] * t, np.repeat(xmin[:, None], len(t), 1)], axis=1)
    ys = np.concatenate([np.repeat(ymin[:, None], len(t), 1), ymin[:, None] + (ymax - ymin)[:, None] * t,
                         np.repeat(ymax[:, None], len(t), 1), ymin[:, None] + (ymax - ymin)[:, None] * t], axis=1)
    lon, lat = region.to_wgs84(xs.ravel(), ys.ravel())
    lon, lat = lon.reshape(xs.shape), lat.reshape(xs.shape)  # (T, 4S)
    return np.stack([lon.min(1), lat.min(1), lon.max(1), lat.max(1)], axis=1)
