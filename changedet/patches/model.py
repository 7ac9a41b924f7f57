"""A map patch: the operations for one connected group of changed tiles, its status and confidence.

The data type the patch stages share (changedet.patches.build makes patches, .lifecycle stores and
applies them, .vet and .review judge and draw them)."""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from typing import Any

import numpy as np

from mapstore.versioning import Op

# 'conflict': applied, then a delivery changed its elements (changedet.patches.rebase); 'superseded': such a
# conflict resolved in the delivery's favour (sql/migrations/007_patch_conflicts.sql).
PATCH_STATUSES = ("candidate", "approved", "needs_review", "rejected", "applied", "rolled_back", "conflict",
                  "superseded")
PENDING = ("candidate", "needs_review", "approved")


@dataclass
class Patch:
    """A set of operations for one connected group of changed tiles."""

    patch_id: str
    region: str
    tiles: list[int]
    ops: list[Op]
    provenance: dict[str, Any]
    confidence: float
    status: str = "candidate"
    reasons: list[str] = field(default_factory=list)
    applied_version: int | None = None
    created_at: datetime | None = None

    @property
    def base_version(self) -> int | None:
        v = self.provenance.get("base_version")
        return None if v is None else int(v)

    def op_counts(self) -> dict[str, int]:
        out = {"add": 0, "retire": 0, "replace": 0}
        for op in self.ops:
            out[op.kind] += 1
        return out


def patch_confidence(ops: list[Op], prov: dict[str, Any]) -> float:
    """Mean posterior of the group's tiles x the weakest op's confidence (in [0, 1])."""
    post = [t["posterior"] for t in prov["evidence"].values() if t["posterior"] is not None]
    p = float(np.mean(post)) if post else 1.0
    return float(p * min(op.evidence.get("confidence", 1.0) for op in ops))
