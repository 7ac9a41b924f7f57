-- The region's 'changed' and 'patched' tiles that tile_wgs84 has no bounds for yet
-- (changedet.decide.sync_changed_tiles computes them with pyproj before rewriting changed_tile_state).
SELECT s.tile_id
FROM tile_state s ANTI JOIN tile_wgs84 g ON g.region = s.region AND g.tile_id = s.tile_id
WHERE s.region = $region AND s.state IN ('changed', 'patched')
ORDER BY s.tile_id;
