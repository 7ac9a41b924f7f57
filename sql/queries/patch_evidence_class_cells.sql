-- The cells the review's "what is there" panel draws (changedet.patches.review_classes.class_raster): per tile of
-- the frame, the kept evidence of the tiles a patch's apply reset (`$kept_ids`, changedet.patches.kept_evidence),
-- else the live evidence; only cells a traversal with class probabilities observed (migration 011).
-- Per cell: class_traversals and the mean P(divider), P(ped_crossing), P(boundary) over them.
-- Parameters: region, patch_id ('' for none), frame_ids, kept_ids (BIGINT lists).
SELECT tile_id, cell, class_traversals, sum_div / class_traversals, sum_xw / class_traversals,
       sum_bnd / class_traversals
FROM cell_evidence
WHERE region = $region AND class_traversals > 0 AND list_contains($frame_ids::BIGINT[], tile_id)
  AND NOT list_contains($kept_ids::BIGINT[], tile_id)
UNION ALL
SELECT tile_id, cell, class_traversals, sum_div / class_traversals, sum_xw / class_traversals,
       sum_bnd / class_traversals
FROM patch_cell_evidence
WHERE patch_id = $patch_id AND class_traversals > 0 AND list_contains($frame_ids::BIGINT[], tile_id)
ORDER BY tile_id, cell;
