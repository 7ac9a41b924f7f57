-- Copy the observations of the tiles a patch's apply is about to reset (`$keep_ids`, a BIGINT list)
-- into patch_observations (changedet.patches.kept_evidence.keep_evidence). Parameters: patch_id, region, keep_ids.
INSERT INTO patch_observations (patch_id, region, obs_id, log_id, cls, wkb, xmin, ymin, xmax, ymax, score, tile_id)
SELECT $patch_id, region, obs_id, log_id, cls, wkb, xmin, ymin, xmax, ymax, score, tile_id
FROM observations
WHERE region = $region AND list_contains($keep_ids::BIGINT[], tile_id)
ON CONFLICT DO NOTHING;
