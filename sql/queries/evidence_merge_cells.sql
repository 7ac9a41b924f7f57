-- Merge a delta of per-traversal cell means into cell_evidence (changedet.ingest).
-- The delta (registered as `delta_cells`) may hold several rows per cell (several traversals in
-- one batch): it is GROUP BY'd to unique keys first, because DuckDB silently collapses duplicate
-- keys inside one INSERT ... ON CONFLICT or MERGE (DESIGN.md, "Upserts"). Sums combine exactly.
-- MERGE rather than INSERT ... ON CONFLICT: same result, ~1.5x faster on 20k-row deltas (DuckDB 2.0).
-- The class sums (migration 011) are merged the same way; class_traversals counts the delta rows that had them.
MERGE INTO cell_evidence AS t
USING (
    SELECT $region AS region, tile_id, cell, sum(traversals) AS traversals, sum(mean_rel) AS sum_rel,
           sum(mean_err) AS sum_err, sum(mean_empty) AS sum_empty, max(last_seen) AS last_seen,
           sum(class_traversals) AS class_traversals, sum(mean_div) AS sum_div, sum(mean_xw) AS sum_xw,
           sum(mean_bnd) AS sum_bnd
    FROM delta_cells
    GROUP BY tile_id, cell
) AS d
ON t.region = d.region AND t.tile_id = d.tile_id AND t.cell = d.cell
WHEN MATCHED THEN UPDATE SET
    traversals = t.traversals + d.traversals,
    sum_rel    = t.sum_rel + d.sum_rel,
    sum_err    = t.sum_err + d.sum_err,
    sum_empty  = t.sum_empty + d.sum_empty,
    last_seen  = CASE WHEN t.last_seen IS NULL OR d.last_seen > t.last_seen THEN d.last_seen ELSE t.last_seen END,
    class_traversals = t.class_traversals + d.class_traversals,
    sum_div    = t.sum_div + d.sum_div,
    sum_xw     = t.sum_xw + d.sum_xw,
    sum_bnd    = t.sum_bnd + d.sum_bnd
WHEN NOT MATCHED THEN INSERT (region, tile_id, cell, traversals, sum_rel, sum_err, sum_empty, last_seen,
                              class_traversals, sum_div, sum_xw, sum_bnd)
    VALUES (d.region, d.tile_id, d.cell, d.traversals, d.sum_rel, d.sum_err, d.sum_empty, d.last_seen,
            d.class_traversals, d.sum_div, d.sum_xw, d.sum_bnd);
