-- Tiles of a bootstrap region that enough drive logs observed to build its map there
-- (changedet.patches.bootstrap): at least $min_logs distinct logs with observed cells in the tile.
SELECT tile_id
FROM tile_traversals
WHERE region = $region AND cells_observed > 0
GROUP BY tile_id
HAVING count(DISTINCT log_id) >= $min_logs
ORDER BY tile_id;
