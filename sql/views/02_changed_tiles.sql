-- changed_tiles: tiles the decision stage found changed, and those already patched since
-- (state 'changed' or 'patched'), with posterior, support (independent traversals), last seen,
-- bounds in region metres (xmin..ymax) and WGS84 (lon_min..lat_max).
-- It reads the small table changed_tile_state (sql/migrations/003_changed_tile_state.sql), which every
-- writer of tile_state keeps in sync in the same transaction, not tile_state + tile_wgs84 (1 M rows each
-- in a 50 km x 50 km region; docs/scaling.md).
CREATE OR REPLACE VIEW changed_tiles AS
SELECT region, tile_id, state, posterior, support, last_seen, updated_at,
       xmin, ymin, xmax, ymax, lon_min, lat_min, lon_max, lat_max
FROM changed_tile_state;
