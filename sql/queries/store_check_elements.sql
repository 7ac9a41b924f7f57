-- Every stored element's geometry and bounding box (mapstore.integrity checks the WKB parses and the bbox columns
-- match it), streamed in batches.
SELECT region, element_id, version_added, wkb, xmin, ymin, xmax, ymax FROM elements ORDER BY region, element_id;
