-- element_changes: what each map version changed, one row per (region, version, element): 'added' (an element id
-- not live before), 'retired' (an element gone) or 'modified' (the same id with new content: a replace), with the
-- version's kind, note and time and, where a patch made the version (its note names it: "patch <id> ..."), the
-- patch: id, confidence, the drive logs behind it (traversals), its support and the op's own evidence. Geometry is
-- the element after the change (before it, for a retired one): WKB in the region frame, with its bbox.
-- `changedet changelog --from V1 --to V2` nets these steps out between two versions (sql/queries/changelog.sql);
-- from V to V + 1 the two agree row for row. A rollback's re-inserted copies show as 'added' again.
CREATE OR REPLACE VIEW element_changes AS
WITH ev AS (
    SELECT region, element_id, version_added AS version, TRUE AS arriving, cls, attrs, wkb, content_hash,
           xmin, ymin, xmax, ymax
    FROM elements
    UNION ALL
    SELECT region, element_id, version_retired AS version, FALSE AS arriving, cls, attrs, wkb, content_hash,
           xmin, ymin, xmax, ymax
    FROM elements
    WHERE version_retired IS NOT NULL
), step AS (
    SELECT region, element_id, version,
           any_value(content_hash) FILTER (WHERE NOT arriving) AS hash_before,
           any_value(content_hash) FILTER (WHERE arriving) AS hash_after,
           coalesce(any_value(cls) FILTER (WHERE arriving), any_value(cls) FILTER (WHERE NOT arriving)) AS cls,
           coalesce(any_value(attrs) FILTER (WHERE arriving), any_value(attrs) FILTER (WHERE NOT arriving)) AS attrs,
           coalesce(any_value(wkb) FILTER (WHERE arriving), any_value(wkb) FILTER (WHERE NOT arriving)) AS wkb,
           coalesce(any_value(xmin) FILTER (WHERE arriving), any_value(xmin) FILTER (WHERE NOT arriving)) AS xmin,
           coalesce(any_value(ymin) FILTER (WHERE arriving), any_value(ymin) FILTER (WHERE NOT arriving)) AS ymin,
           coalesce(any_value(xmax) FILTER (WHERE arriving), any_value(xmax) FILTER (WHERE NOT arriving)) AS xmax,
           coalesce(any_value(ymax) FILTER (WHERE arriving), any_value(ymax) FILTER (WHERE NOT arriving)) AS ymax
    FROM ev
    GROUP BY region, element_id, version
)
SELECT s.region, s.version, s.element_id, s.cls,
       ['divider', 'ped_crossing', 'boundary'][s.cls + 1] AS class,
       CASE WHEN s.hash_before IS NULL THEN 'added' WHEN s.hash_after IS NULL THEN 'retired' ELSE 'modified' END
           AS change,
       v.kind AS version_kind, v.note AS version_note, v.created_at AS version_at,
       p.patch_id, p.status AS patch_status, p.confidence AS patch_confidence,
       json_array_length(p.provenance -> 'logs') AS traversals,
       TRY_CAST(p.provenance ->> 'support' AS INTEGER) AS support,
       list_filter(CAST(json_extract(p.ops, '$[*]') AS JSON[]), lambda o: o ->> 'element_id' = s.element_id)[1]
           -> 'evidence' AS op_evidence,
       s.hash_before, s.hash_after, s.attrs, s.wkb, s.xmin, s.ymin, s.xmax, s.ymax
FROM step s
JOIN map_versions v ON v.region = s.region AND v.version = s.version
LEFT JOIN patches p ON v.kind = 'patch' AND p.region = s.region
                   AND p.patch_id = regexp_extract(v.note, '^patch ([^\s:(]+)', 1)
WHERE s.hash_before IS DISTINCT FROM s.hash_after;
