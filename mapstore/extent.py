"""Where a region's map lies, in its own metres and in WGS84, and whether a lon/lat box was given as lat/lon.

A lat/lon-swapped box of a place at mid latitudes is often still a valid WGS84 box (Pittsburgh's (-80.0, 40.4)
swapped is (40.4, -80.0): longitude 40.4, latitude -80.0), so range checks cannot catch it; against the region's
extent it shows: the box misses the map, its swap covers it.
"""

from __future__ import annotations

import numpy as np

import sql as sql_files

Box = tuple[float, float, float, float]  # (xmin, ymin, xmax, ymax) or (lon_min, lat_min, lon_max, lat_max)


def region_extent(store, region: str) -> Box | None:
    """Bounding box (region metres) of the region's live elements; None for a region with none."""
    x0, y0, x1, y1, n = store.con.execute(sql_files.query("region_extent"), {"region": region}).fetchall()[0]
    return None if not n else (float(x0), float(y0), float(x1), float(y1))


def region_wgs84_extent(store, region: str) -> Box | None:
    """The same box's corners in WGS84 (lon_min, lat_min, lon_max, lat_max); None for an empty region."""
    box = region_extent(store, region)
    if box is None:
        return None
    x0, y0, x1, y1 = box
    lon, lat = store.get_region(region).to_wgs84(np.array([x0, x1, x1, x0]), np.array([y0, y0, y1, y1]))
    return float(lon.min()), float(lat.min()), float(lon.max()), float(lat.max())


def overlaps(a: Box, b: Box) -> bool:
    return a[0] <= b[2] and b[0] <= a[2] and a[1] <= b[3] and b[1] <= a[3]


def swapped_wgs84_bbox(box: Box, extent: Box | None) -> bool:
    """True when `box` misses the region's WGS84 `extent` but its LAT,LON reading covers part of it."""
    if extent is None:
        return False
    return not overlaps(box, extent) and overlaps((box[1], box[0], box[3], box[2]), extent)


__all__ = ["overlaps", "region_extent", "region_wgs84_extent", "swapped_wgs84_bbox"]
