-- Second half (changedet.decide.sync_changed_tiles): the region's 'changed' and 'patched' tiles of
-- tile_state with their bounds; the tile-id decoding is tile_overview's (sql/views/01_tile_overview.sql).
INSERT INTO changed_tile_state
WITH t AS (
    SELECT s.*, ((s.tile_id % 4294967296) + 4294967296) % 4294967296 AS low_word
    FROM tile_state s
    WHERE s.region = $region AND s.state IN ('changed', 'patched')
), k AS (
    SELECT t.*, (t.tile_id - t.low_word) // 4294967296 AS tx, t.low_word - 2147483648 AS ty FROM t
)
SELECT k.region, k.tile_id, k.tx, k.ty, k.state, k.posterior, k.support, k.last_seen, k.updated_at,
       CAST(k.tx AS DOUBLE) * 50, CAST(k.ty AS DOUBLE) * 50, CAST(k.tx + 1 AS DOUBLE) * 50,
       CAST(k.ty + 1 AS DOUBLE) * 50, g.lon_min, g.lat_min, g.lon_max, g.lat_max
FROM k LEFT JOIN tile_wgs84 g ON g.region = k.region AND g.tile_id = k.tile_id;
