-- delivery_lane_hashes: content hash of every stored lane of a region (lanes are replaced by id).
SELECT lane_id, content_hash FROM lanes WHERE region = $region;
