"""The evidence an applied patch was built from, kept when its tiles' evidence is reset (issue 29).

Applying a patch resets the evidence of its tiles (`changedet.decide.reset_tiles`): the cells and observations
described the map before the patch, so the next nights start afresh. The review of that patch (its heat map, its
drives) would then be empty. `keep_evidence` copies what those tiles held into `patch_cell_evidence` /
`patch_observations` (sql/migrations/010_patch_evidence.sql) just before the reset, once per patch: a later apply
(after a rollback), a rebase or a delivery's reset keeps the first copy. `error_cells` and `observations` are what
the review draws: for the tiles the patch's apply reset, the kept evidence; elsewhere in the frame, the live one
(`class_cells`, the "what is there" layer of migration 011, likewise: it is kept with the cells).
A patch applied before migration 010 has nothing kept and is drawn from the live evidence, as before.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import sql as sql_files
from changedet.patches.model import Patch
from mapstore.store import MapStore


def _ids(tile_ids: Iterable[int]) -> list[int]:
    """Tile ids as a BIGINT list parameter (sorted, unique)."""
    return sorted({int(t) for t in tile_ids})


def kept_tiles(store: MapStore, patch_id: str) -> list[int]:
    """The tiles whose evidence the review draws from what the patch kept (those its apply reset that held
    evidence); [] when nothing is kept."""
    rows = store.con.execute(sql_files.query("patch_evidence_tiles"), {"patch_id": patch_id}).fetchall()
    return [int(r[0]) for r in rows]


def keep_evidence(store: MapStore, patch: Patch, tile_ids: Iterable[int]) -> bool:
    """Copy the cell evidence and observations of `tile_ids` (the tiles applying `patch` resets) for the patch,
    unless something is kept for it already; call it before the reset, in the same transaction. True when copied."""
    if kept_tiles(store, patch.patch_id):
        return False
    params = {"patch_id": patch.patch_id, "region": patch.region, "keep_ids": _ids(tile_ids)}
    with store.transaction():
        for q in ("patch_evidence_keep_cells", "patch_evidence_keep_observations"):
            store.con.execute(sql_files.query(q), params).fetchall()
    return True


def error_cells(store: MapStore, patch: Patch, tile_ids: Iterable[int]) -> list[tuple[int, int, float]]:
    """(tile_id, cell, sum_err / traversals) of the observed cells of `tile_ids` as the review draws them."""
    rows = store.con.execute(sql_files.query("patch_evidence_cells"),
                             {"region": patch.region, "patch_id": patch.patch_id, "frame_ids": _ids(tile_ids),
                              "kept_ids": kept_tiles(store, patch.patch_id)}).fetchall()
    return [(int(t), int(c), float(e)) for t, c, e in rows]


def class_cells(store: MapStore, region: str, patch: Patch | None, tile_ids: Iterable[int]
                ) -> list[tuple[int, int, int, float, float, float]]:
    """(tile_id, cell, class_traversals, mean P(divider), P(ped_crossing), P(boundary)) of the cells of `tile_ids`
    with "what is there" evidence as the review draws them (with `patch`: its kept evidence where its apply reset
    the tiles; None: the live evidence of `region`)."""
    rows = store.con.execute(sql_files.query("patch_evidence_class_cells"),
                             {"region": region, "patch_id": "" if patch is None else patch.patch_id,
                              "frame_ids": _ids(tile_ids),
                              "kept_ids": [] if patch is None else kept_tiles(store, patch.patch_id)}).fetchall()
    return [(int(t), int(c), int(n), float(d), float(x), float(b)) for t, c, n, d, x, b in rows]


def observations(store: MapStore, patch: Patch, frame: tuple[float, float, float, float]
                 ) -> list[tuple[str, str, int, bytes, Any]]:
    """(obs_id, log_id, cls, wkb, score) of the observations whose bbox overlaps `frame` (xmin, ymin, xmax, ymax) as
    the review draws them, sorted by id."""
    xmin, ymin, xmax, ymax = frame
    return store.con.execute(sql_files.query("patch_evidence_observations"),
                             {"region": patch.region, "patch_id": patch.patch_id,
                              "kept_ids": kept_tiles(store, patch.patch_id),
                              "xmin": xmin, "xmax": xmax, "ymin": ymin, "ymax": ymax}).fetchall()


__all__ = ["class_cells", "error_cells", "keep_evidence", "kept_tiles", "observations"]
