-- delivery_live_among: which ids of the registered table _delivery_ids are live in the region.
SELECT element_id FROM elements
WHERE region = $region AND version_retired IS NULL AND element_id IN (SELECT element_id FROM _delivery_ids)
ORDER BY element_id;
