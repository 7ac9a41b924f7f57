"""The DuckDB store of a map: regions, versioned prior elements, lanes, SD roads (and, in the same
file, the change-detection tables that `changedet` fills). DESIGN.md, "Storage".

* One file, DuckDB core only; geometry as WKB + bbox columns, shapely refines.
* The schema lives in `sql/migrations/NNN_*.sql`, applied in order of NNN, each in a transaction,
  whenever the store is opened writable.
* One writer at a time: DuckDB locks the file. Opening while another process holds the lock is
  retried (poll every `LOCK_POLL_S`) for up to `wait_s`, then fails with StoreLockedError naming the
  holder (`mapstore.lock`: a writer records its pid and command line beside the file). By default
  (`wait_s=None`) a reader waits `DEFAULT_WAIT_S`, and so does a writer blocked by readers (they are
  short), but a writer blocked by another WRITER (a flow) fails at once with the holder's name.
* Every change to the prior is a map version. An import adds or replaces elements by id (an
  element whose content changed is retired at the new version and re-added); elements the
  import does not mention stay live, so a second archive extends a region. Re-importing
  identical content writes nothing and returns the current version. Lanes and SD roads are a
  non-versioned layer, replaced by id. A region with local edits (applied patches) takes a new
  delivery only through a rebase (`mapstore.delivery`, `changedet.patches.rebase`); `import_result`
  refuses it there, and treats content its base already holds as a no-op.
"""

from __future__ import annotations

import hashlib
import json
import re
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import duckdb
import numpy as np
import pyarrow as pa
import shapely

import sql as sql_files
from mapstore.crs import Region
from mapstore.elements import CLASS_NAMES, Lane, MapElement, SDRoad, class_id, validate_element
from mapstore.importers import ImportResult
from mapstore.lock import Holder, clear_lock_info, write_lock_info
from mapstore.lock import holder as lock_holder

if TYPE_CHECKING:
    from mapstore.window import WindowIndex

LOCK_POLL_S = 0.2  # seconds between tries while another process holds the file lock
# Two versions of an element whose class and attributes match and whose points agree within this
# many metres are the same content: a GeoJSON export rounds to 7 decimals (<= ~6 mm), so an
# exported map re-imports as a no-op.
SAME_GEOMETRY_TOL_M = 0.01
DEFAULT_WAIT_S = 10.0  # how long open() waits for a lock by default (a flow writes one log at a time)
VERSION_KINDS = ("import", "patch", "rollback")  # map_versions.kind (sql/migrations/001_initial.sql)
# A region name becomes part of file names (exports, reports): letters, digits, '_', '-', '.', no '..'.
REGION_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,127}$")


class StoreError(RuntimeError):
    """A store that cannot be opened or used as asked (missing file, read-only, conflicting region...)."""


class StoreLockedError(StoreError):
    """Another process holds the store's lock (a flow is writing, or readers block a writer)."""

    def __init__(self, msg: str, holder: Holder | None = None):
        super().__init__(msg)
        self.holder = holder


def _is_lock_error(e: Exception) -> bool:
    msg = str(e).lower()
    return "lock" in msg and ("conflicting" in msg or "could not set" in msg)


def _canon_json(obj: Any) -> str:
    """Stable JSON text (sorted keys) so equal attributes hash equally."""
    return json.dumps(obj if obj is not None else {}, sort_keys=True, separators=(",", ":"), default=str)


def _hash(*parts: bytes | str) -> str:
    h = hashlib.sha256()
    for p in parts:
        b = p.encode("utf-8") if isinstance(p, str) else p
        h.update(len(b).to_bytes(8, "little"))
        h.update(b)
    return h.hexdigest()


def _bbox_cols(geoms: np.ndarray) -> np.ndarray:
    """(N,) shapely geometries -> (N, 4) xmin, ymin, xmax, ymax."""
    return shapely.bounds(geoms).reshape(-1, 4)


def _bbox_filter(bbox: tuple[float, float, float, float] | None) -> tuple[str, list]:
    if bbox is None:
        return "", []
    xmin, ymin, xmax, ymax = (float(v) for v in bbox)
    if not (xmin <= xmax and ymin <= ymax):
        raise ValueError(f"bad bbox {bbox}: need xmin <= xmax and ymin <= ymax")
    return " AND xmax >= ? AND xmin <= ? AND ymax >= ? AND ymin <= ?", [xmin, xmax, ymin, ymax]


def _normalised(g):
    """2D geometry with polygon rings in one winding, for comparisons that ignore ring direction."""
    return shapely.orient_polygons(shapely.force_2d(g), exterior_cw=False)


class MapStore:
    """An open store. Use `MapStore.open(path)`; close it (or use `with`)."""

    def __init__(self, path: Path, con: duckdb.DuckDBPyConnection, read_only: bool):
        self.path = path
        self.con = con
        self.read_only = read_only
        self._tx_depth = 0

    # ---- opening, closing, schema ----

    @classmethod
    def open(cls, path: str | Path, read_only: bool = False, wait_s: float | None = None) -> MapStore:
        """Open (writable: create and migrate) the store at `path`.

        Raises StoreError for a read-only open of a missing file or of a store with an older schema,
        and StoreLockedError (naming the holder) when another process keeps the lock for longer than
        `wait_s` seconds; `wait_s=None`: see the module docstring (a second writer fails at once).
        """
        path = Path(path)
        if read_only and not path.is_file():
            raise StoreError(f"no store at {path} (create it with `changedet init --db {path}`)")
        if not read_only:
            path.parent.mkdir(parents=True, exist_ok=True)
        t0 = time.monotonic()
        while True:
            try:
                con = duckdb.connect(str(path), read_only=read_only)
                break
            except duckdb.IOException as e:
                if not _is_lock_error(e):
                    raise StoreError(f"cannot open store {path}: {e}") from e
                who = lock_holder(path, str(e))
                limit = wait_s if wait_s is not None else (DEFAULT_WAIT_S if read_only or who.reader else 0.0)
                if time.monotonic() - t0 >= max(0.0, limit):
                    raise StoreLockedError(
                        f"store {path} is locked by another process: {who.describe()}"
                        + ("" if who.reader else " - a flow is writing") + "; try again when it has finished"
                        + (f" (waited {limit:.1f} s)" if limit > 0 else " or pass --wait SECONDS"),
                        who,
                    ) from e
                time.sleep(LOCK_POLL_S)
            except duckdb.ConnectionException as e:
                raise StoreError(
                    f"store {path} is already open in this process with another mode "
                    f"(read-only vs writable); close it first: {e}"
                ) from e
            except duckdb.Error as e:
                raise StoreError(f"cannot open store {path}: {e}") from e
        store = cls(path, con, read_only)
        if not read_only:
            write_lock_info(path)  # who writes, for the message another process gets (mapstore.lock)
        try:
            if read_only:
                have, want = store.schema_version(), sql_files.latest_version()
                if have < want:
                    raise StoreError(
                        f"store {path} has schema version {have}, this code needs {want}; "
                        f"open it writable once (`changedet init --db {path}`) to migrate"
                    )
            else:
                store._migrate()
        except BaseException:
            store.close()
            raise
        return store

    def close(self) -> None:
        if self.con is not None:
            self.con.close()
            self.con = None  # type: ignore[assignment]
            if not self.read_only:
                clear_lock_info(self.path)

    def __enter__(self) -> MapStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require_writable(self, what: str) -> None:
        if self.read_only:
            raise StoreError(f"store {self.path} is open read-only; cannot {what}")

    @contextmanager
    def transaction(self) -> Iterator[MapStore]:
        """BEGIN ... COMMIT; ROLLBACK on any exception. Nested uses join the outer transaction."""
        if self._tx_depth:
            self._tx_depth += 1
            try:
                yield self
            finally:
                self._tx_depth -= 1
            return
        self.con.execute("BEGIN TRANSACTION")
        self._tx_depth = 1
        try:
            yield self
        except BaseException:
            self._tx_depth = 0
            self.con.execute("ROLLBACK")
            raise
        self._tx_depth = 0
        self.con.execute("COMMIT")

    def schema_version(self) -> int:
        """Highest applied migration number (0 for an empty file)."""
        has = self.con.execute(
            "SELECT count(*) FROM information_schema.tables WHERE table_name = 'schema_migrations'"
        ).fetchone()[0]
        if not has:
            return 0
        v = self.con.execute("SELECT max(version) FROM schema_migrations").fetchone()[0]
        return int(v or 0)

    def _migrate(self) -> None:
        current = self.schema_version()
        for m in sql_files.migrations():
            if m.version <= current:
                continue
            with self.transaction():
                self.con.execute(m.sql)
                self.con.execute("INSERT INTO schema_migrations (version) VALUES (?)", [m.version])
        # Views are code, not data: every writable open refreshes them (cheap, idempotent).
        with self.transaction():
            sql_files.install_views(self.con)

    # ---- regions and versions ----

    def add_region(self, region: Region) -> None:
        """Register a region; no-op when an identical one exists, StoreError when the name has another frame."""
        self._require_writable(f"add region {region.name}")
        if not isinstance(region.name, str) or not REGION_NAME_RE.match(region.name) or ".." in region.name:
            raise StoreError(f"region name {region.name!r} is not allowed: use letters, digits, '_', '-' or '.' "
                             f"(no path separators or '..'; it becomes part of file names)")
        region.base_crs  # noqa: B018 -- raises CRSError for an unusable CRS before anything is written
        existing = self._region_or_none(region.name)
        if existing is not None:
            if existing != region:
                raise StoreError(
                    f"region {region.name} already exists with another frame "
                    f"({existing.kind} {existing.crs} offset {existing.offset_x}, {existing.offset_y}); "
                    f"import into a new region name instead"
                )
            return
        self.con.execute(
            "INSERT INTO regions VALUES (?, ?, ?, ?, ?)",
            [region.name, region.kind, region.crs, float(region.offset_x), float(region.offset_y)],
        )

    def _region_or_none(self, name: str) -> Region | None:
        rows = self.con.execute(  # fetchall: a half-read result blocks a later con.register() (DuckDB 2)
            "SELECT name, kind, crs, offset_x, offset_y FROM regions WHERE name = ?", [name]
        ).fetchall()
        return Region(*rows[0]) if rows else None

    def get_region(self, name: str) -> Region:
        r = self._region_or_none(name)
        if r is None:
            known = ", ".join(x.name for x in self.regions()) or "none"
            raise StoreError(f"unknown region {name!r} in {self.path} (known: {known})")
        return r

    def regions(self) -> list[Region]:
        rows = self.con.execute(
            "SELECT name, kind, crs, offset_x, offset_y FROM regions ORDER BY name"
        ).fetchall()
        return [Region(*r) for r in rows]

    def current_version(self, region: str) -> int:
        """Latest map version of the region; 0 for a region with none (or not yet known)."""
        v = self.con.execute("SELECT max(version) FROM map_versions WHERE region = ?", [region]).fetchone()[0]
        return int(v or 0)

    def versions(self, region: str) -> list[dict[str, Any]]:
        cur = self.con.execute(
            "SELECT version, created_at, kind, note, parent_version, content_hash "
            "FROM map_versions WHERE region = ? ORDER BY version",
            [region],
        )
        cols = [d[0] for d in cur.description]
        return [dict(zip(cols, r)) for r in cur.fetchall()]

    def new_version(
        self,
        region: str,
        kind: str,
        note: str = "",
        parent_version: int | None = None,
        content_hash: str | None = None,
    ) -> int:
        """Append a map version row (call inside `transaction()` together with its element changes)."""
        self._require_writable(f"create a version of {region}")
        if kind not in VERSION_KINDS:
            raise ValueError(f"map version kind {kind!r} not one of {VERSION_KINDS}")
        self.get_region(region)
        cur = self.current_version(region)
        v = cur + 1
        self.con.execute(
            "INSERT INTO map_versions (region, version, kind, note, parent_version, content_hash) "
            "VALUES (?, ?, ?, ?, ?, ?)",
            [region, v, kind, note, cur if parent_version is None else parent_version, content_hash],
        )
        return v

    # ---- writing elements ----

    @staticmethod
    def element_hash(el: MapElement) -> str:
        """Content hash of an element: class, attributes and geometry (not its id or versions)."""
        return _hash(str(int(el.cls)), _canon_json(el.attrs), shapely.to_wkb(el.geom))

    def add_elements(self, region: str, elements: list[MapElement], version: int) -> None:
        """Insert elements live from `version` (validated; ids must be unique and not live already)."""
        self._require_writable(f"add elements to {region}")
        if not elements:
            return
        for el in elements:
            validate_element(el)
        geoms = np.array([el.geom for el in elements], dtype=object)
        bb = _bbox_cols(geoms)
        table = pa.table(
            {
                "region": pa.array([region] * len(elements), pa.string()),
                "element_id": pa.array([str(el.id) for el in elements], pa.string()),
                "cls": pa.array([class_id(el.cls) for el in elements], pa.int8()),
                "attrs": pa.array([_canon_json(el.attrs) for el in elements], pa.string()),
                "wkb": pa.array(list(shapely.to_wkb(geoms)), pa.binary()),
                "xmin": bb[:, 0],
                "ymin": bb[:, 1],
                "xmax": bb[:, 2],
                "ymax": bb[:, 3],
                "version_added": pa.array([version] * len(elements), pa.int32()),
                "content_hash": pa.array([self.element_hash(el) for el in elements], pa.string()),
            }
        )
        self.con.register("_new_elements", table)
        try:
            # GROUP BY: unique keys before they reach the table (DESIGN.md, "Upserts").
            dup = self.con.execute(
                "SELECT element_id FROM _new_elements GROUP BY element_id HAVING count(*) > 1 LIMIT 1"
            ).fetchone()
            if dup:
                raise StoreError(f"element {dup[0]} appears twice in one write to region {region}")
            live = self.con.execute(
                "SELECT e.element_id FROM elements e JOIN _new_elements n USING (region, element_id) "
                "WHERE e.version_retired IS NULL LIMIT 1"
            ).fetchone()
            if live:
                raise StoreError(f"element {live[0]} is already live in region {region}; retire it first")
            self.con.execute(
                "INSERT INTO elements (region, element_id, cls, attrs, wkb, xmin, ymin, xmax, ymax, version_added, "
                "version_retired, content_hash) SELECT region, element_id, cls, attrs::JSON, wkb, xmin, ymin, xmax, "
                "ymax, version_added, NULL, content_hash FROM _new_elements"
            )
        finally:
            self.con.unregister("_new_elements")

    def retire_elements(self, region: str, element_ids: list[str], version: int) -> int:
        """Retire live elements at `version` (they stay stored, live at earlier versions). Returns the count."""
        self._require_writable(f"retire elements of {region}")
        if not element_ids:
            return 0
        ids = pa.table({"element_id": pa.array(sorted(set(map(str, element_ids))), pa.string())})
        self.con.register("_retire_ids", ids)
        try:
            n_live = self.con.execute(
                "SELECT count(*) FROM elements WHERE region = ? AND version_retired IS NULL "
                "AND element_id IN (SELECT element_id FROM _retire_ids)",
                [region],
            ).fetchone()[0]
            if n_live != ids.num_rows:
                missing = self.con.execute(
                    "SELECT element_id FROM _retire_ids WHERE element_id NOT IN (SELECT element_id FROM elements "
                    "WHERE region = ? AND version_retired IS NULL) LIMIT 1",
                    [region],
                ).fetchone()
                raise StoreError(f"cannot retire element {missing[0]}: not live in region {region}")
            self.con.execute(
                "UPDATE elements SET version_retired = ? WHERE region = ? AND version_retired IS NULL "
                "AND element_id IN (SELECT element_id FROM _retire_ids)",
                [version, region],
            )
        finally:
            self.con.unregister("_retire_ids")
        return int(n_live)

    def _live_hashes(self, region: str) -> dict[str, str]:
        rows = self.con.execute(
            "SELECT element_id, content_hash FROM elements WHERE region = ? AND version_retired IS NULL",
            [region],
        ).fetchall()
        return dict(rows)

    def _really_changed(self, region: str, candidates: list[MapElement]) -> list[MapElement]:
        """Drop candidates whose live namesake has the same class and attrs and geometry within tolerance."""
        ids = [el.id for el in candidates]
        if not ids:
            return []
        old = {}
        tbl = pa.table({"element_id": pa.array(ids, pa.string())})
        self.con.register("_cand_ids", tbl)
        try:
            for eid, c, a, w in self.con.execute(
                "SELECT element_id, cls, attrs, wkb FROM elements WHERE region = ? AND version_retired IS NULL "
                "AND element_id IN (SELECT element_id FROM _cand_ids)",
                [region],
            ).fetchall():
                old[eid] = (int(c), json.loads(a) if a else {}, shapely.from_wkb(w))
        finally:
            self.con.unregister("_cand_ids")
        out = []
        for el in candidates:
            o = old.get(el.id)
            if o is None or not self.same_content(MapElement(el.id, o[0], o[2], o[1]), el):
                out.append(el)
        return out

    @staticmethod
    def same_content(a: MapElement, b: MapElement, tol_m: float = SAME_GEOMETRY_TOL_M) -> bool:
        """Same class and attributes, and the same points within `tol_m` (polygon rings in either winding)."""
        return (
            a.cls == b.cls
            and _canon_json(a.attrs) == _canon_json(b.attrs)
            and shapely.get_num_coordinates(a.geom) == shapely.get_num_coordinates(b.geom)
            and bool(shapely.equals_exact(_normalised(a.geom), _normalised(b.geom), tolerance=tol_m))
        )

    @staticmethod
    def _check_import(result: ImportResult) -> None:
        seen: set[str] = set()
        for el in result.elements:
            try:
                validate_element(el)
            except ValueError as e:
                raise StoreError(f"import {result.source or '(unnamed)'}: {e}") from e
            if el.id in seen:
                raise StoreError(f"import {result.source or '(unnamed)'}: element id {el.id} appears twice")
            seen.add(el.id)
        for kind, items in (
            ("lane", [(ln.id, ln.centerline) for ln in result.lanes]),
            ("sd road", [(r.id, r.geom) for r in result.sd_roads]),
        ):
            ids: set[str] = set()
            for iid, g in items:
                if g is None or g.is_empty or g.geom_type != "LineString" or g.length <= 0:
                    raise StoreError(
                        f"import {result.source or '(unnamed)'}: {kind} {iid} needs a non-empty LineString"
                    )
                if iid in ids:
                    raise StoreError(f"import {result.source or '(unnamed)'}: {kind} id {iid} appears twice")
                ids.add(iid)

    @staticmethod
    def _lane_hash(ln: Lane) -> str:
        return _hash(
            shapely.to_wkb(ln.centerline), repr(ln.width), _canon_json(ln.successors), _canon_json(ln.attrs)
        )

    @staticmethod
    def _road_hash(r: SDRoad) -> str:
        return _hash(shapely.to_wkb(r.geom), str(int(r.lanes)), r.highway or "", _canon_json(r.attrs))

    def import_result(self, result: ImportResult, region: str | None = None) -> int:
        """Write an importer's result as one new map version of its region (or of `region`, renamed).

        Validates everything first, then writes region, elements, lanes, SD roads and the version row
        in one transaction; nothing is written on any error. Identical content -> no new version.
        Returns the region's version after the import.
        """
        self._require_writable("import")
        reg = result.region if region is None else replace(result.region, name=region)
        self._check_import(result)
        hashes = [self.element_hash(el) for el in result.elements]
        lane_hashes = {ln.id: self._lane_hash(ln) for ln in result.lanes}
        road_hashes = {r.id: self._road_hash(r) for r in result.sd_roads}
        content_hash = self.result_hash(result)
        with self.transaction():
            self.add_region(reg)
            if self._guard_local_edits(reg.name, result):
                return self.current_version(reg.name)
            live = self._live_hashes(reg.name)
            changed = [el for el, h in zip(result.elements, hashes) if live.get(el.id) != h]
            changed = self._really_changed(reg.name, changed)
            old_lanes = dict(
                self.con.execute(
                    "SELECT lane_id, content_hash FROM lanes WHERE region = ?", [reg.name]
                ).fetchall()
            )
            old_roads = dict(
                self.con.execute(
                    "SELECT road_id, content_hash FROM sd_roads WHERE region = ?", [reg.name]
                ).fetchall()
            )
            new_lanes = [ln for ln in result.lanes if old_lanes.get(ln.id) != lane_hashes[ln.id]]
            new_roads = [r for r in result.sd_roads if old_roads.get(r.id) != road_hashes[r.id]]
            if not changed and not new_lanes and not new_roads:
                return self.current_version(reg.name)
            v = self.new_version(reg.name, "import", note=result.source, content_hash=content_hash)
            self.retire_elements(reg.name, [el.id for el in changed if el.id in live], v)
            self.add_elements(reg.name, changed, v)
            self._upsert_lanes(reg.name, new_lanes, lane_hashes)
            self._upsert_roads(reg.name, new_roads, road_hashes)
        return v

    @classmethod
    def result_hash(cls, result: ImportResult) -> str:
        """Content hash of an importer's result (elements, lanes, SD roads by id): map_versions.content_hash."""
        return _hash(
            *sorted(f"{el.id}:{cls.element_hash(el)}" for el in result.elements),
            *sorted(f"L{ln.id}:{cls._lane_hash(ln)}" for ln in result.lanes),
            *sorted(f"S{r.id}:{cls._road_hash(r)}" for r in result.sd_roads),
        )

    def _guard_local_edits(self, region: str, result: ImportResult) -> bool:
        """True when the region has local edits (applied patches) and `result` changes nothing of its base (a
        no-op); StoreError when it would change the base: only a rebase (`changedet.patches.rebase`) may write it,
        an import by id would silently undo the patches. False when the region has no local edits."""
        from mapstore import delivery

        edits = delivery.local_edits(self, region)
        if not edits:
            return False
        if delivery.diff_delivery(self, region, result).is_empty():
            return True
        raise StoreError(
            f"import {result.source or '(unnamed)'}: region {region} has {len(edits)} locally edited element(s) "
            f"(applied patches); import it with `changedet import` (changedet.patches.rebase.import_delivery), "
            f"which rebases the patches onto the delivery"
        )

    def _upsert_lanes(self, region: str, lanes: list[Lane], hashes: dict[str, str]) -> None:
        if not lanes:
            return
        geoms = np.array([ln.centerline for ln in lanes], dtype=object)
        bb = _bbox_cols(geoms)
        table = pa.table(
            {
                "lane_id": pa.array([ln.id for ln in lanes], pa.string()),
                "wkb": pa.array(list(shapely.to_wkb(geoms)), pa.binary()),
                "xmin": bb[:, 0],
                "ymin": bb[:, 1],
                "xmax": bb[:, 2],
                "ymax": bb[:, 3],
                "width": pa.array([ln.width for ln in lanes], pa.float64()),
                "successors": pa.array([_canon_json(list(ln.successors)) for ln in lanes], pa.string()),
                "attrs": pa.array([_canon_json(ln.attrs) for ln in lanes], pa.string()),
                "content_hash": pa.array([hashes[ln.id] for ln in lanes], pa.string()),
            }
        )
        self.con.register("_new_lanes", table)
        try:
            self.con.execute(
                "DELETE FROM lanes WHERE region = ? AND lane_id IN (SELECT lane_id FROM _new_lanes)", [region]
            )
            self.con.execute(
                "INSERT INTO lanes SELECT ?, lane_id, wkb, xmin, ymin, xmax, ymax, width, "
                "successors::JSON, attrs::JSON, content_hash FROM _new_lanes",
                [region],
            )
        finally:
            self.con.unregister("_new_lanes")

    def _upsert_roads(self, region: str, roads: list[SDRoad], hashes: dict[str, str]) -> None:
        if not roads:
            return
        geoms = np.array([r.geom for r in roads], dtype=object)
        bb = _bbox_cols(geoms)
        table = pa.table(
            {
                "road_id": pa.array([r.id for r in roads], pa.string()),
                "wkb": pa.array(list(shapely.to_wkb(geoms)), pa.binary()),
                "xmin": bb[:, 0],
                "ymin": bb[:, 1],
                "xmax": bb[:, 2],
                "ymax": bb[:, 3],
                "lanes": pa.array([int(r.lanes) for r in roads], pa.int32()),
                "highway": pa.array([r.highway for r in roads], pa.string()),
                "attrs": pa.array([_canon_json(r.attrs) for r in roads], pa.string()),
                "content_hash": pa.array([hashes[r.id] for r in roads], pa.string()),
            }
        )
        self.con.register("_new_roads", table)
        try:
            self.con.execute(
                "DELETE FROM sd_roads WHERE region = ? AND road_id IN (SELECT road_id FROM _new_roads)",
                [region],
            )
            self.con.execute(
                "INSERT INTO sd_roads SELECT ?, road_id, wkb, xmin, ymin, xmax, ymax, lanes, highway, "
                "attrs::JSON, content_hash FROM _new_roads",
                [region],
            )
        finally:
            self.con.unregister("_new_roads")

    # ---- reading ----

    def elements(
        self,
        region: str,
        version: int | None = None,
        bbox: tuple[float, float, float, float] | None = None,
        classes: list[int | str] | None = None,
    ) -> list[MapElement]:
        """Elements of the region live at `version` (default: current), optionally those whose bbox
        overlaps `bbox` (region-frame xmin, ymin, xmax, ymax) and of the given classes. Sorted by id."""
        self.get_region(region)
        v = self.current_version(region) if version is None else int(version)
        where, params = _bbox_filter(bbox)
        if classes is not None:
            cls_ids = sorted({class_id(c) for c in classes})
            if not cls_ids:
                return []
            where += f" AND cls IN ({', '.join('?' * len(cls_ids))})"
            params += cls_ids
        rows = self.con.execute(
            "SELECT element_id, cls, attrs, wkb, version_added, version_retired FROM elements "
            "WHERE region = ? AND version_added <= ? AND (version_retired IS NULL OR version_retired > ?)"
            + where
            + " ORDER BY element_id",
            [region, v, v] + params,
        ).fetchall()
        if not rows:
            return []
        ids, clss, attrs, wkbs, added, retired = zip(*rows)
        geoms = shapely.from_wkb(np.array(wkbs, dtype=object))
        return [
            MapElement(
                id=i,
                cls=int(c),
                geom=g,
                attrs=json.loads(a) if a else {},
                version_added=int(va),
                version_retired=None if vr is None else int(vr),
            )
            for i, c, g, a, va, vr in zip(ids, clss, geoms, attrs, added, retired)
        ]

    def class_counts(self, region: str, version: int | None = None) -> dict[str, int]:
        """Number of live elements per class name at `version` (default current)."""
        v = self.current_version(region) if version is None else int(version)
        rows = self.con.execute(
            "SELECT cls, count(*) FROM elements WHERE region = ? AND version_added <= ? AND "
            "(version_retired IS NULL OR version_retired > ?) GROUP BY cls",
            [region, v, v],
        ).fetchall()
        out = {name: 0 for name in CLASS_NAMES}
        for c, n in rows:
            out[CLASS_NAMES[int(c)]] = int(n)
        return out

    def is_bootstrap(self, region: str) -> bool:
        """True for a region that has an SD road layer and no imported HD element (`changedet import osm` alone):
        its HD map is the one the nightly flow builds from the drives (changedet.patches.bootstrap)."""
        if self._region_or_none(region) is None:
            return False
        n_roads, n_imported = self.con.execute(sql_files.query("region_bootstrap"), {"region": region}).fetchone()
        return int(n_roads) > 0 and int(n_imported) == 0

    def lanes(self, region: str, bbox: tuple[float, float, float, float] | None = None) -> list[Lane]:
        self.get_region(region)
        where, params = _bbox_filter(bbox)
        rows = self.con.execute(
            "SELECT lane_id, wkb, width, successors, attrs FROM lanes WHERE region = ?"
            + where
            + " ORDER BY lane_id",
            [region] + params,
        ).fetchall()
        return [
            Lane(
                id=r[0],
                centerline=shapely.from_wkb(r[1]),
                width=r[2],
                successors=json.loads(r[3]) if r[3] else [],
                attrs=json.loads(r[4]) if r[4] else {},
            )
            for r in rows
        ]

    def sd_roads(self, region: str, bbox: tuple[float, float, float, float] | None = None) -> list[SDRoad]:
        self.get_region(region)
        where, params = _bbox_filter(bbox)
        rows = self.con.execute(
            "SELECT road_id, wkb, lanes, highway, attrs FROM sd_roads WHERE region = ?"
            + where
            + " ORDER BY road_id",
            [region] + params,
        ).fetchall()
        return [
            SDRoad(
                id=r[0],
                geom=shapely.from_wkb(r[1]),
                lanes=int(r[2]),
                highway=r[3] or "",
                attrs=json.loads(r[4]) if r[4] else {},
            )
            for r in rows
        ]

    def window_index(self, region: str, version: int | None = None) -> WindowIndex:
        """A window-query index over the region's elements live at `version` (default current)."""
        from mapstore.window import WindowIndex

        return WindowIndex(self.elements(region, version))
