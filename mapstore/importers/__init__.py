"""Importers: read a map source (AV2 archive JSON, Lanelet2 OSM XML, GeoJSON, OpenStreetMap SD roads)
into an ImportResult in one region's metric frame, which `MapStore.import_result` writes in one
transaction. Importers never touch the store themselves, so a failing import writes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
import shapely

from mapstore.crs import Region
from mapstore.elements import Lane, MapElement, SDRoad


@dataclass
class ImportResult:
    """What one importer read: the region it belongs to and its elements (region frame, metres)."""

    region: Region
    elements: list[MapElement]
    lanes: list[Lane] = field(default_factory=list)
    sd_roads: list[SDRoad] = field(default_factory=list)
    source: str = ""  # e.g. "av2:7fab2350"; recorded in map_versions.note
    warnings: list[str] = field(default_factory=list)  # what the importer read past (one line each, naming the file)


class ImportFormatError(ValueError):
    """Malformed importer input; the message names the file and the place (line / feature / element)."""


# How far (degrees) data may lie from a region's anchor (its origin, or for a plain UTM frame the
# zone's central meridian) before it is "not this region": a city-sized region spans well under
# 1 degree, a UTM zone 6 degrees of longitude (+-3 around its meridian, allowed on top).
MAX_OFFSET_DEG = 5.0
_UTM_HALF_ZONE_DEG = 3.0


def region_anchor(region: Region) -> tuple[float, float | None]:
    """(lon, lat) of the region's origin; for a UTM frame without offset, (central meridian, None)."""
    if region.kind == "utm" and region.offset_x == 0.0 and region.offset_y == 0.0:
        zone = region.base_crs.to_dict().get("zone")
        if zone is not None:
            return -183.0 + 6.0 * float(zone), None
    return region.wgs84_origin()


def check_near_region(
    region: Region, lon: np.ndarray, lat: np.ndarray, where: str, max_offset_deg: float = MAX_OFFSET_DEG
) -> None:
    """Raise ImportFormatError when WGS84 points lie far from the region (wrong region or wrong CRS)."""
    lon = np.atleast_1d(np.asarray(lon, dtype=np.float64))
    lat = np.atleast_1d(np.asarray(lat, dtype=np.float64))
    if lon.size == 0:
        return
    lon_a, lat_a = region_anchor(region)
    dlon = np.max(np.abs((lon - lon_a + 180.0) % 360.0 - 180.0))
    far = dlon > max_offset_deg + (0.0 if lat_a is not None else _UTM_HALF_ZONE_DEG)
    if lat_a is not None:
        far = far or np.max(np.abs(lat - lat_a)) > max_offset_deg
    if far:
        anchor = f"lon {lon_a:.3f}" + ("" if lat_a is None else f", lat {lat_a:.3f}")
        raise ImportFormatError(
            f"{where}: lon/lat ({lon[0]:.5f}, {lat[0]:.5f}) is far from region {region.name} "
            f"(anchored at {anchor}): wrong region or wrong coordinates"
        )


def reproject(result: ImportResult, region: Region) -> ImportResult:
    """The same import expressed in another region's frame (through WGS84; exact to well under 1 mm).

    Used when a source is imported into an existing region whose frame differs from the one the
    importer chose (e.g. an OSM SD layer into an AV2 city region)."""
    src = result.region
    if src == region:
        return result
    geoms = (
        [el.geom for el in result.elements]
        + [ln.centerline for ln in result.lanes]
        + [r.geom for r in result.sd_roads]
    )
    if geoms:
        x0, y0, x1, y1 = shapely.total_bounds(np.array(geoms, dtype=object))
        lon, lat = src.to_wgs84(np.array([x0, x1, x0, x1]), np.array([y0, y0, y1, y1]))
        check_near_region(region, lon, lat, f"{result.source or 'import'} into region {region.name}")
    if src.crs == region.crs:  # same base CRS: a pure shift of origin
        dx, dy = src.offset_x - region.offset_x, src.offset_y - region.offset_y

        def f(c: np.ndarray) -> np.ndarray:  # (P, 2)
            return c + np.array([dx, dy])
    else:

        def f(c: np.ndarray) -> np.ndarray:  # (P, 2)
            lon, lat = src.to_wgs84(c[:, 0], c[:, 1])
            x, y = region.from_wgs84(lon, lat)
            return np.column_stack([x, y])

    def move(g):
        return shapely.transform(g, f)

    return ImportResult(
        region=region,
        elements=[el.with_geom(move(el.geom)) for el in result.elements],
        lanes=[
            replace(ln, centerline=move(ln.centerline), successors=list(ln.successors), attrs=dict(ln.attrs))
            for ln in result.lanes
        ],
        sd_roads=[replace(r, geom=move(r.geom), attrs=dict(r.attrs)) for r in result.sd_roads],
        source=result.source,
    )


# Two maps of the same place from one survey repeat its elements to the centimetre under other ids: AV2 log
# archives that overlap (the same lane boundary in two logs' archives) store coordinates in centimetres.
COPY_DECIMALS = 2


def _copy_key(el: MapElement, decimals: int) -> tuple[int, bytes]:
    """(class, geometry rounded to `decimals` and put in canonical order: lines in either direction, rings
    from any start vertex)."""
    g = shapely.normalize(shapely.set_precision(el.geom, 10.0 ** -decimals))
    return el.cls, shapely.to_wkb(g)


def drop_copies(result: ImportResult, live: list[MapElement], decimals: int = COPY_DECIMALS
                ) -> tuple[ImportResult, dict[str, str]]:
    """The import without its elements that repeat a live element of the region under another id (same class,
    same geometry to 10^-decimals m), and {dropped id: the live id it repeats}.

    Importing a second, overlapping AV2 log into a region would otherwise put every element the two logs share
    into the map twice (54 of 283 elements for AV2 7fab2350 + 3bffdcff). An element with a live namesake is
    kept: the store compares it with its own past (`MapStore.import_result`). Lanes and SD roads are kept as
    they are (lane successors name lane ids)."""
    if not live or not result.elements:
        return result, {}
    by_key = {_copy_key(el, decimals): el.id for el in live}
    live_ids = {el.id for el in live}
    kept, dropped = [], {}
    for el in result.elements:
        twin = None if el.id in live_ids else by_key.get(_copy_key(el, decimals))
        if twin is None:
            kept.append(el)
        else:
            dropped[el.id] = twin
    return replace(result, elements=kept), dropped


__all__ = ["COPY_DECIMALS", "ImportFormatError", "ImportResult", "check_near_region", "drop_copies", "region_anchor",
           "reproject"]
