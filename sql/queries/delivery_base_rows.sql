-- delivery_base_rows: a region's base (mapstore.delivery): per element id, the latest row an `import` version
-- added, live or not (a patch may have retired or re-drawn it since).
SELECT e.element_id, e.cls, CAST(e.attrs AS VARCHAR) AS attrs, e.wkb, e.content_hash, e.version_added
FROM elements e
JOIN map_versions v ON v.region = e.region AND v.version = e.version_added AND v.kind = 'import'
WHERE e.region = $region
QUALIFY row_number() OVER (PARTITION BY e.element_id ORDER BY e.version_added DESC) = 1
ORDER BY e.element_id;
