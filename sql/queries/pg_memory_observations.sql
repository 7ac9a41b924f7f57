-- The fleet's earlier predictions in one region: PGMapNet's global map memory (changedet.pg_source).
-- Every traversal-level local-map vector the store holds (changedet.ingest), in a stable order.
SELECT obs_id, log_id, cls, wkb, score
FROM observations
WHERE region = $region
ORDER BY obs_id;
