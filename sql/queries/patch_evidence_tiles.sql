-- The tiles whose evidence was kept for a patch when its apply reset them (changedet.patches.kept_evidence).
-- Parameter: patch_id.
SELECT tile_id FROM patch_cell_evidence WHERE patch_id = $patch_id
UNION
SELECT tile_id FROM patch_observations WHERE patch_id = $patch_id AND tile_id IS NOT NULL
ORDER BY tile_id;
