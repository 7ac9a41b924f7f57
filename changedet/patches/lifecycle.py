"""The life of a stored patch: save, load, list, approve, reject, apply, roll back.

Statuses (sql/migrations/001_initial.sql):
    candidate --vet--> approved | needs_review | rejected
    needs_review --approve--> approved;  candidate | needs_review | approved --reject--> rejected
    approved --apply--> applied  (a conflict on apply: rejected, with the conflict as its reason)
    applied --rollback--> rolled_back
Applying writes the map version (`mapstore.versioning.apply_ops`), the patch's status and version,
and resets the evidence of the patch's tiles (`changedet.decide.reset_tiles`: they become
`patched`) in ONE transaction; the patch's tiles are its group's and every tile its operations move
(`changedet.patches.moved`: a re-drawn divider's changed stretch can reach into a tile the drives had
not flagged, and the evidence there was judged against the old geometry). Rolling back restores the
live set from before the patch exactly (`mapstore.versioning.rollback` when the patch is the latest
version, `revert` otherwise) and resets the same tiles' evidence again, because it was gathered
against the patched prior. What the applied patch's tiles held is kept for its review first
(`changedet.patches.kept_evidence`), so the review still shows the evidence the patch was built from.
"""

from __future__ import annotations

import json
from typing import Any

from changedet import decide
from changedet.patches.kept_evidence import keep_evidence
from changedet.patches.model import PATCH_STATUSES, PENDING, Patch
from changedet.patches.moved import MovedConfig, moved_tiles
from mapstore.store import MapStore, StoreError
from mapstore.versioning import Op, PatchConflict, VersioningConfig, apply_ops, revert, rollback

DEFAULT_VERSIONING = VersioningConfig()
DEFAULT_MOVED = MovedConfig()


class PatchError(StoreError):
    """A patch that does not exist or cannot take the requested step."""


def save_patch(store: MapStore, patch: Patch) -> None:
    """Insert or update a patch row (all fields)."""
    if patch.status not in PATCH_STATUSES:
        raise ValueError(f"patch {patch.patch_id}: unknown status {patch.status!r}")
    store.con.execute(
        "INSERT INTO patches (patch_id, region, status, tiles, ops, provenance, confidence, reasons, applied_version) "
        "VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?) ON CONFLICT (patch_id) DO UPDATE SET status = excluded.status, "
        "tiles = excluded.tiles, ops = excluded.ops, provenance = excluded.provenance, "
        "confidence = excluded.confidence, reasons = excluded.reasons, applied_version = excluded.applied_version",
        [patch.patch_id, patch.region, patch.status, json.dumps(patch.tiles),
         json.dumps([op.to_json() for op in patch.ops], default=float), json.dumps(patch.provenance, default=str),
         float(patch.confidence), json.dumps(patch.reasons), patch.applied_version]).fetchall()


def _from_row(r: tuple) -> Patch:
    pid, region, status, tiles, ops, prov, conf, reasons, created, applied = r
    return Patch(patch_id=pid, region=region, tiles=[int(t) for t in json.loads(tiles or "[]")],
                 ops=[Op.from_json(d) for d in json.loads(ops or "[]")], provenance=json.loads(prov or "{}"),
                 confidence=float(conf or 0.0), status=status, reasons=list(json.loads(reasons or "[]")),
                 applied_version=None if applied is None else int(applied), created_at=created)


_COLS = "patch_id, region, status, tiles, ops, provenance, confidence, reasons, created_at, applied_version"


def load_patch(store: MapStore, patch_id: str) -> Patch:
    r = store.con.execute(f"SELECT {_COLS} FROM patches WHERE patch_id = ?", [patch_id]).fetchone()
    if r is None:
        raise PatchError(f"unknown patch {patch_id!r} in {store.path}")
    return _from_row(r)


def list_patches(store: MapStore, region: str | None = None, status: str | None = None) -> list[Patch]:
    if status is not None and status not in PATCH_STATUSES:
        raise PatchError(f"unknown patch status {status!r}; expected one of {', '.join(PATCH_STATUSES)}")
    where, params = [], []
    if region is not None:
        where.append("region = ?")
        params.append(region)
    if status is not None:
        where.append("status = ?")
        params.append(status)
    sql = f"SELECT {_COLS} FROM patches" + (" WHERE " + " AND ".join(where) if where else "")
    return [_from_row(r) for r in store.con.execute(sql + " ORDER BY created_at, patch_id", params).fetchall()]


def supersede(store: MapStore, patch: Patch) -> list[str]:
    """Reject pending patches of the same region that share a tile with `patch`; returns their ids."""
    out = []
    for old in list_patches(store, patch.region):
        if old.patch_id != patch.patch_id and old.status in PENDING and set(old.tiles) & set(patch.tiles):
            old.status = "rejected"
            old.reasons.append(f"superseded by {patch.patch_id} (newer evidence)")
            save_patch(store, old)
            out.append(old.patch_id)
    return out


def _step(store: MapStore, patch_id: str, allowed: tuple[str, ...], verb: str) -> Patch:
    p = load_patch(store, patch_id)
    if p.status not in allowed:
        hint = {"rejected": "it was rejected" + (f" ({p.reasons[-1]})" if p.reasons else ""),
                "candidate": "it has not been vetted yet",
                "needs_review": "it needs review: approve it first (changedet patches approve)",
                "applied": f"it is already applied (version {p.applied_version})",
                "rolled_back": "it was rolled back"}.get(p.status, f"its status is {p.status}")
        raise PatchError(f"cannot {verb} patch {patch_id}: {hint}")
    return p


def approve_patch(store: MapStore, patch_id: str, note: str = "approved by hand") -> Patch:
    with store.transaction():
        p = _step(store, patch_id, ("candidate", "needs_review"), "approve")
        p.status = "approved"
        p.reasons.append(note)
        save_patch(store, p)
    return p


def reject_patch(store: MapStore, patch_id: str, reason: str = "rejected by hand") -> Patch:
    with store.transaction():
        p = _step(store, patch_id, PENDING, "reject")
        p.status = "rejected"
        p.reasons.append(reason)
        save_patch(store, p)
    return p


def reset_set(p: Patch, moved: MovedConfig = DEFAULT_MOVED) -> list[int]:
    """The tiles whose evidence applying (or rolling back) `p` makes stale: its group's and those its ops move."""
    return sorted(set(p.tiles) | moved_tiles(p.ops, moved))


def apply_patch(store: MapStore, patch_id: str, cfg: VersioningConfig = DEFAULT_VERSIONING) -> int:
    """Apply an approved patch as a new map version; returns the version.

    A conflict (another patch changed one of its elements since it was built) marks the patch rejected
    with the conflict as its reason and raises PatchConflict; the map is not touched."""
    p = _step(store, patch_id, ("approved",), "apply")
    try:
        with store.transaction():
            v = apply_ops(store, p.region, p.ops, note=f"patch {p.patch_id}", base_version=p.base_version, cfg=cfg)
            p.status, p.applied_version = "applied", v
            if p.base_version is not None and p.base_version < v - 1:
                p.reasons.append(f"re-based from version {p.base_version} onto {v - 1}")
            save_patch(store, p)
            keep_evidence(store, p, reset_set(p))  # what the review of the applied patch draws
            decide.reset_tiles(store, p.region, reset_set(p))
    except PatchConflict as e:
        with store.transaction():
            p.status = "rejected"
            p.reasons += [f"conflict: {r}" for r in e.reasons]
            save_patch(store, p)
        raise
    return v


def rollback_patch(store: MapStore, patch_id: str) -> int:
    """Undo an applied patch; returns the new (rollback) version. See the module docstring."""
    p = _step(store, patch_id, ("applied",), "roll back")
    with store.transaction():
        if p.applied_version == store.current_version(p.region):
            v = rollback(store, p.region, note=f"rollback of patch {p.patch_id}")
        else:
            v = revert(store, p.region, p.applied_version, note=f"rollback of patch {p.patch_id}")
        p.status = "rolled_back"
        p.reasons.append(f"rolled back at version {v}")
        save_patch(store, p)
        decide.reset_tiles(store, p.region, reset_set(p))
    return v


def patch_summary(p: Patch) -> dict[str, Any]:
    """A JSON-friendly one-patch summary (list / show)."""
    return {"patch_id": p.patch_id, "region": p.region, "status": p.status, "confidence": round(p.confidence, 4),
            "tiles": p.tiles, "ops": p.op_counts(), "base_version": p.base_version,
            "applied_version": p.applied_version, "logs": len(p.provenance.get("logs", [])),
            "support": p.provenance.get("support"), "reasons": p.reasons,
            "created_at": None if p.created_at is None else str(p.created_at)}
