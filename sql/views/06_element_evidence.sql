-- element_evidence: per (tile, prior element), what the traversals said about it (element_traversals, migrations
-- 004 and 005): how many drives saw it well, how much of it their vectors missed, and PACE's erroneous share on
-- its own cells (away from other prior elements) pooled over them and per drive. A crossing whose own share
-- reaches DecisionConfig.elem_vote_share in a drive is that drive's "changed" vote (changedet.decide).
-- cls is NULL for rows written before migration 005 (they carry no PACE masses).
CREATE OR REPLACE VIEW element_evidence AS
SELECT et.region, et.tile_id, et.element_id, any_value(et.cls) AS cls,
       count(DISTINCT et.log_id) AS traversals,
       sum(et.seen_m) AS seen_m, sum(et.missing_m) AS missing_m,
       sum(et.err_m) AS err_m, sum(et.rel_m) AS rel_m,
       sum(et.err_m) / nullif(sum(et.err_m) + sum(et.rel_m), 0) AS err_share,
       max(et.err_m / nullif(et.err_m + et.rel_m, 0)) AS max_traversal_err_share,
       s.state AS tile_state
FROM element_traversals et
LEFT JOIN tile_state s ON s.region = et.region AND s.tile_id = et.tile_id
GROUP BY et.region, et.tile_id, et.element_id, s.state;
