-- Per-(tile, log) summaries of a region for the change decision (changedet.decide).
SELECT tile_id, log_id, cells_observed, prior_occupied, err_mass, rel_mass, observed_at,
       coalesce(vec_prior_m, 0) AS vec_prior_m, coalesce(vec_missing_m, 0) AS vec_missing_m,
       coalesce(vec_new_m, 0) AS vec_new_m
FROM tile_traversals
WHERE region = $region
ORDER BY tile_id, observed_at, log_id;
