-- tile_overview: every tile with a decision state, with its bounds in the region frame (metres)
-- and in WGS84 (from tile_wgs84; NULL until the writer filled them).
-- Tile ids pack tx * 2^32 + (ty + 2^31) (mapstore/tiles.py); DuckDB's integer // and % truncate
-- toward zero, so the low word is taken modulo 2^32 explicitly. 50.0 = mapstore.tiles.TILE_SIZE
-- (tests/test_views.py checks the bounds against mapstore.tiles.tile_bounds).
-- The 'changed' and 'patched' tiles come from changed_tile_state (sql/migrations/003_changed_tile_state.sql,
-- kept in sync by every writer of tile_state), the others from tile_state + tile_wgs84. The second branch
-- says `state <> 'changed' AND state <> 'patched'` (not NOT IN): with a filter state = 'changed' DuckDB
-- then sees the contradiction and drops the branch, so the query never scans the 1 M-row tables.
CREATE OR REPLACE VIEW tile_overview AS
WITH t AS (
    SELECT s.*, ((s.tile_id % 4294967296) + 4294967296) % 4294967296 AS low_word
    FROM tile_state s
    WHERE s.state <> 'changed' AND s.state <> 'patched'
), k AS (
    SELECT t.*, (t.tile_id - t.low_word) // 4294967296 AS tx, t.low_word - 2147483648 AS ty FROM t
)
SELECT c.region, c.tile_id, c.tx, c.ty, c.state, c.posterior, c.support, c.last_seen, c.updated_at,
       c.xmin, c.ymin, c.xmax, c.ymax, c.lon_min, c.lat_min, c.lon_max, c.lat_max
FROM changed_tile_state c
UNION ALL
SELECT k.region, k.tile_id, k.tx, k.ty, k.state, k.posterior, k.support, k.last_seen, k.updated_at,
       CAST(k.tx AS DOUBLE) * 50 AS xmin, CAST(k.ty AS DOUBLE) * 50 AS ymin,
       CAST(k.tx + 1 AS DOUBLE) * 50 AS xmax, CAST(k.ty + 1 AS DOUBLE) * 50 AS ymax,
       g.lon_min, g.lat_min, g.lon_max, g.lat_max
FROM k LEFT JOIN tile_wgs84 g ON g.region = k.region AND g.tile_id = k.tile_id;
