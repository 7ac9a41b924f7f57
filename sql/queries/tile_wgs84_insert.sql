-- WGS84 bounds of tiles that have none yet, from the registered relation `new_wgs84(tile_id, lon_min,
-- lat_min, lon_max, lat_max)` (changedet.decide.sync_changed_tiles).
INSERT INTO tile_wgs84 (region, tile_id, lon_min, lat_min, lon_max, lat_max)
SELECT $region, tile_id, lon_min, lat_min, lon_max, lat_max FROM new_wgs84;
