-- delivery_tiles_with_evidence: those of the tiles in the registered table _delivery_tiles that have a decision
-- state or per-traversal evidence (changedet.patches.rebase re-decides them after a delivery; a tile no drive has
-- seen has nothing to re-decide).
SELECT tile_id FROM tile_state WHERE region = $region AND tile_id IN (SELECT tile_id FROM _delivery_tiles)
UNION
SELECT tile_id FROM tile_traversals WHERE region = $region AND tile_id IN (SELECT tile_id FROM _delivery_tiles)
ORDER BY tile_id;
