-- tile_evidence_summary: per tile, what the traversals saw (tile_traversals), what the cells hold
-- (cell_evidence), how many vectors were observed (observations) and the decision (tile_state).
-- err_share = erroneous / (erroneous + reliable) mass over the tile's occupied cells; vec_*_m: the vector
-- evidence summed over traversals (metres of prior unseen / of vectors the prior lacks, changedet.vector_evidence).
CREATE OR REPLACE VIEW tile_evidence_summary AS
WITH tr AS (
    SELECT region, tile_id, count(DISTINCT log_id) AS traversals, sum(cells_observed) AS cells_observed,
           sum(prior_occupied) AS prior_occupied, sum(err_mass) AS err_mass, sum(rel_mass) AS rel_mass,
           min(observed_at) AS first_seen, max(observed_at) AS last_seen,
           sum(vec_prior_m) AS vec_prior_m, sum(vec_missing_m) AS vec_missing_m, sum(vec_new_m) AS vec_new_m
    FROM tile_traversals GROUP BY region, tile_id
), ce AS (
    SELECT region, tile_id, count(*) AS cells_with_evidence, max(traversals) AS max_cell_traversals,
           sum(sum_rel) AS cell_rel, sum(sum_err) AS cell_err, sum(sum_empty) AS cell_empty
    FROM cell_evidence GROUP BY region, tile_id
), ob AS (
    SELECT region, tile_id, count(*) AS observations, count(DISTINCT log_id) AS observing_logs
    FROM observations WHERE tile_id IS NOT NULL GROUP BY region, tile_id
), keys AS (
    SELECT region, tile_id FROM tr UNION SELECT region, tile_id FROM ce
    UNION SELECT region, tile_id FROM ob UNION SELECT region, tile_id FROM tile_state
)
SELECT keys.region, keys.tile_id, s.state, s.posterior, s.support,
       coalesce(tr.traversals, 0) AS traversals, tr.cells_observed, tr.prior_occupied,
       tr.err_mass, tr.rel_mass, tr.err_mass / nullif(tr.err_mass + tr.rel_mass, 0) AS err_share,
       tr.first_seen, tr.last_seen, tr.vec_prior_m, tr.vec_missing_m, tr.vec_new_m,
       coalesce(ce.cells_with_evidence, 0) AS cells_with_evidence, ce.max_cell_traversals,
       ce.cell_rel, ce.cell_err, ce.cell_empty,
       coalesce(ob.observations, 0) AS observations, coalesce(ob.observing_logs, 0) AS observing_logs
FROM keys
LEFT JOIN tr ON tr.region = keys.region AND tr.tile_id = keys.tile_id
LEFT JOIN ce ON ce.region = keys.region AND ce.tile_id = keys.tile_id
LEFT JOIN ob ON ob.region = keys.region AND ob.tile_id = keys.tile_id
LEFT JOIN tile_state s ON s.region = keys.region AND s.tile_id = keys.tile_id;
