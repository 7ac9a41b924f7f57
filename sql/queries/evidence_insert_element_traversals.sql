-- Per (tile, prior element, log) vector and own-cell PACE evidence from the delta `delta_elements`
-- (changedet.ingest), grouped to unique keys first (DESIGN.md, "Upserts"). A log is ingested once, so its keys are new.
INSERT INTO element_traversals (region, tile_id, element_id, log_id, seen_m, missing_m, cls, err_m, rel_m)
SELECT $region, tile_id, element_id, log_id, sum(seen_m), sum(missing_m), any_value(cls), sum(err_m), sum(rel_m)
FROM delta_elements
GROUP BY tile_id, element_id, log_id;
