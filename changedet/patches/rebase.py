"""A new delivery of a region's source map: the new base, with the applied local patches rebased onto it.

`import_delivery` (what `changedet import` runs), in ONE transaction:
  1. the delivery is matched by content and diffed against the region's base (`mapstore.delivery`): nothing
     changed -> a no-op (no version, patches untouched);
  2. one `import` version makes the new base live (`mapstore.delivery.write_base`): the delivery's changed and
     new elements, and the elements of applied patches reset to their base rows;
  3. every applied patch, in the order it was applied, is either
       * rebased: its elements are ones the delivery left alone, so its operations are applied again on top of
         the new base (one `patch` version each; its `applied_version` moves there), or
       * a conflict: the delivery changed one of its elements, or brings an element of the same class at the
         same place as one the patch adds or re-draws (`RebaseConfig.same_place_m`), or re-applying it fails
         (it built on a patch that is in conflict). Status `conflict`; the map keeps the delivery's elements
         until `resolve_conflict` keeps ours (the patch applied again over the delivery, a new version) or
         theirs (status `superseded`). A conflict is never dropped, and a patch is never applied twice;
  4. the tiles whose live map changed (before -> after, `changedet.patches.moved`) and that hold evidence are
     reset like a patch's (state `patched`): their evidence was judged against the old prior, so they are
     decided again. Tiles no drive has seen have nothing to re-decide and get no state.
Local edits that no applied patch made (ops applied without a patch row) are left as they are unless the
delivery changed the element; then the delivery wins and the report lists them (`overwritten`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any

import pyarrow as pa
import shapely

import sql as sql_files
from changedet import decide
from changedet.patches.lifecycle import PatchError, list_patches, load_patch, reset_set, save_patch
from changedet.patches.model import Patch
from changedet.patches.moved import MovedConfig, moved_tiles
from mapstore.delivery import (
    DeliveryConfig,
    DeliveryDiff,
    class_counts,
    diff_delivery,
    local_edits,
    write_base,
)
from mapstore.importers import ImportResult
from mapstore.store import MapStore
from mapstore.versioning import Op, PatchConflict, VersioningConfig, apply_ops, live_snapshot

KEEP_CHOICES = ("ours", "theirs")


@dataclass(frozen=True)
class RebaseConfig:
    delivery: DeliveryConfig = DeliveryConfig()
    versioning: VersioningConfig = VersioningConfig()
    moved: MovedConfig = MovedConfig()
    same_place_m: float = VersioningConfig().duplicate_tol_m  # a delivered element of the patch op's class
    #   within this Hausdorff distance of what the op adds or draws is the same paint: the vendor mapped the
    #   change too, and keeping both would duplicate it (mapstore.versioning's re-basing duplicate tolerance)


@dataclass
class DeliveryReport:
    """What one delivery did to a region (see the module docstring)."""

    region: str
    source: str
    version_before: int
    version: int  # the region's version afterwards
    base_version: int | None = None  # the new base's import version (None: nothing written)
    added: dict[str, int] = field(default_factory=lambda: class_counts([]))  # per class: elements the region lacked
    changed: dict[str, int] = field(default_factory=lambda: class_counts([]))  # per class: elements whose content the delivery changed
    unchanged: int = 0
    copies: int = 0  # delivered elements that repeat base elements under other ids (skipped)
    lanes: int = 0  # new or changed lanes
    lane_renames: int = 0  # delivered lanes that are stored lanes under other ids
    renamed_from: str | None = None  # the earlier source the delivery continues under another file name
    sd_roads: int = 0
    rebased: dict[str, int] = field(default_factory=dict)  # patch id -> its new version
    conflicts: dict[str, list[str]] = field(default_factory=dict)  # patch id -> reasons
    overwritten: list[str] = field(default_factory=list)  # local edits without a patch that the delivery replaced
    reset_tiles: list[int] = field(default_factory=list)  # tiles with evidence whose live map moved

    @property
    def is_noop(self) -> bool:
        return self.base_version is None

    def to_json(self) -> dict[str, Any]:
        return {"region": self.region, "source": self.source, "version_before": self.version_before,
                "version": self.version, "new_version": not self.is_noop, "base_version": self.base_version,
                "imported": {c: n + self.changed.get(c, 0) for c, n in self.added.items()}, "added": self.added,
                "changed": self.changed, "unchanged": self.unchanged,
                "copies_skipped": self.copies, "lanes": self.lanes, "lanes_matched": self.lane_renames,
                "sd_roads": self.sd_roads, "renamed_from": self.renamed_from, "rebased": self.rebased, "conflicts": self.conflicts,
                "overwritten_local_edits": self.overwritten, "reset_tiles": self.reset_tiles}


@dataclass
class DeliveredIndex:
    """The delivery's new and changed elements behind an STRtree, for the same-place test."""

    elements: list
    tree: shapely.STRtree

    @classmethod
    def of(cls, diff: DeliveryDiff) -> DeliveredIndex:
        els = diff.added + diff.changed
        return cls(els, shapely.STRtree([el.geom for el in els]))


def _same_place(op: Op, index: DeliveredIndex, tol_m: float) -> list[str]:
    """Delivered (new or changed) elements other than the op's own, of its class, within tol_m of its geometry."""
    if op.kind == "retire" or op.geom is None or not index.elements:
        return []
    out = []
    for k in sorted(index.tree.query(op.geom, predicate="dwithin", distance=tol_m)):
        el = index.elements[int(k)]
        if el.id != op.element_id and el.cls == op.cls and shapely.hausdorff_distance(op.geom, el.geom) <= tol_m:
            out.append(el.id)
    return out


def conflict_reasons(p: Patch, diff: DeliveryDiff, cfg: RebaseConfig = RebaseConfig(),
                     index: DeliveredIndex | None = None) -> tuple[list[str], list[str]]:
    """(reasons, delivered element ids) that make `p` a conflict with the delivery `diff` (empty: none)."""
    index = DeliveredIndex.of(diff) if index is None else index
    changed = {el.id for el in diff.changed}
    reasons, ids = [], []
    for op in p.ops:
        if op.element_id in changed:
            reasons.append(f"{op.kind} {op.element_id}: the delivery changed this element")
            ids.append(op.element_id)
        for other in _same_place(op, index, cfg.same_place_m):
            reasons.append(f"{op.kind} {op.element_id}: the delivery brings element {other} at the same place")
            ids.append(other)
    return reasons, list(dict.fromkeys(ids))


def _mark_conflict(store: MapStore, p: Patch, reasons: list[str], ids: list[str], base_version: int,
                   source: str) -> None:
    p.status = "conflict"
    p.reasons += [f"conflict with delivery {source or '(unnamed)'} (version {base_version}): {r}" for r in reasons]
    p.provenance["conflict"] = {"delivery_version": base_version, "source": source, "elements": ids,
                                "reasons": reasons, "applied_version_before": p.applied_version}
    save_patch(store, p)


def _snapshot(store: MapStore, region: str) -> dict[str, tuple]:
    """element id -> (cls, attrs text, wkb) of the live set."""
    return {r[0]: r[1:] for r in live_snapshot(store, region)}


def changed_tiles(before: dict[str, tuple], after: dict[str, tuple], cfg: MovedConfig = MovedConfig()) -> list[int]:
    """Tiles where the live map moved between two snapshots (`_snapshot`), by `changedet.patches.moved`'s rule."""
    ops = []
    for eid in sorted(set(before) | set(after)):
        a, b = before.get(eid), after.get(eid)
        if a == b:
            continue
        old = None if a is None else shapely.from_wkb(a[2])
        new = None if b is None else shapely.from_wkb(b[2])
        if old is None:
            ops.append(Op("add", eid, b[0], geom=new))
        elif new is None:
            ops.append(Op("retire", eid, a[0], old_geom=old))
        else:
            ops.append(Op("replace", eid, b[0], geom=new, old_geom=old))
    return sorted(moved_tiles(ops, cfg))


def with_evidence(store: MapStore, region: str, tile_ids: list[int]) -> list[int]:
    """Those of `tile_ids` that have a decision state or traversal evidence (what a delivery re-decides)."""
    if not tile_ids:
        return []
    store.con.register("_delivery_tiles", pa.table({"tile_id": pa.array(sorted(set(tile_ids)), pa.int64())}))
    try:
        rows = store.con.execute(sql_files.query("delivery_tiles_with_evidence"), {"region": region}).fetchall()
    finally:
        store.con.unregister("_delivery_tiles")
    return [int(r[0]) for r in rows]


def _rebase_patches(store: MapStore, region: str, diff: DeliveryDiff, patches: list[Patch], base_version: int,
                    source: str, report: DeliveryReport, cfg: RebaseConfig) -> None:
    """Re-apply each applied patch on the new base, or mark it a conflict (module docstring, step 3)."""
    index = DeliveredIndex.of(diff)
    for p in patches:
        reasons, ids = conflict_reasons(p, diff, cfg, index)
        if not reasons:
            try:
                v = apply_ops(store, region, p.ops, note=f"patch {p.patch_id} rebased onto delivery version "
                              f"{base_version}", cfg=cfg.versioning)
            except PatchConflict as e:
                reasons, ids = [f"it no longer fits once rebased: {r}" for r in e.reasons], []
        if reasons:
            _mark_conflict(store, p, reasons, ids, base_version, source)
            report.conflicts[p.patch_id] = reasons
            continue
        p.reasons.append(f"rebased onto delivery version {base_version} (was version {p.applied_version}, now {v})")
        p.applied_version = v
        save_patch(store, p)
        report.rebased[p.patch_id] = v


def import_delivery(store: MapStore, result: ImportResult, region: str | None = None,
                    cfg: RebaseConfig = RebaseConfig()) -> DeliveryReport:
    """Write a delivery as the region's new base and rebase its applied patches (module docstring); one transaction."""
    reg = result.region if region is None else replace(result.region, name=region)
    store._check_import(result)
    with store.transaction():
        store.add_region(reg)
        before = store.current_version(reg.name)
        diff = diff_delivery(store, reg.name, result, cfg.delivery)
        report = DeliveryReport(reg.name, result.source, before, before, unchanged=diff.unchanged,
                                copies=len(diff.copies), lane_renames=len(diff.lane_renames),
                                renamed_from=diff.renamed_from)
        if diff.is_empty():
            return report
        applied = sorted(list_patches(store, reg.name, "applied"), key=lambda p: p.applied_version or 0)
        patched = {op.element_id for p in applied for op in p.ops}
        edits = local_edits(store, reg.name)
        local = {i: k for i, k in edits.items() if i in patched}
        report.overwritten = sorted(i for i in edits if i not in patched and i in diff.element_ids())
        snap = _snapshot(store, reg.name)
        v = write_base(store, reg.name, diff, local, note=result.source, content_hash=store.result_hash(result))
        report.base_version = v
        report.added, report.changed = class_counts(diff.added), class_counts(diff.changed)
        report.lanes, report.sd_roads = len(diff.lanes), len(diff.roads)
        if local:
            _rebase_patches(store, reg.name, diff, applied, v, result.source, report, cfg)
        moved = changed_tiles(snap, _snapshot(store, reg.name), cfg.moved)
        report.reset_tiles = with_evidence(store, reg.name, moved)
        decide.reset_tiles(store, reg.name, report.reset_tiles)
        report.version = store.current_version(reg.name)
    return report


def list_conflicts(store: MapStore, region: str | None = None) -> list[dict[str, Any]]:
    """One record per patch in conflict: its region, the delivery, the elements and the reasons."""
    out = []
    for p in list_patches(store, region, "conflict"):
        c = p.provenance.get("conflict", {})
        out.append({"patch_id": p.patch_id, "region": p.region, "delivery_version": c.get("delivery_version"),
                    "source": c.get("source"), "elements": sorted({op.element_id for op in p.ops} | set(c.get(
                        "elements", []))), "ops": p.op_counts(), "reasons": c.get("reasons", [])})
    return out


def _ours_ops(store: MapStore, p: Patch) -> list[Op]:
    """The patch's ops against the current live map: base hashes and old geometries of the delivery's rows, and a
    retire of every delivered element the conflict found at the same place as one of its geometries."""
    live = {el.id: el for el in store.elements(p.region)}
    own = {op.element_id for op in p.ops}
    out = []
    for eid in p.provenance.get("conflict", {}).get("elements", []):
        if eid not in own and eid in live:
            el = live[eid]
            out.append(Op("retire", eid, el.cls, old_geom=el.geom, base_hash=store.element_hash(el),
                          evidence={"conflict": "the delivery's element at the same place, replaced by ours"}))
    for op in p.ops:
        el = live.get(op.element_id)
        if op.kind != "add" and el is not None:
            op = replace(op, old_geom=el.geom, base_hash=store.element_hash(el), evidence=dict(op.evidence))
        out.append(op)
    return out


def resolve_conflict(store: MapStore, patch_id: str, keep: str, cfg: RebaseConfig = RebaseConfig()) -> Patch:
    """Resolve a patch in conflict: keep 'ours' (its ops applied over the delivery as a new version; status
    applied) or 'theirs' (the delivery's elements stay; status superseded). Raises PatchError / PatchConflict."""
    if keep not in KEEP_CHOICES:
        raise PatchError(f"--keep must be one of {', '.join(KEEP_CHOICES)}, got {keep!r}")
    with store.transaction():
        p = load_patch(store, patch_id)
        if p.status != "conflict":
            raise PatchError(f"cannot resolve patch {patch_id}: it is not in conflict (status {p.status})")
        delivery = p.provenance.get("conflict", {}).get("delivery_version")
        if keep == "theirs":
            p.status = "superseded"
            p.reasons.append(f"conflict resolved: kept the delivery's elements (version {delivery})")
            save_patch(store, p)
            return p
        ops = _ours_ops(store, p)
        v = apply_ops(store, p.region, ops, note=f"patch {p.patch_id}: conflict resolved, ours over delivery "
                      f"version {delivery}", cfg=cfg.versioning)
        p.ops, p.status, p.applied_version = ops, "applied", v
        p.reasons.append(f"conflict resolved: kept ours over the delivery (version {v})")
        save_patch(store, p)
        decide.reset_tiles(store, p.region, reset_set(p, cfg.moved))
    return p


__all__ = [
    "KEEP_CHOICES",
    "DeliveryReport",
    "RebaseConfig",
    "changed_tiles",
    "conflict_reasons",
    "import_delivery",
    "list_conflicts",
    "resolve_conflict",
]
