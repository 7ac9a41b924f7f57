-- Bounding box (region metres) of a region's live prior elements: where its drives can be.
SELECT min(xmin), min(ymin), max(xmax), max(ymax), count(*)
FROM elements
WHERE region = $region AND version_retired IS NULL;
