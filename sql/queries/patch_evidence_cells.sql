-- The cells the review's heat map draws for a patch (changedet.patches.kept_evidence.error_cells): per tile of the
-- frame, the kept evidence of the tiles the patch's apply reset (`$kept_ids`), else the live evidence.
-- Parameters: region, patch_id; frame_ids, kept_ids (BIGINT lists).
SELECT tile_id, cell, sum_err / traversals AS err
FROM cell_evidence
WHERE region = $region AND traversals > 0 AND list_contains($frame_ids::BIGINT[], tile_id)
  AND NOT list_contains($kept_ids::BIGINT[], tile_id)
UNION ALL
SELECT tile_id, cell, sum_err / traversals AS err
FROM patch_cell_evidence
WHERE patch_id = $patch_id AND traversals > 0 AND list_contains($frame_ids::BIGINT[], tile_id)
ORDER BY tile_id, cell;
