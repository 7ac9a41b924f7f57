-- What a store's rows refer to that does not exist (mapstore.integrity.check_store, `changedet store check`):
-- one row per kind of problem, with how many rows have it and one example. Rows with n = 0 are no problem.
SELECT 'elements of a region the store does not have' AS problem, count(*) AS n,
       any_value(region || ' ' || element_id) AS example
FROM elements WHERE region NOT IN (SELECT name FROM regions)
UNION ALL
SELECT 'elements added at a map version their region does not have', count(*),
       any_value(e.region || ' ' || e.element_id || ' v' || e.version_added)
FROM elements AS e
WHERE NOT EXISTS (SELECT 1 FROM map_versions AS v WHERE v.region = e.region AND v.version = e.version_added)
UNION ALL
SELECT 'elements retired at a map version their region does not have', count(*),
       any_value(e.region || ' ' || e.element_id || ' v' || e.version_retired)
FROM elements AS e
WHERE e.version_retired IS NOT NULL
  AND NOT EXISTS (SELECT 1 FROM map_versions AS v WHERE v.region = e.region AND v.version = e.version_retired)
UNION ALL
SELECT 'elements retired no later than they were added', count(*),
       any_value(region || ' ' || element_id || ' v' || version_added || '-v' || version_retired)
FROM elements WHERE version_retired IS NOT NULL AND version_retired <= version_added
UNION ALL
SELECT 'map versions of a region the store does not have', count(*), any_value(region || ' v' || version)
FROM map_versions WHERE region NOT IN (SELECT name FROM regions)
UNION ALL
SELECT 'map versions made from a version that does not exist', count(*),
       any_value(m.region || ' v' || m.version || ' from v' || m.parent_version)
FROM map_versions AS m
WHERE coalesce(m.parent_version, 0) <> 0
  AND NOT EXISTS (SELECT 1 FROM map_versions AS p WHERE p.region = m.region AND p.version = m.parent_version)
UNION ALL
SELECT 'patches of a region the store does not have', count(*), any_value(patch_id || ' ' || region)
FROM patches WHERE region NOT IN (SELECT name FROM regions)
UNION ALL
SELECT 'patches applied at a map version that does not exist', count(*),
       any_value(p.patch_id || ' v' || p.applied_version)
FROM patches AS p
WHERE p.applied_version IS NOT NULL
  AND NOT EXISTS (SELECT 1 FROM map_versions AS v WHERE v.region = p.region AND v.version = p.applied_version)
UNION ALL
SELECT 'patches marked applied without a map version', count(*), any_value(patch_id)
FROM patches WHERE status = 'applied' AND applied_version IS NULL;
