-- Copy the cell evidence of the tiles a patch's apply is about to reset (`$keep_ids`, a BIGINT list)
-- into patch_cell_evidence (changedet.patches.kept_evidence.keep_evidence). Parameters: patch_id, region, keep_ids.
INSERT INTO patch_cell_evidence (patch_id, region, tile_id, cell, traversals, sum_err)
SELECT $patch_id, region, tile_id, cell, traversals, sum_err
FROM cell_evidence
WHERE region = $region AND traversals > 0 AND list_contains($keep_ids::BIGINT[], tile_id)
ON CONFLICT DO NOTHING;
