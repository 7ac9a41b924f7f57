"""A delivery of a region's source map compared with the region's base: what it changes, what repeats.

The *base* of a region is what its sources delivered: for every element id, the latest row an `import`
version added (live or not). The live map is the base plus the local edits of applied patches; an element
whose live state differs from its base row is a *local edit* (`local_edits`). A new delivery is diffed
against the base, never against the live map, so re-importing identical content is a no-op even where a
patch re-drew an element, and an element the delivery did not change keeps its patch.

Content, not file names, identifies what repeats (`match_delivery`):
  * importers name element and lane ids after their source (``opendrive:<file stem>:<road>:...``): a delivery
    whose ids all start with its source and that, with that prefix swapped for an earlier import's source of the
    same kind, names the base's elements for >= `DeliveryConfig.rename_min_share` of its elements is that
    source again under another file name: its element and lane ids are renamed to the stored ones, so what it
    changed is a change of those elements, not new elements beside them;
  * an element whose id the base lacks but whose class and geometry (to 10^-COPY_DECIMALS m, lines in either
    direction) repeat a base element under another id is dropped from the delivery: the same file under
    another name, or an overlapping AV2 archive (`mapstore.importers.drop_copies`, run against the base);
  * a lane whose id the stored lanes lack but whose centreline (same direction) and width repeat a stored
    lane is that lane: its id is renamed, the other lanes' successors follow, and its successors are the
    union of both (an overlapping archive may know more of the graph).

`write_base` writes a delivery over local edits as ONE `import` version whose live set is the new base:
changed and new elements from the delivery, locally edited elements reset to their base rows (copied byte for
byte), locally added elements retired. `changedet.patches.rebase` re-applies the patches on top of it.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import pyarrow as pa
import shapely

import sql as sql_files
from mapstore.elements import Lane, MapElement
from mapstore.importers import COPY_DECIMALS, ImportResult, drop_copies

if TYPE_CHECKING:
    from mapstore.store import MapStore

LOCAL_EDIT_KINDS = ("edited", "retired", "added")  # live row differs from base / base id not live / no base row


@dataclass(frozen=True)
class DeliveryConfig:
    copy_decimals: int = COPY_DECIMALS  # geometry precision (10^-n m) at which two elements or lanes are one
    #                                     content (the AV2 archives' centimetres; mapstore.importers)
    rename_min_share: float = 0.8  # share of a delivery's elements whose prefix-swapped ids must name base
    #   elements for it to be a renamed file of that source: a vendor refresh keeps the ids of most of its
    #   roads, while two overlapping AV2 archives share well under half of their elements (54 of 143 for
    #   7fab2350 / 3bffdcff), and their log ids are no file names


@dataclass
class DeliveryDiff:
    """A delivery against a region's base. Element lists hold the delivery's elements (region frame)."""

    added: list[MapElement] = field(default_factory=list)  # ids the base lacks
    changed: list[MapElement] = field(default_factory=list)  # base ids whose content the delivery changed
    old: dict[str, MapElement] = field(default_factory=dict)  # element id -> its base row (for `changed`)
    unchanged: int = 0  # delivered elements equal to their base row
    copies: dict[str, str] = field(default_factory=dict)  # delivered id -> base id it repeats (dropped)
    renamed_from: str | None = None  # the earlier source this delivery continues under another file name
    lanes: list[Lane] = field(default_factory=list)  # new or changed lanes (ids renamed to stored ones)
    lane_renames: dict[str, str] = field(default_factory=dict)  # delivered lane id -> stored lane id
    roads: list = field(default_factory=list)  # new or changed SD roads
    lane_hashes: dict[str, str] = field(default_factory=dict)
    road_hashes: dict[str, str] = field(default_factory=dict)

    def is_empty(self) -> bool:
        """True when the delivery changes nothing of the base (elements, lanes, SD roads)."""
        return not (self.added or self.changed or self.lanes or self.roads)

    def element_ids(self) -> set[str]:
        """Ids of the elements the delivery adds or changes."""
        return {el.id for el in self.added} | {el.id for el in self.changed}


def _element_of(row: tuple) -> MapElement:
    eid, cls, attrs, wkb, _h, va = row[:6]
    return MapElement(id=eid, cls=int(cls), geom=shapely.from_wkb(wkb), attrs=json.loads(attrs) if attrs else {},
                      version_added=int(va))


def base_rows(store: MapStore, region: str) -> dict[str, tuple[MapElement, str]]:
    """element id -> (its base element, content hash): the latest row an import version added, live or not."""
    rows = store.con.execute(sql_files.query("delivery_base_rows"), {"region": region}).fetchall()
    return {r[0]: (_element_of(r), r[4]) for r in rows}


def local_edits(store: MapStore, region: str) -> dict[str, str]:
    """element id -> 'edited' | 'retired' | 'added' for every element whose live state differs from its base."""
    rows = store.con.execute(sql_files.query("delivery_local_edits"), {"region": region}).fetchall()
    return {r[0]: r[1] for r in rows}


def _lane_key(ln: Lane, decimals: int) -> bytes:
    """A lane's content identity: its centreline (direction kept) and width at the copy precision."""
    g = shapely.set_precision(ln.centerline, 10.0 ** -decimals)
    w = "" if ln.width is None else repr(round(float(ln.width), decimals))
    return shapely.to_wkb(g) + w.encode()


def _match_lanes(lanes: list[Lane], stored: list[Lane], decimals: int) -> tuple[list[Lane], dict[str, str]]:
    """Delivered lanes with ids renamed to the stored lanes they repeat, successors following; and the renames."""
    stored_ids = {ln.id for ln in stored}
    delivered_ids = {ln.id for ln in lanes}
    by_key = {}
    for ln in stored:
        if ln.id not in delivered_ids:
            by_key.setdefault(_lane_key(ln, decimals), ln)
    renames: dict[str, str] = {}
    for ln in lanes:
        if ln.id in stored_ids:
            continue
        twin = by_key.pop(_lane_key(ln, decimals), None)
        if twin is not None:
            renames[ln.id] = twin.id
    stored_by_id = {ln.id: ln for ln in stored}
    out = []
    for ln in lanes:
        lid = renames.get(ln.id, ln.id)
        succ = [renames.get(s, s) for s in ln.successors]
        if ln.id in renames:  # the stored lane, with what both know of its successors
            twin = stored_by_id[lid]
            succ = list(dict.fromkeys(list(twin.successors) + succ))
            out.append(replace(twin, successors=succ, attrs=dict(twin.attrs)))
        else:
            out.append(replace(ln, id=lid, successors=succ, attrs=dict(ln.attrs)))
    return out, renames


def _swap(i: str, new: str, old: str) -> str:
    """Id `i` of source `new` named after source `old` (the prefix swapped)."""
    return old + i[len(new):] if i.startswith(new + ":") else i


def renamed_source(store: MapStore, region: str, result: ImportResult, base_ids: set[str],
                   cfg: DeliveryConfig = DeliveryConfig()) -> str | None:
    """The earlier import source that `result` continues under another file name (module docstring), or None."""
    new = result.source
    if not new or not result.elements or not all(el.id.startswith(new + ":") for el in result.elements):
        return None
    kind = new.split(":")[0] if ":" in new else ""
    for (old,) in store.con.execute(sql_files.query("delivery_import_sources"), {"region": region}).fetchall():
        if old == new or (old.split(":")[0] if ":" in old else "") != kind:
            continue
        hits = sum(_swap(el.id, new, old) in base_ids for el in result.elements)
        if hits >= cfg.rename_min_share * len(result.elements):
            return old
    return None


def rename_source(result: ImportResult, old: str) -> ImportResult:
    """`result` with its element and lane ids (and successors) named after source `old` instead of its own."""
    new = result.source
    els = [replace(el, id=_swap(el.id, new, old), attrs=dict(el.attrs)) for el in result.elements]
    lanes = [replace(ln, id=_swap(ln.id, new, old), successors=[_swap(x, new, old) for x in ln.successors],
                     attrs=dict(ln.attrs)) for ln in result.lanes]
    return replace(result, elements=els, lanes=lanes)


def match_delivery(store: MapStore, region: str, result: ImportResult, cfg: DeliveryConfig = DeliveryConfig()
                   ) -> tuple[ImportResult, dict[str, str], dict[str, str], str | None]:
    """The delivery with its ids named after the source it continues (`renamed_source`), without elements that
    repeat base elements under other ids, its lanes renamed to the stored lanes they repeat; and ({dropped element
    id: base id}, {renamed lane id: stored id}, the source it continues or None). See the module docstring."""
    rows = base_rows(store, region)
    old = renamed_source(store, region, result, set(rows), cfg)
    if old is not None:
        result = rename_source(result, old)
    kept, copies = drop_copies(result, [el for el, _ in rows.values()], cfg.copy_decimals)
    lanes, renames = _match_lanes(result.lanes, store.lanes(region), cfg.copy_decimals)
    return replace(kept, lanes=lanes), copies, renames, old


def diff_delivery(store: MapStore, region: str, result: ImportResult,
                  cfg: DeliveryConfig = DeliveryConfig()) -> DeliveryDiff:
    """Match the delivery by content (`match_delivery`) and diff it against the region's base."""
    from mapstore.store import MapStore as _Store

    matched, copies, renames, renamed_from = match_delivery(store, region, result, cfg)
    base = base_rows(store, region)
    diff = DeliveryDiff(copies=copies, lane_renames=renames, renamed_from=renamed_from)
    for el in matched.elements:
        row = base.get(el.id)
        if row is None:
            diff.added.append(el)
        elif row[1] == _Store.element_hash(el) or _Store.same_content(row[0], el):
            diff.unchanged += 1
        else:
            diff.changed.append(el)
            diff.old[el.id] = row[0]
    diff.lane_hashes = {ln.id: _Store._lane_hash(ln) for ln in matched.lanes}
    diff.road_hashes = {r.id: _Store._road_hash(r) for r in matched.sd_roads}
    old_lanes = dict(store.con.execute(sql_files.query("delivery_lane_hashes"), {"region": region}).fetchall())
    old_roads = dict(store.con.execute(sql_files.query("delivery_road_hashes"), {"region": region}).fetchall())
    diff.lanes = [ln for ln in matched.lanes if old_lanes.get(ln.id) != diff.lane_hashes[ln.id]]
    diff.roads = [r for r in matched.sd_roads if old_roads.get(r.id) != diff.road_hashes[r.id]]
    return diff


def _live_ids(store: MapStore, region: str, ids: set[str]) -> list[str]:
    """Those of `ids` that are live in the region."""
    if not ids:
        return []
    store.con.register("_delivery_ids", pa.table({"element_id": pa.array(sorted(ids), pa.string())}))
    try:
        rows = store.con.execute(sql_files.query("delivery_live_among"), {"region": region}).fetchall()
    finally:
        store.con.unregister("_delivery_ids")
    return [r[0] for r in rows]


def _restore_base(store: MapStore, region: str, ids: list[str], version: int) -> int:
    """Copy the base rows of `ids` (byte for byte, hash kept) as rows live from `version`; returns the count."""
    if not ids:
        return 0
    store.con.register("_delivery_ids", pa.table({"element_id": pa.array(sorted(ids), pa.string())}))
    try:
        store.con.execute(sql_files.query("delivery_restore_base"), {"region": region, "version": version}).fetchall()
    finally:
        store.con.unregister("_delivery_ids")
    return len(ids)


def write_base(store: MapStore, region: str, diff: DeliveryDiff, local: dict[str, str], note: str,
               content_hash: str | None = None) -> int:
    """ONE new `import` version whose live set is the new base (see the module docstring); returns it.

    Call inside `store.transaction()` (it joins it). Elements the delivery changed and local edits are retired
    where live; the delivery's changed and new elements are added; local edits the delivery left alone get
    their base rows back; locally added elements stay retired."""
    v = store.new_version(region, "import", note=note, content_hash=content_hash)
    delivered = {el.id: el for el in diff.added + diff.changed}
    touched = set(delivered) | set(local)
    store.retire_elements(region, _live_ids(store, region, touched), v)
    store.add_elements(region, list(delivered.values()), v)
    _restore_base(store, region, sorted(i for i, k in local.items() if k != "added" and i not in delivered), v)
    store._upsert_lanes(region, diff.lanes, diff.lane_hashes)
    store._upsert_roads(region, diff.roads, diff.road_hashes)
    return v


def class_counts(elements: list[MapElement]) -> dict[str, int]:
    """Number of elements per class name."""
    from mapstore.elements import CLASS_NAMES

    counts = {name: 0 for name in CLASS_NAMES}
    for el in elements:
        counts[CLASS_NAMES[el.cls]] += 1
    return counts


__all__ = [
    "LOCAL_EDIT_KINDS",
    "DeliveryConfig",
    "DeliveryDiff",
    "base_rows",
    "class_counts",
    "diff_delivery",
    "local_edits",
    "match_delivery",
    "rename_source",
    "renamed_source",
    "write_base",
]
