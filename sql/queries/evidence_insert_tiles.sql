-- Per (tile, log) traversal summaries from the delta `delta_tiles` (changedet.ingest); grouped to
-- unique keys first (DESIGN.md, "Upserts"). A log is ingested once, so its keys are new.
INSERT INTO tile_traversals (region, tile_id, log_id, cells_observed, prior_occupied, err_mass, rel_mass,
                             observed_at, vec_prior_m, vec_missing_m, vec_new_m)
SELECT $region, tile_id, log_id, sum(cells_observed), sum(prior_occupied), sum(err_mass), sum(rel_mass),
       max(observed_at), sum(vec_prior_m), sum(vec_missing_m), sum(vec_new_m)
FROM delta_tiles
GROUP BY tile_id, log_id;
