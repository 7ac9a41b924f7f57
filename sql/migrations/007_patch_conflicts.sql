-- 007_patch_conflicts: two patch statuses for map deliveries (changedet.patches.rebase, docs/decisions.md
-- "Map deliveries and local patches"): 'conflict' (an applied patch whose elements a new delivery changed; it
-- waits for `changedet patches resolve --keep ours|theirs`) and 'superseded' (resolved in the delivery's favour).
-- DuckDB cannot alter a CHECK constraint, so the table is rebuilt with every row; the views that read it are
-- dropped here and re-created after the migrations (sql.install_views).
DROP VIEW IF EXISTS pending_patches;
DROP VIEW IF EXISTS element_history;
CREATE TABLE patches_007 (
    patch_id        VARCHAR PRIMARY KEY,
    region          VARCHAR NOT NULL,
    status          VARCHAR NOT NULL CHECK (status IN ('candidate', 'approved', 'needs_review', 'rejected',
                                                       'applied', 'rolled_back', 'conflict', 'superseded')),
    tiles           JSON,
    ops             JSON,
    provenance      JSON,
    confidence      DOUBLE,
    reasons         JSON,
    created_at      TIMESTAMP NOT NULL DEFAULT current_timestamp,
    applied_version INTEGER
);
INSERT INTO patches_007 (patch_id, region, status, tiles, ops, provenance, confidence, reasons, created_at,
                         applied_version)
SELECT patch_id, region, status, tiles, ops, provenance, confidence, reasons, created_at, applied_version
FROM patches;
DROP TABLE patches;
ALTER TABLE patches_007 RENAME TO patches;
