-- delivery_restore_base: copy the base rows (mapstore.delivery) of the ids in the registered table
-- _delivery_ids as rows live from $version (byte for byte, content hash kept). The caller retired them first.
INSERT INTO elements (region, element_id, cls, attrs, wkb, xmin, ymin, xmax, ymax, version_added, version_retired,
                      content_hash)
SELECT e.region, e.element_id, e.cls, e.attrs, e.wkb, e.xmin, e.ymin, e.xmax, e.ymax, $version, NULL, e.content_hash
FROM elements e
JOIN map_versions v ON v.region = e.region AND v.version = e.version_added AND v.kind = 'import'
WHERE e.region = $region AND e.version_added < $version AND e.element_id IN (SELECT element_id FROM _delivery_ids)
QUALIFY row_number() OVER (PARTITION BY e.element_id ORDER BY e.version_added DESC) = 1;
