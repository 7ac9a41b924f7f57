-- Copy the cell evidence of the tiles a patch's apply is about to reset (`$keep_ids`, a BIGINT list)
-- into patch_cell_evidence (changedet.patches.kept_evidence.keep_evidence), the "what is there" sums with it
-- (migration 011). Parameters: patch_id, region, keep_ids.
INSERT INTO patch_cell_evidence (patch_id, region, tile_id, cell, traversals, sum_err, class_traversals, sum_div,
                                 sum_xw, sum_bnd)
SELECT $patch_id, region, tile_id, cell, traversals, sum_err, class_traversals, sum_div, sum_xw, sum_bnd
FROM cell_evidence
WHERE region = $region AND traversals > 0 AND list_contains($keep_ids::BIGINT[], tile_id)
ON CONFLICT DO NOTHING;
