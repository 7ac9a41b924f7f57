-- Is the region mapped by the pipeline itself (bootstrap)? It has an SD road layer, and no map
-- element ever came from an import: every HD element it has, the nightly flow's patches made.
SELECT
    (SELECT count(*) FROM sd_roads WHERE region = $region) AS sd_roads,
    (SELECT count(*)
     FROM elements e JOIN map_versions v ON v.region = e.region AND v.version = e.version_added
     WHERE e.region = $region AND v.kind = 'import') AS imported_elements;
