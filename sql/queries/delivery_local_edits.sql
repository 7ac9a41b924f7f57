-- delivery_local_edits: elements of a region whose live state differs from their base row (mapstore.delivery):
-- 'edited' (live with other content), 'retired' (a base element not live), 'added' (live, no base row).
WITH base AS (
    SELECT e.element_id, e.content_hash
    FROM elements e
    JOIN map_versions v ON v.region = e.region AND v.version = e.version_added AND v.kind = 'import'
    WHERE e.region = $region
    QUALIFY row_number() OVER (PARTITION BY e.element_id ORDER BY e.version_added DESC) = 1
), live AS (
    SELECT element_id, content_hash FROM elements WHERE region = $region AND version_retired IS NULL
)
SELECT coalesce(l.element_id, b.element_id) AS element_id,
       CASE WHEN b.element_id IS NULL THEN 'added' WHEN l.element_id IS NULL THEN 'retired' ELSE 'edited' END AS kind
FROM live l FULL OUTER JOIN base b ON b.element_id = l.element_id
WHERE l.content_hash IS DISTINCT FROM b.content_hash
ORDER BY 1;
