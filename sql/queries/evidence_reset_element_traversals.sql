-- Clear the per-element vector evidence of tiles whose prior a patch changed (changedet.decide.reset_tiles).
DELETE FROM element_traversals WHERE region = $region AND tile_id IN (SELECT tile_id FROM reset_ids);
