"""The changelog of a region between two map versions: added, retired and modified elements, with stable ids.

An element's id is its identity across versions (a patch's replace keeps it, `mapstore.versioning`), so the changelog
from V1 to V2 compares the live sets at V1 and V2 by id and content hash: 'added' (not live at V1), 'retired' (not
live at V2), 'modified' (other content). Each row names the last version step in (V1, V2] that touched the element
and, where a patch made it, the patch and its evidence: confidence, the drive logs behind it (traversals), support
and the op's own evidence. The rows are the named query `changelog` over the view `element_changes` (sql/), so
`changedet sql` shows the same. Written as RFC 7946 GeoJSON (WGS84, `mapstore.geojson_io` rounding) or GeoParquet
(geopandas / pyarrow, EPSG:4326).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import shapely

import sql as sql_files
from mapstore.geojson_io import GeoJSONConfig, _geometry_json, _to_wgs84

CHANGES = ("added", "retired", "modified")
GEOJSON_SUFFIXES = (".geojson", ".json")
PARQUET_SUFFIXES = (".parquet", ".geoparquet")
# Scalar properties of a changelog row, in the order the files show them.
COLUMNS = ("element_id", "class", "change", "version", "version_kind", "version_note", "patch_id", "patch_status",
           "patch_confidence", "traversals", "support", "op_confidence", "hash_before", "hash_after")


class ChangelogError(ValueError):
    """A changelog that cannot be made as asked (versions, output format); one line."""


@dataclass(frozen=True)
class ChangelogConfig:
    geojson: GeoJSONConfig = field(default_factory=GeoJSONConfig)  # coordinate rounding of the GeoJSON output (RFC 7946: 7 decimals)


def changelog_rows(store, region: str, v_from: int, v_to: int) -> list[dict[str, Any]]:
    """The changelog rows (dicts: COLUMNS plus `op_evidence`, `attrs`, `geom` in the region frame), sorted by id."""
    store.get_region(region)
    current = store.current_version(region)
    if not (0 <= v_from < v_to <= current):
        raise ChangelogError(f"region {region} has versions 1..{current}: a changelog needs 0 <= --from < --to <= "
                             f"{current}, got --from {v_from} --to {v_to}")
    if store.read_only:  # the views of this code, whatever code last opened the file writable
        sql_files.install_views(store.con, temp=True)
    cur = store.con.execute(sql_files.query("changelog"), [region, v_from, v_to])
    cols = [d[0] for d in cur.description]
    rows = []
    for r in cur.fetchall():
        d = dict(zip(cols, r))
        ev = json.loads(d["op_evidence"]) if d.get("op_evidence") else None
        d["op_evidence"] = ev
        d["op_confidence"] = ev.get("confidence") if isinstance(ev, dict) else None
        d["attrs"] = json.loads(d["attrs"]) if d.get("attrs") else {}
        d["geom"] = shapely.from_wkb(d.pop("wkb"))
        d["version_at"] = None if d.get("version_at") is None else str(d["version_at"])
        rows.append(d)
    return rows


def change_counts(rows: list[dict[str, Any]]) -> dict[str, int]:
    """{'added': n, 'retired': n, 'modified': n}."""
    return {c: sum(r["change"] == c for r in rows) for c in CHANGES}


def _wgs84(store, region: str, rows: list[dict[str, Any]]) -> list:
    if not rows:
        return []
    return list(_to_wgs84(np.array([r["geom"] for r in rows], dtype=object), store.get_region(region)))


def changelog_features(store, region: str, v_from: int, v_to: int,
                       cfg: ChangelogConfig | None = None) -> dict[str, Any]:
    """The changelog as an RFC 7946 FeatureCollection (a dict); `changedet_changelog` holds its region, versions
    and counts."""
    cfg = cfg or ChangelogConfig()
    rows = changelog_rows(store, region, v_from, v_to)
    feats = []
    for r, g in zip(rows, _wgs84(store, region, rows)):
        props = {k: r.get(k) for k in COLUMNS} | {"op_evidence": r["op_evidence"], "attrs": r["attrs"],
                                                   "region": region, "from_version": v_from, "to_version": v_to}
        feats.append({"type": "Feature", "id": r["element_id"], "geometry": _geometry_json(g, cfg.geojson),
                      "properties": props})
    return {"type": "FeatureCollection",
            "changedet_changelog": {"region": region, "from_version": v_from, "to_version": v_to,
                                    "counts": change_counts(rows)},
            "features": feats}


def write_changelog(store, region: str, v_from: int, v_to: int, out: str | Path,
                    cfg: ChangelogConfig | None = None) -> dict[str, Any]:
    """Write the changelog to `out` (.geojson / .json: GeoJSON; .parquet / .geoparquet: GeoParquet); returns
    {"region", "from_version", "to_version", "counts", "out"}."""
    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in GEOJSON_SUFFIXES + PARQUET_SUFFIXES:
        raise ChangelogError(f"{out}: a changelog is GeoJSON ({', '.join(GEOJSON_SUFFIXES)}) or GeoParquet "
                             f"({', '.join(PARQUET_SUFFIXES)}), got {out.suffix or 'no suffix'}")
    tmp = out.with_name(out.name + ".tmp")
    if suffix in GEOJSON_SUFFIXES:
        fc = changelog_features(store, region, v_from, v_to, cfg)
        tmp.write_text(json.dumps(fc, separators=(",", ":"), allow_nan=False, default=str), encoding="utf-8")
        counts = fc["changedet_changelog"]["counts"]
    else:
        import geopandas as gpd

        rows = changelog_rows(store, region, v_from, v_to)
        data = {k: [r.get(k) for r in rows] for k in COLUMNS}
        data["op_evidence"] = [None if r["op_evidence"] is None else json.dumps(r["op_evidence"]) for r in rows]
        data["attrs"] = [json.dumps(r["attrs"], sort_keys=True) for r in rows]
        gdf = gpd.GeoDataFrame(data, geometry=_wgs84(store, region, rows), crs="EPSG:4326")
        gdf.to_parquet(tmp, index=False)
        counts = change_counts(rows)
    tmp.replace(out)  # never leave a half-written file under the real name
    return {"region": region, "from_version": v_from, "to_version": v_to, "counts": counts, "out": str(out)}


__all__ = ["CHANGES", "ChangelogConfig", "ChangelogError", "change_counts", "changelog_features", "changelog_rows",
           "write_changelog"]
