-- The observations the review's drives panel draws for a patch (changedet.patches.kept_evidence.observations):
-- those whose bbox overlaps the frame, kept ones for the tiles the patch's apply reset (`$kept_ids`),
-- live ones elsewhere. Parameters: region, patch_id, kept_ids, xmin, xmax, ymin, ymax.
SELECT obs_id, log_id, cls, wkb, score
FROM observations
WHERE region = $region AND xmax >= $xmin AND xmin <= $xmax AND ymax >= $ymin AND ymin <= $ymax
  AND (tile_id IS NULL OR NOT list_contains($kept_ids::BIGINT[], tile_id))
UNION ALL
SELECT obs_id, log_id, cls, wkb, score
FROM patch_observations
WHERE patch_id = $patch_id AND xmax >= $xmin AND xmin <= $xmax AND ymax >= $ymin AND ymin <= $ymax
ORDER BY obs_id;
