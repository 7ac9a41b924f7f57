-- The changelog of region $1 from map version $2 to version $3 ($2 < $3): every element whose content differs
-- between the two versions, 'added' (not live at $2), 'retired' (not live at $3) or 'modified' (live at both,
-- other content), with the last version step in ($2, $3] that touched it (sql/views/07_element_changes.sql: its
-- kind, note, patch and the patch's evidence). An element changed and changed back in between is not listed.
-- Geometry: the element at $3 (at $2 for a retired one). Parameters: region, from version, to version.
WITH a AS (
    SELECT element_id, content_hash, wkb, attrs
    FROM elements
    WHERE region = $1 AND version_added <= $2 AND (version_retired IS NULL OR version_retired > $2)
), b AS (
    SELECT element_id, content_hash, wkb, attrs
    FROM elements
    WHERE region = $1 AND version_added <= $3 AND (version_retired IS NULL OR version_retired > $3)
), net AS (
    SELECT coalesce(b.element_id, a.element_id) AS element_id,
           CASE WHEN a.element_id IS NULL THEN 'added' WHEN b.element_id IS NULL THEN 'retired' ELSE 'modified' END
               AS change,
           a.content_hash AS hash_before, b.content_hash AS hash_after,
           coalesce(b.wkb, a.wkb) AS wkb, coalesce(b.attrs, a.attrs) AS attrs
    FROM a FULL OUTER JOIN b ON a.element_id = b.element_id
    WHERE a.element_id IS NULL OR b.element_id IS NULL OR a.content_hash <> b.content_hash
), last AS (
    SELECT c.*, row_number() OVER (PARTITION BY c.element_id ORDER BY c.version DESC) AS k
    FROM element_changes c
    WHERE c.region = $1 AND c.version > $2 AND c.version <= $3
)
SELECT n.element_id, n.change, l.cls, l.class, l.version, l.version_kind, l.version_note, l.version_at,
       l.patch_id, l.patch_status, l.patch_confidence, l.traversals, l.support, l.op_evidence,
       n.hash_before, n.hash_after, n.attrs, n.wkb
FROM net n
JOIN last l ON l.element_id = n.element_id AND l.k = 1
ORDER BY n.element_id;
