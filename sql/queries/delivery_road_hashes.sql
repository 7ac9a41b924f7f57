-- delivery_road_hashes: content hash of every stored SD road of a region (replaced by id).
SELECT road_id, content_hash FROM sd_roads WHERE region = $region;
