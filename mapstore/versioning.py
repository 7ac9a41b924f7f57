"""Versioned edits of a region's prior map: applying patch operations, rollback and revert.

Every change is a new row of `map_versions`; nothing is deleted or overwritten in place
(DESIGN.md, "Storage"). An element row is live at version v when
``version_added <= v AND (version_retired IS NULL OR v < version_retired)``.

Operations (`Op`), applied by `apply_ops` in ONE transaction together with their version row:
  * add     - insert a new row with version_added = V;
  * retire  - set version_retired = V on the live row;
  * replace - retire the live row and insert the new geometry under the same element id at V.

Conflicts. An op that changes an existing element carries `base_hash`, the content hash of the
live row it was built against. Before writing, every op is checked against the CURRENT live set:
the element must still be live with that hash, an added id must not be live, and (when the ops
were built at an older `base_version`) a new geometry must not duplicate an element that was added
after the base. When all checks pass the ops are applied on top of the current version
("re-based": they touch nothing that changed since); otherwise `PatchConflict` is raised with one
reason per failed op and nothing is written. So two patches touching the same element can never
both apply blindly: the second one is refused.

Rollback scheme (history kept, nothing deleted). `rollback(store, region, to_version=T)` makes a new
version R whose live set is EXACTLY the live set at T:
  * rows live now but not at T (added after T) get version_retired = R;
  * rows live at T but not now (retired after T) are re-inserted as COPIES with version_added = R
    (same element id, class, attrs, WKB bytes, bbox and content hash).
Rows live at both are untouched. Hence `elements(version=R)` equals `elements(version=T)` in id,
class, attrs and geometry (byte for byte), and a GeoJSON export at R equals the export at T except
for the history properties version_added / version_retired of the re-inserted copies. The versions
between T and R stay queryable as they were. `revert(store, region, version=P)` undoes only what
version P did (the same two steps restricted to P's rows), refusing when a later version touched
the same elements.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from typing import Any

import shapely
from shapely.geometry.base import BaseGeometry

from mapstore.elements import CLASS_NAMES, MapElement, class_id
from mapstore.store import MapStore, StoreError

OP_KINDS = ("add", "retire", "replace")


@dataclass(frozen=True)
class VersioningConfig:
    duplicate_tol_m: float = 0.5  # a re-based add whose geometry lies within this Hausdorff distance of an
    #                               element added after the patch's base is a duplicate (half the 1 m
    #                               merge tolerance of changedet.evidence.traversal: two fusions of the same paint)


class PatchConflict(StoreError):
    """Operations that no longer fit the region's current version; `reasons` has one line per failed op."""

    def __init__(self, reasons: list[str]):
        super().__init__("; ".join(reasons))
        self.reasons = reasons


@dataclass
class Op:
    """One edit of the prior. Geometry is in the region frame."""

    kind: str  # add | retire | replace
    element_id: str
    cls: int  # 0 divider, 1 ped_crossing, 2 boundary
    geom: BaseGeometry | None = None  # new geometry (add, replace)
    attrs: dict[str, Any] | None = None  # new attributes (add; replace: None keeps the old ones)
    old_geom: BaseGeometry | None = None  # geometry being retired / replaced (for review and checks)
    base_hash: str | None = None  # content hash of the live row the op was built against (retire, replace)
    evidence: dict[str, Any] = field(default_factory=dict)  # why: support, logs, spread, shares ...

    def __post_init__(self) -> None:
        if self.kind not in OP_KINDS:
            raise ValueError(f"op on element {self.element_id}: kind {self.kind!r} not one of {OP_KINDS}")
        self.cls = class_id(self.cls)
        if self.kind in ("add", "replace") and (self.geom is None or self.geom.is_empty):
            raise ValueError(f"{self.kind} op on element {self.element_id} needs a non-empty geometry")

    def to_json(self) -> dict[str, Any]:
        return {"op": self.kind, "element_id": self.element_id, "cls": int(self.cls),
                "class": CLASS_NAMES[self.cls],
                "wkb": None if self.geom is None else shapely.to_wkb(self.geom, hex=True),
                "attrs": self.attrs,
                "old_wkb": None if self.old_geom is None else shapely.to_wkb(self.old_geom, hex=True),
                "base_hash": self.base_hash, "evidence": self.evidence}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> Op:
        try:
            return cls(kind=d["op"], element_id=str(d["element_id"]), cls=int(d["cls"]),
                       geom=None if d.get("wkb") is None else shapely.from_wkb(d["wkb"]),
                       attrs=d.get("attrs"),
                       old_geom=None if d.get("old_wkb") is None else shapely.from_wkb(d["old_wkb"]),
                       base_hash=d.get("base_hash"), evidence=dict(d.get("evidence") or {}))
        except (KeyError, TypeError, shapely.errors.GEOSException) as e:
            raise ValueError(f"malformed patch op {str(d)[:120]}: {e}") from e


def _live_rows(store: MapStore, region: str, ids: list[str]) -> dict[str, tuple]:
    """element_id -> (cls, attrs dict, geometry, content_hash, version_added) of live rows among `ids`."""
    if not ids:
        return {}
    marks = ", ".join("?" * len(ids))
    rows = store.con.execute(
        f"SELECT element_id, cls, attrs, wkb, content_hash, version_added FROM elements WHERE region = ? "
        f"AND version_retired IS NULL AND element_id IN ({marks})", [region, *ids]).fetchall()
    return {r[0]: (int(r[1]), json.loads(r[2]) if r[2] else {}, shapely.from_wkb(r[3]), r[4], int(r[5]))
            for r in rows}


def _retired_at(store: MapStore, region: str, element_id: str) -> str:
    row = store.con.execute(
        "SELECT e.version_retired, v.kind, v.note FROM elements e LEFT JOIN map_versions v ON "
        "v.region = e.region AND v.version = e.version_retired WHERE e.region = ? AND e.element_id = ? "
        "ORDER BY e.version_added DESC LIMIT 1", [region, element_id]).fetchone()
    if row is None:
        return "it does not exist"
    return f"it was retired at version {row[0]} ({row[1]}: {row[2] or 'no note'})"


def check_ops(store: MapStore, region: str, ops: list[Op], base_version: int | None = None,
              cfg: VersioningConfig = VersioningConfig()) -> list[str]:
    """Reasons why `ops` cannot be applied to the region's current version (empty list: they can)."""
    reasons: list[str] = []
    seen: dict[str, int] = {}
    for k, op in enumerate(ops):
        if op.element_id in seen:
            reasons.append(f"ops {seen[op.element_id]} and {k} both touch element {op.element_id}")
        seen[op.element_id] = k
    live = _live_rows(store, region, sorted(seen))
    cur = store.current_version(region)
    for op in ops:
        row = live.get(op.element_id)
        if op.kind == "add":
            if row is not None:
                reasons.append(f"add {op.element_id}: an element with this id is already live "
                               f"(added at version {row[4]})")
        elif row is None:
            reasons.append(f"{op.kind} {op.element_id}: element is not live at version {cur}; "
                           f"{_retired_at(store, region, op.element_id)}")
        elif op.base_hash is not None and row[3] != op.base_hash:
            reasons.append(f"{op.kind} {op.element_id}: element changed at version {row[4]} since the ops were "
                           f"built" + (f" at version {base_version}" if base_version is not None else ""))
    if base_version is not None and base_version < cur:
        reasons += _duplicates_since(store, region, ops, base_version, cfg)
    return reasons


def _duplicates_since(store: MapStore, region: str, ops: list[Op], base_version: int,
                      cfg: VersioningConfig) -> list[str]:
    """New geometries that duplicate an element added after `base_version` (re-basing check)."""
    out = []
    for op in ops:
        if op.kind not in ("add", "replace"):
            continue
        xmin, ymin, xmax, ymax = op.geom.buffer(cfg.duplicate_tol_m).bounds
        rows = store.con.execute(
            "SELECT element_id, wkb, version_added FROM elements WHERE region = ? AND version_retired IS NULL "
            "AND version_added > ? AND cls = ? AND element_id <> ? AND xmax >= ? AND xmin <= ? AND ymax >= ? "
            "AND ymin <= ?", [region, base_version, op.cls, op.element_id, xmin, xmax, ymin, ymax]).fetchall()
        for eid, wkb, va in rows:
            if shapely.hausdorff_distance(op.geom, shapely.from_wkb(wkb)) <= cfg.duplicate_tol_m:
                out.append(f"{op.kind} {op.element_id}: duplicates element {eid} added at version {va} "
                           f"after the ops were built at version {base_version}")
                break
    return out


def apply_ops(store: MapStore, region: str, ops: list[Op], note: str = "", base_version: int | None = None,
              cfg: VersioningConfig = VersioningConfig()) -> int:
    """Apply `ops` as ONE new 'patch' version (one transaction); returns the new version number.

    `base_version`: the version the ops were built against (None: the current one). Raises
    PatchConflict (nothing written) when any op no longer fits the current live set."""
    if not ops:
        raise ValueError(f"no operations to apply to region {region}")
    with store.transaction():
        store.get_region(region)
        reasons = check_ops(store, region, ops, base_version, cfg)
        if reasons:
            raise PatchConflict(reasons)
        cur = store.current_version(region)
        if base_version is not None and base_version < cur:
            note = f"{note} (re-based from version {base_version} onto {cur})".strip()
        v = store.new_version(region, "patch", note=note, parent_version=cur)
        old = _live_rows(store, region, [op.element_id for op in ops if op.kind == "replace"])
        store.retire_elements(region, [op.element_id for op in ops if op.kind in ("retire", "replace")], v)
        new = []
        for op in ops:
            if op.kind == "add":
                new.append(MapElement(op.element_id, op.cls, op.geom, dict(op.attrs or {})))
            elif op.kind == "replace":
                attrs = old[op.element_id][1] if op.attrs is None else dict(op.attrs)
                new.append(MapElement(op.element_id, op.cls, op.geom, attrs))
        store.add_elements(region, new, v)
    return v


def _parent_of(store: MapStore, region: str, version: int) -> int:
    row = store.con.execute("SELECT parent_version FROM map_versions WHERE region = ? AND version = ?",
                            [region, version]).fetchone()
    if row is None:
        raise StoreError(f"region {region} has no version {version}")
    return int(row[0]) if row[0] is not None else version - 1


def _copy_rows(store: MapStore, region: str, where: str, params: list, new_version: int) -> int:
    """Re-insert copies of the selected rows as live rows added at `new_version`; returns the count."""
    n = store.con.execute(f"SELECT count(*) FROM elements WHERE region = ? AND {where}", [region, *params]).fetchone()[0]
    store.con.execute(
        "INSERT INTO elements (region, element_id, cls, attrs, wkb, xmin, ymin, xmax, ymax, version_added, "
        "version_retired, content_hash) SELECT region, element_id, cls, attrs, wkb, xmin, ymin, xmax, ymax, ?, NULL, "
        f"content_hash FROM elements WHERE region = ? AND {where}", [new_version, region, *params]).fetchall()
    return int(n)


def rollback(store: MapStore, region: str, to_version: int | None = None, note: str = "") -> int:
    """New 'rollback' version whose live set equals the live set at `to_version` exactly.

    Default `to_version`: the parent of the current version (undo the latest version). See the module
    docstring for the scheme. Returns the new version."""
    with store.transaction():
        store.get_region(region)
        cur = store.current_version(region)
        if cur == 0:
            raise StoreError(f"region {region} has no versions to roll back")
        target = _parent_of(store, region, cur) if to_version is None else int(to_version)
        if not 0 <= target < cur:
            raise StoreError(f"cannot roll region {region} back to version {target}: it must be an earlier "
                             f"version (current {cur})")
        v = store.new_version(region, "rollback", note=(f"restores version {target}. " + note).strip(),
                              parent_version=cur)
        # live now (retired IS NULL) but not at target (added after it): retire at v
        store.con.execute("UPDATE elements SET version_retired = ? WHERE region = ? AND version_retired IS NULL "
                          "AND version_added > ? AND version_added < ?", [v, region, target, v]).fetchall()
        # live at target but retired since: copies live from v
        _copy_rows(store, region, "version_added <= ? AND version_retired > ? AND version_retired <= ?",
                   [target, target, v], v)
    return v


def revert(store: MapStore, region: str, version: int, note: str = "") -> int:
    """New 'rollback' version that undoes only what `version` changed (other versions' edits stay).

    Raises PatchConflict (nothing written) when a later version touched an element that `version`
    added or retired. Returns the new version."""
    with store.transaction():
        store.get_region(region)
        cur = store.current_version(region)
        if not 1 <= version <= cur:
            raise StoreError(f"region {region} has no version {version} (current {cur})")
        reasons = []
        for eid, vr in store.con.execute(
                "SELECT element_id, version_retired FROM elements WHERE region = ? AND version_added = ? "
                "AND version_retired IS NOT NULL", [region, version]).fetchall():
            reasons.append(f"element {eid} added at version {version} was changed again at version {vr}")
        for (eid,) in store.con.execute(
                "SELECT r.element_id FROM elements r JOIN elements l ON l.region = r.region AND "
                "l.element_id = r.element_id AND l.version_retired IS NULL AND l.version_added <> ? "
                "WHERE r.region = ? AND r.version_retired = ?", [version, region, version]).fetchall():
            reasons.append(f"element {eid} retired at version {version} is live again since a later version")
        if reasons:
            raise PatchConflict(reasons)
        if version == cur:
            return rollback(store, region, _parent_of(store, region, cur), note)
        v = store.new_version(region, "rollback", note=(f"reverts version {version}. " + note).strip(),
                              parent_version=cur)
        store.con.execute("UPDATE elements SET version_retired = ? WHERE region = ? AND version_added = ? "
                          "AND version_retired IS NULL", [v, region, version]).fetchall()
        _copy_rows(store, region, "version_retired = ? AND version_added < ?", [version, version], v)
    return v


def live_snapshot(store: MapStore, region: str, version: int | None = None) -> list[tuple]:
    """Sorted (element_id, cls, attrs JSON text, WKB bytes) of the live set: what rollback preserves."""
    v = store.current_version(region) if version is None else int(version)
    rows = store.con.execute(
        "SELECT element_id, cls, CAST(attrs AS VARCHAR), wkb FROM elements WHERE region = ? AND version_added <= ? "
        "AND (version_retired IS NULL OR version_retired > ?) ORDER BY element_id", [region, v, v]).fetchall()
    return [(r[0], int(r[1]), r[2], bytes(r[3])) for r in rows]
